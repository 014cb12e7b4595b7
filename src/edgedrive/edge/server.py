"""The edge server: answers the simulation node's observations with actions over TCP (the PIL edge node).

    python -m edgedrive.edge.server (--bundle DIR | --encoder E --encoder-sha256 H --actor A --actor-sha256 H) \\
        [--key-file K] [--manifest-mac M] [--host 127.0.0.1] [--port 0] [--sigma 0.2] [--seed 0] \\
        [--deterministic] [--threads 1] [--max-clients N] [--frame-timeout 10] [--idle-timeout 30] \\
        [--handshake-timeout 3]

Loads the key (``--key-file``, see ``edge.auth``; a bad key file exits 2), then loads and verifies the
models (with a key, a ``--bundle`` manifest must carry its MAC). Any load or listen failure exits 2 with
the reason on stderr and never listens. Without a key the server only listens on a loopback address
(127.0.0.0/8, ::1, localhost): an open port would let anyone drive it. Once listening it prints exactly
one line ``READY <host> <port>`` to stdout, so a launcher that asked for port 0 learns the port.

One client is served at a time (the models and the noise generator are single): the main thread
accepts, one worker thread serves the connection. A client that connects meanwhile gets at once an
ERROR frame BUSY (seq 0, unsealed, not counted as served) and is closed; only when the served client
has just closed its end does the listener first wait up to ``_HANDOVER_S`` for the worker, so a quick
reconnect is served. After ``--max-clients`` clients were served, or on SIGTERM/SIGINT (the served
connection is shut down, even mid-frame, and its worker joined), the server exits 0.

Without a key, frames are answered in order: HELLO (optional) gets READY (JSON: model hashes, image
shape, nav_dim, σ, deterministic, protocol version, machine, ``"auth": null``); OBSERVATION gets ACTION
with the same sequence number, the action, the mean and ``compute_s``. A sealed frame (``FLAG_MAC``)
gets BAD_FLAGS. With a key, the connection begins with the handshake of ``edge.auth`` (unsealed HELLO
with the client's nonce → unsealed READY challenge; sealed HELLO, the client's proof → sealed READY
with the info above plus ``"auth"`` and ``"key_id"``); nothing about the models is sent before the
proof. From then on every frame must be sealed and every reply is. Any authentication failure (not
the handshake first, a frame unsealed, altered, replayed, reordered or unreadable, handshake JSON
that ``protocol.decode_json`` refuses) gets an unsealed ERROR AUTH_FAILED and the connection is
closed. Before the proof a frame may be at most ``_HANDSHAKE_MAX_PAYLOAD`` bytes, and the whole
handshake, from the accept to the verified proof, gets ``--handshake-timeout`` s (default 3): past it
the client gets an unsealed AUTH_FAILED and is closed, however it paced its frames, so a client
without the key holds the only slot for seconds, not for the idle and frame timeouts of every frame.

``compute_s`` is the edge's own time from the frame fully read to the reply encoded (the MAC check
included; the seal is not, since it covers ``compute_s`` itself: microseconds).

A bad frame gets an ERROR reply (sealed inside a session); after a ``fatal`` one (bad magic, version,
oversize length, authentication) the connection is closed, after any other the next frame is read.
A client is dropped when it vanishes mid-frame, when a frame is not complete ``--frame-timeout`` s
after its first byte (however slowly it trickles), when it sends nothing for ``--idle-timeout`` s
between frames (0: never), when it does not read a reply for ``--frame-timeout`` s, or (with a key)
when it has not proved the key ``--handshake-timeout`` s after it was accepted. Nothing from
the wire is executed or unpickled. One line per client goes to stderr (one write each); the key is
never logged, only its ``key_id``.

Imports only numpy, onnxruntime and the standard library.
"""

from __future__ import annotations

import argparse
import collections
import ipaddress
import json
import math
import os
import platform
import selectors
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from edgedrive.edge import auth
from edgedrive.edge import protocol as p
from edgedrive.edge.models import EdgePolicy, add_model_arguments, load_policy_pair, resolve_model_arguments

