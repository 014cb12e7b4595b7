"""The PIL client against scripted fake edges on loopback sockets (issue 18): the handshake with and
without the key, sealed frames, whole-frame reply deadlines, replies it must refuse, BUSY; the real-time
watchdog (safe action, edge lost, stale answers dropped) on a fake clock; the key's handling by EdgeNode;
and an authenticated lock-step against the real edge server."""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import os
import socket
import stat
import threading
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from edgedrive.deploy import bundle, dataset
from edgedrive.pi import containers, emulator, rootfs
from edgedrive.core.compose import compose_params
from edgedrive.core.config import flatten, from_dict
from edgedrive.edge import auth
from edgedrive.edge import protocol as p
from edgedrive.sim.episodes import EpisodeAborted
from edgedrive.evaluate.edge_node import GUEST_KEYS, EdgeNode, client_for, link_key
from edgedrive.evaluate.pil import (
    SAFE_ACTION,
    EdgeLost,
    PilFailed,
    drive_realtime,
    median_ms,
    pil_stage,
    run_pil,
    summarise_latency,
)
from edgedrive.evaluate.pil_client import EdgeAuthFailed, EdgeBusy, EdgeClient, EdgeDead, EdgeMismatch, Reply
from edgedrive.sim.env import OUTCOMES
from edgedrive.core.stage import StageError
from conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
PIXELS = np.zeros((80, 160, 3), np.uint8)
NAV = np.zeros(5, np.float32)
INFO = {"protocol_version": p.VERSION, "encoder_sha256": "e" * 64, "actor_sha256": "a" * 64,
        "image_shape": [80, 160, 3], "nav_dim": 5, "sigma": 0.2, "deterministic": True, "machine": "fake"}


# ---- a scripted fake edge ------------------------------------------------------------------------
class FakeEdge:
    """An edge on a loopback socket whose behaviour is ``script(edge)``, run in a thread for one client.
    ``key``: the key it holds (None: it answers like a server without one). ``received`` lists the
    message types it got."""

    def __init__(self, script, *, key: bytes | None = None, info: dict | None = None, port: int = 0) -> None:
        self.script, self.key = script, key
        self.info = {**INFO, **(info or {})}
        self.listener = socket.create_server(("127.0.0.1", port))
        self.port = self.listener.getsockname()[1]
        self.session: auth.Session | None = None
        self.received: list[str] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.conn, _ = self.listener.accept()
            with self.conn:
                self.script(self)
        except Exception:  # the client hung up on a misbehaving edge: that is the point
            pass
        finally:
            self.listener.close()

    def read(self) -> p.Frame | None:
        frame = p.read_frame(self.conn, deadline=time.monotonic() + 10)
        if frame is None:
            return None
        self.received.append(p.MessageType(frame.header.msg_type).name)
        return self.session.open(frame) if self.session is not None else frame

    def write(self, frame: bytes, *, seal: bool = True) -> None:
        self.conn.sendall(self.session.seal(frame) if self.session is not None and seal else frame)

    def handshake(self, info_text: str | None = None) -> None:
        """The edge's side of the handshake; ``info_text``: the (last) READY's payload instead of the info."""
        seq, text = p.decode_hello(self.read())
        if self.key is None:
            self.write(p.encode_ready(seq, info_text or json.dumps({**self.info, "auth": None})))
            return
        client_nonce = auth.parse_nonce(text, "client_nonce")
        server_nonce = auth.new_nonce()
        session = auth.session_key(self.key, client_nonce, server_nonce)
        self.write(p.encode_ready(seq, auth.challenge_payload(server_nonce, session)))
        self.session = auth.Session(session, "edge")
        seq, _ = p.decode_hello(self.read())
        self.write(p.encode_ready(seq, info_text or json.dumps({**self.info, "auth": auth.SCHEME,
                                                                "key_id": auth.key_id(self.key)})))

    def observation(self) -> p.Frame:
        frame = self.read()
        assert frame is not None and frame.header.msg_type == p.MessageType.OBSERVATION
        return frame

    def answer(self, *, seq: int | None = None, compute_s: float | None = None, policy=None) -> int:
        """Answer the next observation: [0.5, 0.1], or ``policy(nav)``, reporting ``compute_s`` or, by
        default, the time it took from the observation read to the reply encoded, as the real server
        does (a fixed figure can exceed a loopback round trip of tens of microseconds)."""
        frame = self.observation()
        start = time.perf_counter()
        action = np.array([0.5, 0.1], np.float32)
        if policy is not None:
            action = policy(p.decode_observation(frame, pixels_shape=(80, 160, 3), nav_len=5)[2])
        if compute_s is None:
            compute_s = time.perf_counter() - start
        self.write(p.encode_action(frame.header.seq if seq is None else seq, action, compute_s, action))
        return frame.header.seq

    def until_closed(self) -> None:
        while self.read() is not None:
            pass


def lane_keeper(nav: np.ndarray) -> np.ndarray:
    """Keeps the route lane at about 22 km/h from the nav features (speed, lane offset, heading error)."""
    speed, _, _, offset, heading = nav
    return np.tanh([0.4 * (22 / 3.6 - speed), -0.3 * offset - 1.5 * heading]).astype(np.float32)


def _client(edge: FakeEdge, key: bytes | None = KEY, reply_timeout_s: float = 5.0, **kwargs) -> EdgeClient:
    return EdgeClient("127.0.0.1", edge.port, 5.0, reply_timeout_s, key=key, **kwargs)


# ---- the handshake -------------------------------------------------------------------------------
def test_authenticated_handshake_then_sealed_lockstep():
    def script(edge):
        edge.handshake()
        edge.answer()
        edge.answer()
        edge.until_closed()

    edge = FakeEdge(script, key=KEY)
    with _client(edge, expected={"encoder_sha256": "e" * 64, "actor_sha256": "a" * 64}) as client:
        assert client.info["machine"] == "fake" and client.info["key_id"] == auth.key_id(KEY)
        for _ in range(2):
            action, mean, timings = client.request(PIXELS, NAV)
            np.testing.assert_array_equal(action, np.array([0.5, 0.1], np.float32))
            assert 0 <= timings["edge_compute"] <= timings["round_trip"] and timings["comm"] >= 0
    edge.thread.join(5)
    assert edge.received == ["HELLO", "HELLO", "OBSERVATION", "OBSERVATION"]


