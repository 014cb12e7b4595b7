"""The INT8 encoder's exact pixel input (edgedrive.deploy.pixel_input) on a small encoder quantized by the
project's own quantize_int8: the int8 tensor the first conv reads is x - 128 for every pixel value, the
bias keeps its float value, the outputs stay with fp32's, models it does not apply to are named and
left alone, and inside the emulated Pi onnxruntime runs the first conv as an integer conv with no float
op and no transpose before it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import helper, numpy_helper

from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.deploy import pixel_input
from edgedrive.deploy.pixel_input import exact_pixel_input, match_input_path, pixel_input_kind, requantized_bias
from edgedrive.deploy.quantize import preprocess, quantize_int8

SRC = Path(__file__).resolve().parents[1] / "src"
H, W = 16, 24


class TinyEncoder(torch.nn.Module):
    """The encoder's input contract (uint8 NHWC pixels, / 255, to NCHW) before two convs and a Gemm."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=2), torch.nn.ReLU(),
                                        torch.nn.Conv2d(8, 8, 3, stride=2), torch.nn.ReLU(), torch.nn.Flatten())
        self.fc = torch.nn.Linear(8 * 3 * 5, 4)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = (pixels.float() / 255.0).permute(0, 3, 1, 2)
        return self.fc(self.conv(x))


def _frames(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, H, W, 3), np.uint8)
    frames[:] = (30, 120, 30)
    for f in frames:
        top = int(rng.integers(2, 8))
        f[top:top + 6] = (90, 90, 90)
        f[top + 2, :: 3] = (234, 234, 234)  # the brightest class colour: never 255, as on the track
        x = int(rng.integers(0, W - 4))
        f[top:top + 3, x:x + 4] = (40, 60, 220)
    return frames


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """fp32 and int8 (QDQ, calibrated by quantize_int8) of the tiny encoder, and the int8 one rewritten."""
    root = tmp_path_factory.mktemp("pixel-input")
    fp32, pre, int8 = root / "fp32.onnx", root / "pre.onnx", root / "int8.onnx"
    torch.onnx.export(TinyEncoder().eval(), (torch.zeros(1, H, W, 3, dtype=torch.uint8),), str(fp32),
                      input_names=["pixels"], output_names=["latent"], dynamic_axes={"pixels": {0: "N"}},
                      opset_version=17, dynamo=False)
    preprocess(fp32, pre)
    quantize_int8(pre, int8, {"pixels": _frames(64, 0)}, per_channel=True, method="MinMax")
    rewritten, why_not = exact_pixel_input(onnx.load(str(int8)))
    assert why_not is None
    exact = root / "exact.onnx"
    onnx.save(rewritten, str(exact))
    return {"fp32": fp32, "int8": int8, "exact": exact}


def _run(path: Path, pixels: np.ndarray, outputs: list[str] | None = None) -> list[np.ndarray]:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(outputs, {"pixels": pixels})


def test_requantized_bias_known_answer():
    # input scale 0.01 -> 0.02, weight scales 0.5 and 0.25: bias scales 0.005, 0.0025 -> 0.01, 0.005
    q, scale = requantized_bias(np.array([100, -51], np.int32), np.array([0.005, 0.0025], np.float32),
                                np.array([0.5, 0.25], np.float32), np.float32(0.02))
    assert q.tolist() == [50, -26] and q.dtype == np.int32  # -25.5 rounds to even
    np.testing.assert_allclose(scale, [0.01, 0.005], rtol=1e-6)
    with pytest.raises(ValueError, match="int32"):
        requantized_bias(np.array([2**31 - 1], np.int32), np.array([1.0], np.float32), np.array([1e-6], np.float32),
                         np.float32(1.0))


def test_the_first_conv_reads_every_pixel_value_exactly(models):
    model = onnx.load(str(models["exact"]))
    path_input = next(n for n in model.graph.node if n.op_type == "DequantizeLinear"
                      and n.input[1] == f"{pixel_input.PIXEL_INPUT}_exact_scale")
    scale = numpy_helper.to_array(next(i for i in model.graph.initializer if i.name == path_input.input[1]))
    assert np.float32(scale) == np.float32(1 / 255)
    model.graph.output.append(helper.make_tensor_value_info(path_input.input[0], onnx.TensorProto.INT8, None))
    probe = models["exact"].with_name("probe.onnx")
    onnx.save(model, str(probe))
    pixels = np.arange(H * W * 3).reshape(1, H, W, 3).astype(np.uint8)  # every value 0..255 at least once
    assert set(np.unique(pixels)) == set(range(256))
    seen = _run(probe, pixels, [path_input.input[0]])[0]
    np.testing.assert_array_equal(seen, (pixels.astype(np.int16) - 128).astype(np.int8).transpose(0, 3, 1, 2))


