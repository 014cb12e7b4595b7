"""export and quantize for real on small models: torch-vs-onnxruntime parity on real frames, the bundle
contract (names, dtypes, dynamic batch, manifest), tamper detection, static QDQ int8, fp16 storage, and
calibration that only ever reads collect's frames."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import mlflow
import numpy as np
import onnx
import onnx.numpy_helper
import pytest
import torch

from edgedrive.deploy import bundle
from edgedrive.train import shards
from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, from_dict
from edgedrive.deploy.export import export_stage, ort_session
from edgedrive.train.ppo_checkpoints import save_policy
from edgedrive.train.ppo_setup import build_agent
from edgedrive.deploy.quantize import quantize_stage
from edgedrive.core.stage import StageError
from edgedrive.train.vae import VAE, save_vae
from edgedrive.core.hashing import sha256_file

pytestmark = pytest.mark.slow  # real export and quantize stages (about 20 s in all)

H, W, LATENT = 80, 160, 95
N_FRAMES = 96


def road_frames(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Semantic-looking frames (off-road, a road band that drifts, lane marks, vehicles, the ego) and
    plausible nav features (speed m/s, throttle, steer, lane offset m, heading rad)."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, H, W, 3), np.uint8)
    frames[:] = (30, 120, 30)
    for i, f in enumerate(frames):
        top = 20 + int(12 * np.sin(i / 7)) + int(rng.integers(-3, 4))
        f[top : top + 36] = (90, 90, 90)
        f[top + 17 : top + 19, (i % 12) :: 12] = (255, 255, 255)
        for _ in range(int(rng.integers(0, 4))):
            y, x = int(rng.integers(top, top + 28)), int(rng.integers(0, W - 20))
            f[y : y + 8, x : x + 18] = (40, 60, 220)
        f[top + 14 : top + 22, 40:58] = (200, 30, 30)
    nav = np.column_stack(
        [
            rng.uniform(3, 10, n),
            rng.uniform(-1, 1, n),
            rng.uniform(-1, 1, n),
            rng.uniform(-2.5, 2.5, n),
            rng.uniform(-0.4, 0.4, n),
        ]
    ).astype(np.float32)
    return frames, nav


def small_vae() -> VAE:
    torch.manual_seed(0)
    vae = VAE(LATENT, H, W, channels=(8, 16, 16, 32), hidden=64).eval()
    with torch.no_grad():  # spread the latents so that some exceed latent_clip and the Clip is exercised
        vae.encoder.mu.weight.mul_(40.0)
        vae.encoder.mu.bias.normal_(0.0, 2.0)
    return vae


@pytest.fixture(scope="module")
def staged(tmp_path_factory) -> dict:
    """Collect-like shards, a VAE and a policy file, then export_stage and quantize_stage, once."""
    root = tmp_path_factory.mktemp("export_quantize")
    cfg = from_dict(compose_params(["experiment=smoke"]))
    paths = dataclasses.replace(
        cfg.paths,
        frames=str(root / "data" / "frames"),
        vae=str(root / "models" / "vae.pt"),
        policy=str(root / "models" / "policy.pt"),
        onnx=str(root / "models" / "onnx"),
        metrics=str(root / "metrics"),
        reports=str(root / "reports"),
        dataset=str(root / "no-such-eval-dataset"),  # calibration must never look here
    )
    # the bundle contracts, not the cost descent (tests/test_mixed_precision.py times candidates on the Pi model)
    cfg = dataclasses.replace(cfg, paths=paths, quantize=dataclasses.replace(cfg.quantize, cost="none"))
    frames, nav = road_frames(N_FRAMES)
    frames_dir = Path(paths.frames)
    entries = [
        shards.write_shard(frames_dir, i, frames[s : s + 32], nav[s : s + 32])
        for i, s in enumerate(range(0, N_FRAMES, 32))
    ]
    shards.write_manifest(frames_dir, entries, {"source": "test"})
    vae = small_vae()
    save_vae(paths.vae, vae)
    torch.manual_seed(1)
    save_policy(Path(paths.policy), build_agent(cfg.ppo, LATENT), cfg, LATENT, {})

    read_from: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
        mp.chdir(root)  # MLflow's default artifact root is relative to the working directory
        real_load = shards.load_frames
        mp.setattr(shards, "load_frames", lambda d, **kw: (read_from.append(str(d)), real_load(d, **kw))[1])
        export_stage(cfg)
        quantize_stage(cfg)
        runs = mlflow.search_runs(experiment_names=[cfg.tracking.experiment])
    return {"cfg": cfg, "root": root, "frames": frames, "nav": nav, "vae": vae, "read_from": read_from, "runs": runs}


def onnx_root(staged) -> Path:
    return Path(staged["cfg"].paths.onnx)


def test_export_parity_on_real_frames(staged):
    cfg: Config = staged["cfg"]
    metrics = json.loads((Path(cfg.paths.metrics) / "export.json").read_text())
    assert metrics["parity_frames"] == cfg.export.parity_frames == 16
    for key in ("parity_latent_max_abs", "parity_actor_max_abs", "parity_mean_max_abs"):
        assert 0 <= metrics[key] <= 1e-5, key
    # the frames did reach the clip: some latents lie beyond ±latent_clip
    with torch.no_grad():
        mu = staged["vae"].encoder(torch.from_numpy(staged["frames"][:16]))[0]
    assert (mu.abs() > cfg.ppo.latent_clip).any()
    fp32 = onnx_root(staged) / "fp32"
    assert metrics["encoder_bytes"] == (fp32 / "encoder.onnx").stat().st_size
    assert metrics["actor_bytes"] == (fp32 / "actor.onnx").stat().st_size
    stages = set(staged["runs"]["tags.stage"])
    assert {"export", "quantize"} <= stages


@pytest.mark.parametrize("precision", bundle.PRECISIONS)
def test_bundle_contract_names_dtypes_dynamic_batch(staged, precision):
    directory = onnx_root(staged) / precision
    assert sorted(p.name for p in directory.iterdir()) == ["actor.onnx", "encoder.onnx", "manifest.json"]
    encoder, actor = ort_session(directory / "encoder.onnx"), ort_session(directory / "actor.onnx")
    (pix,), (lat,) = encoder.get_inputs(), encoder.get_outputs()
    assert (pix.name, pix.type, pix.shape[1:]) == ("pixels", "tensor(uint8)", [H, W, 3])
    assert (lat.name, lat.type, lat.shape[1:]) == ("latent", "tensor(float)", [LATENT])
    assert [(i.name, i.type, i.shape[1:]) for i in actor.get_inputs()] == [
        ("latent", "tensor(float)", [LATENT]),
        ("nav", "tensor(float)", [5]),
    ]
    (mean,) = actor.get_outputs()
    assert (mean.name, mean.type, mean.shape[1:]) == ("mean", "tensor(float)", [2])
    assert all(not isinstance(t.shape[0], int) for t in (pix, lat, mean, *actor.get_inputs()))  # dynamic N

    frames, nav = staged["frames"], staged["nav"]
    one = actor.run(None, {"latent": encoder.run(None, {"pixels": frames[:1]})[0], "nav": nav[:1]})[0]
    latent3 = encoder.run(None, {"pixels": frames[:3]})[0]
    three = actor.run(None, {"latent": latent3, "nav": nav[:3]})[0]
    assert one.shape == (1, 2) and latent3.shape == (3, LATENT) and three.shape == (3, 2)
    assert one.dtype == three.dtype == latent3.dtype == np.float32
    assert np.all(np.abs(three) <= 1)
    np.testing.assert_allclose(three[:1], one, atol=1e-4)  # a frame's action does not depend on the batch


def test_manifests_match_files_and_sources(staged):
    cfg: Config = staged["cfg"]
    for precision in bundle.PRECISIONS:
        directory = onnx_root(staged) / precision
        manifest = bundle.verify_bundle(directory)
        assert manifest == bundle.read_bundle(directory)
        assert set(manifest) == {
            "format", "precision", "files", "latent_dim", "image_shape", "nav_dim", "eval_sigma", "source"
        }
        assert manifest["format"] == "edgedrive.bundle/1" and manifest["precision"] == precision
        assert (manifest["latent_dim"], manifest["image_shape"], manifest["nav_dim"]) == (LATENT, [H, W, 3], 5)
        assert manifest["eval_sigma"] == pytest.approx(cfg.ppo.sigma_min)
        for name in ("encoder.onnx", "actor.onnx"):
            path = directory / name
            assert manifest["files"][name] == {"sha256": sha256_file(path), "bytes": path.stat().st_size}
        assert manifest["source"] == {
            "vae_sha256": sha256_file(Path(cfg.paths.vae)),
            "policy_sha256": sha256_file(Path(cfg.paths.policy)),
        }


def test_verify_bundle_names_a_tampered_or_missing_file(staged, tmp_path):
    copy = tmp_path / "int8"
    shutil.copytree(onnx_root(staged) / "int8", copy)
    original = (copy / "actor.onnx").read_bytes()
    (copy / "actor.onnx").write_bytes(original[:-1] + bytes([original[-1] ^ 0xFF]))  # same size, one bit flipped
    with pytest.raises(StageError, match="actor.onnx"):
        bundle.verify_bundle(copy)
    (copy / "actor.onnx").write_bytes(original)
    bundle.verify_bundle(copy)
    (copy / "encoder.onnx").unlink()
    with pytest.raises(StageError, match="encoder.onnx"):
        bundle.verify_bundle(copy)
    (copy / "manifest.json").write_text("{not json")
    with pytest.raises(StageError, match="manifest.json"):
        bundle.read_bundle(copy)


def test_sizes_shrink_with_precision_and_are_reported(staged):
    sizes = {
        p: {m: (onnx_root(staged) / p / f"{m}.onnx").stat().st_size for m in ("encoder", "actor")}
        for p in bundle.PRECISIONS
    }
    assert sizes["int8"]["encoder"] < sizes["fp16"]["encoder"] < sizes["fp32"]["encoder"]
    assert sizes["fp16"]["actor"] < sizes["fp32"]["actor"]
    metrics = json.loads((Path(staged["cfg"].paths.metrics) / "quantize.json").read_text())
    assert metrics["size_bytes"] == sizes
    assert metrics["rmse_label"].startswith("host onnxruntime")
    sanity = metrics["rmse_vs_fp32_host"]
    for frames in ("calibration", "search"):
        assert 0 < sanity["fp16"][frames]["mean"] < 0.01 and 0 < sanity["int8"][frames]["mean"] < 0.1, sanity
    # the INT8 bundle on disk is the one the search measured
    assert sanity["int8"]["search"]["mean"] == pytest.approx(metrics["int8_search"]["rmse"], rel=1e-6)
    # collect's 64 and up to 64 of the fp32 policy's own (its short smoke episode may give fewer)
    assert 64 < metrics["calibration_frames"] <= 128 and metrics["calibration_episode_seeds"] == [4000000]


@pytest.mark.parametrize("name", ["encoder.onnx", "actor.onnx"])
def test_int8_is_static_qdq(staged, name):
    model = onnx.load(str(onnx_root(staged) / "int8" / name))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert not ops & {"ConvInteger", "MatMulInteger", "DynamicQuantizeLinear"}  # not quantize_dynamic
    int8_weights = [t for t in model.graph.initializer if t.data_type == onnx.TensorProto.INT8 and len(t.dims) >= 2]
    assert int8_weights


def test_int8_encoder_reads_its_pixels_exactly_and_says_so(staged):
    """The stage's INT8 encoder has no float op before its first conv (edgedrive.deploy.pixel_input), and
    quantize.json and the report say so."""
    from edgedrive.deploy.pixel_input import pixel_input_kind

    model = onnx.load(str(onnx_root(staged) / "int8" / "encoder.onnx"))
    assert pixel_input_kind(model) == "exact"
    assert "Div" not in {n.op_type for n in model.graph.node}
    metrics = json.loads((Path(staged["cfg"].paths.metrics) / "quantize.json").read_text())
    assert metrics["int8_pixel_input"] == "exact"
    assert "pixel input: exactly" in (Path(staged["cfg"].paths.reports) / "quantize.md").read_text()


def test_edge_actor_equals_the_trained_actor_on_the_state() -> None:
    """The export graph's split first layer computes what ActorMean(StateBuilder(...)) computes."""
    from edgedrive.train.agent import ActorMean, StateBuilder
    from edgedrive.deploy.export import EdgeActor

    torch.manual_seed(0)
    actor, builder = ActorMean(100, [32, 16]).eval(), StateBuilder(1.5, [0.7, 0.2, 0.3, 0.4, 0.1], [6.0, 0.0, 0.1, 0.0, 0.0])
    latent, nav = torch.randn(64, 95) * 3, torch.randn(64, 5)
    with torch.no_grad():
        torch.testing.assert_close(EdgeActor(builder, actor)(latent, nav), actor(builder(latent, nav)), atol=1e-6, rtol=0)