def test_unauthenticated_link_still_says_hello_and_reads_the_models():
    def script(edge):
        edge.handshake()
        edge.answer()
        edge.until_closed()

    edge = FakeEdge(script)
    with _client(edge, key=None) as client:
        assert client.info["auth"] is None and client.session is None
        client.request(PIXELS, NAV)
    edge.thread.join(5)
    assert edge.received == ["HELLO", "OBSERVATION"]


def test_an_edge_without_the_key_is_refused_before_driving():
    edge = FakeEdge(lambda e: (e.handshake(), e.until_closed()))
    with pytest.raises(EdgeAuthFailed, match=r"answered without authentication .*is this the edge\?"):
        _client(edge).connect()
    edge.thread.join(5)
    assert edge.received == ["HELLO"]  # never an observation


def test_an_edge_with_another_key_fails_its_proof():
    edge = FakeEdge(lambda e: (e.handshake(), e.until_closed()), key=OTHER_KEY)
    with pytest.raises(EdgeAuthFailed, match=r"proof does not match.*is this the edge"):
        _client(edge).connect()
    edge.thread.join(5)
    assert edge.received == ["HELLO"]


def test_a_client_without_the_key_is_told_what_to_set():
    def script(edge):
        seq, text = p.decode_hello(edge.read())
        try:
            auth.parse_nonce(text, "client_nonce")
        except p.AuthFailed as exc:
            edge.write(p.encode_error(seq, p.ErrorCode.AUTH_FAILED, str(exc)))

    with pytest.raises(EdgeAuthFailed, match=r"refused the link \(AUTH_FAILED: .*edge.key_file"):
        _client(FakeEdge(script, key=KEY), key=None).connect()


NESTED = '{"auth": ' + "[" * 1000 + "]" * 1000 + "}"  # json.loads: RecursionError


@pytest.mark.parametrize("where, key", [("challenge", KEY), ("sealed_info", KEY), ("plain_info", None)])
def test_a_ready_nested_deep_is_a_link_error_with_its_reason(where, key):
    """A RecursionError escaped connect() (the PIL stage then recorded a generic failure, not the link's)."""
    def script(edge):
        if where == "challenge":
            seq, _ = p.decode_hello(edge.read())
            edge.write(p.encode_ready(seq, NESTED))
        else:
            edge.handshake(info_text=NESTED)
        edge.until_closed()

    edge = FakeEdge(script, key=key)
    with pytest.raises(EdgeDead, match=r"its READY is nested 1001 deep, deeper than the 16 levels accepted: "
                                       r"refusing the link"):
        _client(edge, key=key).connect()
    edge.thread.join(5)
    assert "OBSERVATION" not in edge.received


def test_wrong_model_hashes_are_refused_naming_both():
    edge = FakeEdge(lambda e: (e.handshake(), e.until_closed()), key=KEY)
    expected = {"encoder_sha256": "f" * 64, "actor_sha256": "a" * 64}
    with pytest.raises(EdgeMismatch, match=rf"encoder_sha256 {'e' * 64} on the edge, {'f' * 64} in the bundle"):
        _client(edge, expected=expected).connect()
    edge.thread.join(5)
    assert "OBSERVATION" not in edge.received


def test_busy_edge_is_a_clear_error():
    def script(edge):
        seq, _ = p.decode_hello(edge.read())
        edge.write(p.encode_error(seq, p.ErrorCode.BUSY, "serving 127.0.0.1:40000"))

    with pytest.raises(EdgeBusy, match=r"edge busy with another client"):
        _client(FakeEdge(script, key=KEY)).connect()


# ---- replies the client refuses ------------------------------------------------------------------
def test_a_trickled_reply_is_bounded_as_a_whole_by_the_reply_timeout():
    """Defect 4: the deadline bounds the whole frame, not each read (1 byte / 0.1 s kept the old client
    waiting for the whole 7 s frame, and it took the action)."""

    def script(edge):
        edge.handshake()
        seq = edge.observation().header.seq
        frame = edge.session.seal(p.encode_action(seq, np.zeros(2, np.float32), 0.0, np.zeros(2, np.float32)))
        for byte in frame:
            edge.conn.sendall(bytes([byte]))
            time.sleep(0.1)

    with _client(FakeEdge(script, key=KEY), reply_timeout_s=1.0) as client:
        client.send(PIXELS, NAV)
        start = time.monotonic()
        with pytest.raises(EdgeDead, match=r"no whole reply within 1 s"):
            client.receive()
        assert time.monotonic() - start < 1.5


@pytest.mark.parametrize("key", [KEY, None], ids=["sealed", "unsealed"])
def test_a_malformed_error_reply_is_edge_dead(key):
    """Defect 5: the ERROR reply is decoded inside the error handling."""

    def script(edge):
        edge.handshake()
        seq = edge.observation().header.seq
        edge.write(p.encode_frame(p.MessageType.ERROR, seq, b"\x07"))  # 1 byte: no room for the code
        edge.until_closed()

    with _client(FakeEdge(script, key=key), key=key) as client:
        with pytest.raises(EdgeDead, match=r"sent a malformed ERROR reply: .*at least 2"):
            client.request(PIXELS, NAV)


def test_an_error_reply_names_its_code():
    def script(edge):
        edge.handshake()
        seq = edge.observation().header.seq
        edge.write(p.encode_error(seq, p.ErrorCode.INTERNAL, "the models failed"))
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY)) as client:
        with pytest.raises(EdgeDead, match=r"answered seq 3 with error INTERNAL: the models failed"):
            client.request(PIXELS, NAV)


