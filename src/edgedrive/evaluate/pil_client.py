"""The PIL client: the host's TCP client of the edge server, speaking ``edge.protocol``.

Each observation is serialised and sent to the edge node, which answers with the action and its own
compute time. Per step the client records serialisation, round trip and edge compute; communication =
round trip − edge compute.

The link (``edge.auth``): the client always opens with a HELLO and learns the edge's models from its
READY (JSON read with ``protocol.decode_json``: bounded in size and nesting). With a key (the default)
it first makes the edge prove it holds the same key, and from then on every frame both ways is sealed;
the served models' hashes must be those of the bundle under evaluation. Every reply must arrive whole
within ``edge.reply_timeout_s``, answer the request in flight and report a compute time inside its
round trip; anything else ends the episode (EdgeDead).

Unsealed frames after the handshake are never believed: anyone on the path can send one, so an
unsealed BUSY, AUTH_FAILED or ACTION is dropped (logged, counted in ``unsealed_dropped``) as if it had
not arrived, by ``receive`` and by ``ready`` alike, and the client goes on waiting for the sealed reply.
A reply that then does not come is the link fault it always was: in lock-step EdgeDead at the reply
timeout, in real time the held action, the safe action after ``pil.safe_after_ms`` and the episode lost
after ``pil.abort_after_s`` (``evaluate.pil``). The real edge's own refusal before it closes is unsealed
too, so the last dropped frame is named in the reason of the failure that follows, not lost. During the
handshake an unsealed BUSY or AUTH_FAILED is believed: the edge refuses a client before any seal exists.
"""

from __future__ import annotations

import json
import logging
import math
import select
import socket
import time
from dataclasses import dataclass

import numpy as np

from edgedrive.edge import auth, protocol
from edgedrive.core.stage import StageError

log = logging.getLogger(__name__)

_CLIENT_INFO = json.dumps({"client": "edgedrive.pil"}, separators=(",", ":"))

ACTION_BOUNDS = ((-1.0, -1.0), (1.0, 1.0))
"""The default (low, high) per action dimension: ``DriveEnv.action_space``, Box(-1, 1, (2,)) (throttle,
steer), which a test holds this to; ``run_pil`` passes its environment's own bounds."""
NOISE_SIGMAS = 8.0
"""How far outside the action space a sampled action may lie, in the σ the edge reports in its READY:
the edge sends mean + σ·N(0, 1) unclipped (the simulator clips, as for the host's own sampling), and a
normal draw beyond 8 has odds of about 1e-15. With ``"deterministic": true`` the bound is the space."""


class EdgeUnreachable(StageError):
    """The edge node could not be reached within the configured timeout."""


class EdgeDead(StageError):
    """The edge node stopped answering (closed the connection, timed out or sent an error)."""


class EdgeBusy(EdgeDead):
    """The edge is serving another client (ERROR BUSY)."""


class EdgeAuthFailed(EdgeDead):
    """The edge did not prove it holds the key, refused ours, or sent a frame without a valid seal."""


class EdgeMismatch(EdgeDead):
    """The edge serves other models than the bundle under evaluation."""


@dataclass
class Reply:
    action: np.ndarray
    mean: np.ndarray | None
    compute_s: float
    round_trip_s: float


def _values(values: np.ndarray) -> str:
    """An action's values as an error message prints them."""
    return "[" + ", ".join(f"{float(v):.7g}" for v in values) + "]"


