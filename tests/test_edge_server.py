"""The edge node for real: small ONNX models that honour the encoder/actor contract, the server as a
subprocess answering over TCP with the wire protocol, bad clients, hash checks, the batch command."""

from __future__ import annotations

import hashlib
import json
import platform
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgedrive.edge import batch
from edgedrive.edge import protocol as p
from edgedrive.edge.models import ModelIntegrityError, NonFiniteOutput, load_policy_pair, sha256_file

from edgedrive.trivial_models import BLOCKS, C, H, LATENT, NAV, W, actor_graph, encoder_graph
from edgedrive.trivial_models import save as _save

SIGMA, SEED = 0.2, 7


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("edge_models")
    rng = np.random.default_rng(0)
    return {
        "encoder": _save(encoder_graph(rng), root / "encoder.onnx"),
        "actor": _save(actor_graph(rng), root / "actor.onnx"),
        "nan_actor": _save(actor_graph(rng, non_finite=True), root / "nan_actor.onnx"),
    }


class Reference:
    """The host's own onnxruntime on the same files, batch 1, the edge's session options."""

    def __init__(self, models: dict) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.encoder = ort.InferenceSession(models["encoder"]["path"], options, providers=["CPUExecutionProvider"])
        self.actor = ort.InferenceSession(models["actor"]["path"], options, providers=["CPUExecutionProvider"])

    def mean(self, pixels: np.ndarray, nav: np.ndarray) -> np.ndarray:
        (latent,) = self.encoder.run(["latent"], {"pixels": pixels[None]})
        (mean,) = self.actor.run(["mean"], {"latent": latent, "nav": nav[None].astype(np.float32)})
        return mean[0]


@pytest.fixture(scope="module")
def reference(models) -> Reference:
    return Reference(models)


def observation(seed: int, shape: tuple[int, ...] = (H, W, C)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=shape, dtype=np.uint8), rng.normal(size=NAV).astype(np.float32)


# --- the server as a subprocess ----------------------------------------------------------------------


def model_args(models: dict, actor: str = "actor", encoder_sha: str | None = None,
               actor_sha: str | None = None) -> list[str]:
    return ["--encoder", models["encoder"]["path"], "--encoder-sha256", encoder_sha or models["encoder"]["sha256"],
            "--actor", models[actor]["path"], "--actor-sha256", actor_sha or models[actor]["sha256"]]


def start_server(models: dict, *extra: str, actor: str = "actor") -> tuple[subprocess.Popen, tuple[str, int]]:
    proc = subprocess.Popen([sys.executable, "-m", "edgedrive.edge.server", *model_args(models, actor),
                             "--port", "0", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], 60)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("READY "):
        proc.kill()
        raise AssertionError(f"server did not print READY (got {line!r}); stderr: {proc.communicate()[1]}")
    _, host, port = line.split()
    return proc, (host, int(port))


def stop_server(proc: subprocess.Popen) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    return proc.returncode, out, err


def connect(address: tuple[str, int], timeout: float = 10.0) -> socket.socket:
    sock = socket.create_connection(address, timeout=timeout)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def ask(sock: socket.socket, frame: bytes) -> p.Frame | None:
    sock.sendall(frame)
    return p.read_frame(sock)


def expect_error(reply: p.Frame | None, *codes: p.ErrorCode) -> tuple[int, int, str]:
    assert reply is not None, "expected an ERROR reply, the server closed the connection"
    seq, code, message = p.decode_error(reply)
    assert code in codes, f"error {code!r} ({message}), expected one of {codes}"
    assert message
    return seq, code, message


def expect_closed(sock: socket.socket) -> None:
    try:
        assert p.read_frame(sock) is None
    except ConnectionResetError:
        pass  # a reset also means closed


def check_answers(sock: socket.socket, reference: Reference, seq: int = 1000, seed: int = 99) -> None:
    pixels, nav = observation(seed)
    got_seq, action, compute_s, mean = p.decode_action(ask(sock, p.encode_observation(seq, pixels, nav)))
    assert got_seq == seq and compute_s > 0
    np.testing.assert_array_equal(mean, reference.mean(pixels, nav))
    np.testing.assert_array_equal(action, mean)


def check_next_client(address: tuple[str, int], reference: Reference) -> None:
    """A fresh client is served correctly (the previous misbehaviour left the server healthy)."""
    with connect(address) as sock:
        check_answers(sock, reference)


