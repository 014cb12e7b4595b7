"""The ``quantize`` stage: the fp32 bundle → an FP16 and an INT8 bundle with onnxruntime's tooling.

- FP16: every float initialiser and intermediate becomes float16; ``keep_io_types=True`` keeps the
  contract's IO (uint8 pixels, float32 latent / nav / mean). On a CPU without fp16 kernels onnxruntime
  inserts casts and computes in fp32, so FP16 is a storage format there (half the bytes, no speed-up).
- INT8: static post-training quantization in QDQ format (QuantizeLinear/DequantizeLinear pairs around
  Conv/Gemm, which the CPU EP fuses into integer kernels), per-channel weight scales, activation ranges
  calibrated on frames from the collect stage — never on the evaluation dataset, which is what the
  edge is judged on. The actor is calibrated on the fp32 encoder's latents of those frames and their
  recorded nav features, i.e. on the inputs it will see. ``quantize_dynamic`` is not used: it also
  quantizes the convolutions with per-call activation ranges and was 5x slower here.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process
from onnxruntime.transformers.float16 import convert_float_to_float16
from onnxruntime.transformers.onnx_model import OnnxModel

from edgedrive import atomic, bundle
from edgedrive.config import Config
from edgedrive.export import ort_session, run_bundle
from edgedrive.stage import StageError

log = logging.getLogger(__name__)

ACTIVATION_TYPE = QuantType.QInt8
"""Signed int8 activations (S8S8 with the weights). onnxruntime's guidance for ARM CPUs (the Pi's
Cortex-A72) is QInt8 activations and weights. On this x86 host (AVX512-VNNI) S8S8 and U8S8 (QUInt8
activations) ran the thesis-size encoder equally fast (0.633 vs 0.636 ms, batch 1, 1 thread; S8S8 is
slow on x86 only in the QOperator format, not in QDQ), so the edge's guidance decides."""
WEIGHT_TYPE = QuantType.QInt8
"""Signed int8 weights, per-channel scales when quantize.per_channel (no reduce_range: only CPUs without
VNNI/dot-product need the 7-bit weights against saturation, and it costs accuracy)."""
CALIBRATION_BATCH = 32
CALIBRATION_METHODS = {
    "MinMax": CalibrationMethod.MinMax,
    "Entropy": CalibrationMethod.Entropy,
    "Percentile": CalibrationMethod.Percentile,
}
SANITY_LABEL = "calibration frames, host"
"""The RMSE this stage reports is a sanity check on the calibration frames on this host; the gate
figure is edge_eval's RMSE on the evaluation dataset on the (emulated) Pi."""


