"""Tiny ONNX models that honour the bundle contract (pixels uint8 [N,80,160,3] → latent [N,95]; latent +
nav → mean [N,2]), for the edge server's tests and the protocol-overhead benchmark: cheap to run, yet
their outputs depend on every input."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

H, W, C = 80, 160, 3
LATENT, NAV = 95, 5
BLOCKS = 32  # the encoder averages the image in 32 contiguous blocks


def save(graph: onnx.GraphProto, path: Path) -> dict:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def encoder_graph(rng: np.random.Generator) -> onnx.GraphProto:
    """pixels uint8 [N,80,160,3] → Cast → Reshape [N,32,1200] → ReduceMean → /255 → MatMul + bias → latent."""
    inits = [
        numpy_helper.from_array(np.array([-1, BLOCKS, H * W * C // BLOCKS], np.int64), "blocks"),
        numpy_helper.from_array(np.array(1 / 255, np.float32), "scale"),
        numpy_helper.from_array((rng.normal(size=(BLOCKS, LATENT)) / np.sqrt(BLOCKS)).astype(np.float32), "w"),
        numpy_helper.from_array(rng.normal(scale=0.1, size=LATENT).astype(np.float32), "b"),
    ]
    nodes = [
        helper.make_node("Cast", ["pixels"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("Reshape", ["f", "blocks"], ["r"]),
        helper.make_node("ReduceMean", ["r"], ["m"], axes=[2], keepdims=0),
        helper.make_node("Mul", ["m", "scale"], ["s"]),
        helper.make_node("MatMul", ["s", "w"], ["z"]),
        helper.make_node("Add", ["z", "b"], ["latent"]),
    ]
    return helper.make_graph(
        nodes, "encoder", [helper.make_tensor_value_info("pixels", TensorProto.UINT8, ["N", H, W, C])],
        [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["N", LATENT])], inits)


def actor_graph(rng: np.random.Generator, non_finite: bool = False) -> onnx.GraphProto:
    """Concat(latent, nav) → MatMul → Tanh → mean; with ``non_finite``, Sqrt(Tanh − 2): always NaN."""
    inits = [numpy_helper.from_array((rng.normal(size=(LATENT + NAV, 2)) * 0.1).astype(np.float32), "w")]
    nodes = [
        helper.make_node("Concat", ["latent", "nav"], ["x"], axis=1),
        helper.make_node("MatMul", ["x", "w"], ["z"]),
        helper.make_node("Tanh", ["z"], ["t" if non_finite else "mean"]),
    ]
    if non_finite:
        inits.append(numpy_helper.from_array(np.array(2.0, np.float32), "two"))
        nodes += [helper.make_node("Sub", ["t", "two"], ["u"]), helper.make_node("Sqrt", ["u"], ["mean"])]
    return helper.make_graph(
        nodes, "actor",
        [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["N", LATENT]),
         helper.make_tensor_value_info("nav", TensorProto.FLOAT, ["N", NAV])],
        [helper.make_tensor_value_info("mean", TensorProto.FLOAT, ["N", 2])], inits)
