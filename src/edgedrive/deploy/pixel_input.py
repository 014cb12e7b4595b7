"""The INT8 encoder reads its uint8 pixels as they are: a graph rewrite of the quantized encoder's input path.

The exported encoder turns the contract's uint8 pixels (NHWC) into floats (``Cast``, ``Div`` by 255,
``Transpose`` to NCHW), and quantize_static puts a ``QuantizeLinear`` in front of the first conv with a
scale calibrated on the frames. On the Pi that is two float passes over 38,400 values before any integer
work, and the calibrated scale rounds pixels that are exact in uint8. A pixel ``x`` means ``x / 255``;
as int8 with scale ``1/255`` and zero point ``-128`` it is ``x - 128``, which is ``x XOR 0x80`` read as
a signed byte. So the rewrite feeds the first conv ``Cast(int8, BitwiseXor(pixels, 0x80))`` on NHWC,
transposed after (onnxruntime's layout transformer then runs the conv channels-last and drops both
transposes), with that scale and zero point, and quantizes the conv's int32 bias again at the new
input scale (``bias scale = input scale x weight scale``). Every pixel value is represented exactly,
where the calibrated scale rounded it; no float op is left before the first integer conv.

Pure functions of ONNX models: nothing here reads or writes files. BitwiseXor needs opset 18: a model
below it is converted first (onnx's version converter; the encoder's ops mean the same at 18).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper, version_converter

PIXEL_INPUT = "pixels"
OPSET = 18
"""BitwiseXor's first opset."""
ZERO_POINT = -128
"""int8 zero point of a pixel: ``x / 255`` is ``(q - ZERO_POINT) / 255`` with ``q = x - 128``."""
SIGN_BIT = 0x80
BIAS_SCALE_RTOL = 1e-5
"""How far a bias scale may be from input scale x weight scale and still be quantize_static's."""


@dataclass(frozen=True)
class InputPath:
    """The nodes of the quantized encoder's input path, in graph order."""

    cast: onnx.NodeProto
    divide: onnx.NodeProto
    transpose: onnx.NodeProto
    quantize: onnx.NodeProto
    divisor: float
    dequantize: tuple[onnx.NodeProto, ...]
    convs: tuple[onnx.NodeProto, ...]


def _consumers(graph: onnx.GraphProto, tensor: str) -> list[onnx.NodeProto]:
    return [n for n in graph.node if tensor in n.input]


def _producer(graph: onnx.GraphProto, tensor: str) -> onnx.NodeProto | None:
    return next((n for n in graph.node if tensor in n.output), None)


def _constant(graph: onnx.GraphProto, name: str) -> np.ndarray | None:
    """An initializer's or a Constant node's value, else None."""
    init = next((i for i in graph.initializer if i.name == name), None)
    if init is not None:
        return numpy_helper.to_array(init)
    node = _producer(graph, name)
    if node is not None and node.op_type == "Constant":
        value = next((a for a in node.attribute if a.name == "value"), None)
        return None if value is None else numpy_helper.to_array(value.t)
    return None


def _only(graph: onnx.GraphProto, tensor: str, op_type: str) -> onnx.NodeProto | str:
    users = _consumers(graph, tensor)
    if len(users) != 1 or users[0].op_type != op_type:
        return f"{tensor} feeds {[u.op_type for u in users]}, not one {op_type}"
    return users[0]


