"""The PIL client for real: an unreachable edge node, an edge node killed mid-episode, lock-step and
real-time modes against a real edge server on the smoke pipeline's bundles."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import _run, free_port
from edgedrive.core.config import from_dict
from edgedrive.edge import auth
from edgedrive.evaluate.edge_node import EdgeNode
from edgedrive.evaluate.pil import PilFailed, run_pil
from edgedrive.evaluate.pil_client import EdgeClient, EdgeUnreachable

pytestmark = pytest.mark.slow


def _cfg(repo: Path, **edge):
    cfg = from_dict(yaml.safe_load((repo / "params.yaml").read_text()))
    paths = {f.name: str(repo / getattr(cfg.paths, f.name)) for f in dataclasses.fields(cfg.paths)}
    cfg = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, **paths))
    return dataclasses.replace(cfg, edge=dataclasses.replace(cfg.edge, **edge))


def test_unreachable_edge_node_fails_within_the_timeout():
    client = EdgeClient("127.0.0.1", free_port(), connect_timeout_s=1.0, reply_timeout_s=1.0)
    start = time.monotonic()
    with pytest.raises(EdgeUnreachable, match=r"not reachable within 1 s"):
        client.connect()
    assert time.monotonic() - start < 3.0


def test_lockstep_on_host_runtime_matches_the_host_baseline(smoke_built):
    """The fp32 bundle through the PIL (edge node, socket, sealed packets) drives exactly the episodes the
    host drove for the dataset: same seeds, same sampling noise, same model, so every distance is the
    same number and the ratios are 1. The INT8 run's ratios are its mean over the host baseline's.
    (Whether INT8 drives like fp32 is not asked of the smoke agent: its episodes end off the road within
    5-11 s, where an action-mean RMSE of 0.002 moved one from 27.6 m to 40.5 m; the distance_ratio gate
    asks it of the trained agent on every default run.)"""
    from edgedrive.deploy.dataset import host_rows as dataset_rows

    cfg = _cfg(smoke_built, runtime="host")
    host_rows = dataset_rows(cfg.paths.dataset)[: cfg.pil.episodes]
    fp32 = run_pil(dataclasses.replace(cfg, pil=dataclasses.replace(cfg.pil, precision="fp32")))
    assert [r["distance_m"] for r in fp32["episodes"]] == [r["distance_m"] for r in host_rows]
    assert [r["outcome"] for r in fp32["episodes"]] == [r["outcome"] for r in host_rows]
    assert fp32["distance_ratio"] == 1.0 and fp32["reward_ratio"] == 1.0

    report = run_pil(cfg)
    assert report["precision"] == "int8" and report["runtime"] == "host" and not report["emulated"]
    assert len(report["episodes"]) == cfg.pil.episodes
    lat = report["latency"]
    assert lat["loop_ms_median"] >= lat["edge_compute_ms_median"] > 0
    assert lat["comm_ms_median"] >= 0
    pil_mean = sum(r["distance_m"] for r in report["episodes"]) / len(report["episodes"])
    host_mean = sum(r["distance_m"] for r in host_rows) / len(host_rows)
    assert report["host_baseline"]["distance_m"] == pytest.approx(host_mean, rel=1e-12)
    assert report["distance_ratio"] == pytest.approx(pil_mean / host_mean, rel=1e-12)


def test_realtime_mode_counts_deadline_misses(smoke_built):
    cfg = _cfg(smoke_built, runtime="host")
    fast = dataclasses.replace(cfg, pil=dataclasses.replace(cfg.pil, mode="realtime", realtime_hz=20.0, episodes=1))
    report = run_pil(fast)
    row = report["episodes"][0]
    assert row["steps"] > 0 and 0 <= row["deadline_misses"] <= row["steps"]
    assert 0 <= row["safe_steps"] <= row["deadline_misses"]
    # ticks four times shorter than the emulated Pi's measured lock-step round trip: an answer cannot
    # arrive within the tick it was asked in, so it is dropped as stale (never applied a tick late), and
    # after pil.safe_after_ms without a fresh one the car brakes; the edge still answers: it is not lost
    emulated = _cfg(smoke_built, runtime="rootfs")
    lockstep = dataclasses.replace(emulated, pil=dataclasses.replace(emulated.pil, episodes=1))
    measured = run_pil(lockstep)["latency"]["round_trip_ms_median"]
    hz = 4000.0 / measured
    hopeless = dataclasses.replace(emulated, pil=dataclasses.replace(emulated.pil, mode="realtime", realtime_hz=hz, episodes=1))
    row = run_pil(hopeless)["episodes"][0]
    assert row["deadline_misses"] > row["steps"] / 2, (row, measured)
    assert row["stale_replies"] > 0 and row["outcome"] != "edge_lost", row
    if row["steps"] / hz > emulated.pil.safe_after_ms / 1e3 + 2 / hz:  # blind for longer than safe_after_ms
        assert row["safe_steps"] > 0, row


def test_edge_node_killed_mid_episode_fails_with_the_reason(smoke_built, monkeypatch):
    cfg = _cfg(smoke_built, runtime="host", reply_timeout_s=5.0)
    nodes: list[EdgeNode] = []
    original_start, original_request = EdgeNode.start, EdgeClient.request

    def start(self):
        nodes.append(original_start(self))
        return nodes[-1]

    calls = {"n": 0}

    def request(self, pixels, nav):
        calls["n"] += 1
        if calls["n"] == 3:  # the third step of the first episode: kill the edge process for real
            nodes[0].proc.kill()
            nodes[0].proc.wait()
        return original_request(self, pixels, nav)

    monkeypatch.setattr(EdgeNode, "start", start)
    monkeypatch.setattr(EdgeClient, "request", request)
    with pytest.raises(PilFailed, match=r"episode 0 failed after 2 steps: .*edge process not running") as info:
        run_pil(cfg)
    assert info.value.episode == 0 and info.value.steps == 2


def test_pil_stage_on_the_emulated_pi_reports_emulated_timings(smoke_built):
    report = json.loads((smoke_built / "metrics/pil.json").read_text())
    assert report["emulated"] and report["runtime"] == "rootfs"
    assert report["authenticated"] and report["edge"]["auth"] == "hmac-sha256-v1"
    assert {"loop_ms_median", "comm_ms_median", "edge_compute_ms_median", "serialise_ms_median"} <= set(report["latency"])
    assert len(report["per_episode_median_ms"]["loop"]) == len(report["episodes"]) >= 3


def test_pil_stage_exits_nonzero_when_the_edge_is_unreachable(smoke_built, tmp_path):
    params = yaml.safe_load((smoke_built / "params.yaml").read_text())
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")  # remote: the key must be given
    params["edge"].update(runtime="remote", host="127.0.0.1", port=free_port(), connect_timeout_s=1.0,
                          key_file=str(key_file))
    for key, rel in params["paths"].items():
        params["paths"][key] = str(smoke_built / rel)
    params["paths"]["metrics"] = str(tmp_path / "metrics")
    (tmp_path / "metrics").mkdir()
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    proc = _run([sys.executable, str(Path(__file__).resolve().parents[1] / "pipeline/pil.py")], cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode == 1
    assert "not reachable within 1 s" in proc.stderr
    assert not (tmp_path / "metrics/pil.json").exists()
