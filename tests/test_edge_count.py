"""The edge_count stage's parts for real: bundles exported by the project's own code, counted by the real
plugin in the real dynamic qemu on the emulated Pi's root filesystem, compared through a real MLflow
registry's champion. A bundle that does clearly more work (the thesis-width encoder, about 3.6x the
default encoder's multiply-adds) fails the relative gate; the same bundle counted again passes it with
counts inside the spread; a counter that cannot count fails closed."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from edgedrive.deploy import bundle
from edgedrive.pi import insn_count
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.evaluate.edge_count import count_precisions, precision_figures
from edgedrive.deploy.export import export_encoder
from edgedrive.evaluate.figures import version_figures
from edgedrive.evaluate.gates import Champion, read_inputs, verdicts
from edgedrive.core.stage import StageError
from edgedrive.bench.trivial_models import actor_graph, save
from edgedrive.train.vae import VAE

pytestmark = pytest.mark.slow
SRC = Path(__file__).resolve().parents[1] / "src"
CFG = from_dict(compose_params())
FRAMES, PROCESSES = 20, 3  # as edge_count counts: a median of 20 frames absorbs the odd slower call


def _bundle(directory: Path, channels, hidden) -> Path:
    """An fp32 bundle: a VAE encoder of these widths (seeded random weights: a count does not depend on
    them) exported as the pipeline exports it, and a tiny actor."""
    directory.mkdir(parents=True)
    torch.manual_seed(0)
    vae = VAE(latent_dim=95, channels=channels, hidden=hidden).eval()
    export_encoder(vae, directory / "encoder.onnx", CFG.export.opset)
    save(actor_graph(np.random.default_rng(0)), directory / "actor.onnx")
    bundle.write_manifest(directory, "fp32", 95, [80, 160, 3], 0.1, {"vae_sha256": "0" * 64, "policy_sha256": "0" * 64})
    return directory


@pytest.fixture(scope="module")
def counter(tmp_path_factory):
    return insn_count.setup_counter(CFG.edge, SRC, tmp_path_factory.mktemp("insn-cache"))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 7, (12, 80, 160, 3), dtype=np.uint8)
    nav = rng.normal(size=(12, 5)).astype(np.float32)
    return insn_count.write_inputs(tmp_path_factory.mktemp("inputs") / "in.npz", pixels, nav, FRAMES)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("bundles")
    lean, thesis = CFG.vae, from_dict(compose_params(["vae=thesis"])).vae
    return {"lean": _bundle(root / "lean", lean.channels, lean.hidden),
            "thesis": _bundle(root / "thesis", thesis.channels, thesis.hidden)}


def _figures(counter, bundle_dir, inputs, processes: int = PROCESSES) -> dict:
    counts = insn_count.count_bundle(*counter, bundle_dir, inputs, SRC, FRAMES, processes)
    return {"processes": processes, "precisions": {"int8": precision_figures(counts, CFG.edge_cost, "int8")}}


def _same_drive(edge_count):
    """The figures with the RMSE and driving held equal, so that only the count can decide."""
    edge_eval = {"label": "emulated", "frames": 12, "precisions": {"int8": {
        "rmse_mean": 0.003, "rmse_per_episode": [0.003] * 3, "host_ms_per_frame": {"median": 0.4, "n": 3},
        "edge_ms_per_frame": {"median": 40.0, "n": 3}}}}
    pil = {"precision": "int8", "per_episode_median_ms": {"loop": [40.0] * 3, "comm": [0.6] * 3}, "distance_ratio": 1.0,
           "episodes": [{}] * 3, "mean": {"distance_m": 500.0, "reward": 300.0}}
    counted = {"frames": FRAMES, "clock_ghz": CFG.edge_cost.clock_ghz, **edge_count}
    return version_figures("int8", edge_eval, counted, pil, {"episodes": [], "mean": {}})


def test_more_work_fails_the_champion_gate_and_the_same_bundle_passes_it(counter, inputs, bundles):
    champion_counts = _figures(counter, bundles["lean"], inputs)
    lean = champion_counts["precisions"]["int8"]
    champion = Champion("1", lean["insns_per_frame"], rmse_vs_fp32=0.003, distance_ratio=1.0)  # as the registry reads it

    # one guest process for the heavy bundle (about 3.6x the lean one's work): its ratio and verdict read
    # the median count, not the spread across processes, which the two lean counts cover
    heavier = _figures(counter, bundles["thesis"], inputs, processes=1)
    ratio = heavier["precisions"]["int8"]["insns_per_frame"] / lean["insns_per_frame"]
    assert ratio > 2.5, ratio  # the thesis widths: about 3.6x the multiply-adds
    results = {v.gate: v for v in verdicts(CFG.gates, _same_drive(heavier), champion)}
    assert {g for g, v in results.items() if not v.passed} == {"insns_vs_champion"}  # it fits the real-time budget
    assert results["insns_vs_champion"].value > results["insns_vs_champion"].threshold  # on its count, not its runs

    again = _figures(counter, bundles["lean"], inputs)
    results = verdicts(CFG.gates, _same_drive(again), champion)
    assert all(v.passed for v in results)
    first = verdicts(CFG.gates, _same_drive(champion_counts), champion)
    assert [(v.gate, v.passed) for v in results] == [(v.gate, v.passed) for v in first]  # the same verdicts
    for name in ("encoder", "actor"):  # from counts that agree within the spread
        first, second = lean[name]["median"], again["precisions"]["int8"][name]["median"]
        assert abs(first - second) / first <= CFG.edge_cost.max_spread


def test_processes_that_disagree_are_refused():
    counts = {name: {"median": 1e6, "spread": 0.02, "process_medians": [1e6, 1.02e6, 1e6]} for name in ("encoder", "actor")}
    with pytest.raises(StageError, match="not reproducible"):
        precision_figures(counts, CFG.edge_cost, "int8")


def test_a_qemu_without_plugins_fails_the_stage_closed(tmp_path, monkeypatch, bundles):
    """With only qemu-user-static on PATH (no -plugin), edge_count stops with a clear error and writes
    nothing; it never falls back to wall time."""
    static = Path("/usr/bin/qemu-aarch64-static")
    if not static.is_file():
        pytest.skip("qemu-user-static is not installed (scripts/dev installs it)")
    fake_path = tmp_path / "bin"
    fake_path.mkdir()
    (fake_path / "qemu-aarch64").symlink_to(static)
    monkeypatch.setenv("PATH", f"{fake_path}:{os.environ['PATH']}")
    dataset = tmp_path / "eval"
    dataset.mkdir()
    rng = np.random.default_rng(0)
    np.savez(dataset / "episode_000.npz", pixels=rng.integers(0, 7, (4, 80, 160, 3), dtype=np.uint8),
             nav=rng.normal(size=(4, 5)).astype(np.float32))
    from edgedrive.core.hashing import sha256_file

    (dataset / "episodes.json").write_text(json.dumps({"episodes": [
        {"file": "episode_000.npz", "sha256": sha256_file(dataset / "episode_000.npz")}]}))
    onnx = tmp_path / "onnx"
    onnx.mkdir()
    (onnx / "fp32").symlink_to(bundles["lean"])
    cfg = dataclasses.replace(CFG, paths=dataclasses.replace(CFG.paths, dataset=str(dataset), onnx=str(onnx),
                                                             metrics=str(tmp_path / "metrics")))
    with pytest.raises(StageError, match="does not accept -plugin"):
        count_precisions(cfg)
    assert not (tmp_path / "metrics" / "edge_count.json").exists()


def test_the_gate_refuses_to_run_without_counts(tmp_path):
    cfg = dataclasses.replace(CFG, paths=dataclasses.replace(CFG.paths, metrics=str(tmp_path)))
    for name in ("edge_eval", "pil", "generate_dataset"):
        (tmp_path / f"{name}.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="edge_count"):
        read_inputs(cfg)