def match_input_path(model: onnx.ModelProto) -> InputPath | str:
    """The uint8 input's Cast → Div → Transpose → QuantizeLinear → DequantizeLinear → Conv path, or why
    the model has none (a first conv kept float, a float model, another input contract)."""
    g = model.graph
    inputs = {i.name: i for i in g.input}
    if PIXEL_INPUT not in inputs or inputs[PIXEL_INPUT].type.tensor_type.elem_type != TensorProto.UINT8:
        return f"no uint8 input {PIXEL_INPUT!r}"
    cast = _only(g, PIXEL_INPUT, "Cast")
    if isinstance(cast, str):
        return cast
    if helper.get_attribute_value(next(a for a in cast.attribute if a.name == "to")) != TensorProto.FLOAT:
        return "the pixels are not cast to float"
    divide = _only(g, cast.output[0], "Div")
    if isinstance(divide, str):
        return divide
    divisor = _constant(g, divide.input[1])
    if divide.input[0] != cast.output[0] or divisor is None or divisor.size != 1 or not float(divisor) > 0:
        return "the pixels are not divided by one positive constant"
    transpose = _only(g, divide.output[0], "Transpose")
    if isinstance(transpose, str):
        return transpose
    quantize = _only(g, transpose.output[0], "QuantizeLinear")
    if isinstance(quantize, str):
        return f"the first layer reads float pixels ({quantize})"
    zero = _constant(g, quantize.input[2]) if len(quantize.input) > 2 else None
    if zero is None or zero.dtype != np.int8 or zero.size != 1:
        return "the pixels are not quantized to int8 with one zero point"
    dequantize = _consumers(g, quantize.output[0])
    if not dequantize or any(d.op_type != "DequantizeLinear" or list(d.input[1:]) != list(quantize.input[1:])
                             for d in dequantize):
        return "the quantized pixels do not go to DequantizeLinear nodes with the same scale and zero point"
    convs = [c for d in dequantize for c in _consumers(g, d.output[0])]
    if not convs or any(c.op_type != "Conv" or c.input[0] not in {d.output[0] for d in dequantize} or len(c.input) < 3
                        for c in convs):
        return "the dequantized pixels do not go to convolutions with a bias"
    return InputPath(cast, divide, transpose, quantize, float(divisor), tuple(dequantize), tuple(convs))


