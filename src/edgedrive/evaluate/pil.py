"""The simulation node of the processor-in-the-loop closed loop.

The host drives the simulator; each observation is serialised (``edge.protocol``) and sent over TCP to
the edge node, which answers with the action and its own compute time. Per step the client records
serialisation, round trip and edge compute; communication = round trip − edge compute.

The link (``edge.auth``): the client always opens with a HELLO and learns the edge's models from its
READY. With a key (the default) it first makes the edge prove it holds the same key, and from then on
every frame both ways is sealed; the served models' hashes must be those of the bundle under
evaluation. Every reply must arrive whole within ``edge.reply_timeout_s``, answer the request in flight
and report a compute time inside its round trip; anything else ends the episode (EdgeDead).

Modes: lock-step waits for every action; real-time ticks the simulator at ``pil.realtime_hz`` on the
wall clock with at most one request in flight. Only the answer to the current tick's request is
applied: one that arrives in a later tick is stale and dropped (the current observation is sent at
once instead), and the last fresh action is held meanwhile (a deadline miss). After
``pil.safe_after_ms`` without a fresh answer the car applies the safe action (full brake, steering
straight); after ``pil.abort_after_s`` without any answer the edge is lost (EdgeLost) and the stage fails.
"""

from __future__ import annotations

import json
import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgedrive.core.config import Config, EdgeConfig
from edgedrive.edge import auth, protocol
from edgedrive.core.stage import StageError
from edgedrive.core.source import SRC_DIR
from edgedrive.pi.runtimes import is_emulated

log = logging.getLogger(__name__)

SAFE_ACTION = np.array([-1.0, 0.0], np.float32)
"""What the car does when the edge has gone quiet: full brake (longitudinal -1), steering straight (0)."""
KEY_NAME = "pil.key"
GUEST_KEYS = "/keys"
"""Where the edge node sees its private copy of the key (read-only)."""
_CLIENT_INFO = json.dumps({"client": "edgedrive.pil"}, separators=(",", ":"))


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


class EdgeLost(StageError):
    """Real-time mode: no answer at all for ``pil.abort_after_s``; ``summary`` is the episode so far."""

    def __init__(self, message: str, steps: int, summary: dict) -> None:
        super().__init__(message)
        self.steps, self.summary = steps, summary


class PilFailed(StageError):
    """A closed-loop episode could not finish because of the edge node; nothing is written. ``rows`` are
    the episodes driven so far, the failed one last when its record survived (an edge_lost episode)."""

    def __init__(self, episode: int, steps: int, reason: str, outcome: str = "edge_dead",
                 rows: list[dict] | None = None) -> None:
        super().__init__(f"PIL episode {episode} failed after {steps} steps: {reason}")
        self.episode, self.steps, self.reason, self.outcome = episode, steps, reason, outcome
        self.rows = list(rows or [])


@dataclass
class Reply:
    action: np.ndarray
    mean: np.ndarray | None
    compute_s: float
    round_trip_s: float