# After a fatal error, read (and drop) what the client already sent for at most this long / this much,
# so closing does not reset the connection before the client has read the ERROR reply.
_DRAIN_S = 0.5
_DRAIN_BYTES = 1 << 20
_BUSY_DRAIN_S = 0.25  # the same for a client refused as BUSY (drained by the main loop, many at once)
_BUSY_MESSAGE = "the edge serves another client (one at a time); try again when it has left"
# A client arriving just as the served one leaves (it closed, the worker has not seen it yet) would be
# refused while the worker is still closing the old connection; then the listener waits this long first.
_HANDOVER_S = 0.25
_TCP_ESTABLISHED = 1  # Linux's tcpi_state; CLOSE_WAIT (8) once the client sent FIN, CLOSE (7) after RST
# Before the client proved the key it may not make the edge allocate more than this for one frame.
_HANDSHAKE_MAX_PAYLOAD = 64 * 1024
_STOP_JOIN_S = 10.0  # on SIGTERM, how long to wait for the worker (it only needs to see its socket shut)
_LOG_LOCK = threading.Lock()


def _log(message: str) -> None:
    """One line on stderr, in one write (the main and the worker thread both log)."""
    line = "edge: " + message.replace("\n", " ") + "\n"
    with _LOG_LOCK:
        sys.stderr.write(line)
        sys.stderr.flush()


class _Idle(Exception):
    """The client sent nothing between frames for the idle timeout."""


class _ReplyNotRead(Exception):
    """The client did not read a reply within the frame timeout."""


class _HandshakeLate(Exception):
    """The client had not proved the key within the handshake timeout of its accept."""


def first_byte_wait(idle_s: float | None, handshake_left_s: float | None) -> tuple[float | None, bool]:
    """How long to wait for a frame's first byte (None: no bound) and whether the handshake's deadline,
    not the idle timeout, is what bounds it. ``handshake_left_s``: the time left to finish the
    handshake (positive), None once it is proven or when the edge takes no key."""
    if handshake_left_s is not None and (idle_s is None or handshake_left_s < idle_s):
        return handshake_left_s, True
    return idle_s, False


@dataclass
class _Link:
    """One connection's state: its authentication (a key only) and what the log line reports."""

    session: auth.Session | None = None  # set by the challenge (step 2)
    proven: bool = False  # the client's sealed HELLO (step 3) was opened
    handshake_deadline: float | None = None  # with a key: the proof must be opened by then (time.monotonic)
    observations: int = 0
    errors: collections.Counter = field(default_factory=collections.Counter)
    last_error: str = ""