def requantized_bias(bias_q: np.ndarray, bias_scale: np.ndarray, weight_scale: np.ndarray,
                     input_scale: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """A conv's int32 bias at a new input scale: the same float bias (``bias_q * bias_scale``), quantized
    with scale ``input_scale * weight_scale`` (per output channel), rounded to nearest."""
    new_scale = (np.float32(input_scale) * weight_scale.astype(np.float32)).astype(np.float32)
    value = bias_q.astype(np.float64) * bias_scale.astype(np.float64)
    q = np.round(value / new_scale.astype(np.float64))
    if np.abs(q).max(initial=0) > np.iinfo(np.int32).max:
        raise ValueError("the bias does not fit int32 at the new input scale")
    return q.astype(np.int32), new_scale


def _bias_parts(g: onnx.GraphProto, conv: onnx.NodeProto, old_scale: float) -> tuple[onnx.NodeProto, np.ndarray, np.ndarray, np.ndarray] | str:
    bias_dq, weight_dq = _producer(g, conv.input[2]), _producer(g, conv.input[1])
    if bias_dq is None or weight_dq is None or bias_dq.op_type != "DequantizeLinear" or weight_dq.op_type != "DequantizeLinear":
        return f"{conv.name}'s weight and bias are not dequantized initializers"
    bias_q, bias_scale, weight_scale = (_constant(g, bias_dq.input[0]), _constant(g, bias_dq.input[1]),
                                        _constant(g, weight_dq.input[1]))
    if bias_q is None or bias_scale is None or weight_scale is None or bias_q.dtype != np.int32:
        return f"{conv.name}'s bias is not an int32 initializer"
    if not np.allclose(bias_scale, np.float32(old_scale) * weight_scale, rtol=BIAS_SCALE_RTOL, atol=0):
        return f"{conv.name}'s bias scale is not input scale x weight scale"
    return bias_dq, bias_q, bias_scale, weight_scale


def exact_pixel_input(model: onnx.ModelProto) -> tuple[onnx.ModelProto, str | None]:
    """The rewritten model and None; or ``model`` itself, untouched, and the reason it has no quantized
    input path to rewrite (see the module's docstring)."""
    path = match_input_path(model)
    if isinstance(path, str):
        return model, path
    old_scale = _constant(model.graph, path.quantize.input[1])
    if old_scale is None or old_scale.size != 1:
        return model, "the pixels' quantization scale is not one constant"
    parts = {c.name: _bias_parts(model.graph, c, float(old_scale)) for c in path.convs}
    bad = next((p for p in parts.values() if isinstance(p, str)), None)
    if bad is not None:
        return model, bad

    out = onnx.ModelProto()
    out.CopyFrom(model)
    if _default_opset(out) < OPSET:
        out = version_converter.convert_version(out, OPSET)
    g = out.graph
    path = match_input_path(out)
    assert not isinstance(path, str), path  # the converter keeps the graph's nodes and names
    scale = np.float32(1.0 / path.divisor)
    prefix = f"{PIXEL_INPUT}_exact"
    g.initializer.extend([
        numpy_helper.from_array(np.array(scale, np.float32), f"{prefix}_scale"),
        numpy_helper.from_array(np.array(ZERO_POINT, np.int8), f"{prefix}_zero_point"),
        numpy_helper.from_array(np.array(SIGN_BIT, np.uint8), f"{prefix}_sign_bit"),
    ])
    for d in path.dequantize:
        d.input[1], d.input[2] = f"{prefix}_scale", f"{prefix}_zero_point"
    for conv in path.convs:
        bias_dq, bias_q, bias_scale, weight_scale = _bias_parts(g, conv, float(old_scale))
        new_q, new_scale = requantized_bias(bias_q, bias_scale, weight_scale, scale)
        q_name, s_name = f"{conv.name}_{prefix}_bias", f"{conv.name}_{prefix}_bias_scale"
        g.initializer.extend([numpy_helper.from_array(new_q, q_name), numpy_helper.from_array(new_scale, s_name)])
        bias_dq.input[0], bias_dq.input[1] = q_name, s_name

    perm = helper.get_attribute_value(next(a for a in path.transpose.attribute if a.name == "perm"))
    new_nodes = [
        helper.make_node("BitwiseXor", [PIXEL_INPUT, f"{prefix}_sign_bit"], [f"{prefix}_flipped"], name=f"{prefix}_xor"),
        helper.make_node("Cast", [f"{prefix}_flipped"], [f"{prefix}_int8"], to=TensorProto.INT8, name=f"{prefix}_cast"),
        helper.make_node("Transpose", [f"{prefix}_int8"], [path.quantize.output[0]], perm=list(perm),
                         name=f"{prefix}_transpose"),
    ]
    gone = {id(n) for n in (path.cast, path.divide, path.transpose, path.quantize)}
    kept = [n for n in g.node if id(n) not in gone]
    del g.node[:]
    g.node.extend(new_nodes + kept)
    _drop_unused(g)
    onnx.checker.check_model(out)
    return out, None


def pixel_input_kind(model: onnx.ModelProto) -> str:
    """How the model reads its pixels, for the report: ``exact`` (this module's rewrite), ``quantized``
    (a calibrated QuantizeLinear after float Cast and Div) or ``float: <why>``."""
    g = model.graph
    if any(n.op_type == "BitwiseXor" and PIXEL_INPUT in n.input for n in g.node):
        return "exact"
    path = match_input_path(model)
    return "quantized" if not isinstance(path, str) else f"float: {path}"


def _default_opset(model: onnx.ModelProto) -> int:
    return next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)


def _drop_unused(g: onnx.GraphProto) -> None:
    """Initializers, Constant nodes and value_info that nothing uses any more."""
    used = {x for n in g.node for x in n.input} | {o.name for o in g.output}
    constants = [n for n in g.node if n.op_type == "Constant" and not set(n.output) & used]
    for n in constants:
        g.node.remove(n)
    for init in [i for i in g.initializer if i.name not in used]:
        g.initializer.remove(init)
    produced = {x for n in g.node for x in n.output}
    for vi in [v for v in g.value_info if v.name not in produced]:
        g.value_info.remove(vi)
