"""Mixed-precision INT8: which layers of the encoder and the actor stay float so that the INT8 bundle's
action-mean error meets ``quantize.rmse_budget``, for whatever policy training produced.

Post-training quantization error is a property of the trained weights: the same recipe gave INT8 RMSEs
from 0.0038 to 0.0058 on six trainings of one config. So the recipe is a search, not a fixed list:

1. every quantizable layer (Conv, Gemm, MatMul) of both models is listed with its cost (multiply-adds
   per frame, weights);
2. each layer's *contribution* is measured: the action-mean RMSE against fp32 when that layer alone is
   INT8 and everything else float;
3. greedy forward selection from the all-INT8 bundle: while the RMSE is over budget, keep float the
   layer whose float version lowers the measured RMSE most (ties: the cheaper layer), up to
   ``quantize.max_float_layers``; each step is measured on the whole bundle, so interactions between
   layers count.

The measurements are made on the search frames (fp32 policy driving, episode seeds disjoint from the
evaluation dataset's), never on the evaluation dataset. This module is the pure part: the layer
inventory of an ONNX graph, the search over a ``measure`` callback, the report. onnxruntime calls live
in :mod:`edgedrive.deploy.quantize`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field

import onnx
from onnx import numpy_helper

QUANTIZABLE_OPS = ("Conv", "Gemm", "MatMul")


@dataclass(frozen=True)
class Layer:
    """One quantizable node: which model, its ONNX node name and op, and what it costs per frame."""

    model: str
    """Bundle file name (encoder.onnx, actor.onnx)."""
    node: str
    op: str
    macs: int
    """Multiply-adds per frame (batch 1)."""
    weights: int
    """Weight elements (bias excluded)."""

    @property
    def key(self) -> str:
        return f"{self.model}:{self.node}"


def _shape(model: onnx.ModelProto, name: str) -> list[int] | None:
    """The static dims of tensor ``name`` after shape inference (the batch dim as 1), or None."""
    for info in (*model.graph.value_info, *model.graph.output, *model.graph.input):
        if info.name == name:
            dims = info.type.tensor_type.shape.dim
            return [d.dim_value if d.HasField("dim_value") else 1 for d in dims]
    return None


def quantizable_layers(model: onnx.ModelProto, model_name: str) -> list[Layer]:
    """The Conv / Gemm / MatMul nodes with an initializer weight, in graph order, with their per-frame
    cost. ``model`` should have been through shape inference (onnxruntime's quant pre-processing does
    it); a node whose output shape is unknown counts the weight's size as its multiply-adds."""
    inferred = onnx.shape_inference.infer_shapes(model)
    inits = {i.name: i for i in model.graph.initializer}
    layers = []
    for node in model.graph.node:
        if node.op_type not in QUANTIZABLE_OPS or len(node.input) < 2 or node.input[1] not in inits:
            continue
        w = numpy_helper.to_array(inits[node.input[1]])
        weights = int(w.size)
        out = _shape(inferred, node.output[0])
        if node.op_type == "Conv" and out is not None and len(out) == 4:
            macs = weights * out[2] * out[3]  # every output pixel: C_out x C_in/groups x kH x kW
        elif out is not None and len(out) > 2:  # a MatMul over extra leading dims
            macs = weights * math.prod(out[1:-1])
        else:
            macs = weights
        if not node.name:
            raise ValueError(f"{model_name}: an unnamed {node.op_type} node cannot be kept float by name")
        layers.append(Layer(model_name, node.name, node.op_type, int(macs), weights))
    return layers


@dataclass
class Step:
    """One point of the search: the layers kept float (beyond the fixed ones) and what it measured."""

    float_layers: list[str]
    rmse: float
    added: str | None = None


