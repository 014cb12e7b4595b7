"""The simulation node of the processor-in-the-loop closed loop.

The host drives the simulator; each observation is serialised (``edge.protocol``) and sent over TCP to
the edge node, which answers with the action and its own compute time. Per step the client records
serialisation, round trip and edge compute; communication = round trip − edge compute.

Modes: lock-step waits for every action; real-time ticks the simulator at ``pil.realtime_hz`` on the
wall clock, keeps at most one request in flight, and when no answer has arrived by a tick's deadline
holds the last action (a deadline miss).
"""

from __future__ import annotations

import logging
import select
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgedrive.config import Config, EdgeConfig
from edgedrive.edge import protocol
from edgedrive.stage import StageError

log = logging.getLogger(__name__)


class EdgeUnreachable(StageError):
    """The edge node could not be reached within the configured timeout."""


class EdgeDead(StageError):
    """The edge node stopped answering (closed the connection, timed out or sent an error)."""


class PilFailed(StageError):
    """A closed-loop episode could not finish because of the edge node; nothing is written."""

    def __init__(self, episode: int, steps: int, reason: str) -> None:
        super().__init__(f"PIL episode {episode} failed after {steps} steps: {reason}")
        self.episode, self.steps, self.reason = episode, steps, reason


@dataclass
class Reply:
    action: np.ndarray
    mean: np.ndarray | None
    compute_s: float
    round_trip_s: float


