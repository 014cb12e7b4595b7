"""The mixed-precision INT8 search: known answers for the layer inventory and the greedy selection, then
the search for real (onnxruntime quantization of a small encoder and actor) under a budget that forces
float layers, and a budget it cannot meet, which fails the stage without writing a bundle."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgedrive.core.compose import compose_params
from edgedrive.core.config import ConfigError, from_dict, validate
from edgedrive.deploy.mixed_precision import (Layer, cost_descent, descent_order, greedy_float_layers,
                                                 quantizable_layers)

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


def _costs(int8_cost: dict[str, float], base: float, pair_bonus: float = 0.0):
    """Batched costs in which each INT8 layer adds ``int8_cost[k]`` to the all-float ``base`` (< 0: INT8
    saves), and the actor's two layers INT8 together save ``pair_bonus`` more (their shared quantize
    step); ``calls`` records each batch."""
    calls: list[list[frozenset[str]]] = []

    def one(float_keys: frozenset[str]) -> float:
        int8 = [k for k in int8_cost if k not in float_keys]
        both = all(k in int8 for k in ("actor:h", "actor:o"))
        return base + sum(int8_cost[k] for k in int8) - (pair_bonus if both else 0.0)

    def costs(sets):
        calls.append(list(sets))
        return [one(s) for s in sets]

    costs.one = one
    return costs, calls


def test_descent_order_tries_whole_models_then_the_costliest_int8_layers():
    savings = {"enc:a": -2.0, "enc:b": 0.5, "actor:h": 1.0, "actor:o": 1.0}
    groups = {"encoder": ["enc:a", "enc:b"], "actor": ["actor:h", "actor:o"]}
    assert descent_order(savings, groups) == [("actor:h", "actor:o"), ("enc:a", "enc:b"), ("actor:h",), ("actor:o",),
                                              ("enc:b",)]


def test_descent_moves_to_float_only_what_lowers_the_cost_within_budget():
    """Encoder a saves 5 as INT8, b costs 1, the actor's h and o cost 2 each: from nothing float (100 - 5
    + 1 + 2 + 2 = 100), the first pass measures the actor float (96), the encoder float (104), h or o
    float (98 each) and b float (99), and keeps the cheapest, the actor; the second measures the encoder
    (100) and b (95) and keeps b; then the only move left (a float) is the bundle the second pass
    measured as the encoder's, so there is no third. Every float layer lowers the RMSE here, so the
    budget never binds."""
    int8_cost = {"enc:a": -5.0, "enc:b": 1.0, "actor:h": 2.0, "actor:o": 2.0}
    costs, calls = _costs(int8_cost, 100.0)
    rmse, _ = _additive({k: 0.001 for k in int8_cost})
    moves = descent_order({"enc:b": 1.0, "actor:h": 2.0, "actor:o": 2.0, "enc:a": -5.0},
                          {"actor": ["actor:h", "actor:o"], "encoder": ["enc:a", "enc:b"]})
    result = cost_descent(moves, [], 100.0, costs, rmse, rmse(frozenset()), budget=0.003, min_saving=0.001)
    assert result.start_cost == 100.0
    assert result.float_layers == ["actor:h", "actor:o", "enc:b"]
    assert result.cost == 95.0 and result.rmse == pytest.approx(0.001)
    assert [len(batch) for batch in calls] == [5, 2]  # one batch (one guest process) a pass
    assert [[c.__len__() for c in batch] for batch in calls][0] == [2, 2, 1, 1, 1]
    assert [(m.moved, m.cost) for m in result.moves if m.kept] == [(["actor:h", "actor:o"], 96.0), (["enc:b"], 95.0)]
    assert [m.cost for m in result.moves] == [96.0, 104.0, 98.0, 98.0, 99.0, 100.0, 95.0]
    cheaper, margin = "a cheaper move was kept", "saves less than the margin"  # what the report prints
    assert [m.why for m in result.moves] == ["", margin, cheaper, cheaper, cheaper, margin, ""]


def test_descent_keeps_int8_where_float_would_break_the_budget_or_save_too_little():
    """b's float version saves 1 of 100, under the 2 % margin: kept INT8, its RMSE never measured. The
    actor's float version saves 4 but its RMSE (0.01) is over the budget: kept INT8 too."""
    int8_cost = {"enc:a": -5.0, "enc:b": 1.0, "actor:h": 2.0, "actor:o": 2.0}
    costs, _ = _costs(int8_cost, 100.0)
    seen: list[frozenset[str]] = []

    def rmse(float_keys: frozenset[str]) -> float:
        seen.append(float_keys)
        return 0.01 if "actor:h" in float_keys else 0.002

    result = cost_descent([("actor:h", "actor:o"), ("enc:b",)], [], 100.0, costs, rmse, 0.002, budget=0.004,
                          min_saving=0.02)
    assert result.float_layers == [] and result.cost == 100.0 and result.rmse == 0.002
    assert [(m.moved, m.cost, m.rmse, m.kept) for m in result.moves] == [
        (["actor:h", "actor:o"], 96.0, 0.01, False), (["enc:b"], 99.0, None, False)]
    assert [m.why for m in result.moves] == ["over the RMSE budget", "saves less than the margin"]
    assert seen == [frozenset({"actor:h", "actor:o"})]