class EdgeServer:
    """Answers one connection at a time with a loaded policy; the noise generator lives as long as the
    server, so a seed fixes the whole sequence of actions across clients."""

    def __init__(self, policy: EdgePolicy, *, sigma: float, deterministic: bool, seed: int,
                 frame_timeout_s: float = 10.0, idle_timeout_s: float | None = 30.0,
                 handshake_timeout_s: float = 3.0, key: bytes | None = None) -> None:
        self.policy = policy
        self.sigma = float(sigma)
        self.deterministic = bool(deterministic)
        self.rng = np.random.default_rng(seed)
        self.frame_timeout_s = float(frame_timeout_s)
        self.idle_timeout_s = idle_timeout_s
        self.handshake_timeout_s = float(handshake_timeout_s)  # with a key: from the accept to the proof
        self._key = key
        self.key_id = auth.key_id(key) if key is not None else None
        self.ready_info = json.dumps({
            "protocol_version": p.VERSION,
            "encoder_sha256": policy.encoder_sha256,
            "actor_sha256": policy.actor_sha256,
            "image_shape": list(policy.image_shape),
            "nav_dim": policy.nav_dim,
            "sigma": self.sigma,
            "deterministic": self.deterministic,
            "machine": platform.machine(),
            "auth": auth.SCHEME if key is not None else None,
            **({"key_id": self.key_id} if key is not None else {}),
        }, separators=(",", ":"))
        self._conn: socket.socket | None = None  # the served connection, for stop()
        self._conn_lock = threading.Lock()
        self._stopping = threading.Event()

    # ---- one connection ------------------------------------------------------------------------

    def serve(self, conn: socket.socket, peer: str) -> None:
        """Answer frames on ``conn`` until the client leaves, breaks the stream or the server stops;
        then close it and log one line."""
        started = time.monotonic()
        link = _Link()
        link.handshake_deadline = started + self.handshake_timeout_s if self._key is not None else None
        drain = False
        reason = "closed by client"
        with self._conn_lock:
            self._conn = conn
        try:
            if self._stopping.is_set():
                raise ConnectionAbortedError("server stopping")
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while True:
                try:
                    frame = self._next_frame(conn, link)
                except p.ProtocolError as exc:
                    if self._key is not None and not exc.fatal:  # e.g. an unknown type: its seal cannot be checked
                        exc = p.AuthFailed(f"{exc} (a frame that cannot be read cannot be authenticated)",
                                           seq=exc.seq)
                    reply, fatal = self._error(exc, link), exc.fatal
                else:
                    received = time.perf_counter()
                    if frame is None:
                        break
                    reply, fatal = self._reply(frame, received, link)
                self._send(conn, reply)
                if fatal:
                    reason, drain = f"fatal protocol error ({link.last_error})", True
                    break
        except _Idle:
            reason = f"idle for {self.idle_timeout_s} s"
        except _HandshakeLate:
            message = (f"handshake not complete within {self.handshake_timeout_s:g} s of the connection "
                       "(the key not proved): closed")
            _try_send(conn, self._error(p.AuthFailed(message), link))
            reason, drain = f"handshake not complete within {self.handshake_timeout_s} s", True
        except p.FrameDeadline as exc:
            reason = f"frame not complete {self.frame_timeout_s} s after its first byte ({exc})"
        except _ReplyNotRead:
            reason = f"did not read a reply for {self.frame_timeout_s} s"
        except p.ConnectionClosed as exc:
            reason = f"disconnected mid-frame ({exc})"
        except OSError as exc:
            reason = f"connection error ({type(exc).__name__}: {exc})"
        except Exception as exc:  # a bug of ours must not take down the server or the next client
            reason = f"internal error ({type(exc).__name__}: {exc})"
        finally:
            if self._stopping.is_set():
                reason, drain = "server stopping", False
            with self._conn_lock:  # from here on stop() leaves this socket alone
                self._conn = None
            _close(conn, _DRAIN_S if drain else 0.0)
            summary = ", ".join(f"{name} x{n}" for name, n in sorted(link.errors.items()))
            auth_state = "" if self._key is None else ", authenticated" if link.proven else ", not authenticated"
            _log(f"client {peer}: {link.observations} observations answered, {sum(link.errors.values())} errors"
                 f"{f' ({summary})' if summary else ''}{auth_state}, {time.monotonic() - started:.2f} s, {reason}")

    def stop(self) -> None:
        """From another thread: make ``serve`` return now (its socket is shut down, even mid-frame)."""
        self._stopping.set()
        with self._conn_lock:
            if self._conn is not None:
                try:
                    self._conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def may_be_leaving(self) -> bool:
        """From another thread: whether the served connection may be ending (its client sent FIN or RST,
        or the worker is between connections), so that a new client should wait a moment for it."""
        with self._conn_lock:
            if self._conn is None:
                return True
            try:  # the kernel's TCP state: read without touching the worker's stream
                state = self._conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 1)[0]
            except (AttributeError, OSError, ValueError, IndexError):  # not Linux: assume it may be
                return True
            return state != _TCP_ESTABLISHED

    def _next_frame(self, conn: socket.socket, link: _Link) -> p.Frame | None:
        """The next frame, None on a clean EOF; the idle timeout bounds the wait for its first byte, the
        frame timeout the rest of it, and until the proof the handshake's deadline bounds both."""
        handshake = None if link.proven else link.handshake_deadline
        left = None if handshake is None else handshake - time.monotonic()
        if left is not None and left <= 0:
            raise _HandshakeLate()
        idle, handshake_first = first_byte_wait(self.idle_timeout_s, left)
        conn.settimeout(idle)
        try:
            conn.recv(1, socket.MSG_PEEK)
        except TimeoutError:
            raise (_HandshakeLate() if handshake_first else _Idle()) from None
        limit = p.DEFAULT_MAX_PAYLOAD if self._key is None or link.proven else _HANDSHAKE_MAX_PAYLOAD
        deadline = time.monotonic() + self.frame_timeout_s
        if handshake is not None and handshake < deadline:
            try:
                return p.read_frame(conn, limit, deadline=handshake)
            except p.FrameDeadline:
                raise _HandshakeLate() from None
        return p.read_frame(conn, limit, deadline=deadline)

    def _send(self, conn: socket.socket, reply: bytes) -> None:
        conn.settimeout(self.frame_timeout_s)
        try:
            p.send_frame(conn, reply)
        except TimeoutError:
            raise _ReplyNotRead() from None

    # ---- replies -------------------------------------------------------------------------------

    def _reply(self, frame: p.Frame, received: float, link: _Link) -> tuple[bytes, bool]:
        """The reply to one well-framed frame, and whether the connection must close after it."""
        if self._key is None:
            return self._answer(frame, received, link)
        try:
            if link.session is None:
                return self._challenge(frame, link), False
            opened = link.session.open(frame)
            if not link.proven:
                return self._accept_proof(opened, link), False
        except p.AuthFailed as exc:
            return self._error(exc, link), True
        reply, fatal = self._answer(opened, received, link)
        return link.session.seal(reply), fatal

    def _challenge(self, frame: p.Frame, link: _Link) -> bytes:
        """Handshake steps 1-2: the client's unsealed HELLO with its nonce, answered by the challenge."""
        header = frame.header
        if header.msg_type != p.MessageType.HELLO or header.flags:
            raise p.AuthFailed(f"handshake: the first frame must be an unsealed HELLO with a client_nonce, got "
                               f"{header.msg_type.name} with flags 0x{header.flags:04x}", seq=header.seq)
        try:
            seq, text = p.decode_hello(frame)
        except p.ProtocolError as exc:
            raise p.AuthFailed(f"handshake: {exc}", seq=header.seq) from None
        client_nonce = auth.parse_nonce(text, "client_nonce")
        server_nonce = auth.new_nonce()
        session_key = auth.session_key(self._key, client_nonce, server_nonce)
        link.session = auth.Session(session_key, "edge")
        return p.encode_ready(seq, auth.challenge_payload(server_nonce, session_key))

    def _accept_proof(self, opened: p.Frame, link: _Link) -> bytes:
        """Handshake steps 3-4: the client's sealed HELLO (only a key holder can seal it), answered by the
        sealed READY with the edge's info."""
        header = opened.header
        if header.msg_type != p.MessageType.HELLO:
            raise p.AuthFailed(f"handshake: expected the client's sealed HELLO, got {header.msg_type.name}",
                               seq=header.seq)
        try:
            seq, _client_info = p.decode_hello(opened)
        except p.ProtocolError as exc:
            raise p.AuthFailed(f"handshake: {exc}", seq=header.seq) from None
        link.proven = True
        return link.session.seal(p.encode_ready(seq, self.ready_info))

    def _answer(self, frame: p.Frame, received: float, link: _Link) -> tuple[bytes, bool]:
        """The (unsealed) reply to a frame of an open conversation, and whether to close after it."""
        msg_type = frame.header.msg_type
        try:
            if msg_type == p.MessageType.OBSERVATION:
                seq, pixels, nav = p.decode_observation(frame, pixels_shape=self.policy.image_shape,
                                                        nav_len=self.policy.nav_dim)
                try:
                    action, mean = self.policy.act(pixels, nav, self.rng, self.sigma, self.deterministic)
                except Exception as exc:  # the models failed on a valid frame: report, keep serving
                    link.errors["INTERNAL"] += 1
                    return p.encode_error(seq, p.ErrorCode.INTERNAL,
                                          f"edge could not compute an action: {type(exc).__name__}: {exc}"), False
                link.observations += 1
                return p.encode_action(seq, action, time.perf_counter() - received, mean), False
            if msg_type == p.MessageType.HELLO:
                seq, _client_info = p.decode_hello(frame)
                return p.encode_ready(seq, self.ready_info), False
            raise p.UnexpectedMessageType(f"the edge accepts OBSERVATION and HELLO, got {msg_type.name}",
                                          seq=frame.header.seq)
        except p.ProtocolError as exc:
            if exc.seq is None:
                exc.seq = frame.header.seq  # a sealed reply must echo the frame's seq
            return self._error(exc, link), exc.fatal

    @staticmethod
    def _error(exc: p.ProtocolError, link: _Link) -> bytes:
        code = exc.code
        link.last_error = code.name if isinstance(code, p.ErrorCode) else str(code)
        link.errors[link.last_error] += 1
        return p.encode_error(exc.seq or 0, code, str(exc))


