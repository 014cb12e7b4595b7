"""Why did an evaluation episode end where it did? ``python -m edgedrive.evaluate.replay`` drives generate_dataset's
episodes again (same bundle, seeds and noise order, host onnxruntime), checks that each one reproduces
the recorded distance, and prints what the recorded arrays do not hold: the traffic. For every episode
the closest approach to the vehicle ahead (bumper gap and time to collision), and for the episodes that
failed, their last steps: route distance, speed, throttle (mean and applied), lane offset and the
vehicle ahead.

  python -m edgedrive.evaluate.replay                 # every episode of the committed params.yaml's dataset
  python -m edgedrive.evaluate.replay --episodes 4 7 --last 30

A diagnostic beside the pipeline, not a stage: it writes nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgedrive.core.config import Config, load
from edgedrive.deploy.dataset import evaluation_episodes
from edgedrive.sim.env import DriveEnv
from edgedrive.sim.route import Pose, Route, wrap_delta
from edgedrive.sim.track import KMH_PER_MS

CORRIDOR_M = 2.5
"""A vehicle is 'ahead' when its lateral offset from the route lane is within this of the ego's."""
LOOK_AHEAD_M = 60.0
"""Vehicles farther ahead along the route than this are ignored."""


@dataclass(frozen=True)
class Ahead:
    gap_m: float
    """Bumper-to-bumper gap along the route."""
    speed_kmh: float
    lateral_m: float
    """The vehicle's lateral offset minus the ego's (positive: to the right)."""


def time_to_collision(gap_m: float, ego_speed_ms: float, other_speed_ms: float) -> float:
    """Seconds until the gap closes at the current speeds; infinite when it does not close."""
    closing = ego_speed_ms - other_speed_ms
    if closing <= 0.0:
        return math.inf
    return max(gap_m, 0.0) / closing


def vehicle_ahead(route: Route, ego, vehicles, me: Pose | None = None) -> Ahead | None:
    """The nearest vehicle ahead of ``ego`` along the route, inside the ego's corridor (``me``: the ego's
    route pose, when the caller has it already)."""
    me = me or route.pose(ego.position, ego.heading, ego.lane_index)
    best: Ahead | None = None
    for v in vehicles:
        if v is ego:
            continue
        pose = route.pose(v.position, v.heading, v.lane_index)
        along = wrap_delta(pose.loop_m - me.loop_m, route.length)
        lateral = pose.offset_m - me.offset_m
        if not 0.0 < along <= LOOK_AHEAD_M or abs(lateral) > CORRIDOR_M:
            continue
        gap = along - (ego.LENGTH + v.LENGTH) / 2
        if best is None or gap < best.gap_m:
            best = Ahead(gap, float(v.speed * KMH_PER_MS), lateral)
    return best


class TrafficProbe:
    """A DriveEnv that notes, before every step, the ego's state and the vehicle ahead."""

    def __init__(self, env: DriveEnv) -> None:
        self.env = env
        self.rows: list[dict] = []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, **kwargs):
        self.rows = []
        return self.env.reset(**kwargs)

    def step(self, action):
        ego = self.env.sim.vehicle
        pose = self.env.route.pose(ego.position, ego.heading, ego.lane_index)
        ahead = vehicle_ahead(self.env.route, ego, self.env.sim.road.vehicles, pose)
        self.rows.append(
            {
                "distance_m": float(self.env.route_distance),
                "speed_kmh": float(ego.speed * KMH_PER_MS),
                "throttle": float(action[0]),
                "steer": float(action[1]),
                "offset_m": float(pose.offset_m),
                "ahead": ahead,
                "ttc_s": time_to_collision(ahead.gap_m, ego.speed, ahead.speed_kmh / KMH_PER_MS) if ahead else math.inf,
            }
        )
        return self.env.step(action)


def replay(cfg: Config, episodes: set[int] | None = None):
    """Drive the dataset's episodes in order (the noise rng is shared, so each episode needs the ones
    before it); yield (episode index, summary, per-step rows, means) for those in ``episodes``."""
    traffic: TrafficProbe | None = None
    means: list[float] = []

    def probe(env: DriveEnv) -> TrafficProbe:
        nonlocal traffic
        traffic = TrafficProbe(env)
        return traffic

    def recording(policy):
        def act(pixels, nav):
            action, mean, times = policy(pixels, nav)
            means.append(float(mean[0]))
            return action, mean, times
        return act

    driven = evaluation_episodes(cfg, Path(cfg.paths.onnx) / "fp32", False, wrap_env=probe, wrap_policy=recording)
    for ep, episode in driven:
        if episodes is None or ep in episodes:
            yield ep, episode.summary, traffic.rows, list(means)
        means.clear()


def _fmt_ahead(row: dict) -> str:
    a = row["ahead"]
    if a is None:
        return "no vehicle ahead"
    return f"ahead {a.gap_m:5.1f} m at {a.speed_kmh:4.1f} km/h (lateral {a.lateral_m:+.1f} m), TTC {_fmt_ttc(row['ttc_s'])}"


def _fmt_ttc(seconds: float) -> str:
    return "—" if math.isinf(seconds) else f"{seconds:.1f} s"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.evaluate.replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--episodes", type=int, nargs="*", help="default: all")
    parser.add_argument("--last", type=int, default=20, help="steps printed before a failure")
    args = parser.parse_args(argv)
    cfg = load(args.params)
    recorded_path = Path(cfg.paths.metrics) / "generate_dataset.json"
    recorded = {}
    if recorded_path.is_file():
        recorded = {e["episode"]: e for e in json.loads(recorded_path.read_text())["episodes"]}
    mismatches = 0
    for ep, summary, rows, means in replay(cfg, set(args.episodes) if args.episodes else None):
        rec = recorded.get(ep)
        same = rec is not None and rec["steps"] == summary["steps"] and np.isclose(rec["distance_m"], summary["distance_m"])
        mismatches += rec is not None and not same
        check = "no record to compare" if rec is None else ("reproduces the record" if same else
                f"DIFFERS from the record ({rec['outcome']} at {rec['distance_m']:.1f} m)")
        ttcs = [r["ttc_s"] for r in rows]
        gaps = [r["ahead"].gap_m for r in rows if r["ahead"] is not None]
        closest = f"min gap {min(gaps):.1f} m" if gaps else "no vehicle ahead at any step"
        print(f"episode {ep}: {summary['outcome']} at {summary['distance_m']:.1f} m after {summary['steps']} steps "
              f"({check}); {closest}, min TTC {_fmt_ttc(min(ttcs, default=math.inf))}")
        if summary["outcome"] != "route_complete":
            for row, mean in list(zip(rows, means))[-args.last:]:
                print(f"  {row['distance_m']:6.1f} m  {row['speed_kmh']:5.1f} km/h  throttle mean {mean:+.2f} "
                      f"applied {row['throttle']:+.2f}  offset {row['offset_m']:+.2f} m  {_fmt_ahead(row)}")
    if mismatches:
        print(f"error: {mismatches} episode(s) did not reproduce generate_dataset's record: is the workspace's "
              "bundle the one that generated it (dvc status)?", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
