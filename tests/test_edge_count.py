"""The edge_count stage's parts for real: bundles exported by the project's own code or built from ONNX
graphs, counted by the real counter and followed by the real timing plugin in the real dynamic qemu on the
emulated Pi's root filesystem, estimated by the timing model, judged by the gates.

- A change that keeps the instruction count but multiplies the memory traffic (the same convolution's
  arithmetic with its input folded so that its weights are twice as large: 4x the DRAM lines) moves the
  estimate and fails the champion-relative gate, which reads estimated cycles; a gate on counts could not
  have seen it.
- A bundle that does clearly more work (the thesis-width encoder) fails it too; the same bundle timed again
  passes it with the same figures.
- Every precision is counted and estimated on its own bundle, and its ratios to fp32 are those figures'.
- A counter that cannot count fails the stage closed, and the stage writes nothing."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from edgedrive.bench.trivial_models import C, H, LATENT, W, actor_graph, encoder_graph, save
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.core.source import SRC_DIR
from edgedrive.core.stage import StageError
from edgedrive.deploy import bundle
from edgedrive.deploy.export import export_encoder
from edgedrive.evaluate.edge_count import checked_counts, edge_count_stage, observation_bytes
from edgedrive.evaluate.figures import version_figures
from edgedrive.evaluate.gates import Champion, read_inputs, verdicts
from edgedrive.pi import insn_count, pi4_estimate, timed_runs
from edgedrive.pi.block_pricing import BlockPricer, Target
from edgedrive.pi.pi4_timing import TimingParams
from edgedrive.pi.timing_profile import Uarch, build_timing_plugin
from edgedrive.train.vae import VAE

pytestmark = pytest.mark.slow
CFG = from_dict(compose_params())
FRAMES, PROCESSES, TIMED = 20, 3, 4
PARAMS = TimingParams(core_scale=0.62, issue_cycles_per_insn=0.85, l2_hit_cycles=13.0, dram_ns_per_line=11.6,
                      mispredict_cycles=15.0)
"""A fitted model of the shape the pi4_timing stage writes (its values near the default run's)."""
BAND = {"low_ratio": 0.97, "high_ratio": 1.08}


def _write(directory: Path, encoder) -> Path:
    directory.mkdir(parents=True)
    if isinstance(encoder, VAE):
        export_encoder(encoder, directory / "encoder.onnx", CFG.export.opset)
    else:
        save(encoder, directory / "encoder.onnx")
    save(actor_graph(np.random.default_rng(0)), directory / "actor.onnx")
    bundle.write_manifest(directory, "fp32", 95, [80, 160, 3], 0.1, {"vae_sha256": "0" * 64, "policy_sha256": "0" * 64})
    return directory


def conv_encoder(cin: int, h: int, w: int, cout: int = 64) -> object:
    """pixels folded into cin x h x w (the same 38,400 values), one 3x3 convolution to ``cout`` channels,
    averaged, projected to the latent: its multiply-adds are 9 x 38,400 x cout whatever the fold, its
    weights 9 x cin x cout."""
    assert cin * h * w == H * W * C
    rng = np.random.default_rng(1)
    inits = [numpy_helper.from_array(np.array([-1, cin, h, w], np.int64), "shape"),
             numpy_helper.from_array((rng.normal(size=(cout, cin, 3, 3)) * 0.01).astype(np.float32), "k"),
             numpy_helper.from_array((rng.normal(size=(cout, LATENT)) * 0.1).astype(np.float32), "w")]
    nodes = [helper.make_node("Cast", ["pixels"], ["f"], to=TensorProto.FLOAT),
             helper.make_node("Reshape", ["f", "shape"], ["x"]),
             helper.make_node("Conv", ["x", "k"], ["y"], pads=[1, 1, 1, 1]),
             helper.make_node("ReduceMean", ["y"], ["m"], axes=[2, 3], keepdims=0),
             helper.make_node("MatMul", ["m", "w"], ["latent"])]
    return helper.make_graph(nodes, "encoder", [helper.make_tensor_value_info("pixels", TensorProto.UINT8, ["N", H, W, C])],
                             [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["N", LATENT])], inits)


@pytest.fixture(scope="module")
def guest(tmp_path_factory):
    cache = tmp_path_factory.mktemp("insn-cache")
    counter = insn_count.setup_counter(CFG.edge, SRC_DIR, cache)
    return timed_runs.TimedGuest(counter, build_timing_plugin(cache), Uarch.from_config(CFG.edge_cost.pi4),
                                 CFG.edge.qemu_cpu, SRC_DIR)