def _try_send(conn: socket.socket, frame: bytes) -> None:
    """Send a small frame if the socket's buffer takes it now; never wait (the client may be hostile)."""
    try:
        conn.setblocking(False)
        conn.send(frame)
    except OSError:
        pass


def _close(conn: socket.socket, drain_s: float) -> None:
    """Close ``conn``; with ``drain_s``, first send EOF and read what the client still sends for at most
    that long, so the close does not reset the connection before the client read our last reply."""
    try:
        if drain_s:
            conn.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + drain_s
            drained = 0
            while drained < _DRAIN_BYTES and (left := deadline - time.monotonic()) > 0:
                conn.settimeout(left)
                chunk = conn.recv(65536)
                if not chunk:
                    break
                drained += len(chunk)
    except OSError:
        pass
    finally:
        conn.close()


# ---- the listener ----------------------------------------------------------------------------------


class _Listener:
    """The main thread's loop: accept, hand the connection to the worker or refuse it as BUSY, and stop
    on a signal (the handler only records it; a wake-up pipe interrupts the wait)."""

    def __init__(self, server: EdgeServer, sock: socket.socket, max_clients: int | None) -> None:
        self.server, self.sock, self.max_clients = server, sock, max_clients
        self.served = 0
        self.signal_name: str | None = None
        self._worker: threading.Thread | None = None
        self._worker_peer = ""
        self._idle = threading.Event()
        self._idle.set()
        self._wake_r, self._wake_w = os.pipe()
        for fd in (self._wake_r, self._wake_w):
            os.set_blocking(fd, False)
        self._refused: dict[socket.socket, tuple[float, int]] = {}  # BUSY sent: drain deadline, bytes drained
        self._selector = selectors.DefaultSelector()  # epoll: no FD_SETSIZE limit under a flood of clients

    def on_signal(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name

    def run(self) -> None:
        """Serve until ``max_clients`` were served or a signal arrived."""
        previous_fd = signal.set_wakeup_fd(self._wake_w, warn_on_full_buffer=False)
        self.sock.setblocking(False)
        self._selector.register(self.sock, selectors.EVENT_READ)
        self._selector.register(self._wake_r, selectors.EVENT_READ)
        try:
            while self.signal_name is None:
                if self.max_clients is not None and self.served >= self.max_clients and self._idle.is_set():
                    break
                timeout = None
                if self._refused:
                    timeout = max(0.0, min(d for d, _ in self._refused.values()) - time.monotonic())
                readable = {key.fileobj for key, _ in self._selector.select(timeout)}
                if self._wake_r in readable:
                    self._drain_wake()
                self._drain_refused(readable)
                if self.sock in readable and self.signal_name is None:
                    self._accept()
        finally:
            signal.set_wakeup_fd(previous_fd)
            for conn in self._refused:
                conn.close()
            self._selector.close()
            if self.signal_name is not None:
                self.server.stop()
            if self._worker is not None:
                self._worker.join(_STOP_JOIN_S)
                if self._worker.is_alive():
                    _log(f"client {self._worker_peer}: the worker did not stop within {_STOP_JOIN_S} s")
            os.close(self._wake_r)
            os.close(self._wake_w)

    def _drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 256):
                pass
        except BlockingIOError:
            pass

    def _accept(self) -> None:
        try:
            conn, address = self.sock.accept()
        except (BlockingIOError, InterruptedError, ConnectionAbortedError):
            return  # the connection went away before we took it
        except OSError as exc:  # e.g. out of file descriptors: say so, do not spin
            _log(f"accept failed: {type(exc).__name__}: {exc}")
            time.sleep(0.1)
            return
        peer = f"{address[0]}:{address[1]}"
        full = self.max_clients is not None and self.served >= self.max_clients
        if not full and not self._idle.is_set() and self.server.may_be_leaving():
            self._idle.wait(_HANDOVER_S)
        if full or not self._idle.is_set():
            self._refuse_busy(conn)
            _log(f"client {peer}: refused (BUSY): serving {self._worker_peer}")
            return
        self.served += 1
        self._idle.clear()
        self._worker_peer = peer
        self._worker = threading.Thread(target=self._serve, args=(conn, peer), name=f"edge-client-{peer}",
                                        daemon=True)
        self._worker.start()

    def _refuse_busy(self, conn: socket.socket) -> None:
        """Tell a client at once that the edge serves another one (BUSY, seq 0, unsealed), send EOF, and
        leave the socket to the loop, which drops what the client still sends until it closes or
        ``_BUSY_DRAIN_S`` passed: the client reads the reply, not a reset, and nobody waits for anyone."""
        try:
            conn.setblocking(False)
            frame = p.encode_error(0, p.ErrorCode.BUSY, _BUSY_MESSAGE)
            if conn.send(frame) == len(frame):  # a fresh socket's buffer takes it whole
                conn.shutdown(socket.SHUT_WR)
                self._refused[conn] = (time.monotonic() + _BUSY_DRAIN_S, 0)
                self._selector.register(conn, selectors.EVENT_READ)
                return
        except OSError:
            pass
        conn.close()

    def _drain_refused(self, readable: set) -> None:
        """Drop what refused clients still send; close each at its EOF, its deadline or the byte cap."""
        now = time.monotonic()
        for conn, (deadline, drained) in list(self._refused.items()):
            done = now >= deadline
            if conn in readable and not done:
                try:
                    chunk = conn.recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    chunk = b""
                drained += len(chunk)
                done = not chunk or drained >= _DRAIN_BYTES
                self._refused[conn] = (deadline, drained)
            if done:
                del self._refused[conn]
                self._selector.unregister(conn)
                conn.close()

    def _serve(self, conn: socket.socket, peer: str) -> None:
        try:
            self.server.serve(conn, peer)
        finally:
            self._idle.set()
            try:
                os.write(self._wake_w, b"w")  # wake the main thread: it may be done (--max-clients)
            except OSError:
                pass