class EdgeClient:
    """A TCP client of the edge server."""

    def __init__(self, host: str, port: int, connect_timeout_s: float, reply_timeout_s: float) -> None:
        self.host, self.port = host, port
        self.connect_timeout_s, self.reply_timeout_s = connect_timeout_s, reply_timeout_s
        self.sock: socket.socket | None = None
        self.seq = 0
        self._sent_at: dict[int, float] = {}

    def connect(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=max(deadline - time.monotonic(), 0.05))
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(self.reply_timeout_s)
                self.sock = sock
                return
            except OSError as exc:
                last = exc
                time.sleep(0.05)
        raise EdgeUnreachable(
            f"edge node {self.host}:{self.port} not reachable within {self.connect_timeout_s:g} s: {last}"
        )

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __enter__(self) -> "EdgeClient":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- one request ---------------------------------------------------------------------------
    def send(self, pixels: np.ndarray, nav: np.ndarray) -> tuple[int, float]:
        """Serialise and send one observation; return (seq, serialisation seconds)."""
        assert self.sock is not None, "connect() first"
        self.seq += 1
        start = time.perf_counter()
        frame = protocol.encode_observation(self.seq, pixels, nav)
        serialised = time.perf_counter()
        try:
            self.sock.sendall(frame)
        except OSError as exc:
            raise EdgeDead(f"edge node {self.host}:{self.port}: send failed: {exc}") from None
        self._sent_at[self.seq] = serialised
        return self.seq, serialised - start

    def ready(self, timeout_s: float) -> bool:
        """Whether a reply can be read within ``timeout_s``."""
        assert self.sock is not None
        readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        return bool(readable)

    def receive(self) -> tuple[int, Reply]:
        assert self.sock is not None
        try:
            frame = protocol.read_frame(self.sock)
        except (TimeoutError, socket.timeout):
            raise EdgeDead(f"edge node {self.host}:{self.port}: no reply within {self.reply_timeout_s:g} s") from None
        except (protocol.ConnectionClosed, OSError) as exc:
            raise EdgeDead(f"edge node {self.host}:{self.port} closed the connection mid-reply: {exc}") from None
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"edge node {self.host}:{self.port} sent a malformed reply: {exc}") from None
        received = time.perf_counter()
        if frame is None:
            raise EdgeDead(f"edge node {self.host}:{self.port} closed the connection")
        if frame.header.msg_type == protocol.MessageType.ERROR:
            seq, code, message = protocol.decode_error(frame)
            raise EdgeDead(f"edge node {self.host}:{self.port} answered seq {seq} with error {code}: {message}")
        try:
            seq, action, compute_s, mean = protocol.decode_action(frame)
        except protocol.ProtocolError as exc:
            raise EdgeDead(f"edge node {self.host}:{self.port} sent a bad action: {exc}") from None
        sent = self._sent_at.pop(seq, received)
        return seq, Reply(action, mean, compute_s, received - sent)

    def request(self, pixels: np.ndarray, nav: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Lock-step: send, wait for the answer; the episode-runner's policy signature."""
        seq, serialise_s = self.send(pixels, nav)
        got, reply = self.receive()
        if got != seq:
            raise EdgeDead(f"edge node answered seq {got}, expected {seq}")
        timings = {
            "serialise": serialise_s,
            "round_trip": reply.round_trip_s,
            "edge_compute": reply.compute_s,
            "comm": max(reply.round_trip_s - reply.compute_s, 0.0),
            "loop": serialise_s + reply.round_trip_s,
        }
        return reply.action, reply.mean if reply.mean is not None else reply.action, timings


# ---- the edge node's process ---------------------------------------------------------------------
class EdgeNode:
    """The edge server started on the configured runtime (emulated Pi, rootless proot, or host); for
    runtime=remote nothing is started and the client connects to edge.host:edge.port."""

    def __init__(self, edge: EdgeConfig, bundle_dir: Path, sigma: float, seed: int, deterministic: bool) -> None:
        self.edge = edge
        self.bundle_dir = Path(bundle_dir).resolve()
        self.sigma, self.seed, self.deterministic = sigma, seed, deterministic
        self.proc: subprocess.Popen | None = None
        self.host, self.port = edge.host, edge.port
        self._stderr: list[str] = []

    def server_args(self, model_dir: str) -> list[str]:
        from edgedrive import bundle

        files = bundle.verify_bundle(self.bundle_dir)["files"]
        args = [
            "-m", "edgedrive.edge.server",
            "--encoder", f"{model_dir}/encoder.onnx", "--encoder-sha256", files["encoder.onnx"]["sha256"],
            "--actor", f"{model_dir}/actor.onnx", "--actor-sha256", files["actor.onnx"]["sha256"],
            "--host", "127.0.0.1", "--port", str(self.edge.port),
            "--sigma", str(self.sigma), "--seed", str(self.seed), "--threads", str(self.edge.threads),
        ]
        return args + (["--deterministic"] if self.deterministic else [])

    def start(self) -> "EdgeNode":
        if self.edge.runtime == "remote":
            return self
        from edgedrive.emulator import EmulatedPi

        pi = EmulatedPi(self.edge, Path(__file__).resolve().parents[1])
        binds = {self.bundle_dir: "/models"}
        self.proc = pi.popen(self.server_args(pi.guest_path(self.bundle_dir, binds)), binds=binds, env={})
        self.host = "127.0.0.1"
        self.port = self._await_ready()
        return self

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

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> "EdgeNode":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def client_for(node: EdgeNode, edge: EdgeConfig) -> EdgeClient:
    return EdgeClient(node.host, node.port, edge.connect_timeout_s, edge.reply_timeout_s)


def summarise_latency(steps: dict[str, np.ndarray]) -> dict[str, float]:
    """Median and mean per step of each timing, in ms."""
    out = {}
    for key, values in steps.items():
        if values.size:
            out[f"{key}_ms_median"] = float(np.median(values) * 1e3)
            out[f"{key}_ms_mean"] = float(np.mean(values) * 1e3)
    return out


# ---- episodes ------------------------------------------------------------------------------------
def drive_realtime(env, client: EdgeClient, hz: float, seed: int):
    """One episode in real-time mode: the simulator ticks every 1/hz s of wall-clock time; at most one
    request is in flight; an answer that has not arrived by the tick's deadline leaves the previous
    action applied (a miss) and is used at a later tick when it arrives."""
    from edgedrive.episodes import Episode, StepLog

    period = 1.0 / hz
    obs, info = env.reset(seed=seed)
    action = np.zeros(2, np.float32)
    in_flight: int | None = None
    misses = 0
    record, latencies = StepLog(), []
    done = False
    tick = time.perf_counter()
    while not done:
        if in_flight is None:
            in_flight, _ = client.send(obs["pixels"], obs["nav"])
        deadline = tick + period
        if client.ready(deadline - time.perf_counter()):
            seq, reply = client.receive()
            if seq != in_flight:
                raise EdgeDead(f"edge node answered seq {seq}, expected {in_flight}")
            action, in_flight = reply.action, None
            latencies.append(reply.round_trip_s)
        else:
            misses += 1
        obs, info, done = record.step(env, action)
        tick = deadline
        pause = tick - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
    if in_flight is not None:  # let the last answer land so the connection stays in sync
        client.receive()
    summary = record.summary(env, info)
    summary.update(
        deadline_misses=misses,
        deadline_miss_rate=misses / max(len(record.rewards), 1),
        round_trip_ms=float(np.mean(latencies) * 1e3) if latencies else float("nan"),
    )
    return Episode({"reward": np.asarray(record.rewards, np.float32), "round_trip_s": np.asarray(latencies, np.float64)}, summary)


TABLE_57 = ["sim_time_s", "reward", "distance_m", "loop_ms", "comm_ms", "edge_compute_ms", "serialise_ms", "speed_kmh", "completed"]


def run_pil(cfg: Config) -> dict:
    """Start the edge node, drive the closed-loop episodes, return the report (raises StageError when
    the edge node fails; nothing is written then)."""
    import json

    from edgedrive.episodes import EpisodeAborted, drive_episode, table_means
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
                try:
                    if p.mode == "lockstep":
                        episode = drive_episode(env, client.request, seed=seed, keep_frames=False)
                    else:
                        episode = drive_realtime(env, client, p.realtime_hz, seed=seed)
                except (EpisodeAborted, EdgeDead) as exc:
                    reason = exc.reason if isinstance(exc, EpisodeAborted) else str(exc)
                    steps = exc.steps if isinstance(exc, EpisodeAborted) else -1
                    alive = "running" if node.alive() else "not running"
                    raise PilFailed(ep, steps, f"{reason} (edge process {alive})") from None
                rows.append({"episode": ep, **episode.summary})
                for key, values in episode.arrays.items():
                    if key.endswith("_s"):
                        timings.setdefault(key[:-2], []).append(values)
                log.info("PIL episode %d: %s", ep, {k: rows[-1][k] for k in ("distance_m", "reward", "outcome")})
    env.close()
    means = table_means(rows, TABLE_57 + ["deadline_misses", "deadline_miss_rate", "round_trip_ms"])
    per_step = {k: np.concatenate(v) for k, v in timings.items()}
    report = {
        "mode": p.mode,
        "precision": p.precision,
        "runtime": cfg.edge.runtime,
        "emulated": cfg.edge.runtime in ("rootfs", "proot", "container"),
        "episodes": rows,
        "mean": means,
        "latency": summarise_latency(per_step),
        "per_episode_median_ms": {
            k: [float(np.median(v) * 1e3) for v in vs] for k, vs in timings.items()
        },
        "host_baseline": {"distance_m": host["distance_m"], "reward": host["reward"]},
        "distance_ratio": means["distance_m"] / host["distance_m"] if host["distance_m"] else float("nan"),
        "reward_ratio": means["reward"] / host["reward"] if host["reward"] else float("nan"),
    }
    return report


def pil_stage(cfg: Config) -> None:
    """DVC stage ``pil``: closed-loop episodes with the edge node; Table 5.7 as metrics."""
    from edgedrive import atomic, tracking

    with tracking.stage_run("pil", cfg, {"edge_runtime": cfg.edge.runtime, "pil_mode": cfg.pil.mode}):
        import mlflow

        try:
            report = run_pil(cfg)
        except PilFailed as exc:  # recorded in MLflow; no metrics file is written
            mlflow.set_tags({"failed_episode": str(exc.episode), "failure_reason": exc.reason[:5000]})
            mlflow.log_metric("pil/failed_after_steps", float(exc.steps))
            raise
        label = "emulated" if report["emulated"] else cfg.edge.runtime
        flat = {f"pil_{label}/{k}": v for k, v in report["mean"].items()}
        flat.update({f"pil_{label}/{k}": v for k, v in report["latency"].items()})
        flat.update({"pil/distance_ratio": report["distance_ratio"], "pil/reward_ratio": report["reward_ratio"]})
        mlflow.log_metrics({k: float(v) for k, v in flat.items() if np.isfinite(float(v))})
        atomic.write_json(Path(cfg.paths.metrics) / "pil.json", report)
        mlflow.log_artifact(str(Path(cfg.paths.metrics) / "pil.json"))
