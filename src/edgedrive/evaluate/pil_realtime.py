"""The pil_realtime stage: the PIL closed loop in real-time mode, at each rate of ``pil.realtime_rates_hz``,
and a stall trial.

In real-time mode the simulator does not wait: it ticks every 1/rate s of wall-clock time and applies
only an answer that arrived within the tick it was asked in; a late (stale) answer is dropped and the
last fresh action held (a deadline miss), and after ``pil.safe_after_ms`` without a fresh answer the
car brakes with the steering straight (the safe action). The simulated world always advances
1/``env.policy_frequency`` s per tick, so at rate = policy_frequency it runs in real time, and at a
higher rate it runs faster than the wall clock: the edge then has 1/rate s of wall-clock time per
simulated step, which is how a tighter deadline (a faster policy rate on the same device) is tested
without changing the driving task. Per rate the report gives the deadline misses, the safe steps and
what they did to distance and reward, beside the lock-step and host figures of the same episodes.

The stall trial drives one more episode at ``pil.stall_rate_hz`` in which the edge process is frozen
(SIGSTOP) for ``pil.stall_s``, ``pil.stall_after_s`` into it: when the safe action came, how many steps
it held, how far the car drove blind, and how the episode ended.
"""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.core.config import Config
from edgedrive.evaluate.pil import record_failure, run_pil
from edgedrive.core.stage import StageError

log = logging.getLogger(__name__)


def realtime_config(cfg: Config, hz: float) -> Config:
    out = copy.deepcopy(cfg)
    out.pil.mode, out.pil.realtime_hz, out.pil.episodes = "realtime", float(hz), cfg.pil.realtime_episodes
    return out


def rate_label(hz: float) -> str:
    return f"{hz:g}hz"


def summarise_rate(report: dict, hz: float, policy_hz: float, lockstep_rows: list[dict] | None) -> dict:
    """One rate's row: misses, deadline, driving results and their ratios to the host (and to lock-step
    over the same episodes, when the lock-step report is there)."""
    rows = report["episodes"]
    steps = sum(int(r["steps"]) for r in rows)
    misses = sum(int(r["deadline_misses"]) for r in rows)
    out = {
        "rate_hz": hz,
        "deadline_ms": 1e3 / hz,
        "speedup_vs_wall_clock": hz / policy_hz,
        "episodes": len(rows),
        "steps": steps,
        "deadline_misses": misses,
        "deadline_miss_rate": misses / max(steps, 1),
        "distance_m": float(np.mean([r["distance_m"] for r in rows])),
        "reward": float(np.mean([r["reward"] for r in rows])),
        "completed": int(sum(int(r["completed"]) for r in rows)),
        "safe_steps": sum(int(r.get("safe_steps", 0)) for r in rows),
        "stale_replies": sum(int(r.get("stale_replies", 0)) for r in rows),
        "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in sorted({r["outcome"] for r in rows})},
        "distance_ratio_vs_host": report["distance_ratio"],
        "reward_ratio_vs_host": report["reward_ratio"],
        "round_trip_ms_median": report["latency"].get("round_trip_ms_median", float("nan")),
    }
    if lockstep_rows is not None and len(lockstep_rows) >= len(rows):
        lock = float(np.mean([r["distance_m"] for r in lockstep_rows[: len(rows)]]))
        out["distance_ratio_vs_lockstep"] = out["distance_m"] / lock if lock else float("nan")
    return out


def stall_config(cfg: Config) -> Config:
    """The stall trial's config: one real-time episode at pil.stall_rate_hz."""
    out = realtime_config(cfg, cfg.pil.stall_rate_hz)
    out.pil.episodes = 1
    return out


def stall_skipped(cfg: Config) -> str | None:
    """Why the stall trial does not run here, or None."""
    if cfg.pil.stall_s == 0:
        return "pil.stall_s is 0"
    if cfg.edge.runtime in ("remote", "container"):
        return f"runtime={cfg.edge.runtime}: the edge process is not ours to freeze"
    return None


def summarise_stall(report: dict, cfg: Config) -> dict:
    """The stall trial's row: whether the stall happened (the episode may end first), and what the
    fail-safe did."""
    (row,) = report["episodes"]
    p = cfg.pil
    return {
        "rate_hz": p.stall_rate_hz,
        "stall_after_s": p.stall_after_s,
        "stall_s": p.stall_s,
        "safe_after_ms": p.safe_after_ms,
        "stalled": int(report["stall"]["episodes_stalled"] > 0),
        "outcome": row["outcome"],
        "steps": int(row["steps"]),
        "safe_steps": int(row["safe_steps"]),
        "first_safe_after_s": float(row["first_safe_after_s"]),
        "blind_distance_m": float(row["blind_distance_m"]),
        "distance_m": float(row["distance_m"]),
        "deadline_misses": int(row["deadline_misses"]),
        "stale_replies": int(row["stale_replies"]),
    }