class EdgeClient:
    """A TCP client of the edge server. ``key``: the shared key (None: an unauthenticated link);
    ``expected``: READY info values the edge must report (the bundle's ``encoder_sha256`` and
    ``actor_sha256``); ``action_bounds``: (low, high) per action dimension, the action space (default
    ``ACTION_BOUNDS``). After ``connect()``, ``info`` is the edge's READY info.

    An ACTION is refused (EdgeDead) when its mean lies outside the action space or its action outside
    the space widened by ``NOISE_SIGMAS`` of the σ the edge reports (by nothing when it reports
    deterministic); NaN and infinity are refused by ``protocol.decode_action`` already."""

    def __init__(self, host: str, port: int, connect_timeout_s: float, reply_timeout_s: float, *,
                 key: bytes | None = None, expected: dict[str, str] | None = None,
                 action_bounds=ACTION_BOUNDS) -> None:
        low, high = (np.asarray(b, np.float64).reshape(-1) for b in action_bounds)
        if low.shape != (protocol.ACTION_DIM,) or high.shape != low.shape or not (
                np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()):
            raise ValueError(f"action_bounds must be (low, high) of {protocol.ACTION_DIM} finite numbers each, "
                             f"low <= high; got {action_bounds!r}")
        self.action_low, self.action_high = low, high
        self.action_noise = 0.0  # how far a sampled action may lie outside the space: set by connect()
        self.host, self.port = host, port
        self.connect_timeout_s, self.reply_timeout_s = connect_timeout_s, reply_timeout_s
        self._key = key
        self.expected = dict(expected or {})
        self.sock: socket.socket | None = None
        self.session: auth.Session | None = None
        self.info: dict = {}
        self.seq = 0
        self._sent_at: dict[int, float] = {}
        self._established = False  # with a key: the sealed READY (handshake step 4) was opened
        self.unsealed_dropped = 0  # unsealed frames that arrived after the handshake: not believed
        self._dropped = ""  # the last of them, for the reason of a failure that follows

    @property
    def name(self) -> str:
        return f"edge node {self.host}:{self.port}"

    def connect(self) -> None:
        """TCP connect, the handshake, the models check; EdgeDead (or a subclass) when any fails."""
        self.sock = self._open()
        try:
            self.info = self._handshake()
            self._check_models()
            self.action_noise = self._sampling_noise()
        except BaseException:
            self.close()
            raise
        log.info("%s ready: %s", self.name,
                 {k: self.info.get(k) for k in ("machine", "auth", "key_id", "encoder_sha256", "actor_sha256")})

    def _open(self) -> socket.socket:
        deadline = time.monotonic() + self.connect_timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=max(deadline - time.monotonic(), 0.05))
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(self.reply_timeout_s)
                return sock
            except OSError as exc:
                last = exc
                time.sleep(0.05)
        raise EdgeUnreachable(
            f"edge node {self.host}:{self.port} not reachable within {self.connect_timeout_s:g} s: {last}"
        )

    def _handshake(self) -> dict:
        """HELLO → READY, or with a key the four frames of ``edge.auth``; the edge's info."""
        if self._key is None:
            info = self._info(self._ask_ready(_CLIENT_INFO))
            if "server_nonce" in info:
                raise EdgeAuthFailed(f"{self.name} wants an authenticated link: give the client its key (edge.key_file)")
            return info
        client_nonce = auth.new_nonce()
        challenge = self._ask_ready(auth.hello_payload(client_nonce))
        if self._info(challenge).get("auth") is None:
            raise EdgeAuthFailed(f"{self.name} answered without authentication (\"auth\": null): is this the edge? "
                                 "It holds no key (start its server with --key-file); refusing to drive with it")
        try:
            server_nonce = auth.parse_nonce(challenge, "server_nonce")
            session_key = auth.session_key(self._key, client_nonce, server_nonce)
            auth.check_edge_proof(challenge, session_key)
        except protocol.AuthFailed as exc:
            raise EdgeAuthFailed(f"{self.name}: {exc}: is this the edge, and does it hold the key of edge.key_file? "
                                 "Refusing to drive with it") from None
        self.session = auth.Session(session_key, "client")
        info = self._info(self._ask_ready(_CLIENT_INFO))
        self._established = True  # from now on only sealed frames are believed
        return info

    def _ask_ready(self, text: str) -> str:
        self.seq += 1
        self._write(self._sealed(protocol.encode_hello(self.seq, text)))
        frame, _ = self._read_reply("READY")
        try:
            return protocol.decode_ready(frame)[1]
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"{self.name} answered HELLO with a bad READY: {exc}") from None

    def _info(self, text: str) -> dict:
        """A READY's JSON object, parsed bounded (``protocol.decode_json``); EdgeDead with the reason else."""
        try:
            info = protocol.decode_json(text, "its READY")
        except protocol.BadJson as exc:
            raise EdgeDead(f"{self.name}: {exc}: refusing the link") from None
        if not isinstance(info, dict):
            raise EdgeDead(f"{self.name}: its READY is not a JSON object: {text[:200]!r}")
        return info

    def _check_models(self) -> None:
        wrong = [f"{k} {self.info.get(k)} on the edge, {v} in the bundle" for k, v in self.expected.items()
                 if self.info.get(k) != v]
        if wrong:
            raise EdgeMismatch(f"{self.name} serves other models than the bundle under evaluation: " + "; ".join(wrong))

    def _sampling_noise(self) -> float:
        """How far outside the action space the edge's actions may lie: ``NOISE_SIGMAS`` of the σ its
        READY reports, 0 when it reports ``"deterministic": true``; EdgeDead when they are malformed."""
        deterministic, sigma = self.info.get("deterministic"), self.info.get("sigma")
        if deterministic is True:
            return 0.0
        if (deterministic is not False or isinstance(sigma, bool) or not isinstance(sigma, (int, float))
                or not math.isfinite(sigma) or sigma < 0):
            raise EdgeDead(f"{self.name}: its READY reports deterministic {deterministic!r} and sigma {sigma!r}: "
                           "expected true or false, and a finite number >= 0")
        return NOISE_SIGMAS * float(sigma)

    def _check_action(self, action: np.ndarray, mean: np.ndarray | None) -> None:
        """ValueOutOfRange unless the mean lies in the action space and the action in the space widened
        by ``action_noise`` (both finite already: decode_action)."""
        low, high, noise = self.action_low, self.action_high, self.action_noise
        if mean is not None and not ((mean >= low) & (mean <= high)).all():
            raise protocol.ValueOutOfRange(f"mean {_values(mean)} lies outside the action space {self._space()}")
        if not ((action >= low - noise) & (action <= high + noise)).all():
            widened = (f" widened by {NOISE_SIGMAS:g} σ = {noise:g} of the edge's sampling noise" if noise
                       else " (the edge is deterministic)")
            raise protocol.ValueOutOfRange(f"action {_values(action)} lies outside the action space "
                                           f"{self._space()}{widened}")

    def _space(self) -> str:
        """The action space as an error message names it (built only when one is raised)."""
        low, high = self.action_low, self.action_high
        return (f"[{low[0]:g}, {high[0]:g}] per dimension" if len(set(low)) == 1 and len(set(high)) == 1
                else f"low {low.tolist()} high {high.tolist()}")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __enter__(self) -> "EdgeClient":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- frames --------------------------------------------------------------------------------
    def _sealed(self, frame: bytes) -> bytes:
        return self.session.seal(frame) if self.session is not None else frame

    def _write(self, frame: bytes) -> None:
        assert self.sock is not None, "connect() first"
        try:
            self.sock.settimeout(self.reply_timeout_s)
            self.sock.sendall(frame)
        except OSError as exc:
            raise EdgeDead(f"{self.name}: send failed: {exc}") from None

    def _read_frame(self, what: str, timeout: float, deadline: float) -> tuple[protocol.Frame | None, float]:
        """The next frame as read, whole by ``deadline`` (time.monotonic), and when it was fully received
        (time.perf_counter); EdgeDead when it is not (with what was dropped before, if anything). After
        the handshake a frame of an unknown message type (no reply the edge sends; the stream is intact)
        is dropped: None."""
        try:
            frame = protocol.read_frame(self.sock, deadline=deadline)
        except protocol.UnknownMessageType as exc:
            if not self._established:
                raise EdgeDead(f"{self.name} sent a malformed {what}: {exc}") from None
            self._drop(f"a frame of unknown message type ({exc})", exc.seq)
            return None, time.perf_counter()
        except TimeoutError as exc:
            raise EdgeDead(f"{self.name}: no whole {what} within {timeout:g} s ({exc}){self._dropped}") from None
        except OSError as exc:  # ConnectionClosed included
            raise EdgeDead(f"{self.name} closed the connection mid-{what}: {exc}{self._dropped}") from None
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"{self.name} sent a malformed {what}: {exc}") from None
        received = time.perf_counter()
        if frame is None:
            raise EdgeDead(f"{self.name} closed the connection{self._dropped}")
        return frame, received

    def _read_reply(self, what: str, timeout_s: float | None = None) -> tuple[protocol.Frame, float]:
        """The next frame, whole within the timeout (however its bytes trickle in) and opened; an ERROR
        reply raises. After the handshake an unsealed frame is dropped, not believed, and the wait goes
        on within the same timeout. Returns the frame and when it was fully received (time.perf_counter)."""
        assert self.sock is not None, "connect() first"
        timeout = self.reply_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            frame, received = self._read_frame(what, timeout, deadline)
            if frame is None:
                continue  # dropped
            if self.session is None or frame.header.flags & protocol.FLAG_MAC:
                break
            if not self._established:  # the edge refusing the handshake speaks unsealed
                if frame.header.msg_type == protocol.MessageType.ERROR:
                    raise self._error_reply(frame, sealed=False)
                break  # refused below: not sealed
            self._drop_unsealed(frame)
        if self.session is not None:
            try:
                frame = self.session.open(frame)
            except protocol.AuthFailed as exc:
                raise EdgeAuthFailed(f"{self.name}: {exc}: is this the edge? Refusing its reply") from None
        if frame.header.msg_type == protocol.MessageType.ERROR:
            raise self._error_reply(frame)
        return frame, received

    def _drop_unsealed(self, frame: protocol.Frame) -> None:
        """An unsealed frame after the handshake: anyone on the path can send one, so it is not believed
        (neither a BUSY or AUTH_FAILED that would end the run nor an action); logged, counted, and kept
        for the reason of a failure that follows (the edge's own refusal before it closes is unsealed)."""
        kind = frame.header.msg_type.name
        if frame.header.msg_type == protocol.MessageType.ERROR:
            try:
                _, code, message = protocol.decode_error(frame)
                kind = f"ERROR {code.name if isinstance(code, protocol.ErrorCode) else code}: {message[:200]!r}"
            except protocol.ProtocolError:
                kind = "malformed ERROR"
        self._drop(f"an unsealed {kind}", frame.header.seq)

    def _drop(self, kind: str, seq: int | None) -> None:
        self.unsealed_dropped += 1
        self._dropped = (f"; before it {self.unsealed_dropped} unsealed frame(s) arrived and were not believed, "
                         f"the last {kind} seq {seq}")
        log.warning("%s: %s seq %s after the handshake: dropped, not believed (anyone on the path could have "
                    "sent it)", self.name, kind, seq)

    def _unsealed_waiting(self) -> bool:
        """Whether the bytes waiting on the socket begin a whole header without FLAG_MAC or of an unknown
        message type (False when fewer than a header's bytes are there, or they are not a header:
        ``receive`` will tell)."""
        try:
            head = self.sock.recv(protocol.HEADER_SIZE, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return False  # receive reports it
        if len(head) < protocol.HEADER_SIZE:
            return False
        try:
            header = protocol.decode_header(head)
        except protocol.UnknownMessageType:
            return True  # magic and version held: a whole header of a type this side does not know
        except protocol.ProtocolError:
            return False
        return not header.flags & protocol.FLAG_MAC

    def _error_reply(self, frame: protocol.Frame, sealed: bool = True) -> EdgeDead:
        """The exception an ERROR reply means; a malformed one is EdgeDead too, never a protocol error."""
        try:
            seq, code, message = protocol.decode_error(frame)
        except protocol.ProtocolError as exc:
            return EdgeDead(f"{self.name} sent a malformed ERROR reply: {exc}")
        name = code.name if isinstance(code, protocol.ErrorCode) else str(code)
        if code == protocol.ErrorCode.BUSY:
            return EdgeBusy(f"{self.name}: edge busy with another client ({message}); is another run using it?")
        if code == protocol.ErrorCode.AUTH_FAILED:
            return EdgeAuthFailed(f"{self.name} refused the link ({name}: {message}): does it hold the key of "
                                  "edge.key_file (and the client one at all)?")
        if not sealed:
            return EdgeAuthFailed(f"{self.name} sent an unsealed ERROR during the handshake ({name}: {message!r}, "
                                  "not authenticated): is this the edge?")
        return EdgeDead(f"{self.name} answered seq {seq} with error {name}: {message}")

    # ---- one request ---------------------------------------------------------------------------
    def send(self, pixels: np.ndarray, nav: np.ndarray) -> tuple[int, float]:
        """Serialise (and seal) and send one observation; return (seq, serialisation seconds)."""
        self.seq += 1
        start = time.perf_counter()
        frame = self._sealed(protocol.encode_observation(self.seq, pixels, nav))
        serialised = time.perf_counter()
        self._write(frame)
        self._sent_at[self.seq] = serialised
        return self.seq, serialised - start

    def ready(self, timeout_s: float) -> bool:
        """Whether a reply has begun to arrive within ``timeout_s``. After the handshake an unsealed frame
        is no reply: one whose header has arrived is read (within ``reply_timeout_s``), dropped as
        ``receive`` drops it, and the wait goes on."""
        assert self.sock is not None
        end = time.monotonic() + max(timeout_s, 0.0)
        while True:
            readable, _, _ = select.select([self.sock], [], [], max(end - time.monotonic(), 0.0))
            if not readable:
                return False
            if not self._established or not self._unsealed_waiting():
                return True
            frame, _ = self._read_frame("unsealed frame", self.reply_timeout_s, time.monotonic() + self.reply_timeout_s)
            if frame is not None:
                self._drop_unsealed(frame)

    def receive(self, timeout_s: float | None = None) -> tuple[int, Reply]:
        """The reply to a request in flight, whole within ``timeout_s`` (default edge.reply_timeout_s)."""
        frame, received = self._read_reply("reply", timeout_s)
        try:
            seq, action, compute_s, mean = protocol.decode_action(frame)
            self._check_action(action, mean)
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"{self.name} sent a bad action: {exc}") from None
        sent = self._sent_at.pop(seq, None)
        if sent is None:
            in_flight = ", ".join(map(str, sorted(self._sent_at))) or "none"
            raise EdgeDead(f"{self.name} answered seq {seq}, which is not in flight (in flight: {in_flight})")
        round_trip = received - sent
        if not 0.0 <= compute_s <= round_trip:
            raise EdgeDead(f"{self.name} reported compute time {compute_s:g} s for a {round_trip:g} s round trip")
        return seq, Reply(action, mean, compute_s, round_trip)

    def request(self, pixels: np.ndarray, nav: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Lock-step: send, wait for the answer; the episode-runner's policy signature."""
        _, serialise_s = self.send(pixels, nav)
        _, reply = self.receive()  # the only request in flight: receive refuses any other seq
        timings = {
            "serialise": serialise_s,
            "round_trip": reply.round_trip_s,
            "edge_compute": reply.compute_s,
            "comm": reply.round_trip_s - reply.compute_s,
            "loop": serialise_s + reply.round_trip_s,
        }
        return reply.action, reply.mean if reply.mean is not None else reply.action, timings