@dataclass
class SearchResult:
    float_layers: list[str]
    """Keys (model:node) of the layers the search kept float, in the order it chose them."""
    rmse: float
    met_budget: bool
    steps: list[Step] = field(default_factory=list)
    """The path taken: the all-INT8 start, then one step per layer kept float."""
    tried: list[Step] = field(default_factory=list)
    """Every bundle measured along the way (each step's candidates)."""


def greedy_float_layers(
    layers: Iterable[Layer],
    measure: Callable[[frozenset[str]], float],
    budget: float,
    max_float: int,
) -> SearchResult:
    """Greedy forward selection of the layers kept float (see the module docstring). ``measure`` maps a
    set of layer keys kept float to the bundle's action-mean RMSE. Stops when the RMSE is within
    ``budget`` or ``max_float`` layers are float (then ``met_budget`` is False)."""
    by_key = {layer.key: layer for layer in layers}
    chosen: list[str] = []
    rmse = measure(frozenset())
    steps = [Step([], rmse)]
    tried = [Step([], rmse)]
    while rmse > budget and len(chosen) < max_float and len(chosen) < len(by_key):
        best: tuple[float, int, str] | None = None
        for key, layer in by_key.items():
            if key in chosen:
                continue
            e = measure(frozenset([*chosen, key]))
            tried.append(Step([*chosen, key], e, key))
            candidate = (e, layer.macs, key)
            if best is None or candidate < best:
                best = candidate
        assert best is not None
        rmse, _, key = best
        chosen.append(key)
        steps.append(Step(list(chosen), rmse, key))
    return SearchResult(chosen, rmse, rmse <= budget, steps, tried)


def search_markdown(layers: list[Layer], contributions: dict[str, float], sqnr: dict[str, dict[str, float]],
                    fixed: list[str], result: SearchResult, costs: list[dict], budget: float) -> str:
    """The quantize report: every layer's cost, local error and contribution, and the search path with
    each choice's size and latency cost."""
    kept = set(result.float_layers) | set(fixed)
    db = lambda v: "—" if v is None else f"{v:.1f}"  # noqa: E731
    lines = [
        "### INT8 layers: cost, local error and contribution to the action-mean error",
        "",
        "Contribution: action-mean RMSE against fp32 on the search frames with only that layer INT8. "
        "SQNR (onnxruntime's qdq_loss_debug, all-INT8 bundle): of the weights, and of the layer's output "
        "against the float model's on the search frames.",
        "",
        "| model | layer | op | multiply-adds | weights | weight SQNR (dB) | output SQNR (dB) | contribution | in INT8 bundle |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for layer in layers:
        c = contributions.get(layer.key)
        s = sqnr.get(layer.key, {})
        where = "float (fixed)" if layer.key in fixed else "float (search)" if layer.key in kept else "int8"
        lines.append(
            f"| {layer.model.removesuffix('.onnx')} | `{layer.node}` | {layer.op} | {layer.macs:,} | {layer.weights:,} | "
            f"{db(s.get('weight_sqnr_db'))} | {db(s.get('output_sqnr_db'))} | {'—' if c is None else f'{c:.5f}'} | {where} |"
        )
    lines += [
        "",
        f"### Search path (budget {budget:g})",
        "",
        "| step | kept float | RMSE (search frames) | size (bytes) | float multiply-adds | host ms/frame |",
        "|---|---|---|---|---|---|",
    ]
    for i, (step, cost) in enumerate(zip(result.steps, costs)):
        added = "all INT8" if step.added is None else f"+ `{step.added.split(':', 1)[1]}`"
        lines.append(
            f"| {i} | {added} | {step.rmse:.5f} | {cost['size_bytes']:,} | {cost['float_macs']:,} | "
            f"{cost['host_ms_per_frame']:.3f} |"
        )
    verdict = "met" if result.met_budget else "NOT met"
    lines += ["", f"Budget {verdict}: RMSE {result.rmse:.5f} with {len(result.float_layers)} layer(s) kept float by the search."]
    return "\n".join(lines) + "\n"


def as_dict(result: SearchResult) -> dict:
    return asdict(result)