def stall_trial(cfg: Config) -> dict:
    """Drive the stall trial: its row, or why it was skipped."""
    skipped = stall_skipped(cfg)
    if skipped:
        return {"skipped": skipped}
    p = cfg.pil
    log.info("stall trial at %g Hz: the edge frozen for %g s after %g s", p.stall_rate_hz, p.stall_s, p.stall_after_s)
    row = summarise_stall(run_pil(stall_config(cfg), stall=(p.stall_after_s, p.stall_s)), cfg)
    log.info("stall trial: %s", row)
    return row


def counted(n: int, noun: str) -> str:
    """``1 step``, ``2 steps``, ``0 steps``: a count and its noun, singular for exactly one."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def stall_line(stall: dict | None) -> str:
    if stall is None:
        return "Stall trial: none."
    if "skipped" in stall:
        return f"Stall trial: skipped ({stall['skipped']})."
    head = (f"Stall trial at {stall['rate_hz']:g} Hz, the edge frozen for {stall['stall_s']:g} s "
            f"after {stall['stall_after_s']:g} s: ")
    if not stall["stalled"]:
        return head + f"the episode ended ({stall['outcome']}, {counted(stall['steps'], 'step')}) before the stall."
    first = stall["first_safe_after_s"]
    safe = (f"the safe action {first:.2f} s after the last fresh answer, for {counted(stall['safe_steps'], 'step')}"
            if np.isfinite(first) else "no safe action")
    return (head + f"{safe}; {stall['blind_distance_m']:.1f} m driven blind, "
            f"{counted(stall['stale_replies'], 'stale answer')} dropped; the episode ended {stall['outcome']} after {stall['distance_m']:.1f} m.")


def markdown(rates: list[dict], precision: str, label: str, safe_after_ms: float, stall: dict | None = None) -> str:
    head = (
        f"Real-time PIL, {precision} on the {label} edge: the simulator ticks at the rate; only an answer that "
        "arrives within its own tick is applied (a late one is dropped and the last action held), and after "
        f"{safe_after_ms:g} ms without one the car brakes with the steering straight (safe steps).\n\n"
        "| rate (deadline) | sim / wall clock | misses | miss rate | safe steps | distance | vs host | vs lock-step "
        "| completed | reward vs host |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rates:
        vs_lock = f"{r['distance_ratio_vs_lockstep']:.1%}" if "distance_ratio_vs_lockstep" in r else "–"
        lines.append(
            f"| {r['rate_hz']:g} Hz ({r['deadline_ms']:.0f} ms) | {r['speedup_vs_wall_clock']:g}x | "
            f"{r['deadline_misses']} of {r['steps']} | {r['deadline_miss_rate']:.1%} | {r['safe_steps']} | "
            f"{r['distance_m']:.1f} m | {r['distance_ratio_vs_host']:.1%} | {vs_lock} | {r['completed']} of {r['episodes']} | "
            f"{r['reward_ratio_vs_host']:.1%} |"
        )
    return head + "\n".join(lines) + "\n\n" + stall_line(stall) + "\n"


def pil_realtime_stage(cfg: Config) -> None:
    """DVC stage ``pil_realtime``."""
    lock_path = Path(cfg.paths.metrics) / "pil.json"
    lockstep_rows = None
    if lock_path.is_file():
        lock = json.loads(lock_path.read_text())
        if lock.get("mode") == "lockstep" and lock.get("precision") == cfg.pil.precision:
            lockstep_rows = lock["episodes"]
    with tracking.stage_run("pil_realtime", cfg, {"edge_runtime": cfg.edge.runtime, "pil_mode": "realtime"}):
        import mlflow

        rates, label, trial = [], "host", "?"
        try:
            for hz in cfg.pil.realtime_rates_hz:
                trial = rate_label(hz)
                log.info("real-time mode at %g Hz, %d episodes", hz, cfg.pil.realtime_episodes)
                report = run_pil(realtime_config(cfg, hz))
                label = "emulated" if report["emulated"] else cfg.edge.runtime
                row = summarise_rate(report, hz, cfg.env.policy_frequency, lockstep_rows)
                rates.append(row)
                log.info("%g Hz: %s", hz, {k: row[k] for k in ("deadline_misses", "safe_steps", "steps", "distance_m")})
                mlflow.log_metrics(_numeric(f"pil_realtime_{label}/{trial}", row))
            trial = "stall"
            stall = stall_trial(cfg)
            mlflow.log_metrics(_numeric(f"pil_realtime_{label}/stall", stall))
        except StageError as exc:  # recorded in MLflow; nothing is written
            record_failure(exc, failed_trial=trial)
            raise
        result = {"precision": cfg.pil.precision, "runtime": cfg.edge.runtime, "label": label, "rates": rates,
                  "stall": stall}
        text = markdown(rates, cfg.pil.precision, label, cfg.pil.safe_after_ms, stall)
        path = Path(cfg.paths.metrics) / "pil_realtime.json"
        report_md = Path(cfg.paths.reports) / "pil_realtime.md"
        atomic.write_json(path, result)
        atomic.write_text(report_md, text)
        mlflow.log_artifact(str(path))
        mlflow.log_artifact(str(report_md))
    print(text)


def _numeric(prefix: str, row: dict) -> dict[str, float]:
    return {f"{prefix}/{k}": float(v) for k, v in row.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(float(v))}