@pytest.mark.parametrize(("compute_s", "message"), [
    (1e300, r"reported compute time 1e\+300 s for a .* s round trip"),
    (-0.5, r"compute_s must be >= 0"),
])
def test_a_compute_time_outside_the_round_trip_is_refused(compute_s, message):
    def script(edge):
        edge.handshake()
        edge.answer(compute_s=compute_s)
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY)) as client:
        with pytest.raises(EdgeDead, match=message):
            client.request(PIXELS, NAV)


SAMPLING = {"deterministic": False, "sigma": 0.2}  # the edge samples mean + 0.2·N(0, 1): 8 σ = 1.6


@pytest.mark.parametrize("info, action, mean, refused", [
    ({}, [1e30, 0.0], [0.5, 0.1], r"action \[1e\+30, 0\] lies outside the action space \[-1, 1\] per dimension "
                                   r"\(the edge is deterministic\)"),
    ({}, [0.0, -1e30], None, r"action \[0, -1e\+30\] lies outside the action space"),
    ({}, [1.5, 0.0], [1.5, 0.0], r"mean \[1\.5, 0\] lies outside the action space \[-1, 1\] per dimension"),
    (SAMPLING, [0.9, 2.7], [0.9, 1.0], r"action \[0\.9, 2\.7\] lies outside the action space \[-1, 1\] per "
                                        r"dimension widened by 8 σ = 1\.6 of the edge's sampling noise"),
    (SAMPLING, [1e30, 0.0], [1.0, 0.0], r"action \[1e\+30, 0\] .* widened by 8 σ = 1\.6"),
    ({}, [float("nan"), 0.0], [0.5, 0.1], r"action must be finite"),  # refused by decode_action, as before
    ({}, [1.0, -1.0], [1.0, -1.0], None),  # the space's own bounds
    (SAMPLING, [2.5, -2.5], [1.0, -1.0], None),  # a sampled action the simulator clips: not the edge's fault
])
def test_an_action_outside_the_action_space_is_refused(info, action, mean, refused):
    """A sealed action of 1e30 went through to the simulator; the client now holds the action to the
    action space (widened by the edge's reported sampling noise) and the mean to the space itself."""
    def script(edge):
        edge.handshake()
        seq = edge.observation().header.seq
        edge.write(p.encode_action(seq, np.array(action, np.float32), 0.0,
                                   None if mean is None else np.array(mean, np.float32)))
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY, info=info)) as client:
        if refused is None:
            got, _, _ = client.request(PIXELS, NAV)
            np.testing.assert_array_equal(got, np.array(action, np.float32))
        else:
            with pytest.raises(EdgeDead, match=r"sent a bad action: " + refused):
                client.request(PIXELS, NAV)


@pytest.mark.parametrize("info", [{"deterministic": False, "sigma": "0.2"}, {"deterministic": False, "sigma": -1},
                                  {"deterministic": False, "sigma": float("inf")}, {"deterministic": None}])
def test_a_ready_without_a_usable_sampling_noise_is_refused(info):
    edge = FakeEdge(lambda e: (e.handshake(), e.until_closed()), key=KEY, info=info)
    with pytest.raises(EdgeDead, match=r"its READY reports deterministic .* and sigma .*: expected true or false"):
        _client(edge).connect()


def test_action_bounds_default_to_the_envs_action_space_and_are_checked():
    from edgedrive.sim.env import DriveEnv

    env = DriveEnv(from_dict(copy.deepcopy(_smoke())).env, training=False)
    try:
        low, high = env.action_space.low, env.action_space.high
    finally:
        env.close()
    client = EdgeClient("127.0.0.1", 1, 1.0, 1.0)
    np.testing.assert_array_equal(client.action_low, low)
    np.testing.assert_array_equal(client.action_high, high)
    assert EdgeClient("127.0.0.1", 1, 1.0, 1.0, action_bounds=([-2, 0], [2, 0.5])).action_high.tolist() == [2, 0.5]
    for bad in [([0, 0, 0], [1, 1, 1]), ([1, 1], [0, 0]), ([float("nan"), 0], [1, 1])]:
        with pytest.raises(ValueError, match="action_bounds must be"):
            EdgeClient("127.0.0.1", 1, 1.0, 1.0, action_bounds=bad)


def test_a_reply_to_a_seq_never_sent_is_refused():
    def script(edge):
        edge.handshake()
        asked = edge.observation().header.seq
        edge.write(p.encode_action(asked + 5, np.zeros(2, np.float32), 0.0))
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY)) as client:
        seq, _ = client.send(PIXELS, NAV)
        with pytest.raises(EdgeDead, match=rf"answered seq {seq + 5}, which is not in flight \(in flight: {seq}\)"):
            client.receive()


def test_a_second_reply_to_the_same_request_is_refused():
    def script(edge):
        edge.handshake()
        asked = edge.answer()
        edge.write(p.encode_action(asked, np.zeros(2, np.float32), 0.0))
        edge.until_closed()

    with _client(FakeEdge(script), key=None) as client:
        seq, _ = client.send(PIXELS, NAV)
        client.receive()
        with pytest.raises(EdgeDead, match=rf"answered seq {seq}, which is not in flight \(in flight: none\)"):
            client.receive()


def test_an_altered_reply_is_refused():
    def script(edge):
        edge.handshake()
        seq = edge.observation().header.seq
        sealed = bytearray(edge.session.seal(p.encode_action(seq, np.zeros(2, np.float32), 0.0)))
        sealed[-1] ^= 1
        edge.write(bytes(sealed), seal=False)
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY)) as client:
        with pytest.raises(EdgeAuthFailed, match=r"bad MAC"):
            client.request(PIXELS, NAV)


def test_an_unsealed_reply_is_not_taken_and_the_reply_timeout_ends_the_wait():
    def script(edge):
        edge.handshake()
        seq = edge.observation().header.seq
        edge.write(p.encode_action(seq, np.zeros(2, np.float32), 0.0), seal=False)
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY), reply_timeout_s=0.5) as client:
        with pytest.raises(EdgeDead, match=r"no whole reply within 0.5 s .*1 unsealed frame\(s\) arrived and were "
                                           r"not believed, the last an unsealed ACTION seq 3"):
            client.request(PIXELS, NAV)
        assert client.unsealed_dropped == 1


