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

from edgedrive.edge import auth, batch
from edgedrive.edge import protocol as p
from edgedrive.edge.server import first_byte_wait
from edgedrive.edge.models import ModelIntegrityError, NonFiniteOutput, load_policy_pair, sha256_file

from edgedrive.bench.trivial_models import BLOCKS, C, H, LATENT, NAV, W, actor_graph, encoder_graph
from edgedrive.bench.trivial_models import save as _save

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


def start_server(models: dict, *extra: str, actor: str = "actor", stderr=subprocess.PIPE,
                 model_options: list[str] | None = None) -> tuple[subprocess.Popen, tuple[str, int]]:
    """The server as a subprocess, once it printed READY; ``stderr`` may be a file (a long run's log
    must not fill a pipe nobody reads)."""
    options = model_args(models, actor) if model_options is None else model_options
    proc = subprocess.Popen([sys.executable, "-m", "edgedrive.edge.server", *options, "--port", "0", *extra],
                            stdout=subprocess.PIPE, stderr=stderr, text=True)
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


def busy_refusal(sock: socket.socket) -> float:
    """Seconds until the edge's BUSY reply (ERROR, seq 0, unsealed), which is followed by the close."""
    started = time.monotonic()
    reply = p.read_frame(sock)
    elapsed = time.monotonic() - started
    assert reply is not None and reply.header.flags == 0
    seq, _, message = expect_error(reply, p.ErrorCode.BUSY)
    assert seq == 0 and "serves another client" in message
    expect_closed(sock)
    return elapsed


def test_a_second_client_is_refused_busy_at_once_and_the_first_is_unaffected(server, reference):
    # the old server let the second client wait silently in the listen backlog
    with connect(server) as first:
        p.decode_ready(ask(first, p.encode_hello(1)))
        with connect(server, timeout=5.0) as second:
            second.sendall(p.encode_observation(2, *observation(5)))  # drained by the edge, not answered
            assert busy_refusal(second) < 1.5
        check_answers(first, reference)
    check_next_client(server, reference)


def test_max_clients_counts_served_clients_not_refused_ones(models, reference):
    proc, address = start_server(models, "--deterministic", "--max-clients", "1")
    try:
        with connect(address) as first:
            p.decode_ready(ask(first, p.encode_hello(1)))
            for _ in range(2):
                with connect(address, timeout=5.0) as other:
                    busy_refusal(other)
            check_answers(first, reference)
        out, err = proc.communicate(timeout=20)  # exits by itself once its one client left
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and out == ""
    assert err.count("refused (BUSY)") == 2 and "1 observations answered" in err and "served 1 clients" in err
    assert all(line.startswith("edge: ") for line in err.splitlines()), err  # one whole line per write


def test_sigterm_while_a_client_is_mid_frame_exits_promptly(models):
    proc, address = start_server(models, "--frame-timeout", "30", "--idle-timeout", "0")
    try:
        with connect(address) as sock:
            sock.sendall(_good()[:1000])  # the rest never comes; the frame deadline is 30 s away
            time.sleep(0.3)
            started = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=20)
            assert time.monotonic() - started < 8  # process exit included; the frame deadline was 30 s off
            expect_closed(sock)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and out == ""
    assert "server stopping" in err and "SIGTERM: exiting" in err


def test_zero_beside_overflowing_dims_is_a_bad_descriptor_and_the_connection_lives(server, reference):
    # (0, 2**32-1, 2**32-1): an empty array numpy cannot shape; it once escaped as an internal error
    pixels_block = struct.pack("<BBH3I", 1, 3, 0, 0, 2**32 - 1, 2**32 - 1)
    nav = np.zeros(NAV, np.float32)
    nav_block = struct.pack("<BBHI", 2, 1, 0, NAV) + nav.tobytes()
    frame = p.encode_frame(p.MessageType.OBSERVATION, 31, struct.pack("<B3x", 2) + pixels_block + nav_block)
    with connect(server) as sock:
        seq, _, _ = expect_error(ask(sock, frame), p.ErrorCode.BAD_ARRAY_DESCRIPTOR)
        assert seq == 31
        check_answers(sock, reference)


