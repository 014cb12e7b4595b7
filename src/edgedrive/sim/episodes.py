"""Driving whole evaluation episodes with any policy (host onnxruntime, or the edge node over TCP) and
summarising them in the thesis's table columns."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from edgedrive.core.config import DEFAULT_SET, DatasetConfig, EnvConfig
from edgedrive.sim.env import OUTCOMES, DriveEnv

# policy(pixels, nav) -> (action, mean, timings in seconds by name)
Policy = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, dict[str, float]]]


class EpisodeAborted(RuntimeError):
    """The policy failed mid-episode (e.g. the edge node died); carries the partial record."""

    def __init__(self, reason: str, steps: int) -> None:
        super().__init__(reason)
        self.reason = reason
        self.steps = steps


@dataclass(frozen=True)
class EpisodeSpec:
    """Which episode to drive: its seed (the start's traffic placement and the simulator's randomness),
    its road and its traffic (None: the env's current ones), and the evaluation set it belongs to."""

    seed: int
    track: str | None = None
    other_vehicles: int | None = None
    set: str = DEFAULT_SET

    def options(self) -> dict:
        """``DriveEnv.reset``'s options for this episode."""
        out: dict = {}
        if self.track is not None:
            out["track"] = self.track
        if self.other_vehicles is not None:
            out["other_vehicles"] = self.other_vehicles
        return out

    def record(self) -> dict:
        """The spec as a table row's fields."""
        return {"set": self.set, "seed": self.seed, "track": self.track, "other_vehicles": self.other_vehicles}

    @classmethod
    def from_record(cls, row: dict) -> "EpisodeSpec":
        return cls(int(row["seed"]), row.get("track"), row.get("other_vehicles"), str(row.get("set", DEFAULT_SET)))


def evaluation_specs(dataset: DatasetConfig, env: EnvConfig) -> list[EpisodeSpec]:
    """The evaluation episodes, the sets interleaved (each set's episode 0, then each set's episode 1,
    ...): ``dataset.episodes`` per set, episode k on seed ``dataset.seed + k`` and the set's track k
    (cycling through them), with a traffic count drawn in the set's range from a generator seeded by that
    seed. No sets: ``env.track`` and ``env.other_vehicles``.

    Interleaved, because the sampling noise of an evaluation is one stream across its episodes (the
    host's generator and the edge node's are each seeded once): the PIL's first ``pil.episodes``
    episodes then are the dataset's first, with the same noise, and still cover every set."""
    if not dataset.sets:
        return [EpisodeSpec(dataset.seed + k, env.track, env.other_vehicles) for k in range(dataset.episodes)]
    specs = []
    for k in range(dataset.episodes):
        seed = dataset.seed + k
        for name, track_set in dataset.sets.items():
            tracks = track_set.specs()
            low, high = track_set.other_vehicles_min, track_set.other_vehicles_max
            traffic = low if low == high else int(np.random.default_rng(seed).integers(low, high + 1))
            specs.append(EpisodeSpec(seed, tracks[k % len(tracks)], traffic, name))
    return specs


def training_specs(env: EnvConfig, first_seed: int, episodes: int) -> list[EpisodeSpec]:
    """Episodes on the training distribution in evaluation mode (train_ppo's selection and final
    evaluation): episode k on seed ``first_seed + k`` and ``env.train_set``'s track k (cycling), traffic
    drawn in its range from that seed. An empty set: ``env.track`` and ``env.other_vehicles``."""
    tracks = env.train_set.specs()
    if not tracks:
        return [EpisodeSpec(first_seed + k) for k in range(episodes)]
    low, high = env.train_set.other_vehicles_min, env.train_set.other_vehicles_max
    return [EpisodeSpec(first_seed + k, tracks[k % len(tracks)],
                        int(np.random.default_rng(first_seed + k).integers(low, high + 1)), "train")
            for k in range(episodes)]


@dataclass
class Episode:
    """One episode: its data, the per-step arrays and the summary row (the same for the same seed and
    params when the policy is), apart from what the wall clock measured while it was driven: the
    policy's timings in seconds per step by name (e.g. ``inference``) and the episode's wall time."""

    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict[str, float | int | str] = field(default_factory=dict)
    timings: dict[str, np.ndarray] = field(default_factory=dict)
    wall_time_s: float = float("nan")

    def timing_summary(self) -> dict[str, float]:
        """The measured columns of the episode's row, wall time on the clock of the process that drove
        it: ``wall_time_s`` and each timing's mean per step in ms (``<name>_ms``; NaN for no steps)."""
        means = {f"{k}_ms": float(np.mean(v) * 1e3) if len(v) else float("nan") for k, v in self.timings.items()}
        return {"wall_time_s": self.wall_time_s, **means}


def episode_summary(env: DriveEnv, info: dict, rewards: list, speeds: list, offsets: list) -> dict:
    """The table row of a finished episode (the thesis's columns and ours)."""
    outcome = OUTCOMES[int(info["outcome"])]
    return {
        "steps": len(rewards),
        "sim_time_s": len(rewards) / env.cfg.policy_frequency,
        "reward": float(np.sum(rewards)),
        "distance_m": float(info["route_distance"]),
        "completed": int(info["route_complete"] > 0),
        "outcome": outcome,
        "collision": int(outcome == "collision"),
        "speed_kmh": float(np.mean(speeds)),
        "mean_abs_offset_m": float(np.mean(offsets)),
    }


@dataclass
class StepLog:
    """What every evaluation episode records per env step, whoever chose the action (a local policy, the
    edge in lock-step, or the edge against a deadline): reward, speed and |lane offset|."""

    rewards: list[float] = field(default_factory=list)
    speeds: list[float] = field(default_factory=list)
    offsets: list[float] = field(default_factory=list)

    def step(self, env: DriveEnv, action: np.ndarray) -> tuple[dict, dict, bool]:
        """Apply ``action``; record the step; (observation, info, episode over)."""
        obs, reward, terminated, truncated, info = env.step(action)
        self.rewards.append(reward)
        self.speeds.append(info["speed_kmh"])
        self.offsets.append(abs(float(obs["nav"][3])))
        return obs, info, terminated or truncated

    def summary(self, env: DriveEnv, info: dict) -> dict:
        return episode_summary(env, info, self.rewards, self.speeds, self.offsets)


def drive_episode(env: DriveEnv, policy: Policy, seed: int, keep_frames: bool, options: dict | None = None) -> Episode:
    """Run one episode from the route's start (``env`` in evaluation mode); ``options`` may name its road
    and traffic (``EpisodeSpec.options``)."""
    obs, info = env.reset(seed=seed, options=options)
    pixels, navs, means, actions = [], [], [], []
    record = StepLog()
    timings: dict[str, list[float]] = {}
    wall = time.perf_counter()
    done = False
    while not done:
        try:
            action, mean, times = policy(obs["pixels"], obs["nav"])
        except Exception as exc:  # the caller decides whether this is fatal; the episode is not
            raise EpisodeAborted(f"{type(exc).__name__}: {exc}", len(record.rewards)) from exc
        if keep_frames:
            pixels.append(obs["pixels"])
        navs.append(obs["nav"])
        means.append(np.asarray(mean, np.float32))
        actions.append(np.asarray(action, np.float32))
        for key, value in times.items():
            timings.setdefault(key, []).append(value)
        obs, info, done = record.step(env, action)
    wall = time.perf_counter() - wall
    arrays = {
        "nav": np.asarray(navs, np.float32),
        "mean": np.asarray(means, np.float32),
        "action": np.asarray(actions, np.float32),
        "reward": np.asarray(record.rewards, np.float32),
    }
    if keep_frames:
        arrays["pixels"] = np.asarray(pixels, np.uint8)
    return Episode(arrays, record.summary(env, info), {k: np.asarray(v, np.float64) for k, v in timings.items()}, wall)


def table_means(rows: list[dict], keys: list[str]) -> dict[str, float]:
    """Average of each numeric column over episodes."""
    return {k: float(np.mean([float(r[k]) for r in rows])) for k in keys if all(k in r for r in rows)}