def _input_scales(model: onnx.ModelProto) -> dict[str, float]:
    """Graph input → the INT8 scale its (clipped / standardised) value is quantized with, if it is."""
    producer = {out: node for node in model.graph.node for out in node.output}
    scales = {init.name: onnx.numpy_helper.to_array(init) for init in model.graph.initializer}
    inputs = {i.name for i in model.graph.input}

    def source(name: str) -> str | None:  # follow first inputs back: Clip(latent), Div(Sub(nav, centre), scale)
        while name not in inputs:
            if name not in producer or not producer[name].input:
                return None
            name = producer[name].input[0]
        return name

    by_input = {}
    for node in model.graph.node:
        if node.op_type == "QuantizeLinear" and node.input[0] in producer:
            src = source(producer[node.input[0]].input[0])
            if src in inputs:
                by_input[src] = float(scales[node.input[1]])
    return by_input


def test_int8_actor_quantizes_latent_and_nav_apart(staged, tmp_path):
    """No Concat of latent and nav in the actor graph: with the nav layer quantized too, each input gets
    its own INT8 scale (the standardised nav features do not share the latent's range)."""
    from edgedrive.deploy.quantize import output_layer, preprocess, quantize_int8

    fp32 = onnx_root(staged) / "fp32" / "actor.onnx"
    assert "Concat" not in {n.op_type for n in onnx.load(str(fp32)).graph.node}
    rng = np.random.default_rng(0)
    calibration = {"latent": rng.normal(0.0, 3.0, (64, LATENT)).astype(np.float32),
                   "nav": rng.normal([6.25, 0, 0, 0, 0], [0.7, 0.22, 0.34, 0.41, 0.094], (64, 5)).astype(np.float32)}
    preprocess(fp32, tmp_path / "pre.onnx")
    last = output_layer(onnx.load(str(tmp_path / "pre.onnx")))
    quantize_int8(tmp_path / "pre.onnx", tmp_path / "actor.onnx", calibration, True, "MinMax", exclude=[last])
    by_input = _input_scales(onnx.load(str(tmp_path / "actor.onnx")))
    assert set(by_input) == {"latent", "nav"} and by_input["latent"] != by_input["nav"]


