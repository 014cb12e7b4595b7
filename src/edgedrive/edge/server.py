"""The edge server: answers the simulation node's observations with actions over TCP (the PIL edge node).

    python -m edgedrive.edge.server --encoder E --encoder-sha256 H --actor A --actor-sha256 H \\
        [--host 127.0.0.1] [--port 0] [--sigma 0.2] [--seed 0] [--deterministic] [--threads 1] \\
        [--max-clients N] [--frame-timeout 10] [--idle-timeout 0]

Loads and verifies the models first (a hash mismatch, like any load or listen failure, exits 2 with
the reason on stderr and never listens), then prints exactly one line ``READY <host> <port>`` to
stdout, so a launcher that asked for port 0 learns the port. Clients are served one at a time, in the order they connect (the next waits
in the listen backlog), until ``--max-clients`` have been served or SIGTERM/SIGINT arrives (exit 0).

Per connection, frames are answered in order: HELLO gets READY (JSON: model hashes, image shape, σ,
deterministic, protocol version, machine); OBSERVATION gets ACTION with the same sequence number, the
action, the mean and ``compute_s``, the edge's own time from the frame fully read to the reply ready.
A bad frame gets an ERROR reply; after a ``fatal`` one (bad magic, version, oversize length) the
connection is closed, after any other the next frame is read. A client that vanishes mid-frame, or
stalls inside a frame longer than ``--frame-timeout``, is dropped and the next client is served.
Nothing from the wire is executed or unpickled. One line per client goes to stderr.

Imports only numpy, onnxruntime and the standard library.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import platform
import signal
import socket
import sys
import time

import numpy as np

from edgedrive.edge import protocol as p
from edgedrive.edge.models import EdgePolicy, add_model_arguments, load_policy_pair, resolve_model_arguments

# After a fatal error, read (and drop) what the client already sent for at most this long / this much,
# so closing does not reset the connection before the client has read the ERROR reply.
_DRAIN_S = 0.5
_DRAIN_BYTES = 1 << 20


class _Shutdown(BaseException):
    """SIGTERM or SIGINT: stop serving (a BaseException so no handler for client faults swallows it)."""


def _raise_shutdown(signum: int, _frame: object) -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):  # a second signal must not interrupt the clean exit
        signal.signal(sig, signal.SIG_IGN)
    raise _Shutdown(signal.Signals(signum).name)


def _log(message: str) -> None:
    print(f"edge: {message}", file=sys.stderr, flush=True)


class EdgeServer:
    """Answers one connection at a time with a loaded policy; the noise generator lives as long as the
    server, so a seed fixes the whole sequence of actions across clients."""

    def __init__(self, policy: EdgePolicy, *, sigma: float, deterministic: bool, seed: int,
                 frame_timeout_s: float = 10.0, idle_timeout_s: float | None = None) -> None:
        self.policy = policy
        self.sigma = float(sigma)
        self.deterministic = bool(deterministic)
        self.rng = np.random.default_rng(seed)
        self.frame_timeout_s = float(frame_timeout_s)
        self.idle_timeout_s = idle_timeout_s
        self.ready_info = json.dumps({
            "protocol_version": p.VERSION,
            "encoder_sha256": policy.encoder_sha256,
            "actor_sha256": policy.actor_sha256,
            "image_shape": list(policy.image_shape),
            "nav_dim": policy.nav_dim,
            "sigma": self.sigma,
            "deterministic": self.deterministic,
            "machine": platform.machine(),
        }, separators=(",", ":"))

    def serve(self, conn: socket.socket, peer: str) -> None:
        """Answer frames on ``conn`` until the client leaves or breaks the stream; then close it and log."""
        started = time.monotonic()
        frames = 0
        errors: collections.Counter[str] = collections.Counter()
        drain = False
        reason = "closed by client"
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(self.frame_timeout_s)
            while True:
                if not self._wait_for_frame(conn):
                    reason = f"idle for {self.idle_timeout_s} s"
                    break
                try:
                    frame = p.read_frame(conn)
                except p.ProtocolError as exc:
                    reply, fatal = self._error(exc, errors), exc.fatal
                else:
                    received = time.perf_counter()
                    if frame is None:
                        break
                    reply, fatal = self._answer(frame, received, errors)
                    frames += reply[5] == p.MessageType.ACTION  # the header's message-type byte
                p.send_frame(conn, reply)
                if fatal:
                    reason, drain = "fatal protocol error", True
                    break
        except p.ConnectionClosed as exc:
            reason = f"disconnected mid-frame ({exc})"
        except TimeoutError:
            reason = f"stalled inside a frame for more than {self.frame_timeout_s} s"
        except OSError as exc:
            reason = f"connection error ({type(exc).__name__}: {exc})"
        except Exception as exc:  # a bug of ours must not take down the server or the next client
            reason = f"internal error ({type(exc).__name__}: {exc})"
        except BaseException:
            reason = "server stopping"
            raise
        finally:
            self._close(conn, drain)
            summary = ", ".join(f"{name} x{n}" for name, n in sorted(errors.items()))
            _log(f"client {peer}: {frames} observations answered, {sum(errors.values())} errors"
                 f"{f' ({summary})' if summary else ''}, {time.monotonic() - started:.2f} s, {reason}")

    def _answer(self, frame: p.Frame, received: float, errors: collections.Counter) -> tuple[bytes, bool]:
        """The reply to one well-framed frame, and whether the connection must close after it."""
        msg_type = frame.header.msg_type
        try:
            if msg_type == p.MessageType.OBSERVATION:
                seq, pixels, nav = p.decode_observation(frame, pixels_shape=self.policy.image_shape,
                                                        nav_len=self.policy.nav_dim)
                try:
                    action, mean = self.policy.act(pixels, nav, self.rng, self.sigma, self.deterministic)
                except Exception as exc:  # the models failed on a valid frame: report, keep serving
                    errors["INTERNAL"] += 1
                    return p.encode_error(seq, p.ErrorCode.INTERNAL,
                                          f"edge could not compute an action: {type(exc).__name__}: {exc}"), False
                compute_s = time.perf_counter() - received
                return p.encode_action(seq, action, compute_s, mean), False
            if msg_type == p.MessageType.HELLO:
                seq, _client_info = p.decode_hello(frame)
                return p.encode_ready(seq, self.ready_info), False
            raise p.UnexpectedMessageType(f"the edge accepts OBSERVATION and HELLO, got {msg_type.name}",
                                          seq=frame.header.seq)
        except p.ProtocolError as exc:
            return self._error(exc, errors), exc.fatal

    @staticmethod
    def _error(exc: p.ProtocolError, errors: collections.Counter) -> bytes:
        code = exc.code
        errors[code.name if isinstance(code, p.ErrorCode) else str(code)] += 1
        return p.encode_error(exc.seq or 0, code, str(exc))

    def _wait_for_frame(self, conn: socket.socket) -> bool:
        """True once the next frame's first byte (or EOF) is there; False after the idle timeout.

        Waiting between frames is unbounded by default; the frame timeout only applies inside one."""
        deadline = None if self.idle_timeout_s is None else time.monotonic() + self.idle_timeout_s
        while True:
            try:
                conn.recv(1, socket.MSG_PEEK)
                return True
            except TimeoutError:
                if deadline is not None and time.monotonic() >= deadline:
                    return False

    @staticmethod
    def _close(conn: socket.socket, drain: bool) -> None:
        try:
            if drain:
                conn.shutdown(socket.SHUT_WR)  # the client sees EOF right after the ERROR reply
                deadline = time.monotonic() + _DRAIN_S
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
    parser = argparse.ArgumentParser(prog="python -m edgedrive.edge.server", description=__doc__.split("\n\n")[0])
    add_model_arguments(parser)
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on")
    parser.add_argument("--port", type=int, default=0, help="port to listen on (0: any free port)")
    parser.add_argument("--sigma", type=_sigma, default=0.2, help="std of the Gaussian exploration noise")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise generator (whole server life)")
    parser.add_argument("--deterministic", action="store_true", help="answer the mean, no noise")
    parser.add_argument("--threads", type=_positive_int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--max-clients", type=_positive_int, default=None,
                        help="exit 0 after serving this many clients (default: serve forever)")
    parser.add_argument("--frame-timeout", type=_positive_float, default=10.0,
                        help="seconds a started frame may take to arrive before the client is dropped")
    parser.add_argument("--idle-timeout", type=_non_negative_float, default=0.0,
                        help="drop a client silent this long between frames (0: never)")
    args = parser.parse_args(argv)
    resolve_model_arguments(parser, args)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be 0..65535, got {args.port}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, _raise_shutdown)
    signal.signal(signal.SIGINT, _raise_shutdown)
    try:
        try:
            policy = load_policy_pair(args.encoder, args.encoder_sha256, args.actor, args.actor_sha256,
                                      threads=args.threads)
        except Exception as exc:  # integrity, contract, missing file, unparsable model: never listen
            print(f"edge server: cannot load the models: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
            return 2
        server = EdgeServer(policy, sigma=args.sigma, deterministic=args.deterministic, seed=args.seed,
                            frame_timeout_s=args.frame_timeout, idle_timeout_s=args.idle_timeout or None)
        try:
            listener = socket.create_server((args.host, args.port))
        except OSError as exc:
            print(f"edge server: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr, flush=True)
            return 2
        with listener:
            host, port = listener.getsockname()[:2]
            print(f"READY {host} {port}", flush=True)
            _log(f"listening on {host}:{port}; {server.ready_info}")
            served = 0
            while args.max_clients is None or served < args.max_clients:
                conn, address = listener.accept()
                served += 1
                server.serve(conn, f"{address[0]}:{address[1]}")
        _log(f"served {served} clients, exiting")
        return 0
    except _Shutdown as stop:
        _log(f"{stop}: exiting")
        return 0


if __name__ == "__main__":
    sys.exit(main())