def test_descent_takes_the_next_cheapest_when_the_cheapest_breaks_the_budget():
    """The actor float is cheapest (96) but over budget; b float (99) saves within it and is kept."""
    costs, _ = _costs({"enc:b": 1.0, "actor:h": 2.0, "actor:o": 2.0}, 95.0)
    rmse = lambda keys: 0.01 if "actor:h" in keys else 0.002  # noqa: E731
    result = cost_descent([("actor:h", "actor:o"), ("enc:b",)], [], 100.0, costs, rmse, 0.003, budget=0.004,
                          min_saving=0.0)
    assert result.float_layers == ["enc:b"] and result.cost == 99.0 and result.rmse == 0.002


def test_descent_finds_a_pair_that_pays_only_together():
    """The actor's layers cost 2 each as INT8 and save 3 together (a shared quantize step): all INT8 51,
    one float 52, both float 50. Single moves stop at 51; the group move reaches 50."""
    costs, _ = _costs({"actor:h": 2.0, "actor:o": 2.0}, 50.0, pair_bonus=3.0)
    rmse, _ = _additive({"actor:h": 0.001, "actor:o": 0.001})
    singles = cost_descent([("actor:h",), ("actor:o",)], [], 51.0, costs, rmse, 0.0014, budget=0.004, min_saving=0.0)
    assert singles.float_layers == [] and singles.cost == 51.0
    assert [(m.cost, m.kept) for m in singles.moves] == [(52.0, False), (52.0, False)]
    grouped = cost_descent(descent_order({}, {"actor": ["actor:h", "actor:o"]}), [], 51.0, costs, rmse, 0.0014,
                           budget=0.004, min_saving=0.0)
    assert grouped.float_layers == ["actor:h", "actor:o"] and grouped.cost == 50.0 and grouped.rmse == 0.0


def test_descent_starts_from_the_search_set_and_refuses_bad_input():
    costs, calls = _costs({"m:a": 1.0, "m:b": 1.0}, 10.0)
    rmse, _ = _additive({"m:a": 0.001, "m:b": 0.001})
    result = cost_descent([("m:a",), ("m:b",)], ["m:a"], 11.0, costs, rmse, 0.001, budget=0.004, min_saving=0.0)
    assert calls[0] == [frozenset({"m:a", "m:b"})] and result.start_cost == 11.0
    assert result.float_layers == ["m:a", "m:b"] and [m.moved for m in result.moves] == [["m:b"]]
    with pytest.raises(ValueError, match="min_saving"):
        cost_descent([], [], 1.0, costs, rmse, 0.0, budget=0.004, min_saving=1.0)
    with pytest.raises(ValueError, match="values for 1 bundles"):
        cost_descent([("m:a",)], [], 12.0, lambda sets: [], rmse, 0.0, budget=0.004, min_saving=0.0)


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
    return builder, search, search_int8(builder, search, q, None)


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