# ---- unsealed frames after the handshake: never believed ---------------------------------------------
INJECTED = {  # what anyone on the path can put into the stream: no seal, as the edge's refusals before one exists
    "busy": p.encode_error(0, p.ErrorCode.BUSY, "the edge serves another client (one at a time)"),
    "auth_failed": p.encode_error(3, p.ErrorCode.AUTH_FAILED, "HELLO seq 3: bad MAC"),
    "internal": p.encode_error(3, p.ErrorCode.INTERNAL, "edge could not compute an action"),
    "action": p.encode_action(3, np.array([1.0, -1.0], np.float32), 0.0, np.array([1.0, -1.0], np.float32)),
    "unknown_type": p.encode_frame(99, 3, b"not a reply"),
}


@pytest.mark.parametrize("injected", INJECTED)
def test_an_unsealed_frame_injected_after_the_handshake_is_dropped_and_the_sealed_reply_taken(injected):
    """An unsealed BUSY (or AUTH_FAILED) after the handshake ended the run (EdgeBusy); an unsealed
    ACTION ended it too. None of them is believed now: the edge's sealed reply is what is applied."""
    def script(edge):
        edge.handshake()
        for _ in range(2):
            frame = edge.observation()
            edge.write(INJECTED[injected], seal=False)
            edge.write(p.encode_action(frame.header.seq, np.array([0.5, 0.1], np.float32), 0.0))
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY)) as client:
        for _ in range(2):
            action, _, _ = client.request(PIXELS, NAV)
            np.testing.assert_array_equal(action, np.array([0.5, 0.1], np.float32))
        assert client.unsealed_dropped == 2


@pytest.mark.parametrize("injected", ["busy", "unknown_type"])
def test_ready_does_not_take_an_unsealed_frame_for_a_reply(injected):
    """Real-time mode asks ready() whether a reply has begun: an injected unsealed BUSY is no reply."""
    def script(edge):
        edge.handshake()
        frame = edge.observation()
        edge.write(INJECTED[injected], seal=False)
        time.sleep(0.4)
        edge.write(p.encode_action(frame.header.seq, np.array([0.5, 0.1], np.float32), 0.0))
        edge.until_closed()

    with _client(FakeEdge(script, key=KEY)) as client:
        seq, _ = client.send(PIXELS, NAV)
        assert not client.ready(0.2)  # the BUSY came and was dropped; the reply has not begun
        assert client.unsealed_dropped == 1
        assert client.ready(5.0)
        assert client.receive()[0] == seq


def test_an_unsealed_busy_in_real_time_is_a_silent_edge_safe_action_then_lost():
    """On a real socket, real clock: the edge answers twice, then only an unsealed BUSY comes. The client's
    fault handling applies as to any silence: the safe action, then edge_lost (it was EdgeBusy at once)."""
    def script(edge):
        edge.handshake()
        for _ in range(2):
            edge.answer()
        edge.observation()
        edge.write(INJECTED["busy"], seal=False)
        edge.until_closed()

    env = FakeEnv(100)
    with _client(FakeEdge(script, key=KEY)) as client:
        with pytest.raises(EdgeLost, match=r"no answer for 0\.\d s \(pil.abort_after_s = 0.6\)") as info:
            drive_realtime(env, client, 20.0, seed=0, safe_after_s=0.2, abort_after_s=0.6)
        assert client.unsealed_dropped == 1
    summary = info.value.summary
    assert summary["outcome"] == "edge_lost" and summary["safe_steps"] >= 1
    assert any(np.array_equal(a, SAFE_ACTION) for a in env.applied)


def test_the_edges_unsealed_refusal_before_its_close_is_named_in_the_reason():
    """The real edge refuses a frame it cannot authenticate unsealed, then closes: not believed, not lost."""
    def script(edge):
        edge.handshake()
        edge.observation()
        edge.write(p.encode_error(3, p.ErrorCode.AUTH_FAILED, "OBSERVATION seq 3: bad MAC"), seal=False)

    with _client(FakeEdge(script, key=KEY)) as client:
        with pytest.raises(EdgeDead, match=r"closed the connection.*not believed, the last an unsealed ERROR "
                                           r"AUTH_FAILED: 'OBSERVATION seq 3: bad MAC' seq 3") as info:
            client.request(PIXELS, NAV)
        assert not isinstance(info.value, (EdgeBusy, EdgeAuthFailed))


# ---- the real-time watchdog on a fake clock ------------------------------------------------------
class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def action_for(seq: int) -> np.ndarray:
    return np.array([0.5, seq / 1000], np.float32)


class ScriptedEdge:
    """drive_realtime's side of a client: the reply to a request sent at t arrives at reply_at(t) (None:
    never); answers carry action_for(seq). Refuses a second request in flight."""

    name = "edge node scripted"

    def __init__(self, clock: Clock, reply_at) -> None:
        self.clock, self.reply_at = clock, reply_at
        self.pending: tuple[int, float, float | None] | None = None
        self.seq = 0
        self.sent: list[float] = []

    def send(self, pixels, nav):
        assert self.pending is None, "two requests in flight"
        self.seq += 1
        self.pending = (self.seq, self.clock.now, self.reply_at(self.clock.now))
        self.sent.append(self.clock.now)
        return self.seq, 0.0

    def ready(self, timeout_s: float) -> bool:
        timeout_s = max(timeout_s, 0.0)
        if self.pending is not None and self.pending[2] is not None and self.pending[2] <= self.clock.now + timeout_s:
            self.clock.now = max(self.clock.now, self.pending[2])
            return True
        self.clock.now += timeout_s
        return False

    def receive(self, timeout_s: float | None = None):
        assert self.pending is not None and self.pending[2] is not None and self.pending[2] <= self.clock.now
        seq, sent, _ = self.pending
        self.pending = None
        return seq, Reply(action_for(seq), None, 1e-4, self.clock.now - sent)


