"""The mixed-precision INT8 search: known answers for the layer inventory and the greedy selection, then
the search for real (onnxruntime quantization of a small encoder and actor) under a budget that forces
float layers, and a budget it cannot meet, which fails the stage without writing a bundle."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgedrive.core.compose import compose_params
from edgedrive.core.config import ConfigError, from_dict, validate
from edgedrive.deploy.mixed_precision import Layer, greedy_float_layers, quantizable_layers

# ---- known answers --------------------------------------------------------------------------------


def test_quantizable_layers_count_multiply_adds():
    """Conv 3→4 channels, 3x3 kernel, stride 2 on 1x3x9x9 → 4x4x4 output: 4*3*9 weights x 16 pixels;
    then a Gemm 64 → 5 (transB) and a MatMul 5 → 2: weights = multiply-adds."""
    conv_w = numpy_helper.from_array(np.ones((4, 3, 3, 3), np.float32), "cw")
    gemm_w = numpy_helper.from_array(np.ones((5, 64), np.float32), "gw")
    mm_w = numpy_helper.from_array(np.ones((5, 2), np.float32), "mw")
    shape = numpy_helper.from_array(np.array([-1, 64], np.int64), "shape")
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "cw"], ["c"], name="conv", strides=[2, 2]),
         helper.make_node("Relu", ["c"], ["r"], name="relu"),
         helper.make_node("Reshape", ["r", "shape"], ["f"], name="flat"),
         helper.make_node("Gemm", ["f", "gw"], ["g"], name="gemm", transB=1),
         helper.make_node("MatMul", ["g", "mw"], ["y"], name="matmul")],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 9, 9])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 2])],
        [conv_w, gemm_w, mm_w, shape],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    layers = quantizable_layers(model, "m.onnx")
    assert [(l.node, l.op, l.macs, l.weights) for l in layers] == [
        ("conv", "Conv", 4 * 3 * 9 * 16, 108),
        ("gemm", "Gemm", 320, 320),
        ("matmul", "MatMul", 10, 10),
    ]
    assert layers[0].key == "m.onnx:conv"


def _additive(errors: dict[str, float], base: float = 0.0):
    """A measure in which each INT8 layer adds its error in quadrature (float layers add none)."""
    calls: list[frozenset[str]] = []

    def measure(float_keys: frozenset[str]) -> float:
        calls.append(float_keys)
        return float(np.sqrt(base**2 + sum(e**2 for k, e in errors.items() if k not in float_keys)))

    return measure, calls


LAYERS = [Layer("m", name, "Gemm", macs, macs) for name, macs in (("a", 10), ("b", 1000), ("c", 5), ("d", 5))]


def test_greedy_keeps_the_fewest_layers_that_meet_the_budget():
    errors = {"m:a": 3.0, "m:b": 4.0, "m:c": 1.0, "m:d": 1.0}
    measure, calls = _additive(errors)
    # all INT8: sqrt(9 + 16 + 1 + 1) = 5.196; b float: sqrt(11) = 3.317; then a float: sqrt(2) = 1.414
    result = greedy_float_layers(LAYERS, measure, budget=2.0, max_float=4)
    assert result.float_layers == ["m:b", "m:a"]
    assert result.met_budget and result.rmse == pytest.approx(np.sqrt(2))
    assert [s.added for s in result.steps] == [None, "m:b", "m:a"]
    assert [s.rmse for s in result.steps] == pytest.approx([np.sqrt(27), np.sqrt(11), np.sqrt(2)])
    assert len(calls) == 1 + 4 + 3  # the start, then every remaining layer at each step


def test_greedy_prefers_the_cheaper_layer_among_equals_and_stops_at_max_float():
    measure, _ = _additive({"m:a": 1.0, "m:b": 1.0, "m:c": 1.0, "m:d": 1.0})
    result = greedy_float_layers(LAYERS, measure, budget=0.5, max_float=2)
    assert result.float_layers == ["m:c", "m:d"]  # 5 multiply-adds each, before a (10) and b (1000)
    assert not result.met_budget and result.rmse == pytest.approx(np.sqrt(2))


def test_greedy_keeps_everything_int8_when_within_budget():
    measure, calls = _additive({"m:a": 0.001})
    result = greedy_float_layers(LAYERS, measure, budget=0.004, max_float=4)
    assert result.float_layers == [] and result.met_budget and len(calls) == 1


# ---- config ----------------------------------------------------------------------------------------


def test_config_refuses_a_budget_over_the_gate_and_drive_seeds_of_the_evaluation():
    cfg = from_dict(compose_params(["experiment=smoke"]))
    over = dataclasses.replace(cfg, quantize=dataclasses.replace(cfg.quantize, rmse_budget=cfg.gates.int8_rmse_max * 1.01))
    with pytest.raises(ConfigError, match="rmse_budget"):
        validate(over)
    overlap = dataclasses.replace(cfg, quantize=dataclasses.replace(cfg.quantize, drive_seed=cfg.dataset.seed - 1))
    with pytest.raises(ConfigError, match="drive_seed"):
        validate(overlap)


# ---- the search for real ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A small VAE and policy exported to an fp32 bundle, with collect-like shards (see test_export_quantize)."""
    import torch

    from edgedrive.train import shards
    from edgedrive.deploy.export import export_stage
    from edgedrive.train.ppo_checkpoints import save_policy
    from edgedrive.train.ppo_setup import build_agent
    from edgedrive.train.vae import save_vae
    from test_export_quantize import LATENT, road_frames, small_vae

    root = tmp_path_factory.mktemp("mixed_precision")
    cfg = from_dict(compose_params(["experiment=smoke"]))
    paths = dataclasses.replace(
        cfg.paths, frames=str(root / "frames"), vae=str(root / "vae.pt"), policy=str(root / "policy.pt"),
        onnx=str(root / "onnx"), metrics=str(root / "metrics"), reports=str(root / "reports"),
    )
    cfg = dataclasses.replace(cfg, paths=paths)
    frames, nav = road_frames(64)
    entries = [shards.write_shard(Path(paths.frames), i, frames[s : s + 32], nav[s : s + 32]) for i, s in enumerate((0, 32))]
    shards.write_manifest(Path(paths.frames), entries, {"source": "test"})
    save_vae(paths.vae, small_vae())
    torch.manual_seed(1)
    agent = build_agent(cfg.ppo, LATENT)
    with torch.no_grad():  # a sharper actor than at initialisation, so INT8 errors are visible in the means
        for layer in agent.actor_mean.net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.mul_(3.0)
    save_policy(Path(paths.policy), agent, cfg, LATENT, {})
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
        mp.chdir(root)
        export_stage(cfg)
    return cfg, root


