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
- Mixed precision: the layers that stay float are chosen per trained model so that the INT8 bundle's
  action-mean RMSE against fp32 meets ``quantize.rmse_budget`` on the search frames (the fp32 policy
  driving episodes whose seeds the evaluation dataset does not use): :mod:`edgedrive.deploy.mixed_precision`
  searches, :class:`Int8Builder` builds and measures each candidate. Every candidate reuses one
  pre-processing and one calibration per model (onnxruntime's ``calibration_cache_path``).
- Pixels: every INT8 encoder whose first conv is quantized reads its uint8 pixels as int8 at scale 1/255,
  exactly, with no float op before that conv (:mod:`edgedrive.deploy.pixel_input`; estimated Pi 4: the
  default bundle's encoder 3.75 -> 3.36 ms in the study of docs/quantization-history.md).
- Cost: with ``quantize.cost`` pi4_estimated the stage is given a :data:`BundleCosts` (bundles'
  estimated Raspberry Pi 4 time per inference, many in one guest process, from
  :mod:`edgedrive.pi.bundle_timing`, which this part of the package may not import:
  :mod:`edgedrive.evaluate.quantize_stage` hands it in), and the search keeps a layer INT8 only where
  the estimate says it pays.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process
from onnxruntime.transformers.float16 import convert_float_to_float16
from onnxruntime.transformers.onnx_model import OnnxModel

from edgedrive.core import atomic
from edgedrive.deploy import bundle
from edgedrive.core.config import Config, QuantizeConfig
from edgedrive.core.sampling import evenly_spaced
from edgedrive.deploy.export import ort_session, run_bundle
from edgedrive.deploy.pixel_input import exact_pixel_input, pixel_input_kind
from edgedrive.deploy.mixed_precision import (DescentResult, Layer, SearchResult, cost_descent, descent_order,
                                             greedy_float_layers, quantizable_layers, search_markdown)
from edgedrive.core.stage import StageError
from edgedrive.core.stats import rmse_vs_reference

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
BundleCosts = Callable[[list[Path]], list[float]]
"""Bundle directories → each one's cost per inference (estimated Pi 4 milliseconds), in order."""
CostOpener = Callable[["FrameSet"], AbstractContextManager[BundleCosts]]
"""Frames the cost may run the bundles on (the search frames) → a context giving the :data:`BundleCosts`."""
COST_LABEL = "estimated Pi 4 ms per inference (timing model of the pi4_timing stage, search frames)"
SANITY_LABEL = "host onnxruntime, calibration and search frames (not the gate figure)"
"""The RMSEs this stage reports are measured on this host on the calibration and search frames; the
gate figure is edge_eval's RMSE on the evaluation dataset on the (emulated) Pi."""


def calibration_sample(frames: np.ndarray, nav: np.ndarray, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` frames (all when fewer) drawn without replacement, seeded, kept in collect order."""
    n = len(frames)
    index = np.sort(np.random.default_rng(seed).choice(n, size=min(count, n), replace=False))
    return frames[index], nav[index].astype(np.float32)


def equal_batch(n: int, largest: int = CALIBRATION_BATCH) -> int:
    """The largest batch size <= ``largest`` that divides ``n``: onnxruntime's histogram calibrators
    (Percentile, Entropy) stack the batches' outputs into one array, so every batch must be one size."""
    if n <= 0:
        raise ValueError(f"need at least one calibration row, got {n}")
    return max(d for d in range(1, min(largest, n) + 1) if n % d == 0)


class ArrayReader(CalibrationDataReader):
    """Feeds named arrays to the calibrator in batches of one size along the first axis."""

    def __init__(self, arrays: dict[str, np.ndarray], batch: int = CALIBRATION_BATCH) -> None:
        n = len(next(iter(arrays.values())))
        batch = equal_batch(n, batch)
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


def preprocess(src: Path, dst: Path) -> None:
    """onnxruntime's quantization pre-processing (symbolic shape inference + graph optimisation), as its
    quantizer recommends before ``quantize_static``."""
    quant_pre_process(str(src), str(dst))


def quantize_int8(
    pre: Path, dst: Path, calibration: dict[str, np.ndarray], per_channel: bool, method: str,
    exclude: list[str] | tuple[str, ...] = (), only: list[str] | None = None, cache: Path | None = None,
) -> None:
    """Static QDQ int8 of the pre-processed model ``pre``, calibrated on ``calibration`` (input name →
    array). ``exclude``: node names kept float; ``only``: quantize these nodes and no other. ``cache``:
    onnxruntime's calibration cache (written on first use, read after), so that many variants of one
    model are calibrated once (the activation ranges do not depend on which nodes are quantized)."""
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
        nodes_to_quantize=only,
        nodes_to_exclude=list(exclude),
        calibration_cache_path=cache,
    )
    onnx.checker.check_model(str(dst))
    ort_session(dst)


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


def size_table(sizes: dict[str, dict[str, int]]) -> str:
    """Markdown of bytes per model per precision (the thesis's Table 5.3)."""
    rows = ["| model | " + " | ".join(sizes) + " |", "|---|" + "---|" * len(sizes)]
    for model in ("encoder", "actor"):
        rows.append(f"| {model} | " + " | ".join(f"{sizes[p][model]:,} B" for p in sizes) + " |")
    return "\n".join(rows) + "\n"


def pixel_input_line(kind: str) -> str:
    """The report's line on how the INT8 encoder reads its pixels (:func:`pixel_input_kind`)."""
    what = {"exact": "exactly, as int8 x - 128 at scale 1/255, no float op before the first conv",
            "quantized": "through float Cast and Div and a calibrated QuantizeLinear"}.get(kind, kind)
    return f"INT8 encoder's pixel input: {what}.\n"


@contextlib.contextmanager
def _bundle_dirs(onnx_root: str, precisions: tuple[str, ...]) -> Iterator[dict[str, Path]]:
    """Temporary directories that replace every bundle together on success and vanish on an error."""
    with contextlib.ExitStack() as stack:
        yield {p: stack.enter_context(atomic.directory(bundle.bundle_dir(onnx_root, p))) for p in precisions}


@dataclass
class FrameSet:
    """Frames with their nav features and the fp32 bundle's latents and action means on them."""

    frames: np.ndarray
    nav: np.ndarray
    latent32: np.ndarray
    mean32: np.ndarray

    @classmethod
    def of(cls, fp32: Path, frames: np.ndarray, nav: np.ndarray) -> "FrameSet":
        latent, mean = run_bundle(fp32, frames, nav)
        return cls(frames, nav.astype(np.float32), latent, mean)


class Int8Builder:
    """INT8 bundles of the fp32 bundle for any set of layers kept float, each built once (cached by that
    set) from one pre-processing and one calibration per model; the actor's float output layer is
    bias-corrected on the calibration frames when ``quantize.bias_correction``."""

    def __init__(self, fp32: Path, work: Path, calibration: FrameSet, q: QuantizeConfig) -> None:
        self.fp32, self.work, self.calibration, self.q = fp32, work, calibration, q
        self.inputs = {
            bundle.ENCODER_FILE: {bundle.ENCODER_INPUT: calibration.frames},
            bundle.ACTOR_FILE: {bundle.ACTOR_INPUTS[0]: calibration.latent32, bundle.ACTOR_INPUTS[1]: calibration.nav},
        }
        self.pre: dict[str, Path] = {}
        self.fixed: list[str] = []
        self.layers: list[Layer] = []
        for name in bundle.FILES:
            self.pre[name] = work / "pre" / name
            self.pre[name].parent.mkdir(parents=True, exist_ok=True)
            preprocess(fp32 / name, self.pre[name])
            model = onnx.load(str(self.pre[name]))
            self.layers += quantizable_layers(model, name)
            if name.removesuffix(".onnx") in q.float_output_layer:
                self.fixed.append(f"{name}:{output_layer(model)}")
        self._built: dict[tuple, Path] = {}

    def nodes_of(self, name: str, keys: Iterable[str]) -> list[str]:
        """The node names of model file ``name`` among layer ``keys`` (model:node), sorted."""
        return sorted(k.split(":", 1)[1] for k in keys if k.split(":", 1)[0] == name)

    def _model(self, name: str, exclude: list[str], only: list[str] | None, tag: str) -> Path:
        key = (name, tuple(exclude), None if only is None else tuple(only))
        if key not in self._built:
            dst = self.work / "models" / f"{len(self._built):03d}-{tag}-{name}"
            dst.parent.mkdir(parents=True, exist_ok=True)
            quantize_int8(self.pre[name], dst, self.inputs[name], self.q.per_channel, self.q.calibrate_method,
                          exclude=exclude, only=only, cache=self.work / f"calibration-{name}.json")
            if name == bundle.ENCODER_FILE:
                rewritten, why_not = exact_pixel_input(onnx.load(str(dst)))
                if why_not is None:
                    onnx.save(rewritten, str(dst))
                    ort_session(dst)
            self._built[key] = dst
        return self._built[key]

    def _directory(self, files: dict[str, Path]) -> Path:
        directory = self.work / "bundles" / hashlib.sha256(repr(sorted((k, str(v)) for k, v in files.items())).encode()).hexdigest()[:16]
        if not directory.is_dir():
            directory.mkdir(parents=True)
            for name, path in files.items():
                shutil.copyfile(path, directory / name)
        return directory

    def bundle(self, float_layers: frozenset[str]) -> Path:
        """A directory with the INT8 encoder and actor, the fixed float layers and ``float_layers`` kept
        float, the actor's output bias corrected (the correction depends on the INT8 encoder too)."""
        keys = set(float_layers) | set(self.fixed)
        encoder = self._model(bundle.ENCODER_FILE, self.nodes_of(bundle.ENCODER_FILE, keys), None, "int8")
        actor = self._model(bundle.ACTOR_FILE, self.nodes_of(bundle.ACTOR_FILE, keys), None, "int8")
        directory = self._directory({bundle.ENCODER_FILE: encoder, bundle.ACTOR_FILE: actor})
        marker = directory / ".bias-corrected"
        if self.q.bias_correction and not marker.exists():
            c = self.calibration
            latent_q = run_bundle(directory, c.frames, c.nav)[0]
            delta = correct_output_bias(
                directory / bundle.ACTOR_FILE, self.fp32 / bundle.ACTOR_FILE,
                {bundle.ACTOR_INPUTS[0]: latent_q, bundle.ACTOR_INPUTS[1]: c.nav},
                {bundle.ACTOR_INPUTS[0]: c.latent32, bundle.ACTOR_INPUTS[1]: c.nav},
            )
            marker.write_text(json.dumps([float(d) for d in delta]))
        return self._sealed(directory, "int8")

    def correction(self, directory: Path) -> list[float]:
        """The output-bias correction applied in ``directory`` (empty without bias correction)."""
        marker = directory / ".bias-corrected"
        return json.loads(marker.read_text()) if marker.exists() else []

    def single_layer(self, layer: Layer) -> Path:
        """A bundle in which ``layer`` alone is INT8 (its model's other layers and the other model float)."""
        quantized = self._model(layer.model, [], [layer.node], "only")
        other = next(n for n in bundle.FILES if n != layer.model)
        return self._sealed(self._directory({layer.model: quantized, other: self.fp32 / other}), "int8")

    def _sealed(self, directory: Path, precision: str) -> Path:
        """``directory`` with a manifest of its files as they are now (the guest that times a candidate
        verifies it as it verifies any bundle)."""
        if not (directory / bundle.MANIFEST_FILE).exists():
            m = bundle.read_bundle(self.fp32)
            bundle.write_manifest(directory, precision, m["latent_dim"], m["image_shape"], m["eval_sigma"], m["source"])
        return directory


def bundle_rmse(directory: Path, frames: FrameSet) -> float:
    """Action-mean RMSE of the bundle in ``directory`` against the fp32 bundle's on ``frames``."""
    mean = run_bundle(directory, frames.frames, frames.nav)[1]
    if not np.isfinite(mean).all():
        raise StageError(f"the bundle in {directory} gives non-finite action means")
    return rmse_vs_reference(mean, frames.mean32)


def host_ms_per_frame(directory: Path, frames: FrameSet, count: int = 32, repeats: int = 3) -> float:
    """Median over ``repeats`` of the mean host time (1 thread, batch 1) of encoder + actor per frame."""
    encoder = ort_session(directory / bundle.ENCODER_FILE)
    actor = ort_session(directory / bundle.ACTOR_FILE)
    n = min(count, len(frames.frames))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(n):
            latent = encoder.run(None, {bundle.ENCODER_INPUT: frames.frames[i : i + 1]})[0]
            actor.run(None, {bundle.ACTOR_INPUTS[0]: latent, bundle.ACTOR_INPUTS[1]: frames.nav[i : i + 1]})
        times.append((time.perf_counter() - start) / n * 1e3)
    return float(np.median(times))


def bundle_bytes(directory: Path) -> int:
    return sum((directory / name).stat().st_size for name in bundle.FILES)


def driven_frames(cfg: Config, fp32: Path, first_seed: int, episodes: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` frames (evenly spaced) and their nav features from ``episodes`` episodes the fp32 bundle
    drives from seed ``first_seed`` on (σ = ``dataset.sigma``), on the training set's roads in turn
    (``training_specs``: never an evaluation set's held-out road): what the policy sees when it drives."""
    from edgedrive.deploy.dataset import bundle_episodes
    from edgedrive.sim.episodes import training_specs

    pixels, nav = [], []
    specs = training_specs(cfg.env, first_seed, episodes)
    for _, episode in bundle_episodes(cfg.env, fp32, cfg.dataset.sigma, first_seed, specs, keep_frames=True):
        pixels.append(episode.arrays["pixels"])
        nav.append(episode.arrays["nav"])
    frames, navs = np.concatenate(pixels), np.concatenate(nav)
    pick = evenly_spaced(len(frames), count)
    return frames[pick], navs[pick]


def drive_seeds(q: QuantizeConfig) -> tuple[range, range]:
    """The episode seeds of the policy's calibration episodes and of the search episodes: consecutive
    from ``quantize.drive_seed``, which the config keeps apart from the evaluation's."""
    calibration = range(q.drive_seed, q.drive_seed + q.calibration_episodes)
    return calibration, range(calibration.stop, calibration.stop + q.search_episodes)


def calibration_set(cfg: Config, fp32: Path, frames: np.ndarray, nav: np.ndarray) -> FrameSet:
    """What INT8 is calibrated on: ``calibration_frames`` of collect's frames (its exploring controller
    covers off-centre and off-speed states the policy seldom reaches) and ``calibration_episode_frames``
    of the fp32 policy's own driving (the states it does reach, failures included: an untrained seed
    drove to 3 m off the lane centre, beyond collect's 2.4 m, and a range calibrated on collect alone
    clipped its nav features)."""
    q = cfg.quantize
    collect_frames, collect_nav = calibration_sample(frames, nav, q.calibration_frames, q.seed)
    seeds, _ = drive_seeds(q)
    if q.calibration_episodes:
        driven, driven_nav = driven_frames(cfg, fp32, seeds.start, len(seeds), q.calibration_episode_frames)
        collect_frames, collect_nav = np.concatenate([collect_frames, driven]), np.concatenate([collect_nav, driven_nav])
    return FrameSet.of(fp32, collect_frames, collect_nav)


def search_frames(cfg: Config, fp32: Path) -> FrameSet:
    """The frames every candidate INT8 bundle is measured on: ``quantize.search_frames`` of the fp32
    policy's driving in ``quantize.search_episodes`` episodes (seeds after the calibration episodes')."""
    _, seeds = drive_seeds(cfg.quantize)
    return FrameSet.of(fp32, *driven_frames(cfg, fp32, seeds.start, len(seeds), cfg.quantize.search_frames))


ACTIVATIONS = ("Relu", "Clip", "Tanh", "Sigmoid")


def layer_sqnr(builder: Int8Builder, frames: FrameSet) -> dict[str, dict[str, float]]:
    """Per layer of the all-INT8 bundle, onnxruntime's own quantization-debugging figures
    (``qdq_loss_debug``): the signal-to-quantization-noise ratio (dB) of its weights, and of its output
    against the float model's on ``frames`` (the actor fed the fp32 latents, so each model's own error).
    Local figures: what a layer's error does to the action means is its contribution, measured apart."""
    from onnxruntime.quantization import qdq_loss_debug as debug

    int8 = builder.bundle(frozenset())
    inputs = {
        bundle.ENCODER_FILE: {bundle.ENCODER_INPUT: frames.frames},
        bundle.ACTOR_FILE: {bundle.ACTOR_INPUTS[0]: frames.latent32, bundle.ACTOR_INPUTS[1]: frames.nav},
    }
    out: dict[str, dict[str, float]] = {}
    for name in bundle.FILES:
        weights = debug.compute_weight_error(debug.create_weight_matching(str(builder.pre[name]), str(int8 / name)))
        activations = {}
        for tag, model in (("float", builder.pre[name]), ("int8", int8 / name)):
            augmented = builder.work / "debug" / f"{tag}-{name}"
            augmented.parent.mkdir(parents=True, exist_ok=True)
            debug.modify_model_output_intermediate_tensors(str(model), str(augmented))
            activations[tag] = debug.collect_activations(str(augmented), ArrayReader(inputs[name]))
        errors = debug.compute_activation_error(debug.create_activation_matching(activations["int8"], activations["float"]))
        nodes = onnx.load(str(builder.pre[name])).graph.node
        by_name = {n.name: n for n in nodes}
        consumer = {i: n for n in nodes for i in n.input}
        for layer in (l for l in builder.layers if l.model == name):
            node = by_name[layer.node]
            figures = {}
            if node.input[1] in weights:
                figures["weight_sqnr_db"] = float(weights[node.input[1]])
            output = node.output[0]
            if output not in errors and output in consumer and consumer[output].op_type in ACTIVATIONS:
                output = consumer[output].output[0]  # a Conv's ReLU: the QDQ pair sits after it
            if "xmodel_err" in errors.get(output, {}):
                figures["output_sqnr_db"] = float(errors[output]["xmodel_err"])
            out[layer.key] = figures
    return out


def search_int8(builder: Int8Builder, frames: FrameSet, q: QuantizeConfig, cost: BundleCosts | None = None) -> dict:
    """Contributions, the greedy search and each step's costs, and with ``cost`` each layer's
    single-layer saving and the cost descent from the greedy set; the chosen bundle's directory."""
    layers = [layer for layer in builder.layers if layer.key not in builder.fixed]
    contributions = {layer.key: bundle_rmse(builder.single_layer(layer), frames) for layer in layers}
    rmse = lambda keys: bundle_rmse(builder.bundle(keys), frames)  # noqa: E731
    result = greedy_float_layers(layers, rmse, q.rmse_budget, q.max_float_layers)
    chosen_float = list(result.float_layers)
    descent: DescentResult | None = None
    savings: dict[str, float] = {}
    estimated: dict[str, float] = {}
    step_ms: list[float] = []
    if cost is not None and result.met_budget:
        # one guest process: the fp32 bundle, each layer alone INT8, and every step of the greedy path
        step_dirs = [builder.bundle(frozenset(step.float_layers)) for step in result.steps]
        values = _costs(cost, [builder.fp32, *(builder.single_layer(layer) for layer in layers), *step_dirs])
        estimated["fp32"], step_ms = values[0], values[1 + len(layers):]
        savings = {layer.key: v - values[0] for layer, v in zip(layers, values[1:1 + len(layers)])}
        estimated["all_int8"] = step_ms[0]
        groups = {name: [layer.key for layer in layers if layer.model == name] for name in bundle.FILES}
        measured = lambda sets: _costs(cost, [builder.bundle(keys) for keys in sets])  # noqa: E731
        descent = cost_descent(descent_order(savings, {k: v for k, v in groups.items() if v}), chosen_float,
                               step_ms[-1], measured, rmse, result.rmse, q.rmse_budget, q.min_saving)
        chosen_float = descent.float_layers
        for move in descent.moves:
            log.info("descent: %s float -> %.3f ms (%s)%s", ", ".join(move.moved), move.cost,
                     "RMSE not measured" if move.rmse is None else f"RMSE {move.rmse:.5f}", ", kept" if move.kept else "")
    macs = {layer.key: layer.macs for layer in builder.layers}
    costs = []
    for i, step in enumerate(result.steps):
        directory = builder.bundle(frozenset(step.float_layers))
        row = {
            "size_bytes": bundle_bytes(directory),
            "float_macs": int(sum(macs[k] for k in {*step.float_layers, *builder.fixed})),
            "host_ms_per_frame": host_ms_per_frame(directory, frames),
        }
        if step_ms:
            row["pi4_ms_estimated"] = step_ms[i]
        costs.append(row)
    directory = builder.bundle(frozenset(chosen_float))
    return {"result": result, "contributions": contributions, "costs": costs, "directory": directory,
            "float_layers": chosen_float, "rmse": descent.rmse if descent is not None else result.rmse, "descent": descent,
            "savings": savings, "estimated": estimated, "sqnr": layer_sqnr(builder, frames)}


def _costs(cost: BundleCosts, directories: list[Path]) -> list[float]:
    values = [float(v) for v in cost(directories)]
    if len(values) != len(directories) or not all(np.isfinite(values)):
        raise StageError(f"the bundles' cost gave {values} for {len(directories)} bundles")
    return values


@contextlib.contextmanager
def _no_cost(frames: FrameSet) -> Iterator[None]:
    yield None


def quantize_stage(cfg: Config, open_cost: CostOpener | None = None) -> None:
    """The DVC stage: fp32 bundle + collect frames → fp16 and int8 bundles (the INT8 layers kept float
    chosen to meet the RMSE budget, and with ``open_cost`` to lower the bundle's cost), sizes, the search
    report and sanity RMSEs. ``quantize.cost`` pi4_estimated needs ``open_cost``."""
    import mlflow

    from edgedrive.train import shards
    from edgedrive.core import tracking

    q = cfg.quantize
    if q.cost != "none" and open_cost is None:
        raise StageError(f"quantize.cost {q.cost} needs the bundle's estimated cost: run the stage as "
                         "edgedrive.evaluate.quantize_stage (pipeline/quantize.py), or set quantize.cost none")
    fp32 = bundle.bundle_dir(cfg.paths.onnx, "fp32")
    manifest = bundle.verify_bundle(fp32)
    frames, nav = shards.load_frames(cfg.paths.frames, with_nav=True)
    if list(frames.shape[1:]) != manifest["image_shape"]:
        raise StageError(
            f"frames in {cfg.paths.frames} are {list(frames.shape[1:])}, the bundle {fp32} expects "
            f"{manifest['image_shape']}"
        )
    calibration = calibration_set(cfg, fp32, frames, nav)
    search = search_frames(cfg, fp32)
    calibration_seeds, search_seeds = drive_seeds(q)
    log.info("calibrating on %d frames: collect's (seed %d) and the fp32 policy's in episodes %s; searching on %d "
             "frames of episodes %s", len(calibration.frames), q.seed, calibration_seeds, len(search.frames), search_seeds)

    metrics_json = Path(cfg.paths.metrics) / "quantize.json"
    report_md = Path(cfg.paths.reports) / "quantize.md"
    with tracking.stage_run("quantize", cfg), tempfile.TemporaryDirectory(prefix="edgedrive-quant-") as work:
        builder = Int8Builder(fp32, Path(work), calibration, q)
        with (_no_cost(search) if open_cost is None or q.cost == "none" else open_cost(search)) as cost:
            found = search_int8(builder, search, q, cost)
        result: SearchResult = found["result"]
        for step in result.steps:
            log.info("search: %s float -> RMSE %.5f", step.added or "nothing", step.rmse)
        if not result.met_budget:
            raise StageError(
                f"INT8 cannot meet quantize.rmse_budget {q.rmse_budget:g} with up to {q.max_float_layers} layers kept "
                f"float (RMSE {result.rmse:.5f} on the search frames with {result.float_layers}): raise "
                "quantize.max_float_layers, or fine-tune the policy for quantization; no bundle was written"
            )
        with _bundle_dirs(cfg.paths.onnx, ("fp16", "int8")) as tmp:
            for name in bundle.FILES:
                convert_fp16(fp32 / name, tmp["fp16"] / name)
                shutil.copyfile(found["directory"] / name, tmp["int8"] / name)
            manifests = {"fp32": manifest}
            sanity: dict[str, dict[str, dict[str, float]]] = {}
            for precision, directory in tmp.items():
                manifests[precision] = bundle.write_manifest(
                    directory, precision, manifest["latent_dim"], manifest["image_shape"], manifest["eval_sigma"],
                    manifest["source"],
                )
                sanity[precision] = {}
                for label, fs in (("calibration", calibration), ("search", search)):
                    latent, mean = run_bundle(directory, fs.frames, fs.nav)
                    if not (np.isfinite(latent).all() and np.isfinite(mean).all()):
                        raise StageError(f"the {precision} models give non-finite outputs on the {label} frames")
                    sanity[precision][label] = {"mean": rmse_vs_reference(mean, fs.mean32),
                                                "latent": rmse_vs_reference(latent, fs.latent32)}
        sizes = {
            p: {name.removesuffix(".onnx"): m["files"][name]["bytes"] for name in bundle.FILES}
            for p, m in manifests.items()
        }
        float_layers: list[str] = found["float_layers"]
        descent: DescentResult | None = found["descent"]
        kept_float = {name: builder.nodes_of(name, [*builder.fixed, *float_layers]) for name in bundle.FILES}
        metrics = {
            "size_bytes": sizes,
            "rmse_vs_fp32_host": sanity,
            "rmse_label": SANITY_LABEL,
            "rmse_budget": q.rmse_budget,
            "int8_search": {
                "rmse": found["rmse"],
                "met_budget": result.met_budget,
                "cost": q.cost,
                "cost_label": COST_LABEL if descent is not None else "",
                "fixed_float": builder.fixed,
                "float_layers": float_layers,
                "greedy": {"float_layers": result.float_layers, "rmse": result.rmse},
                "descent": asdict(descent) if descent is not None else None,
                "int8_alone_ms": found["savings"],
                "estimated_ms": found["estimated"],
                "layers": [asdict(layer) for layer in builder.layers],
                "contributions": found["contributions"],
                "sqnr_db": found["sqnr"],
                "steps": [{**asdict(s), **c} for s, c in zip(result.steps, found["costs"])],
                "bundles_measured": len(result.tried) + len(found["contributions"]),
                "bundles_estimated": (1 + len(found["savings"]) + len(result.steps) + len(descent.moves)) if descent is not None else 0,
                "search_frames": len(search.frames),
                "search_episode_seeds": list(search_seeds),
            },
            "calibration_frames": len(calibration.frames),
            "calibration_episode_seeds": list(calibration_seeds),
            "calibrate_method": q.calibrate_method,
            "per_channel": q.per_channel,
            "int8_float_nodes": kept_float,
            "int8_pixel_input": pixel_input_kind(onnx.load(str(found["directory"] / bundle.ENCODER_FILE))),
            "int8_output_bias_correction": {bundle.ACTOR_FILE: builder.correction(found["directory"])} if q.bias_correction else {},
            "activation_type": ACTIVATION_TYPE.name,
            "weight_type": WEIGHT_TYPE.name,
        }
        atomic.write_json(metrics_json, metrics)
        atomic.write_text(report_md, size_table(sizes) + "\n" + pixel_input_line(metrics["int8_pixel_input"]) + "\n" + search_markdown(
            builder.layers, found["contributions"], found["sqnr"], builder.fixed, result, found["costs"], q.rmse_budget,
            found["savings"], descent, found["estimated"]))
        mlflow.log_metrics(
            {f"size_bytes_{model}_{p}": float(b) for p, per in sizes.items() for model, b in per.items()}
            | {f"host_rmse_{what}_{p}_{frames_}": v for p, per in sanity.items() for frames_, d in per.items() for what, v in d.items()}
            | {"int8_search_rmse": found["rmse"], "int8_float_layers": float(len(float_layers)),
               "int8_bundles_measured": float(metrics["int8_search"]["bundles_measured"])}
        )
        mlflow.set_tags({"host_rmse": SANITY_LABEL, "activation_type": ACTIVATION_TYPE.name,
                         "int8_pixel_input": metrics["int8_pixel_input"],
                         "int8_float_layers": ", ".join(float_layers) or "none", "int8_cost": q.cost})
        if descent is not None:
            mlflow.log_metrics({"int8_pi4_ms_estimated": descent.cost, "fp32_pi4_ms_estimated": found["estimated"]["fp32"],
                                "int8_greedy_pi4_ms_estimated": descent.start_cost})
        mlflow.log_text(size_table(sizes), "table_5_3_sizes.md")
        mlflow.log_artifact(str(metrics_json))
        mlflow.log_artifact(str(report_md))
        for p in ("fp16", "int8"):
            mlflow.log_artifact(str(bundle.bundle_dir(cfg.paths.onnx, p) / bundle.MANIFEST_FILE), artifact_path=p)
    for p, per in sanity.items():
        log.info("%s: action-mean RMSE vs fp32 %s (%s)", p, {k: round(v["mean"], 6) for k, v in per.items()}, SANITY_LABEL)
    log.info("sizes (bytes):\n%s", size_table(sizes))