def _float_and_int8_layers(model: onnx.ModelProto) -> tuple[set[str], set[str]]:
    """Names of the Conv/Gemm/MatMul nodes that read float weights, and of those that read INT8 ones."""
    dequantized = {n.output[0] for n in model.graph.node if n.op_type == "DequantizeLinear"}
    layers = [n for n in model.graph.node if n.op_type in ("Conv", "Gemm", "MatMul")]
    int8 = {n.name for n in layers if set(n.input[1:2]) & dequantized}
    return {n.name for n in layers} - int8, int8


def test_int8_bundle_keeps_float_exactly_the_reported_layers(staged):
    """quantize.json's int8_float_nodes (the fixed output layer + what the search chose) are the layers
    that read float weights in the INT8 bundle; every other layer reads INT8 weights."""
    from edgedrive.deploy.quantize import output_layer

    cfg: Config = staged["cfg"]
    metrics = json.loads((Path(cfg.paths.metrics) / "quantize.json").read_text())
    search = metrics["int8_search"]
    assert search["met_budget"] and search["rmse"] <= cfg.quantize.rmse_budget
    for name in bundle.FILES:
        model = onnx.load(str(onnx_root(staged) / "int8" / name))
        floats, int8 = _float_and_int8_layers(model)
        assert floats == set(metrics["int8_float_nodes"][name]), name
        assert int8, name
        if name == "actor.onnx":
            assert output_layer(model) in floats  # quantize.float_output_layer = [actor]
    assert search["fixed_float"] == [f"actor.onnx:{output_layer(onnx.load(str(onnx_root(staged) / 'int8' / 'actor.onnx')))}"]
    assert set(search["contributions"]) == {f"{l['model']}:{l['node']}" for l in search["layers"]} - set(search["fixed_float"])
    # onnxruntime's qdq_loss_debug figures for every INT8 layer: weights and output, in dB
    for key in search["contributions"]:
        figures = search["sqnr_db"][key]
        assert set(figures) == {"weight_sqnr_db", "output_sqnr_db"} and all(20 < v < 80 for v in figures.values()), (key, figures)
    report = (Path(cfg.paths.reports) / "quantize.md").read_text()
    assert "Search path" in report and "contribution" in report and "SQNR" in report


