"""The pil_realtime stage: the PIL closed loop in real-time mode, at each rate of ``pil.realtime_rates_hz``.

In real-time mode the simulator does not wait: it ticks every 1/rate s of wall-clock time and, when the
edge node's answer has not arrived by a tick, applies the previous action again (a deadline miss). The
simulated world always advances 1/``env.policy_frequency`` s per tick, so at rate = policy_frequency it
runs in real time, and at a higher rate it runs faster than the wall clock: the edge then has 1/rate s
of wall-clock time per simulated step, which is how a tighter deadline (a faster policy rate on the same
device) is tested without changing the driving task. Per rate the report gives the deadline misses and
what they did to distance and reward, beside the lock-step and host figures of the same episodes.
"""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import numpy as np

from edgedrive import atomic, tracking
from edgedrive.config import Config
from edgedrive.pil import run_pil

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
        "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in sorted({r["outcome"] for r in rows})},
        "distance_ratio_vs_host": report["distance_ratio"],
        "reward_ratio_vs_host": report["reward_ratio"],
        "round_trip_ms_median": report["latency"].get("round_trip_ms_median", float("nan")),
    }
    if lockstep_rows is not None and len(lockstep_rows) >= len(rows):
        lock = float(np.mean([r["distance_m"] for r in lockstep_rows[: len(rows)]]))
        out["distance_ratio_vs_lockstep"] = out["distance_m"] / lock if lock else float("nan")
    return out


def markdown(rates: list[dict], precision: str, label: str) -> str:
    head = (
        f"Real-time PIL, {precision} on the {label} edge: the simulator ticks at the rate; a late answer "
        "holds the last action.\n\n"
        "| rate (deadline) | sim / wall clock | misses | miss rate | distance | vs host | vs lock-step | completed | reward vs host |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rates:
        vs_lock = f"{r['distance_ratio_vs_lockstep']:.1%}" if "distance_ratio_vs_lockstep" in r else "–"
        lines.append(
            f"| {r['rate_hz']:g} Hz ({r['deadline_ms']:.0f} ms) | {r['speedup_vs_wall_clock']:g}x | "
            f"{r['deadline_misses']} of {r['steps']} | {r['deadline_miss_rate']:.1%} | {r['distance_m']:.1f} m | "
            f"{r['distance_ratio_vs_host']:.1%} | {vs_lock} | {r['completed']} of {r['episodes']} | "
            f"{r['reward_ratio_vs_host']:.1%} |"
        )
    return head + "\n".join(lines) + "\n"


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

        rates, label = [], "host"
        for hz in cfg.pil.realtime_rates_hz:
            log.info("real-time mode at %g Hz, %d episodes", hz, cfg.pil.realtime_episodes)
            report = run_pil(realtime_config(cfg, hz))
            label = "emulated" if report["emulated"] else cfg.edge.runtime
            row = summarise_rate(report, hz, cfg.env.policy_frequency, lockstep_rows)
            rates.append(row)
            log.info("%g Hz: %s", hz, {k: row[k] for k in ("deadline_misses", "steps", "distance_m", "distance_ratio_vs_host")})
            mlflow.log_metrics(
                {
                    f"pil_realtime_{label}/{rate_label(hz)}/{k}": float(v)
                    for k, v in row.items()
                    if isinstance(v, (int, float)) and np.isfinite(float(v))
                }
            )
        result = {"precision": cfg.pil.precision, "runtime": cfg.edge.runtime, "label": label, "rates": rates}
        path = Path(cfg.paths.metrics) / "pil_realtime.json"
        report_md = Path(cfg.paths.reports) / "pil_realtime.md"
        atomic.write_json(path, result)
        atomic.write_text(report_md, markdown(rates, cfg.pil.precision, label))
        mlflow.log_artifact(str(path))
        mlflow.log_artifact(str(report_md))
    print(markdown(rates, cfg.pil.precision, label))