# --- timeouts -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def strict_server(models, tmp_path_factory):
    """Short timeouts: idle 1 s between frames, 2 s for a whole frame; (address, its stderr file)."""
    log = tmp_path_factory.mktemp("strict_server") / "stderr.log"
    with log.open("w") as stderr:
        proc, address = start_server(models, "--deterministic", "--idle-timeout", "1", "--frame-timeout", "2",
                                     stderr=stderr)
    yield address, log
    rc, _, _ = stop_server(proc)
    assert rc == 0, log.read_text()


def wait_for_log(log: Path, text: str, timeout: float = 5.0) -> str:
    """The server's log once it contains ``text`` (its line follows the close by a moment)."""
    deadline = time.monotonic() + timeout
    while text not in (content := log.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert text in content, content
    return content


def seconds_until_closed(sock: socket.socket, limit: float) -> float:
    started = time.monotonic()
    sock.settimeout(limit)
    expect_closed(sock)
    return time.monotonic() - started


def test_idle_timeout_defaults_to_30_s_and_0_means_never():
    from edgedrive.edge.server import parse_args

    common = ["--encoder", "e", "--encoder-sha256", "0" * 64, "--actor", "a", "--actor-sha256", "0" * 64]
    assert parse_args(common).idle_timeout == 30.0 and parse_args(common).frame_timeout == 10.0
    assert parse_args([*common, "--idle-timeout", "0"]).idle_timeout == 0.0  # main passes 0 as None: never


def test_handshake_timeout_defaults_to_3_s_and_must_be_positive(capsys):
    from edgedrive.edge.server import EdgeServer, parse_args

    common = ["--encoder", "e", "--encoder-sha256", "0" * 64, "--actor", "a", "--actor-sha256", "0" * 64]
    assert parse_args(common).handshake_timeout == 3.0 == EdgeServer.__init__.__kwdefaults__["handshake_timeout_s"]
    assert parse_args([*common, "--handshake-timeout", "0.5"]).handshake_timeout == 0.5
    for bad in ("0", "-1", "nan"):
        with pytest.raises(SystemExit):
            parse_args([*common, "--handshake-timeout", bad])
        assert "--handshake-timeout" in capsys.readouterr().err


def test_a_silent_client_is_dropped_after_the_idle_timeout(strict_server, reference):
    address, log = strict_server
    with connect(address) as sock:
        check_answers(sock, reference)  # the idle clock restarts after every frame
        assert 0.8 < seconds_until_closed(sock, 10) < 4
    wait_for_log(log, "1 observations answered, 0 errors, ")
    wait_for_log(log, "idle for 1.0 s")
    check_next_client(address, reference)


def test_a_trickling_client_is_dropped_at_the_whole_frame_deadline(strict_server, reference):
    # one byte per 0.5 s: every read is well within 2 s, but the frame is not; the old per-read timeout
    # would have kept it for 38 KB x 0.5 s
    address, log = strict_server
    frame = _good()
    with connect(address) as sock:
        started = time.monotonic()
        closed_at = None
        for byte in frame[:20]:
            try:
                sock.sendall(bytes([byte]))
            except OSError:
                closed_at = time.monotonic() - started
                break
            if select.select([sock], [], [], 0.5)[0]:
                expect_closed(sock)
                closed_at = time.monotonic() - started
                break
        assert closed_at is not None, "still connected after 10 s of trickling"
        assert 1.8 < closed_at < 4.5
    wait_for_log(log, "frame not complete 2.0 s after its first byte")
    check_next_client(address, reference)


# --- authentication ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def key_file(tmp_path_factory) -> Path:
    return auth.create_key_file(tmp_path_factory.mktemp("edge_key") / "pil.key")


class AuthClient:
    """The client's side of edge.auth's handshake and sealed frames over one socket."""

    def __init__(self, sock: socket.socket, key: bytes) -> None:
        self.sock, self.key = sock, key
        self.session: auth.Session | None = None

    def challenge(self, seq: int = 1) -> str:
        """Steps 1-2: the unsealed HELLO with a nonce; the edge's challenge is checked and returned."""
        client_nonce = auth.new_nonce()
        reply = ask(self.sock, p.encode_hello(seq, auth.hello_payload(client_nonce)))
        assert reply is not None and reply.header.flags == 0, reply
        got_seq, text = p.decode_ready(reply)
        assert got_seq == seq
        session_key = auth.session_key(self.key, client_nonce, auth.parse_nonce(text, "server_nonce"))
        auth.check_edge_proof(text, session_key)
        self.session = auth.Session(session_key, "client")
        return text

    def handshake(self, seq: int = 1) -> dict:
        """The whole handshake; the edge's info (sealed READY)."""
        self.challenge(seq)
        got_seq, text = p.decode_ready(self.ask(p.encode_hello(seq + 1, '{"client":"test"}')))
        assert got_seq == seq + 1
        return json.loads(text)

    def seal(self, frame: bytes) -> bytes:
        return self.session.seal(frame)

    def ask(self, frame: bytes) -> p.Frame:
        """Send ``frame`` sealed; the reply, opened (AuthFailed when it is not sealed by the edge)."""
        reply = ask(self.sock, self.seal(frame))
        assert reply is not None, "the edge closed the connection"
        return self.session.open(reply)


def expect_auth_failed(sock: socket.socket, reply: p.Frame | None = None) -> str:
    """An UNSEALED ERROR AUTH_FAILED, then the close; its message."""
    reply = p.read_frame(sock) if reply is None else reply
    assert reply is not None and not reply.header.flags & p.FLAG_MAC, reply
    _, _, message = expect_error(reply, p.ErrorCode.AUTH_FAILED)
    expect_closed(sock)
    return message


@pytest.fixture(scope="module")
def auth_server(models, key_file):
    proc, address = start_server(models, "--deterministic", "--frame-timeout", "1.0", "--key-file", str(key_file))
    yield address
    rc, out, err = stop_server(proc)
    assert rc == 0, err
    key = auth.load_key(key_file)
    assert key.hex() not in err and key.hex().upper() not in err and key.hex() not in out  # never logged
    assert f"key id {auth.key_id(key)}" in err


def check_authenticated_client(address: tuple[str, int], key: bytes, reference: Reference) -> None:
    with connect(address) as sock:
        client = AuthClient(sock, key)
        client.handshake()
        pixels, nav = observation(42)
        seq, action, compute_s, mean = p.decode_action(client.ask(p.encode_observation(10, pixels, nav)))
        assert seq == 10 and compute_s > 0
        np.testing.assert_array_equal(mean, reference.mean(pixels, nav))


def test_authenticated_session_gets_sealed_replies_and_the_info_only_after_the_proof(auth_server, key_file,
                                                                                     models, reference):
    key = auth.load_key(key_file)
    with connect(auth_server) as sock:
        client = AuthClient(sock, key)
        challenge = json.loads(client.challenge(seq=5))
        assert set(challenge) == {"auth", "server_nonce", "proof"}  # no hashes, no sigma before the proof
        got_seq, text = p.decode_ready(client.ask(p.encode_hello(6, "{}")))
        info = json.loads(text)
        assert got_seq == 6 and info["auth"] == auth.SCHEME and info["key_id"] == auth.key_id(key)
        assert info["encoder_sha256"] == models["encoder"]["sha256"]
        assert info["actor_sha256"] == models["actor"]["sha256"]
        assert info["image_shape"] == [H, W, C] and info["nav_dim"] == NAV and info["sigma"] == SIGMA
        assert info["deterministic"] is True and info["protocol_version"] == p.VERSION
        for seq in (7, 8, 1000):
            pixels, nav = observation(seq)
            started = time.perf_counter()
            got, action, compute_s, mean = p.decode_action(client.ask(p.encode_observation(seq, pixels, nav)))
            assert got == seq and 0 < compute_s < time.perf_counter() - started
            np.testing.assert_array_equal(mean, reference.mean(pixels, nav))
        # a protocol error inside a valid sealed frame: a sealed ERROR, and the session goes on
        small = observation(3, shape=(H // 2, W // 2, C))
        seq, _, _ = expect_error(client.ask(p.encode_observation(1001, *small)), p.ErrorCode.SHAPE_MISMATCH)
        assert seq == 1001
        assert p.decode_ready(client.ask(p.encode_hello(1002)))[0] == 1002
        assert p.decode_action(client.ask(p.encode_observation(1003, *observation(1))))[0] == 1003


def _sealed_with_another_key(seq: int) -> bytes:
    return auth.Session(b"\x01" * 32, "client").seal(p.encode_hello(seq, "{}"))


def observation_first(sock, key):
    expect_auth_failed(sock, ask(sock, _good(1)))


def sealed_hello_first(sock, key):
    expect_auth_failed(sock, ask(sock, _sealed_with_another_key(1)))


def hello_without_nonce(sock, key):
    expect_auth_failed(sock, ask(sock, p.encode_hello(1, '{"client":"old"}')))


def hello_not_json(sock, key):
    expect_auth_failed(sock, ask(sock, p.encode_hello(1, "{not json")))


def hello_nested_deep(sock, key):
    # json.loads raised RecursionError on it: the edge dropped the connection without a reply
    nested = '{"auth": "hmac-sha256-v1", "client_nonce": ' + "[" * 1000 + "]" * 1000 + "}"
    assert "nested 1001 deep" in expect_auth_failed(sock, ask(sock, p.encode_hello(1, nested)))


def short_nonce(sock, key):
    expect_auth_failed(sock, ask(sock, p.encode_hello(1, json.dumps({"auth": auth.SCHEME, "client_nonce": "ab"}))))


def unknown_type_first(sock, key):
    expect_auth_failed(sock, ask(sock, p.encode_frame(99, 1, b"x")))


def oversize_before_the_proof(sock, key):
    # more than a handshake needs: refused before it is read (the edge allocates nothing for it)
    sock.sendall(p.encode_header(p.MessageType.HELLO, 1, 1 << 20))
    expect_error(p.read_frame(sock), p.ErrorCode.PAYLOAD_TOO_LARGE)
    expect_closed(sock)


def proof_unsealed(sock, key):
    AuthClient(sock, key).challenge()
    expect_auth_failed(sock, ask(sock, p.encode_hello(2, "{}")))


def proof_with_another_key(sock, key):
    AuthClient(sock, key).challenge()  # a fake client cannot compute the session key: it guesses one
    expect_auth_failed(sock, ask(sock, _sealed_with_another_key(2)))


def observation_as_the_proof(sock, key):
    client = AuthClient(sock, key)
    client.challenge()
    expect_auth_failed(sock, ask(sock, client.seal(_good(2))))


def unsealed_after_the_handshake(sock, key):
    AuthClient(sock, key).handshake()
    expect_auth_failed(sock, ask(sock, _good(3)))


def tampered_byte(sock, key):
    client = AuthClient(sock, key)
    client.handshake()
    frame = bytearray(client.seal(_good(3)))
    frame[5000] ^= 0x01  # one pixel bit
    expect_auth_failed(sock, ask(sock, bytes(frame)))


def replayed_frame(sock, key):
    client = AuthClient(sock, key)
    client.handshake()
    frame = client.seal(_good(3))
    assert p.decode_action(client.session.open(ask(sock, frame)))[0] == 3
    assert "replayed" in expect_auth_failed(sock, ask(sock, frame))


def reordered_frames(sock, key):
    client = AuthClient(sock, key)
    client.handshake()
    earlier = client.seal(_good(9))
    later = client.seal(_good(10))
    assert p.decode_action(client.session.open(ask(sock, later)))[0] == 10
    assert "reordered" in expect_auth_failed(sock, ask(sock, earlier))


def reflected_frame(sock, key):
    client = AuthClient(sock, key)
    client.handshake()
    reply = ask(sock, client.seal(_good(3)))  # the edge's own sealed ACTION, fed back to it byte for byte
    assert reply.header.flags & p.FLAG_MAC
    reflected = p.encode_frame(reply.header.msg_type, reply.header.seq, reply.payload, reply.header.flags)
    assert "bad MAC" in expect_auth_failed(sock, ask(sock, reflected))  # the direction label differs


def unknown_type_after_the_handshake(sock, key):
    client = AuthClient(sock, key)
    client.handshake()
    expect_auth_failed(sock, ask(sock, p.encode_frame(99, 3, b"x" * 40, p.FLAG_MAC)))


@pytest.mark.parametrize("attack", [
    observation_first, sealed_hello_first, hello_without_nonce, hello_not_json, hello_nested_deep, short_nonce,
    unknown_type_first,
    oversize_before_the_proof, proof_unsealed, proof_with_another_key, observation_as_the_proof,
    unsealed_after_the_handshake, tampered_byte, replayed_frame, reordered_frames, reflected_frame,
    unknown_type_after_the_handshake,
], ids=lambda f: f.__name__)
def test_authentication_failure_is_an_unsealed_auth_failed_and_the_close(auth_server, key_file, reference, attack):
    key = auth.load_key(key_file)
    with connect(auth_server) as sock:
        attack(sock, key)
    check_authenticated_client(auth_server, key, reference)


def test_without_a_key_ready_says_auth_null_and_sealed_frames_are_bad_flags(server, reference):
    with connect(server) as sock:
        info = json.loads(p.decode_ready(ask(sock, p.encode_hello(1)))[1])
        assert info["auth"] is None and "key_id" not in info and info["nav_dim"] == NAV
        sealed = auth.Session(b"\x02" * 32, "client").seal(_good(2))
        expect_error(ask(sock, sealed), p.ErrorCode.BAD_FLAGS)
        check_answers(sock, reference)


def _server_exit(models: dict, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edgedrive.edge.server", *model_args(models), "--port", "0",
                           *extra], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("problem", ["group_readable", "symlink", "malformed", "missing", "directory"])
def test_a_bad_key_file_exits_2_with_the_reason_and_never_listens(models, tmp_path, problem):
    path = tmp_path / "pil.key"
    if problem == "group_readable":
        auth.create_key_file(path).chmod(0o640)
        reason = "mode 0640"
    elif problem == "symlink":
        target = auth.create_key_file(tmp_path / "real.key")
        path.symlink_to(target)
        reason = "symbolic link"
    elif problem == "malformed":
        path.write_text("not hex\n")
        path.chmod(0o600)
        reason = "64 hex digits"
    elif problem == "missing":
        reason = "does not exist"
    else:
        path.mkdir(mode=0o700)
        reason = "not a regular file"
    out = _server_exit(models, "--key-file", str(path))
    assert out.returncode == 2 and "READY" not in out.stdout
    assert "--key-file" in out.stderr and reason in out.stderr, out.stderr


def test_without_a_key_the_server_refuses_a_non_loopback_address(models):
    out = _server_exit(models, "--host", "0.0.0.0")
    assert out.returncode == 2 and "READY" not in out.stdout
    assert "not a loopback address" in out.stderr and "--key-file" in out.stderr


@pytest.mark.parametrize("host, allowed", [
    ("127.0.0.1", True), ("127.1.2.3", True), ("::1", True), ("localhost", True),
    ("0.0.0.0", False), ("::", False), ("", False), ("192.168.1.10", False), ("example.org", False),
])
def test_loopback_hosts_need_no_key_others_do(tmp_path, capsys, host, allowed):
    from edgedrive.edge.server import is_loopback, parse_args

    assert is_loopback(host) is allowed
    common = ["--encoder", "e", "--encoder-sha256", "0" * 64, "--actor", "a", "--actor-sha256", "0" * 64,
              "--host", host]
    if allowed:
        assert parse_args(common).key is None
    else:
        with pytest.raises(SystemExit) as exit_:
            parse_args(common)
        assert exit_.value.code == 2 and "not a loopback address" in capsys.readouterr().err
    key_path = auth.create_key_file(tmp_path / "k")
    assert parse_args([*common, "--key-file", str(key_path)]).key == auth.load_key(key_path)  # any host with a key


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


@pytest.mark.parametrize("idle, left, expected", [
    (30.0, None, (30.0, False)),   # proven (or no key): the idle timeout alone
    (None, None, (None, False)),   # no idle timeout, nothing to finish: wait as long as it takes
    (30.0, 2.5, (2.5, True)),      # the handshake ends first: its deadline bounds the wait
    (2.0, 2.5, (2.0, False)),      # the idle timeout ends first
    (None, 4.0, (4.0, True)),      # no idle timeout: the handshake still bounds it
    (2.5, 2.5, (2.5, False)),      # a tie is the idle timeout's (reported as idle, not late)
])
def test_first_byte_wait_takes_the_nearer_of_idle_and_handshake(idle, left, expected):
    assert first_byte_wait(idle, left) == expected