class FakeEnv:
    """1 m per step whatever the action; records the actions applied; ends after ``steps`` steps."""

    cfg = SimpleNamespace(policy_frequency=4)

    def __init__(self, steps: int) -> None:
        self.steps = steps

    def reset(self, seed, options=None):
        self.applied: list[np.ndarray] = []
        return self._obs(), self._info("running")

    def step(self, action):
        self.applied.append(np.array(action, np.float32))
        done = len(self.applied) >= self.steps
        return self._obs(), 1.0, False, done, self._info("step_limit" if done else "running")

    @staticmethod
    def _obs():
        return {"pixels": np.zeros((2, 2, 3), np.uint8), "nav": np.zeros(5, np.float32)}

    def _info(self, outcome):
        return {"route_distance": np.float64(len(self.applied)) if hasattr(self, "applied") else 0.0,
                "speed_kmh": 20.0, "outcome": OUTCOMES.index(outcome), "route_complete": 0.0}


# 4 Hz and 1/64 s answers: every instant is a binary fraction, so the fake clock's sums are exact
HZ, FAST, SAFE_AFTER = 4.0, 1 / 64, 0.5


def _drive(env, edge, clock, abort_after_s=10.0):
    return drive_realtime(env, edge, HZ, seed=0, safe_after_s=SAFE_AFTER, abort_after_s=abort_after_s,
                          clock=clock, sleep=clock.sleep)


def test_a_fast_edge_steers_every_tick_with_the_answer_to_that_tick():
    clock, env = Clock(), FakeEnv(8)
    episode = _drive(env, ScriptedEdge(clock, lambda t: t + FAST), clock)
    np.testing.assert_array_equal(env.applied, [action_for(k + 1) for k in range(8)])
    s = episode.summary
    assert s["deadline_misses"] == s["safe_steps"] == s["stale_replies"] == 0 and s["blind_distance_m"] == 0
    assert np.isnan(s["first_safe_after_s"]) and len(episode.timings["round_trip"]) == 8
    assert "round_trip_s" not in episode.arrays  # measured: kept apart from the episode's data


def test_a_stalled_edge_gets_the_safe_action_then_drives_again():
    """The edge frozen in [1, 2) s: the last fresh action held for < safe_after, then the safe action;
    the answer that lands after the stall is stale (asked 4 ticks ago), dropped and asked again."""
    clock, env = Clock(), FakeEnv(12)
    edge = ScriptedEdge(clock, lambda t: (2.0 if 1.0 - FAST < t < 2.0 else t) + FAST)
    s = _drive(env, edge, clock).summary
    np.testing.assert_array_equal(env.applied[3], action_for(4))  # tick 3: fresh
    np.testing.assert_array_equal(env.applied[4], action_for(4))  # tick 4: 0.48 s blind, held
    np.testing.assert_array_equal(env.applied[5:8], [SAFE_ACTION] * 3)  # from 0.73 s blind: brake, straight
    np.testing.assert_array_equal(env.applied[8], action_for(6))  # seq 5 (asked at tick 4) dropped
    assert not any(np.array_equal(a, action_for(5)) for a in env.applied)
    assert s["deadline_misses"] == 4 and s["safe_steps"] == 3 and s["stale_replies"] == 1
    assert s["first_safe_after_s"] == 1.5 - (0.75 + FAST) and s["blind_distance_m"] == 4.0
    assert edge.sent[5] == 2.0 + FAST  # the current observation asked the moment the stale answer landed


def test_a_late_answer_is_dropped_not_applied_a_tick_late():
    """Every answer lands 1.25 ticks after its request: the old loop applied each one tick late; now none
    is applied (the car waits, then brakes) and each stale answer is followed at once by the current
    observation, so one request is in flight at a time."""
    clock, env = Clock(), FakeEnv(8)
    edge = ScriptedEdge(clock, lambda t: t + 1.25 / HZ)
    s = _drive(env, edge, clock).summary
    np.testing.assert_array_equal(env.applied[0], [0, 0])  # before any answer: no throttle, straight
    np.testing.assert_array_equal(env.applied[1:], [SAFE_ACTION] * 7)
    assert s["safe_steps"] == 7 and s["deadline_misses"] == 8 and s["stale_replies"] >= 6
    assert edge.sent[:4] == [0.0, 0.3125, 0.625, 0.9375]


def test_an_edge_silent_for_abort_after_is_lost_with_the_episode_so_far():
    clock, env = Clock(), FakeEnv(50)
    edge = ScriptedEdge(clock, lambda t: t + FAST if t < 0.5 else None)  # never answers from tick 2 on
    with pytest.raises(EdgeLost, match=r"no answer for 1\.0 s \(pil.abort_after_s = 1\)") as info:
        _drive(env, edge, clock, abort_after_s=1.0)
    assert info.value.steps == len(env.applied) == 5  # 2 fresh, 1 held, 2 safe, then lost at 1.5 s
    assert info.value.summary["outcome"] == "edge_lost" and info.value.summary["safe_steps"] == 2


def test_an_edge_silent_at_the_episodes_end_is_lost_and_the_episode_keeps_its_outcome():
    """The episode ends with a request in flight: its answer is awaited (so the link stays in sync for
    the next episode) for what is left of abort_after_s, no longer."""
    clock, env = Clock(), FakeEnv(3)
    edge = ScriptedEdge(clock, lambda t: t + FAST if t < 0.5 else None)
    with pytest.raises(EdgeLost, match=r"lost after the episode ended: no answer for 1\.0 s") as info:
        _drive(env, edge, clock, abort_after_s=1.0)
    assert info.value.summary["outcome"] == "step_limit" and info.value.summary["edge_lost"] == 1
    assert clock.now == 0.5 + 1.0  # the last request went out at tick 2


def test_edge_failures_in_realtime_mode_keep_the_steps():
    class Dying(ScriptedEdge):
        def receive(self, timeout_s=None):
            if self.seq == 3:
                raise EdgeDead("edge node scripted sent a malformed ERROR reply")
            return super().receive(timeout_s)

    clock = Clock()
    with pytest.raises(EpisodeAborted, match="malformed ERROR") as info:
        _drive(FakeEnv(10), Dying(clock, lambda t: t + FAST), clock)
    assert info.value.steps == 2