@pytest.fixture(scope="module")
def server(models):
    """A deterministic server shared by the tests below; it must exit 0 on SIGTERM at the end."""
    proc, address = start_server(models, "--deterministic", "--frame-timeout", "1.0")
    yield address
    rc, out, err = stop_server(proc)
    assert rc == 0, err
    assert out == ""  # READY (read by start_server) was the only stdout line
    assert "client 127.0.0.1:" in err and "SIGTERM: exiting" in err


# --- answers ------------------------------------------------------------------------------------------


def test_hello_gets_ready_with_the_edge_settings(server, models):
    with connect(server) as sock:
        seq, text = p.decode_ready(ask(sock, p.encode_hello(3, '{"client":"test"}')))
    info = json.loads(text)
    assert seq == 3
    assert info["protocol_version"] == p.VERSION and info["machine"] == platform.machine()
    assert info["encoder_sha256"] == models["encoder"]["sha256"] and info["actor_sha256"] == models["actor"]["sha256"]
    assert info["image_shape"] == [H, W, C] and info["deterministic"] is True and info["sigma"] == SIGMA


def test_deterministic_action_is_exactly_the_host_mean(server, reference):
    with connect(server) as sock:
        for i, seq in enumerate([0, 7, 2**32 - 1, 12345]):
            pixels, nav = observation(i)
            got_seq, action, compute_s, mean = p.decode_action(ask(sock, p.encode_observation(seq, pixels, nav)))
            assert got_seq == seq
            assert 0 < compute_s < 5
            np.testing.assert_array_equal(mean, reference.mean(pixels, nav))
            np.testing.assert_array_equal(action, mean)


def test_sampled_actions_are_reproducible_known_and_spread_by_sigma(models, reference):
    steps = 300
    observations = [observation(i % 10) for i in range(steps)]
    runs = []
    for _ in range(2):
        proc, address = start_server(models, "--sigma", str(SIGMA), "--seed", str(SEED), "--max-clients", "1")
        with connect(address) as sock:
            runs.append([p.decode_action(ask(sock, p.encode_observation(i, *observations[i])))
                         for i in range(steps)])
        _, err = proc.communicate(timeout=20)  # --max-clients 1: exits by itself
        assert proc.returncode == 0 and f"{steps} observations answered" in err and "served 1 clients" in err
    actions = np.array([[r[1] for r in run] for run in runs])
    means = np.array([[r[3] for r in run] for run in runs])
    np.testing.assert_array_equal(actions[0], actions[1])  # same seed, same observations: same actions
    np.testing.assert_array_equal(means[0], [reference.mean(*o) for o in observations])
    rng = np.random.default_rng(SEED)  # the known answer: mean + σ·N(0,1) drawn from the seeded generator
    expected = np.array([m + SIGMA * rng.standard_normal(2).astype(np.float32) for m in means[0]])
    np.testing.assert_array_equal(actions[0], expected)
    noise = (actions[0] - means[0]).ravel()
    assert abs(noise.std() - SIGMA) < 0.02 and abs(noise.mean()) < 0.03


def test_a_second_client_waits_until_the_first_leaves(server, reference):
    first = connect(server)
    p.decode_ready(ask(first, p.encode_hello(1)))
    with connect(server) as second:
        pixels, nav = observation(5)
        second.sendall(p.encode_observation(2, pixels, nav))
        assert select.select([second], [], [], 0.3)[0] == []  # queued behind the first client
        first.close()
        assert p.decode_action(p.read_frame(second))[0] == 2


# --- bad clients: each gets an ERROR or a closed connection, and the next client is served ------------


def _good(seq: int = 1) -> bytes:
    return p.encode_observation(seq, *observation(1))


def _tampered(offset: int, value: bytes, seq: int = 1) -> bytes:
    frame = bytearray(_good(seq))
    frame[offset:offset + len(value)] = value
    return bytes(frame)


def _nav_frame(value: float, seq: int) -> bytes:
    pixels, nav = observation(2)
    nav[3] = value
    return p.encode_frame(p.MessageType.OBSERVATION, seq, p.encode_arrays([pixels, nav]))


def bad_magic(sock, reference):
    expect_error(ask(sock, _tampered(0, b"XXXX")), p.ErrorCode.BAD_MAGIC)
    expect_closed(sock)