def test_cost_aware_stage_keeps_int8_only_where_the_estimate_says_it_pays(exported, tmp_path, monkeypatch):
    """The quantize stage as DVC runs it (edgedrive.evaluate.quantize_stage: the timing plugin in the
    emulated guest, llvm-mca, a timing model at the config's priors), on a bundle of its own, under a
    budget that binds nothing: every layer's single-layer saving is measured, the descent starts from the
    all-INT8 bundle, keeps only moves that saved more than the margin within budget, and the written INT8
    bundle is what the metrics say: its float layers read float weights, and timed alone, in a guest of
    its own at other addresses, its estimate is the descent's last. (The smoke pipeline runs the stage
    without the descent, quantize.cost none: this is where the stage's cost path runs.)"""
    from edgedrive.core.source import SRC_DIR
    from edgedrive.deploy.quantize import search_frames
    from edgedrive.evaluate.quantize_stage import quantize_stage
    from edgedrive.pi.bundle_timing import BundleTimer
    from edgedrive.pi.pi4_timing import TimingParams
    from test_export_quantize import _float_and_int8_layers

    cfg, root = exported
    priors = cfg.edge_cost.model.fixed
    model = tmp_path / "pi4_timing.json"
    model.write_text(json.dumps({"params": TimingParams(**priors, mispredict_cycles=cfg.edge_cost.pi4.mispredict_cycles).as_dict(),
                                 "band": {"low_ratio": 0.9, "high_ratio": 1.1}, "errors": {"held_out": {"n": 0}}}))
    shutil.copytree(Path(cfg.paths.onnx) / "fp32", tmp_path / "onnx" / "fp32")  # the module's bundle stays untouched
    paths = dataclasses.replace(cfg.paths, onnx=str(tmp_path / "onnx"), metrics=str(tmp_path / "metrics"),
                                reports=str(tmp_path / "reports"), timing_model=str(model))
    q = dataclasses.replace(cfg.quantize, rmse_budget=1.0, max_float_layers=4, min_saving=0.01, cost="pi4_estimated")
    cfg = dataclasses.replace(cfg, paths=paths, quantize=q)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.chdir(root)
    quantize_stage(cfg)

    found = json.loads((tmp_path / "metrics" / "quantize.json").read_text())["int8_search"]
    descent, fixed = found["descent"], found["fixed_float"]
    layers = [key for key in (f"{layer['model']}:{layer['node']}" for layer in found["layers"]) if key not in fixed]
    assert found["cost"] == "pi4_estimated" and sorted(found["int8_alone_ms"]) == sorted(layers)
    assert found["greedy"]["float_layers"] == [] and descent["start_cost"] == pytest.approx(found["estimated_ms"]["all_int8"], rel=1e-4)
    current = descent["start_cost"]
    for move in descent["moves"]:
        if move["kept"]:
            assert move["cost"] < current * (1 - q.min_saving) and move["rmse"] <= q.rmse_budget
            current = move["cost"]
        else:
            assert move["rmse"] is None or move["rmse"] > q.rmse_budget or move["cost"] >= current * (1 - q.min_saving)
    assert descent["cost"] == current <= descent["start_cost"]
    assert found["float_layers"] == descent["float_layers"]
    int8 = tmp_path / "onnx" / "int8"
    for name in ("encoder.onnx", "actor.onnx"):
        floats, _ = _float_and_int8_layers(onnx.load(str(int8 / name)))
        assert floats == {k.split(":", 1)[1] for k in (*descent["float_layers"], *fixed) if k.startswith(name)}
    assert all("pi4_ms_estimated" in step for step in found["steps"])
    assert "### Cost descent" in (tmp_path / "reports" / "quantize.md").read_text()
    search = search_frames(cfg, tmp_path / "onnx" / "fp32")
    with BundleTimer.open(cfg.edge, cfg.edge_cost, model, SRC_DIR, search.frames, search.nav) as timer:
        alone = timer.inference_ms(int8)
    assert alone == pytest.approx(descent["cost"], rel=0.03)


def test_quantize_stage_that_cannot_meet_its_budget_fails_and_writes_nothing(exported, monkeypatch):
    from edgedrive.deploy.quantize import quantize_stage
    from edgedrive.core.stage import StageError

    cfg, root = exported
    cfg = dataclasses.replace(cfg, quantize=dataclasses.replace(cfg.quantize, rmse_budget=1e-9, max_float_layers=1,
                                                                cost="none"))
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