def test_latency_summaries_of_no_replies_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert summarise_latency({"round_trip": np.array([])}) == {}
        assert np.isnan(median_ms(np.array([])))
        assert median_ms(np.array([0.001, 0.003])) == pytest.approx(2.0)


# ---- the key in EdgeNode -------------------------------------------------------------------------
def _trivial_bundle(root: Path, precision: str = "int8") -> Path:
    from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save

    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    save(encoder_graph(rng), root / bundle.ENCODER_FILE)
    save(actor_graph(rng), root / bundle.ACTOR_FILE)
    bundle.write_manifest(root, precision, 95, [80, 160, 3], 0.2, {"vae_sha256": "t", "policy_sha256": "t"})
    return root


@functools.cache
def _smoke() -> dict:
    return compose_params(["experiment=smoke"])


def _edge_cfg(**edge):
    return dataclasses.replace(from_dict(copy.deepcopy(_smoke())).edge, **edge)


def test_the_pipelines_own_key_is_created_private_under_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EDGEDRIVE_CACHE", str(tmp_path / "cache"))
    path, key = link_key(_edge_cfg(runtime="rootfs", key_file=""))
    assert path == tmp_path / "cache" / "keys" / "pil.key" and len(key) == auth.KEY_BYTES
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert link_key(_edge_cfg(runtime="host", key_file=""))[1] == key  # kept, not replaced


def test_remote_needs_a_key_file(tmp_path, monkeypatch):
    monkeypatch.setenv("EDGEDRIVE_CACHE", str(tmp_path / "cache"))
    node = EdgeNode(_edge_cfg(runtime="remote", key_file=""), _trivial_bundle(tmp_path / "b"), 0.2, 0, True)
    with pytest.raises(StageError, match=r"runtime=remote needs the key .*set edge.key_file .*does not exist"):
        node.start()
    assert not (tmp_path / "cache" / "keys").exists()  # a new key would be no use: the Pi holds its own
    with pytest.raises(StageError, match=r"edge.key_file .*missing.key does not exist: give a copy"):
        link_key(_edge_cfg(runtime="remote", key_file=str(tmp_path / "missing.key")))
    with pytest.raises(StageError, match=r"edge.key_file .*missing.key does not exist \(leave edge.key_file empty"):
        link_key(_edge_cfg(runtime="rootfs", key_file=str(tmp_path / "missing.key")))
    (tmp_path / "open.key").write_text(KEY.hex() + "\n")
    (tmp_path / "open.key").chmod(0o644)
    with pytest.raises(StageError, match=r"edge.key_file: .*group or others may read"):
        link_key(_edge_cfg(runtime="remote", key_file=str(tmp_path / "open.key")))


@pytest.mark.parametrize("runtime", ["rootfs", "proot", "container"])
def test_the_node_sees_a_private_read_only_copy_of_the_key(tmp_path, monkeypatch, runtime):
    key_file = auth.create_key_file(tmp_path / "secrets" / "pil.key")
    (tmp_path / "secrets" / "other").write_text("not for the edge")
    started = {}

    def popen(self, argv, binds=None, env=None, **kwargs):
        started.update(argv=list(argv), binds=dict(binds))
        for host in binds:  # what the node is given exists while it runs
            assert Path(host).exists()
        started["modes"] = {str(h): stat.S_IMODE(Path(h).stat().st_mode) for h in binds}
        return SimpleNamespace(poll=lambda: 0)

    monkeypatch.setattr(emulator.EmulatedPi, "runtime", property(lambda self: runtime))
    monkeypatch.setattr(emulator.EmulatedPi, "popen", popen)
    monkeypatch.setattr(EdgeNode, "_await_ready", lambda self: 4321)
    node = EdgeNode(_edge_cfg(runtime=runtime, key_file=str(key_file)), _trivial_bundle(tmp_path / "b"), 0.2, 0, True)
    node.start()
    argv, binds = started["argv"], started["binds"]
    assert argv[argv.index("--key-file") + 1] == f"{GUEST_KEYS}/pil.key"
    (copy_host, guest), = [(h, g) for h, g in binds.items() if g.startswith(GUEST_KEYS)]
    copy_dir = Path(copy_host) if runtime != "container" else Path(copy_host).parent
    assert copy_dir != key_file.parent and sorted(os.listdir(copy_dir)) == ["pil.key"]  # nothing else of the folder
    assert auth.load_key(copy_dir / "pil.key") == auth.load_key(key_file)
    assert started["modes"][str(copy_host)] == (0o600 if runtime == "container" else 0o700)
    if runtime == "container":  # the file itself, handed to the image's user (uid 10001)
        assert guest == f"{GUEST_KEYS}/pil.key:secret"
        bind = rootfs.parse_binds({copy_host: guest})
        podman = containers.run_command(_edge_cfg(container_engine="podman"), "img", argv, bind)
        assert f"{copy_host}:{GUEST_KEYS}/pil.key:ro,U" in podman
        docker = containers.run_command(_edge_cfg(container_engine="docker"), "img", argv, bind)
        assert docker[docker.index("--user") + 1] == f"{os.getuid()}:{os.getgid()}"
        assert f"{copy_host}:{GUEST_KEYS}/pil.key:ro" in docker
    else:
        assert guest == GUEST_KEYS  # read-only (parse_binds' default)
    assert node.expected == {"encoder_sha256": bundle.verify_bundle(tmp_path / "b")["files"]["encoder.onnx"]["sha256"],
                             "actor_sha256": bundle.verify_bundle(tmp_path / "b")["files"]["actor.onnx"]["sha256"]}
    assert client_for(node, node.edge).expected == node.expected
    assert node.key.hex() not in " ".join(argv)
    node.stop()
    assert not copy_dir.exists() and key_file.exists()


def test_the_key_path_may_be_logged_never_the_key(tmp_path):
    key_file = auth.create_key_file(tmp_path / "pil.key")
    cfg = from_dict({**_smoke(), "edge": {**_smoke()["edge"], "key_file": str(key_file)}})
    params = " ".join(f"{k}={v}" for k, v in flatten(cfg).items())
    assert f"edge.key_file={key_file}" in params and auth.load_key(key_file).hex() not in params


