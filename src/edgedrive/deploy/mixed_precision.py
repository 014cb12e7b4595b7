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

4. cost descent (when the stage has a cost: the bundle's estimated Raspberry Pi 4 time per inference under
   the pi4_timing stage's model): from the greedy set, which meets the budget, every move of a whole
   model, or of a layer whose INT8 version alone costs more than float, to float is measured on the
   whole bundle; the cheapest that saves more than ``quantize.min_saving`` of the cost and keeps the
   RMSE within budget is kept, and passes repeat until none is. INT8 stays only where it pays on the Pi.

The measurements are made on the search frames (fp32 policy driving, episode seeds disjoint from the
evaluation dataset's), never on the evaluation dataset. This module is the pure part: the layer
inventory of an ONNX graph, the search over a ``measure`` callback, the report. onnxruntime calls live
in :mod:`edgedrive.deploy.quantize`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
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


@dataclass
class Move:
    """One trial of the cost descent: the layers kept float after it, what it moved, the bundle's cost and
    RMSE (None when the cost did not fall, so the RMSE was not needed), and whether it was kept."""

    float_layers: list[str]
    moved: list[str]
    cost: float
    rmse: float | None
    kept: bool
    why: str = ""
    """Why it was not kept: "saves less than the margin", "over the RMSE budget", or "a cheaper move was
    kept" (the pass keeps its cheapest move within budget; the others' RMSEs are not needed)."""


@dataclass
class DescentResult:
    float_layers: list[str]
    """The search's float layers and then the descent's, in the order they were chosen."""
    cost: float
    rmse: float
    start_cost: float
    """The greedy set's cost, where the descent began."""
    moves: list[Move] = field(default_factory=list)


def descent_order(savings: dict[str, float], groups: dict[str, list[str]]) -> list[tuple[str, ...]]:
    """The moves the descent tries, in order: every group (a whole model's layers) first, then each layer
    whose INT8 version alone costs more than float (``savings`` = cost with it alone INT8 minus the
    all-float cost: > 0 where INT8 costs), the costliest first, ties by key. Layers whose INT8 saves are
    not moved alone: the single-layer figure says float costs there, and the group moves cover a model
    whose layers pay only together."""
    singles = sorted((k for k, v in savings.items() if v > 0), key=lambda k: (-savings[k], k))
    return [tuple(groups[g]) for g in sorted(groups)] + [(k,) for k in singles]


def cost_descent(
    moves: Sequence[tuple[str, ...]],
    start: Sequence[str],
    start_cost: float,
    costs: Callable[[Sequence[frozenset[str]]], Sequence[float]],
    rmse: Callable[[frozenset[str]], float],
    start_rmse: float,
    budget: float,
    min_saving: float,
) -> DescentResult:
    """Cost descent from the float set ``start`` (cost ``start_cost``, RMSE ``start_rmse``; see the module
    docstring). Each pass measures every move of ``moves`` not yet tried on the current set (layers
    already float skipped) in one call of ``costs`` (float sets → the bundles' costs, in order), then
    keeps the cheapest that saves more than ``min_saving`` x the current cost and whose ``rmse`` is
    within ``budget`` (RMSEs measured cheapest first, only where the cost saves); passes repeat until one
    keeps nothing. The margin keeps the choice stable against the estimate's last digits."""
    if not (0 <= min_saving < 1):
        raise ValueError(f"min_saving must be in [0, 1), got {min_saving!r}")
    chosen, current, error = list(start), start_cost, start_rmse
    result = DescentResult(list(chosen), current, error, current)
    tried: set[frozenset[str]] = {frozenset(chosen)}
    while True:
        trials: list[tuple[list[str], frozenset[str]]] = []
        for move in moves:
            new = sorted(k for k in move if k not in chosen)
            trial = frozenset([*chosen, *new])
            if new and trial not in tried:
                tried.add(trial)
                trials.append((new, trial))
        if not trials:
            break
        values = list(costs([t for _, t in trials]))
        if len(values) != len(trials):
            raise ValueError(f"costs gave {len(values)} values for {len(trials)} bundles")
        pass_moves = [Move(sorted(t), new, float(c), None, False) for (new, t), c in zip(trials, values)]
        result.moves += pass_moves
        best = None
        for i in sorted(range(len(trials)), key=lambda i: (values[i], i)):
            if not values[i] < current * (1 - min_saving):
                break
            pass_moves[i].rmse = rmse(trials[i][1])
            if pass_moves[i].rmse <= budget:
                best = i
                break
        for i, move in enumerate(pass_moves):
            move.why = ("" if i == best else "over the RMSE budget" if move.rmse is not None
                        else "a cheaper move was kept" if move.cost < current * (1 - min_saving)
                        else "saves less than the margin")
        if best is None:
            break
        pass_moves[best].kept = True
        chosen += trials[best][0]
        current, error = values[best], pass_moves[best].rmse
    result.float_layers, result.cost, result.rmse = chosen, current, error
    return result


def search_markdown(layers: list[Layer], contributions: dict[str, float], sqnr: dict[str, dict[str, float]],
                    fixed: list[str], result: SearchResult, costs: list[dict], budget: float,
                    savings: dict[str, float] | None = None, descent: DescentResult | None = None,
                    estimated: dict[str, float] | None = None) -> str:
    """The quantize report: every layer's cost, local error, contribution and (with a cost) what INT8
    saves or costs it alone; the search path with each choice's size and latency cost; the descent."""
    savings, estimated = savings or {}, estimated or {}
    final = descent.float_layers if descent is not None else result.float_layers
    kept = set(final) | set(fixed)
    by_descent = set(final) - set(result.float_layers)
    db = lambda v: "—" if v is None else f"{v:.1f}"  # noqa: E731
    lines = [
        "### INT8 layers: cost, local error and contribution to the action-mean error",
        "",
        "Contribution: action-mean RMSE against fp32 on the search frames with only that layer INT8. "
        "SQNR (onnxruntime's qdq_loss_debug, all-INT8 bundle): of the weights, and of the layer's output "
        "against the float model's on the search frames.",
        "",
        "INT8 alone: the estimated Pi 4 ms per inference of the bundle with only that layer INT8, less the "
        "fp32 bundle's (< 0: INT8 saves; > 0: its quantize and dequantize steps cost more than it saves)."
        if savings else "",
        "",
        "| model | layer | op | multiply-adds | weights | weight SQNR (dB) | output SQNR (dB) | contribution | INT8 alone (ms) | in INT8 bundle |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for layer in layers:
        c = contributions.get(layer.key)
        s = sqnr.get(layer.key, {})
        d = savings.get(layer.key)
        where = ("float (fixed)" if layer.key in fixed else "float (cost)" if layer.key in by_descent
                 else "float (search)" if layer.key in kept else "int8")
        lines.append(
            f"| {layer.model.removesuffix('.onnx')} | `{layer.node}` | {layer.op} | {layer.macs:,} | {layer.weights:,} | "
            f"{db(s.get('weight_sqnr_db'))} | {db(s.get('output_sqnr_db'))} | {'—' if c is None else f'{c:.5f}'} | "
            f"{'—' if d is None else f'{d:+.3f}'} | {where} |"
        )
    lines += [
        "",
        f"### Search path (budget {budget:g})",
        "",
        "| step | kept float | RMSE (search frames) | size (bytes) | float multiply-adds | host ms/frame | estimated Pi 4 ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, (step, cost) in enumerate(zip(result.steps, costs)):
        added = "all INT8" if step.added is None else f"+ `{step.added.split(':', 1)[1]}`"
        pi4 = cost.get("pi4_ms_estimated")
        lines.append(
            f"| {i} | {added} | {step.rmse:.5f} | {cost['size_bytes']:,} | {cost['float_macs']:,} | "
            f"{cost['host_ms_per_frame']:.3f} | {'—' if pi4 is None else f'{pi4:.3f}'} |"
        )
    verdict = "met" if result.met_budget else "NOT met"
    lines += ["", f"Budget {verdict}: RMSE {result.rmse:.5f} with {len(result.float_layers)} layer(s) kept float by the search."]
    if descent is not None:
        name = lambda keys: ", ".join(f"`{k.split(':', 1)[1]}` ({k.split(':', 1)[0].removesuffix('.onnx')})" for k in keys)  # noqa: E731
        lines += [
            "",
            f"### Cost descent (estimated Pi 4 ms per inference; a move kept when it saves > the margin and the RMSE stays within {budget:g})",
            "",
            f"fp32 bundle {estimated.get('fp32', float('nan')):.3f} ms; all INT8 {estimated.get('all_int8', float('nan')):.3f} ms; "
            f"the search's set {descent.start_cost:.3f} ms.",
            "",
            "| move to float | estimated Pi 4 ms | RMSE (search frames) | kept |",
            "|---|---|---|---|",
        ]
        for move in descent.moves:
            lines.append(f"| {name(move.moved)} | {move.cost:.3f} | {'not measured' if move.rmse is None else f'{move.rmse:.5f}'} | "
                         f"{'yes' if move.kept else 'no: ' + move.why} |")
        lines += ["", f"Chosen: {len(descent.float_layers)} layer(s) float, {descent.cost:.3f} ms estimated "
                      f"({descent.cost / estimated['fp32']:.2f}x the fp32 bundle), RMSE {descent.rmse:.5f}."
                  if estimated.get("fp32") else ""]
    return "\n".join(lines) + "\n"


def as_dict(result: SearchResult) -> dict:
    return asdict(result)