def test_no_float_op_is_left_before_the_first_conv_and_the_bias_keeps_its_value(models):
    before, after = onnx.load(str(models["int8"])), onnx.load(str(models["exact"]))
    assert pixel_input_kind(before) == "quantized" and pixel_input_kind(after) == "exact"
    ops = [n.op_type for n in after.graph.node if n.op_type not in ("DequantizeLinear",)]
    assert ops[:4] == ["BitwiseXor", "Cast", "Transpose", "Conv"]
    assert "Div" not in ops and pixel_input._default_opset(after) == pixel_input.OPSET
    path = match_input_path(before)
    conv = path.convs[0]

    def bias(model: onnx.ModelProto) -> np.ndarray:
        g = model.graph
        dq = next(n for n in g.node if conv.input[2] in n.output)
        value = {i.name: numpy_helper.to_array(i) for i in g.initializer}
        return value[dq.input[0]].astype(np.float64) * value[dq.input[1]]

    new_quantum = np.float32(1 / 255) * numpy_helper.to_array(
        next(i for i in before.graph.initializer if i.name == next(n for n in before.graph.node if conv.input[1] in n.output).input[1]))
    assert np.all(np.abs(bias(after) - bias(before)) <= new_quantum / 2 + 1e-12)


def test_outputs_stay_with_fp32(models):
    pixels = _frames(128, 1)  # not the calibration frames
    ref, old, new = (_run(models[k], pixels)[0] for k in ("fp32", "int8", "exact"))
    rmse = lambda a: float(np.sqrt(np.mean((a - ref) ** 2)))  # noqa: E731
    spread = float(ref.std())
    # the calibrated input was already close; exact pixels must not be the worse by more than a rounding
    assert rmse(new) < 0.05 * spread and rmse(new) <= 1.1 * rmse(old)


def test_models_it_does_not_apply_to_are_named_and_left_alone(models):
    fp32 = onnx.load(str(models["fp32"]))
    same, why = exact_pixel_input(fp32)
    assert same is fp32 and "float pixels" in why
    assert pixel_input_kind(fp32).startswith("float: ")
    exact = onnx.load(str(models["exact"]))
    assert exact_pixel_input(exact)[1] == "pixels feeds ['BitwiseXor'], not one Cast"
    no_input = onnx.load(str(models["int8"]))
    no_input.graph.input[0].name = "image"
    assert exact_pixel_input(no_input)[1] == "no uint8 input 'pixels'"


@pytest.mark.slow
def test_inside_the_emulated_pi_the_first_conv_is_an_integer_conv_on_the_pixels(models, tmp_path):
    """onnxruntime's arm64 build fuses the rewritten path (on x86 it leaves DequantizeLinear + Conv):
    the optimized graph it writes starts BitwiseXor, Cast, then an integer conv, no transpose between."""
    from edgedrive.pi.emulator import EmulatedPi

    pi = EmulatedPi(from_dict(compose_params()).edge, SRC)
    pi.ensure()
    work = tmp_path / "guest"
    work.mkdir()
    work.chmod(0o777)
    (work / "exact.onnx").write_bytes(models["exact"].read_bytes())
    (work / "exact.onnx").chmod(0o644)
    script = ("import onnxruntime as ort, sys\n"
              "so = ort.SessionOptions(); so.optimized_model_filepath = sys.argv[2]; so.intra_op_num_threads = 1\n"
              "ort.InferenceSession(sys.argv[1], so, providers=['CPUExecutionProvider'])\n")
    guest = pi.guest_path(work, {str(work): f"{work}:rw"})
    proc = pi.run(["-c", script, f"{guest}/exact.onnx", f"{guest}/opt.onnx"], {str(work): f"{work}:rw"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    ops = [(n.op_type, n.domain) for n in onnx.load(str(work / "opt.onnx")).graph.node]
    assert [op for op, _ in ops[:3]] == ["BitwiseXor", "Cast", "QLinearConv"], ops
    assert ops[2][1] == "com.microsoft"  # the channels-last integer conv: the transposes cancelled
    assert json.dumps(ops).count("QuantizeLinear") == 0