def _gemm_tanh(path: Path, weight: np.ndarray, bias: np.ndarray) -> None:
    """x (N, k) → tanh(x Wᵀ + b): the actor's output layer in miniature."""
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Gemm", ["x", "W", "b"], ["z"], name="/out/Gemm", transB=1),
         helper.make_node("Tanh", ["z"], ["mean"], name="/Tanh")],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, weight.shape[1]])],
        [helper.make_tensor_value_info("mean", TensorProto.FLOAT, [None, weight.shape[0]])],
        [onnx.numpy_helper.from_array(weight, "W"), onnx.numpy_helper.from_array(bias, "b")],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def test_output_bias_correction_known_answer(tmp_path):
    """The 'int8' pipeline's inputs are the fp32 ones shifted by a constant (a biased encoder) and its
    layer's bias is off by 0.1: the correction is exactly the mean output difference, and after it
    the mean error over the calibration inputs is zero."""
    from edgedrive.deploy.quantize import correct_output_bias, layer_outputs

    rng = np.random.default_rng(0)
    weight = rng.normal(size=(2, 3)).astype(np.float32)
    bias = np.array([0.2, -0.1], np.float32)
    _gemm_tanh(tmp_path / "fp32.onnx", weight, bias)
    _gemm_tanh(tmp_path / "int8.onnx", weight, bias + np.float32(0.1))
    x32 = rng.normal(size=(300, 3)).astype(np.float32)
    xq = x32 + np.float32(0.05)
    expected = 0.1 + weight @ np.full(3, 0.05)
    delta = correct_output_bias(tmp_path / "int8.onnx", tmp_path / "fp32.onnx", {"x": xq}, {"x": x32}, layer="/out/Gemm")
    np.testing.assert_allclose(delta, expected, atol=1e-5)
    corrected = onnx.numpy_helper.to_array(onnx.load(str(tmp_path / "int8.onnx")).graph.initializer[1])
    np.testing.assert_allclose(corrected, bias + 0.1 - expected, atol=1e-6)
    error = layer_outputs(tmp_path / "int8.onnx", "/out/Gemm", {"x": xq}) - layer_outputs(tmp_path / "fp32.onnx", "/out/Gemm", {"x": x32})
    np.testing.assert_allclose(error.mean(axis=0), 0.0, atol=1e-5)
    with pytest.raises(StageError, match="no node"):
        layer_outputs(tmp_path / "fp32.onnx", "/missing", {"x": x32})
    _gemm_tanh(tmp_path / "int8.onnx", weight, bias + np.float32(0.1))
    by_default = correct_output_bias(tmp_path / "int8.onnx", tmp_path / "fp32.onnx", {"x": xq}, {"x": x32})
    np.testing.assert_allclose(by_default, expected, atol=1e-5)  # the output layer is found by itself