# ---- run_pil against a fake remote edge ------------------------------------------------------------
def _host_dataset(tmp_path: Path, rows: list[dict]) -> str:
    """An evaluation dataset's index holding just the host's episode rows (what run_pil reads of it)."""
    directory = tmp_path / "data" / "eval"
    directory.mkdir(parents=True)
    (directory / dataset.INDEX).write_text(json.dumps({"format": dataset.INDEX_FORMAT, "episodes": rows}))
    return str(directory)


def _pil_cfg(tmp_path: Path, port: int, **pil):
    onnx = tmp_path / "onnx"
    _trivial_bundle(onnx / "int8")
    (tmp_path / "metrics").mkdir()
    host = _host_dataset(tmp_path, [{"distance_m": 100.0, "reward": 10.0}] * 3)
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")
    cfg = from_dict(copy.deepcopy(_smoke()))
    return dataclasses.replace(
        cfg,
        paths=dataclasses.replace(cfg.paths, onnx=str(onnx), metrics=str(tmp_path / "metrics"), dataset=host),
        edge=dataclasses.replace(cfg.edge, runtime="remote", host="127.0.0.1", port=port, key_file=str(key_file),
                                 reply_timeout_s=5.0, connect_timeout_s=5.0),
        pil=dataclasses.replace(cfg.pil, **{"mode": "realtime", "realtime_hz": 20.0, "episodes": 1, **pil}),
        tracking=dataclasses.replace(cfg.tracking, tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}"),
    )


def _bundle_info(tmp_path: Path) -> dict:
    files = bundle.verify_bundle(tmp_path / "onnx" / "int8")["files"]
    return {"encoder_sha256": files["encoder.onnx"]["sha256"], "actor_sha256": files["actor.onnx"]["sha256"]}


def _malformed_error_after(answers: int):
    def script(edge):
        edge.handshake()
        for _ in range(answers):
            edge.answer()
        seq = edge.observation().header.seq
        edge.write(p.encode_frame(p.MessageType.ERROR, seq, b"\x07"))
        edge.until_closed()
    return script


def _fake_on(tmp_path: Path, script, port: int) -> FakeEdge:
    """A fake remote edge holding the config's key and serving the bundle's models."""
    return FakeEdge(script, key=auth.load_key(tmp_path / "keys" / "pil.key"), info=_bundle_info(tmp_path), port=port)