class EdgeClient:
    """A TCP client of the edge server. ``key``: the shared key (None: an unauthenticated link);
    ``expected``: READY info values the edge must report (the bundle's ``encoder_sha256`` and
    ``actor_sha256``). After ``connect()``, ``info`` is the edge's READY info."""

    def __init__(self, host: str, port: int, connect_timeout_s: float, reply_timeout_s: float, *,
                 key: bytes | None = None, expected: dict[str, str] | None = None) -> None:
        self.host, self.port = host, port
        self.connect_timeout_s, self.reply_timeout_s = connect_timeout_s, reply_timeout_s
        self._key = key
        self.expected = dict(expected or {})
        self.sock: socket.socket | None = None
        self.session: auth.Session | None = None
        self.info: dict = {}
        self.seq = 0
        self._sent_at: dict[int, float] = {}

    @property
    def name(self) -> str:
        return f"edge node {self.host}:{self.port}"

    def connect(self) -> None:
        """TCP connect, the handshake, the models check; EdgeDead (or a subclass) when any fails."""
        self.sock = self._open()
        try:
            self.info = self._handshake()
            self._check_models()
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
        return self._info(self._ask_ready(_CLIENT_INFO))

    def _ask_ready(self, text: str) -> str:
        self.seq += 1
        self._write(self._sealed(protocol.encode_hello(self.seq, text)))
        frame, _ = self._read_reply("READY")
        try:
            return protocol.decode_ready(frame)[1]
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"{self.name} answered HELLO with a bad READY: {exc}") from None

    def _info(self, text: str) -> dict:
        try:
            info = json.loads(text)
        except ValueError:
            info = None
        if not isinstance(info, dict):
            raise EdgeDead(f"{self.name}: its READY is not a JSON object: {text[:200]!r}")
        return info

    def _check_models(self) -> None:
        wrong = [f"{k} {self.info.get(k)} on the edge, {v} in the bundle" for k, v in self.expected.items()
                 if self.info.get(k) != v]
        if wrong:
            raise EdgeMismatch(f"{self.name} serves other models than the bundle under evaluation: " + "; ".join(wrong))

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

    def _read_reply(self, what: str, timeout_s: float | None = None) -> tuple[protocol.Frame, float]:
        """The next frame, whole within the timeout (however its bytes trickle in) and opened; an ERROR
        reply raises. Returns the frame and when it was fully received (time.perf_counter)."""
        assert self.sock is not None, "connect() first"
        timeout = self.reply_timeout_s if timeout_s is None else timeout_s
        try:
            frame = protocol.read_frame(self.sock, deadline=time.monotonic() + timeout)
        except TimeoutError as exc:
            raise EdgeDead(f"{self.name}: no whole {what} within {timeout:g} s ({exc})") from None
        except OSError as exc:  # ConnectionClosed included
            raise EdgeDead(f"{self.name} closed the connection mid-{what}: {exc}") from None
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"{self.name} sent a malformed {what}: {exc}") from None
        received = time.perf_counter()
        if frame is None:
            raise EdgeDead(f"{self.name} closed the connection")
        if self.session is not None:
            if frame.header.msg_type == protocol.MessageType.ERROR and not frame.header.flags & protocol.FLAG_MAC:
                raise self._error_reply(frame, sealed=False)
            try:
                frame = self.session.open(frame)
            except protocol.AuthFailed as exc:
                raise EdgeAuthFailed(f"{self.name}: {exc}: is this the edge? Refusing its reply") from None
        if frame.header.msg_type == protocol.MessageType.ERROR:
            raise self._error_reply(frame)
        return frame, received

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
            return EdgeAuthFailed(f"{self.name} sent an unsealed ERROR after the handshake ({name}: {message!r}, "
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
        """Whether a reply has begun to arrive within ``timeout_s``."""
        assert self.sock is not None
        readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        return bool(readable)

    def receive(self, timeout_s: float | None = None) -> tuple[int, Reply]:
        """The reply to a request in flight, whole within ``timeout_s`` (default edge.reply_timeout_s)."""
        frame, received = self._read_reply("reply", timeout_s)
        try:
            seq, action, compute_s, mean = protocol.decode_action(frame)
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


# ---- the key -------------------------------------------------------------------------------------
def default_key_file() -> Path:
    """The pipeline's own key: ``${EDGEDRIVE_CACHE:-~/.cache/edgedrive}/keys/pil.key``."""
    from edgedrive.pi.rootfs import cache_root

    return cache_root() / "keys" / KEY_NAME


def link_key(edge: EdgeConfig) -> tuple[Path, bytes]:
    """(path, key) of the PIL link: edge.key_file, or the pipeline's own key, created when missing (but
    not for runtime=remote: the Pi's server holds a key that must be copied here)."""
    remote = edge.runtime == "remote"
    path = Path(edge.key_file).expanduser() if edge.key_file else default_key_file()
    try:
        if not edge.key_file and not remote:
            auth.create_key_file(path)
        elif not path.is_file() and edge.key_file:
            raise StageError(f"edge.key_file {path} does not exist" + (
                ": give a copy of the key file the Pi's edge server was started with (--key-file)" if remote else
                " (leave edge.key_file empty for the pipeline's own key, created when missing)"))
        elif not path.is_file():
            raise StageError(f"runtime=remote needs the key the Pi's edge server holds: set edge.key_file to a copy "
                             f"of the key file it was started with (edge.key_file is empty and {path} does not exist)")
        return path, auth.load_key(path)
    except auth.KeyFileError as exc:
        raise StageError(f"edge.key_file: {exc}") from None


# ---- the edge node's process ---------------------------------------------------------------------
class EdgeNode:
    """The edge server started on the configured runtime (emulated Pi, rootless proot, container or
    host); for runtime=remote nothing is started and the client connects to edge.host:edge.port.
    ``authenticate=False`` runs an unauthenticated link (tests)."""

    def __init__(self, edge: EdgeConfig, bundle_dir: Path, sigma: float, seed: int, deterministic: bool, *,
                 authenticate: bool = True) -> None:
        self.edge = edge
        self.bundle_dir = Path(bundle_dir).resolve()
        self.sigma, self.seed, self.deterministic = sigma, seed, deterministic
        self.authenticate = authenticate
        self.proc: subprocess.Popen | None = None
        self.host, self.port = edge.host, edge.port
        self.key: bytes | None = None
        self.key_path: Path | None = None
        self.expected: dict[str, str] = {}
        self.stalls = 0
        self._stderr: list[str] = []
        self._key_dir: Path | None = None
        self._stalled: list[int] = []
        self._resume_timer: threading.Timer | None = None

    def bundle_hashes(self) -> dict[str, str]:
        """The READY info the edge must report: the sha256 of the bundle's models (files checked)."""
        if not self.expected:
            from edgedrive.deploy import bundle

            files = bundle.verify_bundle(self.bundle_dir)["files"]
            self.expected = {"encoder_sha256": files[bundle.ENCODER_FILE]["sha256"],
                             "actor_sha256": files[bundle.ACTOR_FILE]["sha256"]}
        return self.expected

    def server_args(self, model_dir: str, key_file: str | None = None) -> list[str]:
        hashes = self.bundle_hashes()
        args = [
            "-m", "edgedrive.edge.server",
            "--encoder", f"{model_dir}/encoder.onnx", "--encoder-sha256", hashes["encoder_sha256"],
            "--actor", f"{model_dir}/actor.onnx", "--actor-sha256", hashes["actor_sha256"],
            "--host", "127.0.0.1", "--port", str(self.edge.port),
            "--sigma", str(self.sigma), "--seed", str(self.seed), "--threads", str(self.edge.threads),
        ]
        args += ["--key-file", key_file] if key_file else []
        return args + (["--deterministic"] if self.deterministic else [])

    def start(self) -> "EdgeNode":
        self.bundle_hashes()
        if self.authenticate:
            self.key_path, self.key = link_key(self.edge)
            log.info("PIL link key %s (key id %s)", self.key_path, auth.key_id(self.key))
        if self.edge.runtime == "remote":
            return self
        from edgedrive.pi.emulator import EmulatedPi

        pi = EmulatedPi(self.edge, SRC_DIR)
        binds = {self.bundle_dir: "/models"}
        try:
            guest_key = self._bind_key(pi.runtime, binds) if self.key is not None else None
            argv = self.server_args(pi.guest_path(self.bundle_dir, binds), guest_key)
            self.proc = pi.popen(argv, binds=binds, env={})
        except BaseException:
            self._drop_key_copy()
            raise
        self.host = "127.0.0.1"
        self.port = self._await_ready()
        return self

    def _bind_key(self, runtime: str, binds: dict) -> str:
        """The key file as the server sees it. Off the host, a private copy (folder 0700, file 0600)
        holds only the key, so the node sees nothing else of the key's folder; the container's user
        (not ours) is handed the file itself."""
        assert self.key is not None and self.key_path is not None
        if runtime == "host":  # binds are not remapped there
            return str(self.key_path)
        self._key_dir = Path(tempfile.mkdtemp(prefix="edgedrive-key-"))
        copy = self._key_dir / KEY_NAME
        fd = os.open(copy, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(self.key.hex() + "\n")
        if runtime == "container":
            binds[copy] = f"{GUEST_KEYS}/{KEY_NAME}:secret"
        else:
            binds[self._key_dir] = GUEST_KEYS
        return f"{GUEST_KEYS}/{KEY_NAME}"

    def _drop_key_copy(self) -> None:
        if self._key_dir is not None:
            shutil.rmtree(self._key_dir, ignore_errors=True)
            if self._key_dir.exists():
                log.warning("could not remove the key's copy %s", self._key_dir)
            self._key_dir = None

    def _await_ready(self) -> int:
        assert self.proc is not None and self.proc.stdout is not None
        threading.Thread(target=self._drain_stderr, daemon=True).start()
        result: dict[str, str] = {}

        def read_ready() -> None:
            for line in self.proc.stdout:  # type: ignore[union-attr]
                if line.startswith("READY"):
                    result["line"] = line
                    return

        reader = threading.Thread(target=read_ready, daemon=True)
        reader.start()
        reader.join(self.edge.connect_timeout_s)
        if "line" not in result:
            self.stop()
            tail = "".join(self._stderr[-20:])
            raise EdgeUnreachable(
                f"edge node ({self.edge.runtime}) did not become ready within {self.edge.connect_timeout_s:g} s"
                + (f"; its stderr:\n{tail}" if tail else "")
            )
        return int(result["line"].split()[2])

    def _drain_stderr(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            self._stderr.append(line)
            log.debug("edge: %s", line.rstrip())

    def alive(self) -> bool:
        return self.proc is None or self.proc.poll() is None

    def stall(self, seconds: float) -> None:
        """Freeze the edge process and its children (SIGSTOP) for ``seconds``, then let them go on
        (SIGCONT, from a background timer): a hung edge, as the client sees it."""
        if self.proc is None or self.proc.poll() is not None or self.edge.runtime == "container":
            raise StageError(f"cannot stall the edge node of runtime={self.edge.runtime}: no running edge process "
                             "of ours (a container's runs under its engine)")
        pids = _process_tree(self.proc.pid)
        for pid in pids:
            _signal(pid, signal.SIGSTOP)
        self._stalled = pids
        self.stalls += 1
        log.info("edge node stalled (SIGSTOP) for %g s", seconds)
        self._resume_timer = threading.Timer(seconds, self._resume)
        self._resume_timer.daemon = True
        self._resume_timer.start()

    def _resume(self) -> None:
        pids, self._stalled = self._stalled, []
        for pid in pids:
            _signal(pid, signal.SIGCONT)

    def stop(self) -> None:
        if self._resume_timer is not None:
            self._resume_timer.cancel()
        self._resume()  # a stopped process cannot act on SIGTERM
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._drop_key_copy()

    def __enter__(self) -> "EdgeNode":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (proot runs the server as its child)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for children in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo.extend(int(c) for c in children.read_text().split())
            except OSError:
                pass
    return out


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def client_for(node: EdgeNode, edge: EdgeConfig) -> EdgeClient:
    """A client of the started node: its key, and the bundle's model hashes to expect."""
    return EdgeClient(node.host, node.port, edge.connect_timeout_s, edge.reply_timeout_s,
                      key=node.key, expected=node.expected or None)


def median_ms(values: np.ndarray) -> float:
    """Median in ms; NaN for no values (without numpy's empty-slice warning)."""
    return float(np.median(values) * 1e3) if len(values) else float("nan")


def summarise_latency(steps: dict[str, np.ndarray]) -> dict[str, float]:
    """Median and mean per step of each timing, in ms (a timing without steps is left out)."""
    out = {}
    for key, values in steps.items():
        if len(values):
            out[f"{key}_ms_median"] = median_ms(values)
            out[f"{key}_ms_mean"] = float(np.mean(values) * 1e3)
    return out


# ---- episodes ------------------------------------------------------------------------------------
@dataclass
class RealtimeTally:
    """What a real-time episode counts besides the driving."""

    misses: int = 0
    """Ticks without a fresh answer (the last fresh action, or the safe action, was applied)."""
    stale: int = 0
    """Answers that arrived after the tick of their request: dropped."""
    safe_steps: int = 0
    """Steps that applied SAFE_ACTION."""
    first_safe_after_s: float = float("nan")
    """Time from the last fresh answer to the first safe action (NaN: none)."""
    blind_distance_m: float = 0.0
    """Route distance driven in ticks without a fresh answer."""

    def summary(self, steps: int, round_trips: list[float]) -> dict:
        return {
            "deadline_misses": self.misses,
            "deadline_miss_rate": self.misses / max(steps, 1),
            "stale_replies": self.stale,
            "safe_steps": self.safe_steps,
            "first_safe_after_s": float(self.first_safe_after_s),
            "blind_distance_m": self.blind_distance_m,
            "round_trip_ms": float(np.mean(round_trips) * 1e3) if round_trips else float("nan"),
        }


def drive_realtime(env, client: EdgeClient, hz: float, seed: int, *, safe_after_s: float, abort_after_s: float,
                   clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
    """One episode in real-time mode (see the module's docstring): the simulator ticks every 1/hz s of
    wall-clock time; at most one request is in flight; only an answer within the tick of its request is
    applied, SAFE_ACTION after ``safe_after_s`` without one; EdgeLost after ``abort_after_s`` without any
    answer. Edge failures raise EpisodeAborted with the steps driven."""
    from edgedrive.sim.episodes import Episode, EpisodeAborted, StepLog

    period = 1.0 / hz
    obs, info = env.reset(seed=seed)
    action = np.zeros(2, np.float32)  # until the first answer: no throttle, steering straight
    tally, record, round_trips = RealtimeTally(), StepLog(), []
    in_flight: tuple[int, int, float] | None = None  # (seq, the tick it asks about, sent at)

    def ask(tick_index: int) -> tuple[int, int, float]:
        seq, _ = client.send(obs["pixels"], obs["nav"])
        return seq, tick_index, clock()

    def lost(silent_s: float, finished: bool = False) -> EdgeLost:
        """The edge silent for abort_after_s: mid-episode the episode's outcome is edge_lost; after it
        finished (waiting for the last answer) it keeps its own."""
        steps = len(record.rewards)
        summary = {**(record.summary(env, info) if steps else {"steps": 0}), **tally.summary(steps, round_trips),
                   **({} if finished else {"outcome": "edge_lost"}), "edge_lost": 1}
        when = " after the episode ended" if finished else ""
        return EdgeLost(f"{getattr(client, 'name', 'edge node')} lost{when}: no answer for {silent_s:.1f} s "
                        f"(pil.abort_after_s = {abort_after_s:g})", steps, summary)

    tick = last_fresh = clock()
    k, done = 0, False
    try:
        while not done:
            deadline = tick + period
            if in_flight is None:
                in_flight = ask(k)
            fresh = False
            while client.ready(deadline - clock()):
                seq, reply = client.receive(timeout_s=period)  # once begun, a reply must not hold the tick up
                if seq != in_flight[0]:
                    raise EdgeDead(f"{getattr(client, 'name', 'edge node')} answered seq {seq}, expected {in_flight[0]}")
                round_trips.append(reply.round_trip_s)
                if in_flight[1] == k:
                    action, fresh, last_fresh, in_flight = reply.action, True, clock(), None
                    break
                tally.stale += 1  # it answers an older tick: drop it, ask about this one
                in_flight = ask(k)
            now = clock()
            if not fresh:
                tally.misses += 1
                if now - in_flight[2] >= abort_after_s:
                    raise lost(now - in_flight[2])
            applied = action
            if now - last_fresh >= safe_after_s:
                applied = SAFE_ACTION
                tally.safe_steps += 1
                if np.isnan(tally.first_safe_after_s):
                    tally.first_safe_after_s = now - last_fresh
            before = float(info["route_distance"])
            obs, info, done = record.step(env, applied)
            if not fresh:
                tally.blind_distance_m += float(info["route_distance"]) - before
            tick, k = deadline, k + 1
            pause = tick - clock()
            if pause > 0:
                sleep(pause)
        if in_flight is not None:  # let the last answer land so the connection stays in sync
            if not client.ready(abort_after_s - (clock() - in_flight[2])):
                raise lost(clock() - in_flight[2], finished=True)
            client.receive()
    except EdgeDead as exc:
        raise EpisodeAborted(str(exc), len(record.rewards)) from exc
    summary = {**record.summary(env, info), **tally.summary(len(record.rewards), round_trips)}
    return Episode({"reward": np.asarray(record.rewards, np.float32), "round_trip_s": np.asarray(round_trips, np.float64)},
                   summary)


TABLE_57 = ["sim_time_s", "reward", "distance_m", "loop_ms", "comm_ms", "edge_compute_ms", "serialise_ms", "speed_kmh", "completed"]
REALTIME_COLUMNS = ["deadline_misses", "deadline_miss_rate", "round_trip_ms", "stale_replies", "safe_steps", "blind_distance_m"]


def run_pil(cfg: Config, *, stall: tuple[float, float] | None = None) -> dict:
    """Start the edge node, drive the closed-loop episodes, return the report (raises StageError when
    the edge node fails; nothing is written then). ``stall=(after_s, seconds)`` freezes the edge process
    that long into every episode (the stall trial)."""
    from edgedrive.sim.episodes import EpisodeAborted, drive_episode, table_means
    from edgedrive.sim.env import DriveEnv

    p = cfg.pil
    bundle_dir = Path(cfg.paths.onnx) / p.precision
    host_path = Path(cfg.paths.metrics) / "generate_dataset.json"
    if not host_path.is_file():
        raise FileNotFoundError(f"host baseline not found: {host_path} (run the generate_dataset stage)")
    # the host episodes with the same seeds (PIL episode k drives dataset episode k's start and traffic)
    host_rows = json.loads(host_path.read_text())["episodes"][: p.episodes]
    host = table_means(host_rows, ["distance_m", "reward"])
    env = DriveEnv(cfg.env, training=False)
    rows: list[dict] = []
    timings: dict[str, list[np.ndarray]] = {}
    with EdgeNode(cfg.edge, bundle_dir, p.sigma, p.seed, p.deterministic) as node:
        with client_for(node, cfg.edge) as client:
            for ep in range(p.episodes):
                seed = cfg.dataset.seed + ep  # the same starts and traffic as the host baseline
                timer = threading.Timer(stall[0], node.stall, (stall[1],)) if stall else None
                try:
                    if timer is not None:
                        timer.start()
                    if p.mode == "lockstep":
                        episode = drive_episode(env, client.request, seed=seed, keep_frames=False)
                    else:
                        episode = drive_realtime(env, client, p.realtime_hz, seed=seed,
                                                 safe_after_s=p.safe_after_ms / 1e3, abort_after_s=p.abort_after_s)
                except EdgeLost as exc:
                    rows.append({"episode": ep, **exc.summary})
                    raise PilFailed(ep, exc.steps, f"{exc} ({_process_state(node)})", "edge_lost", rows) from None
                except (EpisodeAborted, EdgeDead) as exc:
                    reason = exc.reason if isinstance(exc, EpisodeAborted) else str(exc)
                    steps = exc.steps if isinstance(exc, EpisodeAborted) else -1
                    raise PilFailed(ep, steps, f"{reason} ({_process_state(node)})", rows=rows) from None
                finally:
                    if timer is not None:
                        timer.cancel()
                rows.append({"episode": ep, **episode.summary})
                for key, values in episode.arrays.items():
                    if key.endswith("_s"):
                        timings.setdefault(key[:-2], []).append(values)
                log.info("PIL episode %d: %s", ep, {k: rows[-1][k] for k in ("distance_m", "reward", "outcome")})
            stalls = node.stalls
    env.close()
    means = table_means(rows, TABLE_57 + REALTIME_COLUMNS)
    per_step = {k: np.concatenate(v) for k, v in timings.items()}
    report = {
        "mode": p.mode,
        "precision": p.precision,
        "runtime": cfg.edge.runtime,
        "emulated": is_emulated(cfg.edge.runtime),
        "authenticated": client.session is not None,
        "edge": {k: client.info.get(k) for k in ("machine", "protocol_version", "auth", "key_id")},
        "episodes": rows,
        "mean": means,
        "latency": summarise_latency(per_step),
        "per_episode_median_ms": {k: [median_ms(v) for v in vs] for k, vs in timings.items()},
        "host_baseline": {"distance_m": host["distance_m"], "reward": host["reward"]},
        "distance_ratio": means["distance_m"] / host["distance_m"] if host["distance_m"] else float("nan"),
        "reward_ratio": means["reward"] / host["reward"] if host["reward"] else float("nan"),
    }
    if stall:
        report["stall"] = {"after_s": stall[0], "seconds": stall[1], "episodes_stalled": stalls}
    return report


def _process_state(node: EdgeNode) -> str:
    return f"edge process {'running' if node.alive() else 'not running'}"


def record_failure(exc: StageError, **tags: str) -> None:
    """Tag the active MLflow run with why the edge made the stage fail (and the failed episode)."""
    import mlflow

    if isinstance(exc, PilFailed):
        mlflow.set_tags({"failed_episode": str(exc.episode), "failed_outcome": exc.outcome,
                         "failure_reason": exc.reason[:5000], **tags})
        mlflow.log_metric("pil/failed_after_steps", float(exc.steps))
        if exc.rows:
            mlflow.log_dict({"episodes": exc.rows}, "pil_failed_episodes.json")
    else:
        mlflow.set_tags({"failure_reason": str(exc)[:5000], **tags})


def pil_stage(cfg: Config) -> None:
    """DVC stage ``pil``: closed-loop episodes with the edge node; Table 5.7 as metrics."""
    from edgedrive.core import atomic, tracking

    with tracking.stage_run("pil", cfg, {"edge_runtime": cfg.edge.runtime, "pil_mode": cfg.pil.mode}):
        import mlflow

        try:
            report = run_pil(cfg)
        except StageError as exc:  # recorded in MLflow; no metrics file is written
            record_failure(exc)
            raise
        label = "emulated" if report["emulated"] else cfg.edge.runtime
        flat = {f"pil_{label}/{k}": v for k, v in report["mean"].items()}
        flat.update({f"pil_{label}/{k}": v for k, v in report["latency"].items()})
        flat.update({"pil/distance_ratio": report["distance_ratio"], "pil/reward_ratio": report["reward_ratio"]})
        mlflow.log_metrics({k: float(v) for k, v in flat.items() if np.isfinite(float(v))})
        atomic.write_json(Path(cfg.paths.metrics) / "pil.json", report)
        mlflow.log_artifact(str(Path(cfg.paths.metrics) / "pil.json"))