def test_int8_actor_output_bias_is_corrected_on_the_calibration_frames(staged):
    """quantize.bias_correction: the int8 pipeline's action means carry no mean offset from the fp32
    ones on the calibration frames (in the pre-tanh output), and the correction is reported."""
    from edgedrive.deploy.export import run_bundle
    from edgedrive.deploy.quantize import calibration_set, layer_outputs, output_layer

    cfg: Config = staged["cfg"]
    assert cfg.quantize.bias_correction
    metrics = json.loads((Path(cfg.paths.metrics) / "quantize.json").read_text())
    correction = metrics["int8_output_bias_correction"]["actor.onnx"]
    assert len(correction) == 2 and all(np.isfinite(correction))
    frames, nav = shards.load_frames(cfg.paths.frames, with_nav=True)
    root = onnx_root(staged)
    calibration = calibration_set(cfg, root / "fp32", frames, nav)  # collect's frames and the policy's own
    frames, nav = calibration.frames, calibration.nav
    layer = output_layer(onnx.load(str(root / "int8" / "actor.onnx")))
    assert layer in metrics["int8_float_nodes"]["actor.onnx"]
    outputs = {}
    for precision in ("fp32", "int8"):
        latent, _ = run_bundle(root / precision, frames, nav)
        outputs[precision] = layer_outputs(root / precision / "actor.onnx", layer, {"latent": latent, "nav": nav})
    error = (outputs["int8"] - outputs["fp32"]).mean(axis=0)
    np.testing.assert_allclose(error, 0.0, atol=1e-4)


