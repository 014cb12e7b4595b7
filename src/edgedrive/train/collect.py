"""The collect stage: drive the exploration controller and write camera frames for the VAE as shards."""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.core.progress import progress as progress_of
from edgedrive.train import shards
from edgedrive.core.config import Config
from edgedrive.sim.controller import ExplorationController
from edgedrive.sim.env import OUTCOMES, DriveEnv

log = logging.getLogger(__name__)


def collect_frames(cfg: Config, out_dir: Path, progress: bool = True) -> dict:
    """Drive ``cfg.collect.frames`` steps and write shards + manifest into ``out_dir``; return stats."""
    c = cfg.collect
    rng = np.random.default_rng(c.seed)
    env = DriveEnv(cfg.env, training=True)
    controller = ExplorationController(
        rng, c.offset_amplitude_m, c.speed_low_kmh, c.speed_high_kmh, c.random_action_prob, c.steer_noise
    )
    obs, _ = env.reset(seed=c.seed)
    entries: list[shards.ShardEntry] = []
    frames = np.empty((c.shard_size, cfg.env.image.height, cfg.env.image.width, 3), np.uint8)
    navs = np.empty((c.shard_size, 5), np.float32)
    outcomes: Counter[str] = Counter()
    road_frames: Counter[str] = Counter()  # frames per road: every road of env.train_set should be seen
    filled = 0
    start = time.perf_counter()
    for _ in progress_of(range(c.frames), "collect", "frame", enabled=progress):
        frames[filled], navs[filled] = obs["pixels"], obs["nav"]
        road_frames[env.sim.track] += 1
        filled += 1
        if filled == c.shard_size:
            entries.append(shards.write_shard(out_dir, len(entries), frames, navs))
            filled = 0
        obs, _, terminated, truncated, info = env.step(controller.act(env))
        if terminated or truncated:
            outcomes[OUTCOMES[info["outcome"]]] += 1
            obs, _ = env.reset()
    if filled:
        entries.append(shards.write_shard(out_dir, len(entries), frames[:filled], navs[:filled]))
    seconds = time.perf_counter() - start
    env.close()
    stats = {
        "frames": c.frames,
        "shards": len(entries),
        "episodes": int(sum(outcomes.values())),
        "seconds": round(seconds, 3),
        "steps_per_s": round(c.frames / seconds, 1),
        **{f"outcome_{k}": int(v) for k, v in sorted(outcomes.items())},
        "roads": len(road_frames),
        "frames_per_road": dict(sorted(road_frames.items())),
    }
    # The manifest is part of the frames' DVC hash: the run's timing stays out of it (it is in the metrics).
    content = {k: v for k, v in stats.items() if k not in ("seconds", "steps_per_s")}
    shards.write_manifest(
        out_dir,
        entries,
        {"image_shape": [cfg.env.image.height, cfg.env.image.width, 3], "seed": c.seed, "stats": content},
    )
    return stats


def collect_stage(cfg: Config) -> None:
    """DVC stage ``collect``: frames to ``paths.frames``, metrics to ``paths.metrics/collect.json``."""
    with tracking.stage_run("collect", cfg):
        import mlflow

        with atomic.directory(cfg.paths.frames) as tmp:
            stats = collect_frames(cfg, tmp)
            mlflow.log_metrics({k: float(v) for k, v in stats.items() if isinstance(v, (int, float))})
            mlflow.log_artifact(str(tmp / shards.MANIFEST))
        atomic.write_json(Path(cfg.paths.metrics) / "collect.json", stats)
        log.info("collected %d frames in %d shards (%.0f steps/s)", stats["frames"], stats["shards"], stats["steps_per_s"])