@pytest.fixture(scope="module")
def pricer():
    pi4 = CFG.edge_cost.pi4
    return BlockPricer(Target(pi4.mcpu, pi4.mattr, CFG.edge_cost.model.iterations))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 7, (12, 80, 160, 3), dtype=np.uint8)
    nav = rng.normal(size=(12, 5)).astype(np.float32)
    root = tmp_path_factory.mktemp("inputs")
    return (insn_count.write_inputs(root / "in.npz", pixels, nav, FRAMES),
            insn_count.write_inputs(root / "timed.npz", pixels, nav, TIMED))


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("bundles")
    torch.manual_seed(0)
    lean, thesis = CFG.vae, from_dict(compose_params(["vae=thesis"])).vae
    return {"lean": _write(root / "lean", VAE(latent_dim=95, channels=lean.channels, hidden=lean.hidden).eval()),
            "thesis": _write(root / "thesis", VAE(latent_dim=95, channels=thesis.channels, hidden=thesis.hidden).eval()),
            "cache_friendly": _write(root / "cache_friendly", conv_encoder(600, 8, 8)),
            "cache_hostile": _write(root / "cache_hostile", conv_encoder(1200, 4, 8))}


def _edge_count(guest, pricer, bundle_dir: Path, inputs, processes: int = PROCESSES) -> dict:
    """edge_count.json's shape for one int8 bundle: counts, the estimate, a link."""
    counts = insn_count.count_bundle(*guest.counter, bundle_dir, inputs[0], SRC_DIR, FRAMES, processes)
    regions = timed_runs.time_bundle(guest, bundle_dir, inputs[1], TIMED)
    acts = {name: timed_runs.price_region(r, pricer, CFG.edge_cost.model.coverage) for name, r in regions.items()}
    figures = checked_counts(counts, CFG.edge_cost, "int8")
    figures["pi4"] = pi4_estimate.bundle_estimate(acts, PARAMS, BAND, CFG.edge_cost.pi4.clock_ghz)
    link = {"ms": {"optimistic": 0.5, "estimate": 1.0, "pessimistic": 2.0}, "network": "gigabit_ethernet", "frames": 4,
            "compute": {"ms": {"optimistic": 0.1, "estimate": 0.1, "pessimistic": 0.1}}}
    return {"processes": processes, "frames": FRAMES, "timing_frames": TIMED, "clock_ghz": CFG.edge_cost.pi4.clock_ghz,
            "held_out": {"n": 16}, "link": link, "precisions": {"int8": figures}}


def _same_drive(edge_count):
    """The figures with the RMSE and driving held equal, so that only the cost can decide."""
    edge_eval = {"label": "emulated", "frames": 12, "precisions": {"int8": {
        "rmse_mean": 0.003, "rmse_per_episode": [0.003] * 3, "host_ms_per_frame": {"median": 0.4, "n": 3},
        "edge_ms_per_frame": {"median": 40.0, "n": 3}}}}
    pil = {"precision": "int8", "per_episode_median_ms": {"loop": [40.0] * 3, "comm": [0.6] * 3}, "distance_ratio": 1.0,
           "episodes": [{}] * 3, "mean": {"distance_m": 500.0, "reward": 300.0}}
    return version_figures("int8", edge_eval, edge_count, pil, {"episodes": [], "mean": {}})


def _champion(figures) -> Champion:
    """The champion as the registry reads it back from its run's metrics."""
    return Champion("1", figures["pi4_estimated.cycles_per_frame"].value, rmse_vs_fp32=0.003, distance_ratio=1.0)


def test_memory_traffic_at_the_same_instruction_count_moves_the_estimate_and_fails_the_gate(guest, pricer, inputs,
                                                                                            bundles):
    friendly = _edge_count(guest, pricer, bundles["cache_friendly"], inputs, processes=1)
    hostile = _edge_count(guest, pricer, bundles["cache_hostile"], inputs, processes=1)
    f, h = friendly["precisions"]["int8"], hostile["precisions"]["int8"]
    insns_ratio = h["insns_per_frame"] / f["insns_per_frame"]
    assert abs(insns_ratio - 1) < CFG.gates.cycles_vs_champion_margin, insns_ratio  # a count gate would pass it
    dram = h["pi4"]["encoder"]["activity"]["dram_lines"] / f["pi4"]["encoder"]["activity"]["dram_lines"]
    assert dram > 3, dram  # what the fold changed: the weights no longer stay in the L2
    f_ms, h_ms = f["pi4"]["inference"]["ms"]["estimate"], h["pi4"]["inference"]["ms"]["estimate"]
    assert h_ms / f_ms > 1 + 2 * CFG.gates.cycles_vs_champion_margin, (f_ms, h_ms)
    assert h["pi4"]["inference"]["breakdown_ms"]["dram"] > 3 * f["pi4"]["inference"]["breakdown_ms"]["dram"]
    results = {v.gate: v for v in verdicts(CFG.gates, _same_drive(hostile), _champion(_same_drive(friendly)))}
    assert {g for g, v in results.items() if not v.passed} == {"cycles_vs_champion"}
    assert results["cycles_vs_champion"].value > results["cycles_vs_champion"].threshold