# ---- command line ------------------------------------------------------------------------------------


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (127.0.0.0/8, ::1) or ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _sigma(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"sigma must be finite and >= 0, got {text}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _non_negative_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The options; ``args.key`` holds the loaded key (None without ``--key-file``). Exits 2 on a bad key
    file, on a non-loopback ``--host`` without a key, and on a bundle whose manifest is not authenticated."""
    parser = argparse.ArgumentParser(prog="python -m edgedrive.edge.server", description=__doc__.split("\n\n")[0])
    add_model_arguments(parser)
    parser.add_argument("--key-file", help="shared key (edge.auth): authenticate every client and frame; "
                                           "required to listen on a non-loopback address")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on")
    parser.add_argument("--port", type=int, default=0, help="port to listen on (0: any free port)")
    parser.add_argument("--sigma", type=_sigma, default=0.2, help="std of the Gaussian exploration noise")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise generator (whole server life)")
    parser.add_argument("--deterministic", action="store_true", help="answer the mean, no noise")
    parser.add_argument("--threads", type=_positive_int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--max-clients", type=_positive_int, default=None,
                        help="exit 0 after serving this many clients (default: serve forever)")
    parser.add_argument("--frame-timeout", type=_positive_float, default=10.0,
                        help="seconds a frame may take from its first byte to its last (and a reply to be read)")
    parser.add_argument("--idle-timeout", type=_non_negative_float, default=30.0,
                        help="drop a client silent this long between frames (0: never)")
    parser.add_argument("--handshake-timeout", type=_positive_float, default=3.0,
                        help="with --key-file: seconds from a client's accept to its proof of the key, "
                             "however it paces its frames; past it the client is refused and closed")
    args = parser.parse_args(argv)
    args.key = None
    if args.key_file is not None:
        try:
            args.key = auth.load_key(args.key_file)
        except (auth.KeyFileError, OSError) as exc:
            parser.error(f"--key-file: {exc}")
    elif not is_loopback(args.host):
        parser.error(f"--host {args.host} is not a loopback address: without --key-file anyone who reaches the "
                     "port could drive the edge; give --key-file, or listen on 127.0.0.1")
    resolve_model_arguments(parser, args, args.key)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be 0..65535, got {args.port}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    stop: list[str] = []  # a signal before the listener exists (while the models load)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: stop.append(signal.Signals(signum).name))
    try:
        policy = load_policy_pair(args.encoder, args.encoder_sha256, args.actor, args.actor_sha256,
                                  threads=args.threads)
    except Exception as exc:  # integrity, contract, missing file, unparsable model: never listen
        print(f"edge server: cannot load the models: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 2
    server = EdgeServer(policy, sigma=args.sigma, deterministic=args.deterministic, seed=args.seed,
                        frame_timeout_s=args.frame_timeout, idle_timeout_s=args.idle_timeout or None,
                        handshake_timeout_s=args.handshake_timeout, key=args.key)
    if stop:
        _log(f"{stop[0]}: exiting")
        return 0
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    try:
        sock = socket.create_server((args.host, args.port), family=family)
    except OSError as exc:
        print(f"edge server: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr, flush=True)
        return 2
    with sock:
        listener = _Listener(server, sock, args.max_clients)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, listener.on_signal)
        if stop:  # arrived while the listener was being set up
            listener.signal_name = stop[0]
        host, port = sock.getsockname()[:2]
        print(f"READY {host} {port}", flush=True)
        security = (f"auth {auth.SCHEME}, key id {server.key_id}" if args.key is not None
                    else "no key: unauthenticated, loopback only")
        _log(f"listening on {host}:{port} ({security}); {server.ready_info}")
        listener.run()
    if listener.signal_name is not None:
        _log(f"{listener.signal_name}: exiting")
    else:
        _log(f"served {listener.served} clients, exiting")
    return 0


if __name__ == "__main__":
    sys.exit(main())