@pytest.mark.parametrize("name", ["encoder.onnx", "actor.onnx"])
def test_fp16_stores_half_floats_and_keeps_the_io(staged, name):
    model = onnx.load(str(onnx_root(staged) / "fp16" / name))
    weights = [t for t in model.graph.initializer if len(t.dims) >= 2]
    assert weights and all(t.data_type == onnx.TensorProto.FLOAT16 for t in weights)
    io = [(v.name, v.type.tensor_type.elem_type) for v in (*model.graph.input, *model.graph.output)]
    f32, u8 = onnx.TensorProto.FLOAT, onnx.TensorProto.UINT8
    if name == "encoder.onnx":
        expected = [("pixels", u8), ("latent", f32)]
    else:
        expected = [("latent", f32), ("nav", f32), ("mean", f32)]
    assert io == expected


def test_calibration_reads_only_collect_frames(staged):
    cfg: Config = staged["cfg"]
    assert staged["read_from"] and set(staged["read_from"]) == {cfg.paths.frames}
    assert not Path(cfg.paths.dataset).exists()


def test_missing_policy_is_named(staged, tmp_path):
    cfg: Config = staged["cfg"]
    missing = tmp_path / "models" / "policy.pt"
    paths = dataclasses.replace(cfg.paths, policy=str(missing), onnx=str(tmp_path / "onnx"))
    broken = dataclasses.replace(cfg, paths=paths)
    with pytest.raises(FileNotFoundError, match="policy.pt"):
        export_stage(broken)
    assert not (tmp_path / "onnx").exists()


def test_parity_failure_names_the_figure_and_writes_no_bundle(staged, tmp_path, monkeypatch):
    cfg: Config = staged["cfg"]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.chdir(tmp_path)
    strict = dataclasses.replace(
        cfg,
        export=dataclasses.replace(cfg.export, parity_atol=1e-12),
        paths=dataclasses.replace(cfg.paths, onnx=str(tmp_path / "onnx"), metrics=str(tmp_path / "metrics")),
    )
    with pytest.raises(StageError, match=r"parity_latent_max_abs = \d[\d.e-]*.*export\.parity_atol 1e-12"):
        export_stage(strict)
    assert not (tmp_path / "onnx" / "fp32").exists() and not (tmp_path / "metrics").exists()