def test_more_work_fails_the_champion_gate_and_the_same_bundle_passes_it(guest, pricer, inputs, bundles):
    lean = _edge_count(guest, pricer, bundles["lean"], inputs, processes=1)  # counts are information here
    champion = _champion(_same_drive(lean))
    heavier = _edge_count(guest, pricer, bundles["thesis"], inputs, processes=1)
    ratio = (heavier["precisions"]["int8"]["pi4"]["inference"]["cycles"]
             / lean["precisions"]["int8"]["pi4"]["inference"]["cycles"])
    assert ratio > 2.5, ratio  # the thesis widths: about 3.6x the multiply-adds, 4x the weights
    results = {v.gate: v for v in verdicts(CFG.gates, _same_drive(heavier), champion)}
    assert {g for g, v in results.items() if not v.passed} == {"cycles_vs_champion"}  # it fits the real-time budget

    again = _edge_count(guest, pricer, bundles["lean"], inputs, processes=1)
    # the timed run repeats to a few instructions in a million (onnxruntime now and then runs a call a few
    # hundred instructions heavier: docs/reproducibility.md), far inside the gate's 3 %
    assert again["precisions"]["int8"]["pi4"]["inference"]["cycles"] == pytest.approx(
        lean["precisions"]["int8"]["pi4"]["inference"]["cycles"], rel=1e-4)
    assert all(v.passed for v in verdicts(CFG.gates, _same_drive(again), champion))


def test_the_link_guest_times_the_edge_servers_path(guest, pricer):
    regions = timed_runs.time_link(guest, (80, 160), bundle.NAV_DIM, 3)
    acts = {name: timed_runs.price_region(r, pricer, CFG.edge_cost.model.coverage) for name, r in regions.items()}
    # receiving a 38 KB observation checks its HMAC over every byte: far more work than sealing the action
    assert acts["receive"].insns > 2 * acts["reply"].insns > 0
    request, reply = observation_bytes((80, 160), bundle.NAV_DIM)
    assert request > 80 * 160 * 3 and reply < 512
    net = CFG.edge_cost.link.networks[CFG.edge_cost.link.network]
    link = pi4_estimate.link_estimate(acts["receive"], acts["reply"], PARAMS, BAND, CFG.edge_cost.pi4.clock_ghz,
                                      {"rtt_ms": list(net.rtt_ms), "mbps": list(net.mbps)}, request, reply)
    assert 0 < link["compute"]["ms"]["estimate"] < 5 and link["ms"]["pessimistic"] > link["network_ms"]["pessimistic"]


def test_processes_that_disagree_are_refused():
    counts = {name: {"median": 1e6, "spread": 0.02, "process_medians": [1e6, 1.02e6, 1e6]} for name in ("encoder", "actor")}
    with pytest.raises(StageError, match="not reproducible"):
        checked_counts(counts, CFG.edge_cost, "int8")
    # either part beyond edge_cost.max_spread (0.5 %) refuses the count, not only the first one read
    encoder = {"median": 5e6, "spread": 0.001, "process_medians": [5e6, 5.005e6, 5e6]}
    actor = {"median": 2e5, "spread": 0.006, "process_medians": [2e5, 2.012e5, 2e5]}
    with pytest.raises(StageError, match=r"^fp16 actor: .* differ by 0\.600 % \(> edge_cost\.max_spread 0\.500 %\)"):
        checked_counts({"encoder": encoder, "actor": actor}, CFG.edge_cost, "fp16")
    # within it, at the bound itself: the figures are the two medians' sum and the wider spread
    actor = {**actor, "spread": CFG.edge_cost.max_spread}
    figures = checked_counts({"encoder": encoder, "actor": actor}, CFG.edge_cost, "fp16")
    assert figures == {"encoder": encoder, "actor": actor, "insns_per_frame": 5.2e6, "spread": 0.005}