def unknown_version(sock, reference):
    expect_error(ask(sock, _tampered(4, b"\x02")), p.ErrorCode.UNSUPPORTED_VERSION)
    expect_closed(sock)


def length_shorter_than_payload(sock, reference):
    frame = _good(4)
    length = len(frame) - p.HEADER_SIZE - 100
    sock.sendall(frame[:12] + struct.pack("<I", length) + frame[16:])
    seq, _, _ = expect_error(p.read_frame(sock), p.ErrorCode.BAD_ARRAY_DESCRIPTOR, p.ErrorCode.LENGTH_MISMATCH)
    assert seq == 4
    # the 100 bytes left over are read as the next header: not our magic, so the stream is dropped
    expect_error(p.read_frame(sock), p.ErrorCode.BAD_MAGIC)
    expect_closed(sock)


def length_longer_than_payload(sock, reference):
    frame = _good()
    sock.sendall(frame[:12] + struct.pack("<I", len(frame) - p.HEADER_SIZE + 100) + frame[16:])
    sock.shutdown(socket.SHUT_WR)  # the promised bytes never come
    expect_closed(sock)


def wrong_image_shape(sock, reference):
    pixels, nav = observation(3, shape=(H // 2, W // 2, C))
    seq, _, message = expect_error(ask(sock, p.encode_observation(9, pixels, nav)), p.ErrorCode.SHAPE_MISMATCH)
    assert seq == 9 and "(40, 80, 3)" in message
    check_answers(sock, reference)  # not fatal: the same connection carries on


def nan_nav(sock, reference):
    expect_error(ask(sock, _nav_frame(float("nan"), 10)), p.ErrorCode.NON_FINITE)
    check_answers(sock, reference)


def inf_nav(sock, reference):
    expect_error(ask(sock, _nav_frame(float("-inf"), 11)), p.ErrorCode.NON_FINITE)
    check_answers(sock, reference)


def undefined_flags(sock, reference):
    expect_error(ask(sock, _tampered(6, b"\x01\x00")), p.ErrorCode.BAD_FLAGS)
    check_answers(sock, reference)


def unknown_message_type(sock, reference):
    expect_error(ask(sock, p.encode_frame(99, 12, b"abc")), p.ErrorCode.UNKNOWN_MESSAGE_TYPE)
    check_answers(sock, reference)


def action_sent_to_the_edge(sock, reference):
    expect_error(ask(sock, p.encode_action(13, [0.0, 0.0], 0.0)), p.ErrorCode.UNEXPECTED_MESSAGE_TYPE)
    check_answers(sock, reference)


def hello_not_utf8(sock, reference):
    expect_error(ask(sock, p.encode_frame(p.MessageType.HELLO, 14, b"\xff\xfe")), p.ErrorCode.BAD_TEXT)
    check_answers(sock, reference)


def truncated_frame_then_close(sock, reference):
    sock.sendall(_good()[:20000])
    sock.shutdown(socket.SHUT_WR)
    expect_closed(sock)


def disconnect_mid_frame(sock, reference):
    sock.sendall(_good()[:5])
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close with a reset


def stall_inside_a_frame(sock, reference):
    sock.sendall(_good()[:30000])
    started = time.monotonic()
    expect_closed(sock)  # dropped after --frame-timeout (1 s here), the next client is not held up
    assert time.monotonic() - started < 5


@pytest.mark.parametrize("misbehave", [
    bad_magic, unknown_version, length_shorter_than_payload, length_longer_than_payload, wrong_image_shape,
    nan_nav, inf_nav, undefined_flags, unknown_message_type, action_sent_to_the_edge, hello_not_utf8,
    truncated_frame_then_close, disconnect_mid_frame, stall_inside_a_frame,
], ids=lambda f: f.__name__)
def test_bad_client_then_the_next_client_is_served(server, reference, misbehave):
    with connect(server) as sock:
        misbehave(sock, reference)
    check_next_client(server, reference)


def test_oversized_length_is_refused_without_reading_the_payload(server, reference):
    with connect(server) as sock:
        # 100 MB promised, nothing sent after the header: the answer must come now, not after the payload
        sock.sendall(p.encode_header(p.MessageType.OBSERVATION, 21, 100 * 1024 * 1024))
        sock.settimeout(3.0)
        seq, _, message = expect_error(p.read_frame(sock), p.ErrorCode.PAYLOAD_TOO_LARGE)
        assert seq == 21 and "104857600" in message
        expect_closed(sock)
    check_next_client(server, reference)


def test_model_failure_is_an_internal_error_and_sigterm_exits_cleanly(models):
    proc, address = start_server(models, actor="nan_actor")
    try:
        with connect(address) as sock:
            seq, _, message = expect_error(ask(sock, _good(5)), p.ErrorCode.INTERNAL)
            assert seq == 5 and "non-finite" in message
            assert p.decode_ready(ask(sock, p.encode_hello(6)))[0] == 6  # the connection lives on
            proc.send_signal(signal.SIGTERM)  # while a client is connected and idle
            out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and out == ""
    assert "1 errors (INTERNAL x1)" in err and "server stopping" in err


# --- model integrity --------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["encoder", "actor"])
def test_hash_mismatch_exits_non_zero_and_never_listens(models, which):
    wrong = "0" * 64
    args = model_args(models, encoder_sha=wrong if which == "encoder" else None,
                      actor_sha=wrong if which == "actor" else None)
    out = subprocess.run([sys.executable, "-m", "edgedrive.edge.server", *args, "--port", "0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "READY" not in out.stdout
    assert models[which]["path"] in out.stderr and wrong in out.stderr and models[which]["sha256"] in out.stderr


def test_hashes_are_checked_before_any_model_is_parsed(tmp_path):
    encoder, actor = tmp_path / "encoder.onnx", tmp_path / "actor.onnx"
    encoder.write_bytes(b"not an onnx model")
    actor.write_bytes(b"nor this")
    assert sha256_file(encoder) == hashlib.sha256(b"not an onnx model").hexdigest()
    # the encoder's hash is right but its bytes are garbage: had a session been built before the actor's
    # hash was checked, onnxruntime would have failed first
    with pytest.raises(ModelIntegrityError, match=f"actor model {actor}: sha256 .* expected {'1' * 64}"):
        load_policy_pair(encoder, sha256_file(encoder), actor, "1" * 64)


def test_policy_shapes_come_from_the_models_and_non_finite_output_raises(models):
    policy = load_policy_pair(models["encoder"]["path"], models["encoder"]["sha256"].upper(),
                              models["nan_actor"]["path"], models["nan_actor"]["sha256"])
    assert policy.image_shape == (H, W, C) and policy.nav_dim == NAV and policy.latent_dim == LATENT
    pixels, nav = observation(0)
    with pytest.raises(NonFiniteOutput):
        policy.act(pixels, nav, np.random.default_rng(0), SIGMA, deterministic=True)


# --- the import boundary ------------------------------------------------------------------------------------


def test_edge_modules_import_only_numpy_onnxruntime_and_the_standard_library():
    code = ("import sys; before=set(sys.modules); "
            "import edgedrive.edge.server, edgedrive.edge.models, edgedrive.edge.batch; "
            "allowed=sys.stdlib_module_names|{'numpy','onnxruntime'}; "
            "print(sorted(m for m in set(sys.modules)-before if m.split('.')[0] not in allowed "
            "and m != 'edgedrive' and not m.startswith('edgedrive.edge')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]"  # in particular no torch, gymnasium, mlflow, onnx


# --- batch ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("edge_batch") / "eval.npz"
    frames = [observation(100 + i) for i in range(6)]
    np.savez(path, pixels=np.stack([f[0] for f in frames]), nav=np.stack([f[1] for f in frames]),
             episode=np.array([0, 0, 0, 1, 1, 1], np.int32))
    return path


def test_batch_means_match_the_host_and_timings_are_recorded(models, reference, dataset, tmp_path):
    out_path = tmp_path / "out" / "edge.npz"
    run = subprocess.run([sys.executable, "-m", "edgedrive.edge.batch", *model_args(models), "--dataset",
                          str(dataset), "--out", str(out_path), "--repeats", "2", "--warmup", "1"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary["frames"] == 6 and summary["repeats"] == 2 and summary["machine"] == platform.machine()
    assert summary["encoder_ms_median"] > 0 and summary["actor_ms_median"] > 0
    with np.load(out_path) as out:
        assert sorted(out.files) == ["actor_s", "encoder_s", "means", "repeat_actor_s", "repeat_encoder_s", "repeat_index"]
        means, encoder_s, actor_s = out["means"], out["encoder_s"], out["actor_s"]
        # without --latency-frames the timed repeats are the full passes
        np.testing.assert_array_equal(out["repeat_index"], np.arange(6))
        np.testing.assert_array_equal(out["repeat_encoder_s"], encoder_s)
    assert means.dtype == np.float32 and means.shape == (6, 2)
    assert encoder_s.dtype == actor_s.dtype == np.float64 and encoder_s.shape == actor_s.shape == (2, 6)
    assert (encoder_s > 0).all() and (actor_s > 0).all()
    with np.load(dataset) as data:
        expected = [reference.mean(px, nv) for px, nv in zip(data["pixels"], data["nav"])]
    np.testing.assert_array_equal(means, expected)
    assert [f.name for f in out_path.parent.iterdir()] == ["edge.npz"]  # no temporary left behind


def test_batch_latency_frames_time_a_subset_after_one_full_pass(models, reference, dataset, tmp_path):
    out_path = tmp_path / "edge.npz"
    run = subprocess.run([sys.executable, "-m", "edgedrive.edge.batch", *model_args(models), "--dataset",
                          str(dataset), "--out", str(out_path), "--repeats", "3", "--latency-frames", "3",
                          "--warmup", "0"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    with np.load(out_path) as out:
        assert out["means"].shape == (6, 2) and out["encoder_s"].shape == (1, 6)
        np.testing.assert_array_equal(out["repeat_index"], [0, 2, 5])  # evenly spaced over the dataset
        assert out["repeat_encoder_s"].shape == out["repeat_actor_s"].shape == (3, 3)
        assert (out["repeat_encoder_s"] > 0).all()
        with np.load(dataset) as data:
            expected = [reference.mean(px, nv) for px, nv in zip(data["pixels"], data["nav"])]
        np.testing.assert_array_equal(out["means"], expected)


def test_batch_refuses_a_bad_hash_or_dataset_and_writes_nothing(models, dataset, tmp_path, capsys):
    out_path = tmp_path / "edge.npz"
    common = ["--dataset", str(dataset), "--out", str(out_path), "--repeats", "1", "--warmup", "0"]
    assert batch.main([*model_args(models, actor_sha="2" * 64), *common]) == 2
    assert "ModelIntegrityError" in capsys.readouterr().err
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, pixels=np.zeros((2, 40, 80, 3), np.uint8), nav=np.zeros((2, NAV), np.float32))
    assert batch.main([*model_args(models), *common[:1], str(wrong), *common[2:]]) == 2
    assert "the encoder takes uint8 [N,80,160,3]" in capsys.readouterr().err
    assert not out_path.exists()


def test_bundle_option_fills_paths_and_hashes_from_the_manifest(tmp_path, capsys):
    from edgedrive.edge.server import parse_args

    (tmp_path / "manifest.json").write_text(
        json.dumps({"files": {"encoder.onnx": {"sha256": "e" * 64}, "actor.onnx": {"sha256": "a" * 64}}})
    )
    args = parse_args(["--bundle", str(tmp_path), "--port", "7000"])
    assert (args.encoder, args.encoder_sha256) == (str(tmp_path / "encoder.onnx"), "e" * 64)
    assert (args.actor, args.actor_sha256) == (str(tmp_path / "actor.onnx"), "a" * 64)
    # an explicit hash wins over the manifest's
    assert parse_args(["--bundle", str(tmp_path), "--actor-sha256", "b" * 64]).actor_sha256 == "b" * 64


@pytest.mark.parametrize(
    "manifest, message",
    [(None, "cannot read"), ("{not json", "cannot read"), ('{"files": {"encoder.onnx": {}}}', "no sha256")],
)
def test_bundle_option_rejects_a_bad_manifest(tmp_path, capsys, manifest, message):
    from edgedrive.edge.server import parse_args

    if manifest is not None:
        (tmp_path / "manifest.json").write_text(manifest)
    with pytest.raises(SystemExit):
        parse_args(["--bundle", str(tmp_path)])
    assert message in capsys.readouterr().err


def test_model_options_are_required_without_a_bundle(capsys):
    from edgedrive.edge.batch import parse_args

    with pytest.raises(SystemExit):
        parse_args(["--encoder", "e.onnx", "--dataset", "d.npz", "--out", "o.npz"])
    err = capsys.readouterr().err
    assert "--encoder-sha256" in err and "--actor" in err and "--bundle" in err