@pytest.mark.slow  # a real stage run: MLflow's store is created
def test_realtime_pil_fails_with_the_reason_on_a_malformed_error_reply(tmp_path, monkeypatch):
    """Defect 5 end to end: the real-time loop turns it into a recorded stage failure, with MLflow tags."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    port = free_port()
    cfg = _pil_cfg(tmp_path, port)
    _fake_on(tmp_path, _malformed_error_after(3), port)
    with pytest.raises(PilFailed, match=r"episode 0 failed after 3 steps: .*malformed ERROR reply") as info:
        pil_stage(cfg)
    assert info.value.outcome == "edge_dead"
    assert not (tmp_path / "metrics" / "pil.json").exists()
    import mlflow

    client = mlflow.MlflowClient(cfg.tracking.tracking_uri)
    (run,) = client.search_runs([client.get_experiment_by_name(cfg.tracking.experiment).experiment_id],
                                "tags.stage = 'pil'")
    assert run.data.tags["failed_episode"] == "0" and run.data.tags["failed_outcome"] == "edge_dead"
    assert "malformed ERROR reply" in run.data.tags["failure_reason"]
    assert run.data.metrics["pil/failed_after_steps"] == 3.0
    assert run.data.params["edge.key_file"] == cfg.edge.key_file
    key_hex = auth.load_key(cfg.edge.key_file).hex()
    assert all(key_hex not in value for value in run.data.params.values())


def test_an_edge_lost_in_realtime_fails_the_run_with_the_episode_recorded(tmp_path):
    """A lane-keeping edge goes silent after 3 answers at 5 Hz: the last action is held for
    safe_after_ms, then the car brakes (a wide speed band keeps the episode going), then it is lost."""
    port = free_port()
    cfg = _pil_cfg(tmp_path, port, realtime_hz=5.0, abort_after_s=1.0)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, min_speed_kmh=2.0))

    def script(edge):
        edge.handshake()
        for _ in range(3):
            edge.answer(policy=lane_keeper)
        edge.until_closed()  # then silence

    _fake_on(tmp_path, script, port)
    start = time.monotonic()
    with pytest.raises(PilFailed, match=r"lost: no answer for 1\.\d s") as info:
        run_pil(cfg)
    assert time.monotonic() - start < 15
    row = info.value.rows[-1]
    assert info.value.outcome == row["outcome"] == "edge_lost" and row["edge_lost"] == 1, json.dumps(row)
    assert row["steps"] == info.value.steps > row["deadline_misses"] >= 4, json.dumps(row)  # 1 s silent at 5 Hz
    assert row["safe_steps"] >= 2 and row["first_safe_after_s"] >= cfg.pil.safe_after_ms / 1e3, json.dumps(row)


def test_run_pil_fails_with_the_reason_on_an_action_outside_the_action_space(tmp_path):
    """The sealed 1e30 reached the simulator; now the episode fails with the reason, nothing written."""
    port = free_port()
    cfg = _pil_cfg(tmp_path, port, mode="lockstep")

    def script(edge):
        edge.handshake()
        edge.answer()
        seq = edge.observation().header.seq
        edge.write(p.encode_action(seq, np.array([1e30, 0.0], np.float32), 0.0))
        edge.until_closed()

    _fake_on(tmp_path, script, port)
    with pytest.raises(PilFailed, match=r"episode 0 failed after 1 steps: .*lies outside the action space") as info:
        run_pil(cfg)
    assert info.value.outcome == "edge_dead" and not (tmp_path / "metrics" / "pil.json").exists()


def test_run_pil_refuses_an_edge_serving_other_models(tmp_path):
    port = free_port()
    cfg = _pil_cfg(tmp_path, port, mode="lockstep")
    FakeEdge(lambda e: (e.handshake(), e.until_closed()), key=auth.load_key(cfg.edge.key_file),
             info={**_bundle_info(tmp_path), "actor_sha256": "0" * 64}, port=port)
    with pytest.raises(EdgeMismatch, match=r"actor_sha256 0{64} on the edge, [0-9a-f]{64} in the bundle"):
        run_pil(cfg)


# ---- the real edge server ------------------------------------------------------------------------
needs_key_file = pytest.mark.skipif(
    "--key-file" not in (ROOT / "src/edgedrive/edge/server.py").read_text(),
    reason="the edge server does not take --key-file yet")


@needs_key_file
def test_authenticated_lockstep_against_the_real_server(tmp_path, caplog):
    caplog.set_level("DEBUG")
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")
    key = auth.load_key(key_file)
    edge = _edge_cfg(runtime="host", port=0, key_file=str(key_file), connect_timeout_s=60.0, reply_timeout_s=10.0)
    with EdgeNode(edge, _trivial_bundle(tmp_path / "b"), 0.2, 0, True) as node:
        with client_for(node, edge) as client:
            assert client.session is not None and client.info["auth"] == auth.SCHEME
            assert client.info["key_id"] == auth.key_id(key)
            assert {k: client.info[k] for k in node.expected} == node.expected
            for _ in range(3):
                action, mean, t = client.request(PIXELS, NAV)
                assert action.shape == (2,) and 0 < t["edge_compute"] <= t["round_trip"]
            # a second client while the first is served: BUSY
            with pytest.raises(EdgeBusy, match="edge busy with another client"):
                client_for(node, edge).connect()
            # a frozen edge answers nothing until it goes on: stalled far longer than the test waits and
            # resumed by hand, so a busy machine that delays this thread cannot let the timer resume it first
            node.stall(600.0)
            client.send(PIXELS, NAV)
            assert not client.ready(0.5)
            node._resume_timer.cancel()
            node._resume()
            _, reply = client.receive()
            assert reply.round_trip_s >= 0.5
        # one at a time: a client without the key, then one with another key, are refused
        with pytest.raises(EdgeAuthFailed):
            EdgeClient(node.host, node.port, 10.0, 10.0).connect()
        with pytest.raises(EdgeAuthFailed):
            EdgeClient(node.host, node.port, 10.0, 10.0, key=OTHER_KEY).connect()
        assert node.alive()
    assert key.hex() not in caplog.text and key.hex() not in "".join(node._stderr)


def _lane_keeper_bundle(root: Path) -> Path:
    """A bundle whose actor keeps the lane from the nav features alone (tanh of a linear controller on
    speed, lane offset and heading error): it drives the route long enough for a stall to matter."""
    from onnx import TensorProto, helper, numpy_helper

    from edgedrive.bench.trivial_models import LATENT, NAV, encoder_graph, save

    w = np.zeros((LATENT + NAV, 2), np.float32)
    w[LATENT + 0, 0] = -0.4  # throttle: 0.4 per m/s below the target speed
    w[LATENT + 3, 1], w[LATENT + 4, 1] = -0.3, -1.5  # steer against the offset and the heading error
    b = np.array([0.4 * 22 / 3.6, 0.0], np.float32)
    graph = helper.make_graph(
        [helper.make_node("Concat", ["latent", "nav"], ["x"], axis=1), helper.make_node("MatMul", ["x", "w"], ["z"]),
         helper.make_node("Add", ["z", "b"], ["y"]), helper.make_node("Tanh", ["y"], ["mean"])],
        "actor",
        [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["N", LATENT]),
         helper.make_tensor_value_info("nav", TensorProto.FLOAT, ["N", NAV])],
        [helper.make_tensor_value_info("mean", TensorProto.FLOAT, ["N", 2])],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")])
    root.mkdir(parents=True)
    save(encoder_graph(np.random.default_rng(0)), root / bundle.ENCODER_FILE)
    save(graph, root / bundle.ACTOR_FILE)
    bundle.write_manifest(root, "int8", 95, [80, 160, 3], 0.2, {"vae_sha256": "t", "policy_sha256": "t"})
    return root


@needs_key_file
def test_stall_trial_against_the_real_server(tmp_path):
    """The edge process frozen for real (SIGSTOP) 1 s into a 5 Hz episode: the safe action comes after
    safe_after_ms, the answer that lands after SIGCONT is stale and dropped, and the car drives on."""
    from edgedrive.evaluate.pil_realtime import stall_line, stall_trial

    _lane_keeper_bundle(tmp_path / "onnx" / "int8")
    (tmp_path / "metrics").mkdir()
    host = _host_dataset(tmp_path, [{"distance_m": 1.0, "reward": 1.0}])
    cfg = from_dict(copy.deepcopy(_smoke()))
    cfg = dataclasses.replace(
        cfg,
        # a wide speed band: full braking for a few extra steps (a loaded host) must not end the episode
        env=dataclasses.replace(cfg.env, max_steps=25, min_speed_kmh=2.0),
        paths=dataclasses.replace(cfg.paths, onnx=str(tmp_path / "onnx"), metrics=str(tmp_path / "metrics"), dataset=host),
        edge=dataclasses.replace(cfg.edge, runtime="host", port=0, connect_timeout_s=60.0,
                                 key_file=str(auth.create_key_file(tmp_path / "keys" / "pil.key"))),
        pil=dataclasses.replace(cfg.pil, deterministic=True, stall_rate_hz=5.0, stall_after_s=1.0, stall_s=0.7,
                                safe_after_ms=300.0))
    stall = stall_trial(cfg)
    assert stall["stalled"] == 1 and stall["outcome"] == "step_limit" and stall["steps"] == 25, stall
    assert 1 <= stall["safe_steps"] <= 5 and stall["first_safe_after_s"] >= 0.3, stall
    assert stall["stale_replies"] >= 1 and stall["blind_distance_m"] > 0 and stall["deadline_misses"] >= 3, stall
    assert "the safe action" in stall_line(stall)