def _stage_cfg(root: Path, onnx: Path, **edge_cost):
    """The default config with every path the edge_count stage reads or writes inside ``root``: a one-episode
    evaluation dataset, the bundles in ``onnx`` (one folder per precision), and ``metrics/`` holding only the
    fitted timing model, which ``paths.timing_model`` names; ``edge_cost`` replaces counting settings."""
    from edgedrive.core.hashing import sha256_file

    dataset = root / "eval"
    dataset.mkdir()
    rng = np.random.default_rng(0)
    np.savez(dataset / "episode_000.npz", pixels=rng.integers(0, 7, (4, 80, 160, 3), dtype=np.uint8),
             nav=rng.normal(size=(4, 5)).astype(np.float32))
    (dataset / "episodes.json").write_text(json.dumps({"episodes": [
        {"file": "episode_000.npz", "sha256": sha256_file(dataset / "episode_000.npz")}]}))
    metrics = root / "metrics"
    metrics.mkdir()
    (metrics / "pi4_timing.json").write_text(json.dumps({"params": PARAMS.as_dict(), "band": BAND,
                                                         "errors": {"held_out": {"n": 16, "mape": 0.04,
                                                                                 "worst_case": "x", "worst_error": 0.1}}}))
    link = edge_cost.pop("link_frames", CFG.edge_cost.link.frames)
    cost = dataclasses.replace(CFG.edge_cost, link=dataclasses.replace(CFG.edge_cost.link, frames=link), **edge_cost)
    return dataclasses.replace(CFG, edge_cost=cost, paths=dataclasses.replace(
        CFG.paths, dataset=str(dataset), onnx=str(onnx), metrics=str(metrics), timing_model=str(metrics / "pi4_timing.json")))


def test_a_qemu_without_plugins_fails_the_stage_closed(tmp_path, monkeypatch, bundles):
    """With only qemu-user-static on PATH (no -plugin), the edge_count stage stops at the first bundle with a
    StageError naming that qemu, before any figure: no edge_count.json (the one file it writes), nothing
    else in its folders, and its MLflow run FAILED with the reason and no metric or artifact; it never
    falls back to wall time."""
    import mlflow

    from edgedrive.core import tracking

    static = Path("/usr/bin/qemu-aarch64-static")
    if not static.is_file():
        pytest.skip("qemu-user-static is not installed (scripts/dev installs it)")
    fake_path = tmp_path / "bin"
    fake_path.mkdir()
    (fake_path / "qemu-aarch64").symlink_to(static)
    monkeypatch.setenv("PATH", f"{fake_path}:{os.environ['PATH']}")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)  # a relative path written by mistake would land here
    onnx = tmp_path / "onnx"
    onnx.mkdir()
    for precision in ("fp32", "fp16", "int8"):
        (onnx / precision).symlink_to(bundles["lean"])
    cfg = _stage_cfg(tmp_path, onnx)
    timing_model = Path(cfg.paths.timing_model).read_bytes()
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    with pytest.raises(StageError) as failed:
        edge_count_stage(cfg)
    message = str(failed.value)
    assert message.startswith("counting the fp32 bundle failed: ")  # the first bundle, before any count or estimate
    assert f"{fake_path / 'qemu-aarch64'} does not accept -plugin" in message
    assert not (Path(cfg.paths.metrics) / "edge_count.json").exists()
    after = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if not p.name.startswith("mlflow.db"))
    assert after == before and Path(cfg.paths.timing_model).read_bytes() == timing_model
    client = mlflow.MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name(cfg.tracking.experiment).experiment_id],
                                f"tags.`{tracking.KIND_TAG}` = 'stage'")
    assert run.data.tags["stage"] == "edge_count" and run.info.status == "FAILED"
    assert run.data.tags["failure_reason"] == f"StageError: {message}"
    assert run.data.metrics == {} and client.list_artifacts(run.info.run_id) == []  # no figure of any kind