def _search(cfg, root, budget: float, max_float: int):
    from edgedrive.train import shards
    from edgedrive.deploy.quantize import Int8Builder, calibration_set, search_frames, search_int8

    q = dataclasses.replace(cfg.quantize, rmse_budget=budget, max_float_layers=max_float)
    cfg = dataclasses.replace(cfg, quantize=q)
    fp32 = Path(cfg.paths.onnx) / "fp32"
    frames, nav = shards.load_frames(cfg.paths.frames, with_nav=True)
    calibration = calibration_set(cfg, fp32, frames, nav)
    search = search_frames(cfg, fp32)
    work = root / f"work-{budget:.6f}-{max_float}"
    work.mkdir()
    builder = Int8Builder(fp32, work, calibration, q)
    return builder, search, search_int8(builder, search, q)


def test_search_keeps_layers_float_until_a_tight_budget_is_met(exported):
    from edgedrive.deploy.quantize import bundle_rmse

    cfg, root = exported
    _, search, loose = _search(cfg, root, budget=1.0, max_float=4)
    all_int8 = loose["result"].steps[0].rmse
    assert loose["result"].float_layers == [] and all_int8 > 0
    # a budget the all-INT8 bundle misses: the search must keep layers float, measured on the whole bundle
    builder, search, tight = _search(cfg, root, budget=all_int8 * 0.6, max_float=4)
    result = tight["result"]
    assert result.met_budget and 1 <= len(result.float_layers) <= 4, result
    # the same start (calibration and quantization are deterministic); errors need not fall step by step
    # (keeping one more layer float can undo a cancellation), only the last step is within the budget
    rmses = [s.rmse for s in result.steps]
    assert rmses[0] == pytest.approx(all_int8) and all(r > all_int8 * 0.6 for r in rmses[:-1])
    assert result.rmse <= all_int8 * 0.6
    assert bundle_rmse(tight["directory"], search) == pytest.approx(result.rmse, rel=1e-6)
    # each step's choice is the best of the candidates it measured at that step
    for i, step in enumerate(result.steps[1:], start=1):
        candidates = [t.rmse for t in result.tried if len(t.float_layers) == i and t.float_layers[:-1] == result.steps[i - 1].float_layers]
        assert step.rmse == pytest.approx(min(candidates))
    # the float layers of the chosen bundle read float weights, the rest INT8
    from test_export_quantize import _float_and_int8_layers

    for name in ("encoder.onnx", "actor.onnx"):
        floats, _ = _float_and_int8_layers(onnx.load(str(tight["directory"] / name)))
        expected = {k.split(":", 1)[1] for k in (*result.float_layers, *builder.fixed) if k.startswith(name)}
        assert floats == expected
    costs = tight["costs"]
    assert len(costs) == len(result.steps)
    assert [c["float_macs"] for c in costs] == sorted(c["float_macs"] for c in costs)
    assert costs[-1]["size_bytes"] > costs[0]["size_bytes"]  # float weights take 4 bytes, INT8 ones 1


def test_quantize_stage_that_cannot_meet_its_budget_fails_and_writes_nothing(exported, monkeypatch):
    from edgedrive.deploy.quantize import quantize_stage
    from edgedrive.core.stage import StageError

    cfg, root = exported
    cfg = dataclasses.replace(cfg, quantize=dataclasses.replace(cfg.quantize, rmse_budget=1e-9, max_float_layers=1))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    monkeypatch.chdir(root)
    with pytest.raises(StageError, match="cannot meet quantize.rmse_budget"):
        quantize_stage(cfg)
    assert not (Path(cfg.paths.onnx) / "int8").exists() and not (Path(cfg.paths.onnx) / "fp16").exists()
    assert not (Path(cfg.paths.metrics) / "quantize.json").exists()
    assert json.loads((Path(cfg.paths.onnx) / "fp32" / "manifest.json").read_text())["precision"] == "fp32"


@pytest.mark.parametrize(("n", "expected"), [(1024, 32), (96, 32), (86, 2), (31, 31), (37, 1), (1, 1)])
def test_calibration_batches_are_of_one_size(n, expected):
    from edgedrive.deploy.quantize import ArrayReader, equal_batch

    assert equal_batch(n) == expected
    reader = ArrayReader({"x": np.zeros((n, 3), np.float32)})
    sizes = []
    while (batch := reader.get_next()) is not None:
        sizes.append(len(batch["x"]))
    assert set(sizes) == {expected} and sum(sizes) == n