def calibration_sample(frames: np.ndarray, nav: np.ndarray, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` frames (all when fewer) drawn without replacement, seeded, kept in collect order."""
    n = len(frames)
    index = np.sort(np.random.default_rng(seed).choice(n, size=min(count, n), replace=False))
    return frames[index], nav[index].astype(np.float32)


class ArrayReader(CalibrationDataReader):
    """Feeds named arrays to the calibrator in batches along the first axis."""

    def __init__(self, arrays: dict[str, np.ndarray], batch: int = CALIBRATION_BATCH) -> None:
        n = len(next(iter(arrays.values())))
        self._batches = iter(
            [{name: a[start : start + batch] for name, a in arrays.items()} for start in range(0, n, batch)]
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._batches, None)


def convert_fp16(src: Path, dst: Path) -> None:
    """Float16 weights and arithmetic inside, the contract's uint8/float32 IO kept; loadable by onnxruntime."""
    model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
    # the converter appends the input Casts at the end of the node list; ONNX wants topological order
    OnnxModel.graph_topological_sort(model.graph)
    onnx.save(model, str(dst))
    onnx.checker.check_model(str(dst))
    ort_session(dst)  # raises if onnxruntime cannot place a kernel


def output_layer(model: onnx.ModelProto) -> str:
    """The name of the graph's last Gemm / MatMul node (nodes are in topological order): the layer that
    produces the output, before any squashing."""
    names = [n.name for n in model.graph.node if n.op_type in ("Gemm", "MatMul")]
    if not names:
        raise StageError("the model has no Gemm or MatMul layer to keep in float")
    return names[-1]


def input_layer(model: onnx.ModelProto, input_name: str) -> str:
    """The name of the first Gemm / MatMul node (in topological order) that the graph input
    ``input_name`` reaches, through whatever elementwise nodes lie between (the actor's nav features
    pass a Sub and a Div, the standardisation, before their Gemm)."""
    if input_name not in {i.name for i in model.graph.input}:
        raise StageError(f"the model has no input {input_name!r}")
    reached = {input_name}
    for node in model.graph.node:
        if not reached & set(node.input):
            continue
        if node.op_type in ("Gemm", "MatMul"):
            return node.name
        reached |= set(node.output)
    raise StageError(f"input {input_name!r} reaches no Gemm or MatMul layer to keep in float")


def quantize_int8(
    src: Path, dst: Path, calibration: dict[str, np.ndarray], per_channel: bool, method: str,
    float_output_layer: bool = False, float_input_layer: str | None = None,
) -> list[str]:
    """Static QDQ int8, calibrated on ``calibration`` (input name → array), after onnxruntime's
    pre-processing (symbolic shape inference + graph optimisation), as its quantizer recommends. With
    ``float_output_layer`` the last Gemm / MatMul stays float; with ``float_input_layer`` (a graph
    input's name) the first one that input reaches. The names of the nodes kept float."""
    with tempfile.TemporaryDirectory(prefix="edgedrive-quant-") as work:
        pre = Path(work) / src.name
        quant_pre_process(str(src), str(pre))
        model = onnx.load(str(pre))
        excluded = [input_layer(model, float_input_layer)] if float_input_layer else []
        if float_output_layer:
            excluded.append(output_layer(model))
        quantize_static(
            str(pre),
            str(dst),
            ArrayReader(calibration),
            quant_format=QuantFormat.QDQ,
            per_channel=per_channel,
            reduce_range=False,
            activation_type=ACTIVATION_TYPE,
            weight_type=WEIGHT_TYPE,
            calibrate_method=CALIBRATION_METHODS[method],
            nodes_to_exclude=excluded,
        )
    onnx.checker.check_model(str(dst))
    ort_session(dst)
    return excluded


def _node(model: onnx.ModelProto, layer: str, where: Path) -> onnx.NodeProto:
    node = next((n for n in model.graph.node if n.name == layer), None)
    if node is None:
        raise StageError(f"{where} has no node {layer!r}")
    return node


def layer_outputs(model_path: Path, layer: str, inputs: dict[str, np.ndarray], batch: int = 256) -> np.ndarray:
    """The output of node ``layer`` of the model at ``model_path`` on ``inputs`` (batched along axis 0)."""
    model = onnx.load(str(model_path))
    node = _node(model, layer, model_path)
    model.graph.output.append(onnx.helper.make_tensor_value_info(node.output[0], onnx.TensorProto.FLOAT, None))
    with tempfile.TemporaryDirectory(prefix="edgedrive-layer-") as work:
        probe = Path(work) / model_path.name
        onnx.save(model, str(probe))
        session = ort_session(probe)
    n = len(next(iter(inputs.values())))
    return np.concatenate([
        session.run([node.output[0]], {k: v[start : start + batch] for k, v in inputs.items()})[0]
        for start in range(0, n, batch)
    ])


def correct_output_bias(
    int8_actor: Path, fp32_actor: Path, int8_inputs: dict[str, np.ndarray], fp32_inputs: dict[str, np.ndarray],
    layer: str | None = None,
) -> np.ndarray:
    """Empirical bias correction (Nagel et al., "Data-Free Quantization", 2019) of the float output layer
    ``layer`` of the int8 actor (by default its ``output_layer``): the mean of its output on the
    calibration frames through the int8 pipeline minus the same through the fp32 pipeline is subtracted
    from the layer's bias, so that the quantization error of everything before it averages out to zero
    instead of steering the car to one side. ``int8_inputs`` are the int8 encoder's latents (+ nav),
    ``fp32_inputs`` the fp32 encoder's. Writes ``int8_actor`` in place; returns the correction subtracted."""
    from onnx import numpy_helper

    model = onnx.load(str(int8_actor))
    layer = layer or output_layer(model)
    node = _node(model, layer, int8_actor)
    if node.op_type != "Gemm" or len(node.input) < 3:
        raise StageError(f"bias correction needs a Gemm with a bias as {layer!r}, got {node.op_type}")
    init = next((i for i in model.graph.initializer if i.name == node.input[2]), None)
    if init is None:
        raise StageError(f"{layer!r}'s bias {node.input[2]!r} is not an initializer")
    bias = numpy_helper.to_array(init)
    delta = (layer_outputs(int8_actor, layer, int8_inputs) - layer_outputs(fp32_actor, layer, fp32_inputs)).mean(axis=0)
    if bias.dtype != np.float32 or bias.shape != delta.shape:
        raise StageError(f"{layer!r}'s bias is {bias.dtype}{bias.shape}, not a float layer's {delta.shape}")
    init.CopyFrom(numpy_helper.from_array((bias - delta).astype(np.float32), init.name))
    onnx.save(model, str(int8_actor))
    onnx.checker.check_model(str(int8_actor))
    return delta


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean squared difference over all elements."""
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def size_table(sizes: dict[str, dict[str, int]]) -> str:
    """Markdown of bytes per model per precision (the thesis's Table 5.3)."""
    rows = ["| model | " + " | ".join(sizes) + " |", "|---|" + "---|" * len(sizes)]
    for model in ("encoder", "actor"):
        rows.append(f"| {model} | " + " | ".join(f"{sizes[p][model]:,} B" for p in sizes) + " |")
    return "\n".join(rows) + "\n"


@contextlib.contextmanager
def _bundle_dirs(onnx_root: str, precisions: tuple[str, ...]) -> Iterator[dict[str, Path]]:
    """Temporary directories that replace every bundle together on success and vanish on an error."""
    with contextlib.ExitStack() as stack:
        yield {p: stack.enter_context(atomic.directory(bundle.bundle_dir(onnx_root, p))) for p in precisions}


def quantize_stage(cfg: Config) -> None:
    """The DVC stage: fp32 bundle + collect frames → fp16 and int8 bundles, sizes and a sanity RMSE."""
    import mlflow

    from edgedrive import shards, tracking

    q = cfg.quantize
    fp32 = bundle.bundle_dir(cfg.paths.onnx, "fp32")
    manifest = bundle.verify_bundle(fp32)
    frames, nav = shards.load_frames(cfg.paths.frames, with_nav=True)
    if list(frames.shape[1:]) != manifest["image_shape"]:
        raise StageError(
            f"frames in {cfg.paths.frames} are {list(frames.shape[1:])}, the bundle {fp32} expects "
            f"{manifest['image_shape']}"
        )
    frames, nav = calibration_sample(frames, nav, q.calibration_frames, q.seed)
    latent32, mean32 = run_bundle(fp32, frames, nav)
    calibration = {
        bundle.ENCODER_FILE: {bundle.ENCODER_INPUT: frames},
        bundle.ACTOR_FILE: {bundle.ACTOR_INPUTS[0]: latent32, bundle.ACTOR_INPUTS[1]: nav},
    }
    log.info("calibrating on %d frames from %s (seed %d)", len(frames), cfg.paths.frames, q.seed)

    metrics_json = Path(cfg.paths.metrics) / "quantize.json"
    with tracking.stage_run("quantize", cfg):
        with _bundle_dirs(cfg.paths.onnx, ("fp16", "int8")) as tmp:
            kept_float: dict[str, list[str]] = {}
            for name in bundle.FILES:
                convert_fp16(fp32 / name, tmp["fp16"] / name)
                kept_float[name] = quantize_int8(
                    fp32 / name, tmp["int8"] / name, calibration[name], q.per_channel, q.calibrate_method,
                    float_output_layer=name.removesuffix(".onnx") in q.float_output_layer,
                    float_input_layer=bundle.ACTOR_INPUTS[1] if name == bundle.ACTOR_FILE and q.float_nav_layer else None,
                )
            corrections: dict[str, list[float]] = {}
            if q.bias_correction:
                actor = bundle.ACTOR_FILE
                latent_q = run_bundle(tmp["int8"], frames, nav)[0]
                delta = correct_output_bias(
                    tmp["int8"] / actor, fp32 / actor,
                    {bundle.ACTOR_INPUTS[0]: latent_q, bundle.ACTOR_INPUTS[1]: nav},
                    {bundle.ACTOR_INPUTS[0]: latent32, bundle.ACTOR_INPUTS[1]: nav},
                )
                corrections[actor] = [float(d) for d in delta]
                log.info("int8 actor: output bias corrected by %s (calibration frames)", np.round(-delta, 5))
            manifests = {"fp32": manifest}
            sanity: dict[str, dict[str, float]] = {}
            for precision, directory in tmp.items():
                manifests[precision] = bundle.write_manifest(
                    directory, precision, manifest["latent_dim"], manifest["image_shape"], manifest["eval_sigma"],
                    manifest["source"],
                )
                latent, mean = run_bundle(directory, frames, nav)
                if not (np.isfinite(latent).all() and np.isfinite(mean).all()):
                    raise StageError(f"the {precision} models give non-finite outputs on the calibration frames")
                sanity[precision] = {"mean": rmse(mean, mean32), "latent": rmse(latent, latent32)}
        sizes = {
            p: {name.removesuffix(".onnx"): m["files"][name]["bytes"] for name in bundle.FILES}
            for p, m in manifests.items()
        }
        metrics = {
            "size_bytes": sizes,
            "rmse_vs_fp32_calibration_frames_host": sanity,
            "rmse_label": SANITY_LABEL + " (a sanity check, not the gate figure)",
            "calibration_frames": len(frames),
            "calibrate_method": q.calibrate_method,
            "per_channel": q.per_channel,
            "int8_float_nodes": kept_float,
            "int8_output_bias_correction": corrections,
            "activation_type": ACTIVATION_TYPE.name,
            "weight_type": WEIGHT_TYPE.name,
        }
        atomic.write_json(metrics_json, metrics)
        mlflow.log_metrics(
            {f"size_bytes_{model}_{p}": float(b) for p, per in sizes.items() for model, b in per.items()}
            | {f"calib_host_rmse_{what}_{p}": v for p, per in sanity.items() for what, v in per.items()}
        )
        mlflow.set_tags({"calib_host_rmse": SANITY_LABEL, "activation_type": ACTIVATION_TYPE.name})
        mlflow.log_text(size_table(sizes), "table_5_3_sizes.md")
        mlflow.log_artifact(str(metrics_json))
        for p in ("fp16", "int8"):
            mlflow.log_artifact(str(bundle.bundle_dir(cfg.paths.onnx, p) / bundle.MANIFEST_FILE), artifact_path=p)
    for p, per in sanity.items():
        log.info("%s: action-mean RMSE vs fp32 %.5f (%s)", p, per["mean"], SANITY_LABEL)
    log.info("sizes (bytes):\n%s", size_table(sizes))