def test_each_precision_is_counted_and_estimated_on_its_own_bundle(tmp_path, monkeypatch):
    """The edge_count stage over three bundles of clearly different work, each under its precision's folder:
    the trivial encoder (fp32), one 3x3 convolution to 16 channels (int8) and to 64 (fp16), the same actor.
    Each precision's counts and estimate are its own bundle's, the ratios over fp32 are theirs, and the
    MLflow metrics the stage logs for a precision are that precision's figures in edge_count.json (not
    another precision's)."""
    import mlflow

    from edgedrive.core import tracking

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    onnx = tmp_path / "onnx"
    _write(onnx / "fp32", encoder_graph(np.random.default_rng(2)))
    _write(onnx / "int8", conv_encoder(600, 8, 8, cout=16))
    _write(onnx / "fp16", conv_encoder(600, 8, 8, cout=64))
    cfg = _stage_cfg(tmp_path, onnx, processes=1, frames=2, timing_frames=2, link_frames=2)
    edge_count_stage(cfg)
    report = json.loads((Path(cfg.paths.metrics) / "edge_count.json").read_text())
    p = report["precisions"]
    assert sorted(p) == ["fp16", "fp32", "int8"]  # edge_count.json is written with sorted keys
    insns = {name: r["insns_per_frame"] for name, r in p.items()}
    ms = {name: r["pi4"]["inference"]["ms"]["estimate"] for name, r in p.items()}
    assert insns["fp32"] < insns["int8"] < insns["fp16"], insns  # each its own bundle's work
    assert ms["fp32"] < ms["int8"] < ms["fp16"], ms
    # 4x the multiply-adds: about 2.1x the encoder's instructions
    assert p["fp16"]["encoder"]["median"] > 1.5 * p["int8"]["encoder"]["median"]
    for name in ("fp16", "int8"):  # the same actor graph in every bundle: the encoders made the difference
        assert p[name]["actor"]["median"] == pytest.approx(p["fp32"]["actor"]["median"], rel=0.01)
    assert report["ratios"] == pytest.approx({
        "fp16_over_fp32_insns": insns["fp16"] / insns["fp32"], "fp16_over_fp32_pi4_ms": ms["fp16"] / ms["fp32"],
        "int8_over_fp32_insns": insns["int8"] / insns["fp32"], "int8_over_fp32_pi4_ms": ms["int8"] / ms["fp32"]})
    assert min(report["ratios"].values()) > 1
    assert report["timing_model"] == PARAMS.as_dict() and report["band"] == BAND  # the model paths.timing_model names
    assert report["link"]["compute"]["ms"]["estimate"] > 0 and report["link"]["frames"] == 2
    client = mlflow.MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name(cfg.tracking.experiment).experiment_id],
                                f"tags.`{tracking.KIND_TAG}` = 'stage'")
    assert run.data.tags["stage"] == "edge_count" and run.info.status == "FINISHED"
    logged = run.data.metrics
    for name, r in p.items():  # the three estimates differ (above): a metric logged from the wrong precision shows
        band = r["pi4"]["inference"]["ms"]
        assert logged[f"{name}/insns_per_frame"] == pytest.approx(r["insns_per_frame"])
        assert logged[f"{name}/encoder_insns_per_frame"] == pytest.approx(r["encoder"]["median"])
        assert logged[f"{name}/pi4_ms_estimated"] == pytest.approx(band["estimate"]) == pytest.approx(ms[name])
        assert logged[f"{name}/pi4_ms_optimistic_estimated"] == pytest.approx(band["optimistic"])
        assert logged[f"{name}/pi4_ms_pessimistic_estimated"] == pytest.approx(band["pessimistic"])
        assert logged[f"{name}/pi4_cycles_estimated"] == pytest.approx(r["pi4"]["inference"]["cycles"])
    assert {k: logged[k] for k in report["ratios"]} == pytest.approx(report["ratios"])
    assert logged["link/pi4_ms_pessimistic_estimated"] == pytest.approx(report["link"]["ms"]["pessimistic"])


def test_edge_count_needs_the_fitted_model(tmp_path):
    cfg = dataclasses.replace(CFG, paths=dataclasses.replace(CFG.paths, metrics=str(tmp_path)))
    from edgedrive.pi.bundle_timing import BundleTimingError, TimingModel

    path = Path(cfg.paths.metrics) / "pi4_timing.json"
    with pytest.raises(BundleTimingError, match="dvc repro pi4_timing"):
        TimingModel.read(path)
    path.write_text("{}")
    with pytest.raises(BundleTimingError, match="not a pi4_timing result"):
        TimingModel.read(path)


def test_the_gate_refuses_to_run_without_counts(tmp_path):
    cfg = dataclasses.replace(CFG, paths=dataclasses.replace(CFG.paths, metrics=str(tmp_path)))
    for name in ("edge_eval", "pil", "generate_dataset"):
        (tmp_path / f"{name}.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="edge_count"):
        read_inputs(cfg)
