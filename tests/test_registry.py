"""A real `mlflow server` (lean settings) as the tracking server: the gate stage registers every precision's
bundle there, and its REST API shows each version's metrics, hashes and gate verdicts; promote refuses a
version whose gates failed."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from conftest import _run

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow-server")
    port = _free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "mlflow", "server",
            "--backend-store-uri", f"sqlite:///{root / 'mlflow.db'}",
            "--artifacts-destination", str(root / "artifacts"),
            "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
        ],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            if proc.poll() is not None:
                pytest.fail(f"mlflow server exited: {proc.stderr.read()[-2000:]}")
            time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("mlflow server did not become healthy within 120 s")
    yield url
    proc.terminate()
    proc.wait(timeout=30)


def _get(url: str, path: str, **params) -> dict:
    with urllib.request.urlopen(f"{url}{path}?{urllib.parse.urlencode(params)}", timeout=10) as r:
        return json.loads(r.read())


def _post(url: str, path: str, body: dict) -> dict:
    req = urllib.request.Request(
        f"{url}{path}", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def gated_on_server(smoke_repo, mlflow_server, tmp_path_factory):
    repo = tmp_path_factory.mktemp("gate-on-server") / "repo"
    shutil.copytree(smoke_repo, repo, ignore=shutil.ignore_patterns("mlflow.db", "mlruns"))
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_server}
    proc = _run([sys.executable, "pipeline/gate.py"], cwd=repo, env=env, timeout=300)
    return repo, proc


def test_versions_carry_metrics_hashes_and_verdicts(gated_on_server, mlflow_server):
    repo, proc = gated_on_server
    gate = json.loads((repo / "metrics/gate.json").read_text())
    assert proc.returncode == (0 if gate["passed"] else 1), proc.stderr[-2000:]
    for precision in ("fp32", "fp16", "int8"):
        mv = _get(mlflow_server, "/api/2.0/mlflow/registered-models/alias", name=f"edgedrive-{precision}", alias="candidate")
        tags = {t["key"]: t["value"] for t in mv["model_version"]["tags"]}
        for key in ("rmse_vs_fp32", "inference_ms_host", "inference_ms_emulated", "size_bytes", "sha256.encoder.onnx",
                    "sha256.actor.onnx", "encoder_insns_per_frame", "actor_insns_per_frame", "insns_per_frame",
                    "pi4_ms_estimated_optimistic", "pi4_ms_estimated_pessimistic", "pi4_label", "insns_label"):
            assert key in tags, (precision, key)
        counted = json.loads((repo / "metrics/edge_count.json").read_text())["precisions"][precision]
        assert int(tags["insns_per_frame"]) == round(counted["insns_per_frame"])  # the count measured in this run
        assert float(tags["pi4_ms_estimated_optimistic"]) <= float(tags["pi4_ms_estimated_pessimistic"])
        manifest = json.loads((repo / f"models/onnx/{precision}/manifest.json").read_text())
        assert tags["sha256.encoder.onnx"] == manifest["files"]["encoder.onnx"]["sha256"]
    int8 = _get(mlflow_server, "/api/2.0/mlflow/registered-models/alias", name="edgedrive-int8", alias="candidate")["model_version"]
    tags = {t["key"]: t["value"] for t in int8["tags"]}
    for key in ("loop_latency_ms", "comm_ms", "distance_m", "reward", "distance_ratio", "gates_passed"):
        assert key in tags, key
    assert tags["gated_against"] == "no champion: absolute thresholds only"  # a fresh registry
    assert {f"gate.{v['gate']}" for v in gate["verdicts"]} <= set(tags)
    assert tags["gates_passed"] == str(gate["passed"]).lower()
    run = _get(mlflow_server, "/api/2.0/mlflow/runs/get", run_id=int8["run_id"])["run"]
    metrics = {m["key"]: m["value"] for m in run["data"]["metrics"]}
    for v in gate["verdicts"]:
        assert metrics[f"gate/{v['gate']}"] == pytest.approx(v["value"])


def test_promote_follows_the_gates(gated_on_server, mlflow_server):
    repo, _ = gated_on_server
    passed = json.loads((repo / "metrics/gate.json").read_text())["passed"]
    int8 = _get(mlflow_server, "/api/2.0/mlflow/registered-models/alias", name="edgedrive-int8", alias="candidate")["model_version"]
    version = int8["version"]
    promote = [sys.executable, "-m", "edgedrive", "promote", version, "--tracking-uri", mlflow_server]
    first = _run(promote, cwd=repo)
    assert first.returncode == (0 if passed else 1), first.stderr
    if passed:
        champion = _get(mlflow_server, "/api/2.0/mlflow/registered-models/alias", name="edgedrive-int8", alias="champion")
        assert champion["model_version"]["version"] == version
    # a version whose gates failed is refused, whatever else it carries
    _post(mlflow_server, "/api/2.0/mlflow/model-versions/set-tag", {"name": "edgedrive-int8", "version": version, "key": "gates_passed", "value": "false"})
    refused = _run(promote, cwd=repo)
    assert refused.returncode == 1 and "refusing" in refused.stderr


def test_the_next_gate_compares_with_the_champion(gated_on_server, mlflow_server):
    """After a promotion, the gate reads that champion from the registry: the same bundle and metrics
    gated again meet the champion-relative gates, and the verdicts name the champion."""
    repo, _ = gated_on_server
    champion = _get(mlflow_server, "/api/2.0/mlflow/registered-models/alias", name="edgedrive-int8", alias="champion")
    version = champion["model_version"]["version"]  # promoted by test_promote_follows_the_gates
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_server}
    proc = _run([sys.executable, "pipeline/gate.py"], cwd=repo, env=env, timeout=300)
    gate = json.loads((repo / "metrics/gate.json").read_text())
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert gate["champion"]["version"] == version
    relative = {v["gate"]: v for v in gate["verdicts"] if v["gate"].endswith("_vs_champion")}
    assert set(relative) == {"insns_vs_champion", "rmse_vs_champion", "distance_ratio_vs_champion"}
    assert all(v["passed"] for v in relative.values())
    assert f"Gated against: champion version {version}." in (repo / "reports/gate.md").read_text()
