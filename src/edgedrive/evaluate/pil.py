"""The ``pil`` stage: the processor-in-the-loop closed loop, the simulation node's side.

The host drives the simulator; each observation goes over the PIL link (``evaluate.pil_client``) to
the edge node (``evaluate.edge_node``), and the action it returns is applied. ``run_pil`` starts the
node, drives ``pil.episodes`` episodes with the host baseline's seeds and reports distance, reward
and per-step latency against the host (Table 5.7; the host's episodes are read from the dataset's index,
``deploy.dataset.host_rows``); ``pil_stage`` logs that to MLflow and writes
``pil.json``. ``pil_realtime`` reuses ``run_pil`` and ``record_failure``.

Modes: lock-step waits for every action; real-time ticks the simulator at ``pil.realtime_hz`` on the
wall clock with at most one request in flight. Only the answer to the current tick's request is
applied: one that arrives in a later tick is stale and dropped (the current observation is sent at
once instead), and the last fresh action is held meanwhile (a deadline miss). After
``pil.safe_after_ms`` without a fresh answer the car applies the safe action (full brake, steering
straight); after ``pil.abort_after_s`` without any answer the edge is lost (EdgeLost) and the stage fails.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgedrive.core.config import Config
from edgedrive.core.stage import StageError
from edgedrive.evaluate.edge_node import EdgeNode, client_for
from edgedrive.evaluate.pil_client import EdgeClient, EdgeDead
from edgedrive.pi.runtimes import is_emulated

log = logging.getLogger(__name__)

SAFE_ACTION = np.array([-1.0, 0.0], np.float32)
"""What the car does when the edge has gone quiet: full brake (longitudinal -1), steering straight (0)."""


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
                   options: dict | None = None, clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep):
    """One episode in real-time mode (see the module's docstring): the simulator ticks every 1/hz s of
    wall-clock time; at most one request is in flight; only an answer within the tick of its request is
    applied, SAFE_ACTION after ``safe_after_s`` without one; EdgeLost after ``abort_after_s`` without any
    answer. Edge failures raise EpisodeAborted with the steps driven. ``options`` may name the road and
    traffic (``EpisodeSpec.options``)."""
    from edgedrive.sim.episodes import Episode, EpisodeAborted, StepLog

    period = 1.0 / hz
    obs, info = env.reset(seed=seed, options=options)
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

    tick = last_fresh = started = clock()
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
    return Episode({"reward": np.asarray(record.rewards, np.float32)}, summary,
                   {"round_trip": np.asarray(round_trips, np.float64)}, clock() - started)


TABLE_57 = ["sim_time_s", "reward", "distance_m", "loop_ms", "comm_ms", "edge_compute_ms", "serialise_ms", "speed_kmh", "completed"]
REALTIME_COLUMNS = ["deadline_misses", "deadline_miss_rate", "round_trip_ms", "stale_replies", "safe_steps", "blind_distance_m"]


def run_pil(cfg: Config, *, stall: tuple[float, float] | None = None) -> dict:
    """Start the edge node, drive the closed-loop episodes, return the report (raises StageError when
    the edge node fails; nothing is written then). ``stall=(after_s, seconds)`` freezes the edge process
    that long into every episode (the stall trial)."""
    from edgedrive.deploy.dataset import host_rows as dataset_rows
    from edgedrive.sim.episodes import EpisodeAborted, EpisodeSpec, drive_episode, table_means
    from edgedrive.sim.env import DriveEnv

    p = cfg.pil
    bundle_dir = Path(cfg.paths.onnx) / p.precision
    # the host's first pil.episodes evaluation episodes (the sets interleaved: evaluation_specs), each
    # driven again with the same seed, road and traffic and the same place in the sampling noise's stream,
    # so the ratios compare the same episodes; their table is in the dataset's index
    host_rows = dataset_rows(cfg.paths.dataset)[: p.episodes]
    if len(host_rows) < p.episodes:
        raise StageError(f"pil.episodes is {p.episodes} but the dataset {cfg.paths.dataset} has {len(host_rows)} "
                         "episodes: run generate_dataset again")
    specs = [EpisodeSpec.from_record(r) if "seed" in r else EpisodeSpec(cfg.dataset.seed + i) for i, r in enumerate(host_rows)]
    host = table_means(host_rows, ["distance_m", "reward"])
    env = DriveEnv(cfg.env, training=False)
    rows: list[dict] = []
    timings: dict[str, list[np.ndarray]] = {}
    with EdgeNode(cfg.edge, bundle_dir, p.sigma, p.seed, p.deterministic) as node:
        with client_for(node, cfg.edge, (env.action_space.low, env.action_space.high)) as client:
            for ep, spec in enumerate(specs):
                seed = spec.seed
                timer = threading.Timer(stall[0], node.stall, (stall[1],)) if stall else None
                try:
                    if timer is not None:
                        timer.start()
                    if p.mode == "lockstep":
                        episode = drive_episode(env, client.request, seed=seed, keep_frames=False, options=spec.options())
                    else:
                        episode = drive_realtime(env, client, p.realtime_hz, seed=seed, options=spec.options(),
                                                 safe_after_s=p.safe_after_ms / 1e3, abort_after_s=p.abort_after_s)
                except EdgeLost as exc:
                    rows.append({"episode": ep, **spec.record(), **exc.summary})
                    raise PilFailed(ep, exc.steps, f"{exc} ({_process_state(node)})", "edge_lost", rows) from None
                except (EpisodeAborted, EdgeDead) as exc:
                    reason = exc.reason if isinstance(exc, EpisodeAborted) else str(exc)
                    steps = exc.steps if isinstance(exc, EpisodeAborted) else -1
                    raise PilFailed(ep, steps, f"{reason} ({_process_state(node)})", rows=rows) from None
                finally:
                    if timer is not None:
                        timer.cancel()
                rows.append({"episode": ep, **spec.record(), **episode.summary, **episode.timing_summary()})
                for key, values in episode.timings.items():
                    timings.setdefault(key, []).append(values)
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
