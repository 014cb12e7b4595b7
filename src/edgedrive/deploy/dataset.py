"""The generate_dataset stage: the fp32 agent (ONNX, host onnxruntime) drives the evaluation episodes;
per step the frame, nav, predicted mean, sampled action and host inference latency are kept (the
reference every quantized model is compared against), per episode the thesis's Table 5.6 row."""

from __future__ import annotations

import json
import logging
import platform
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.deploy import bundle
from edgedrive.core.config import Config, EnvConfig
from edgedrive.edge.models import load_policy_pair
from edgedrive.sim.episodes import Episode, drive_episode, table_means
from edgedrive.sim.env import DriveEnv
from edgedrive.core.stage import StageError

log = logging.getLogger(__name__)

INDEX = "episodes.json"
TABLE_56 = ["sim_time_s", "reward", "distance_m", "inference_ms", "speed_kmh", "completed", "mean_abs_offset_m"]


def host_policy(bundle_dir: Path, sigma: float, seed: int, threads: int = 1):
    """The bundle's encoder + actor on host onnxruntime, sampling with ``sigma`` from a seeded rng."""
    manifest = bundle.verify_bundle(bundle_dir)
    files = manifest["files"]
    policy = load_policy_pair(
        bundle_dir / "encoder.onnx",
        files["encoder.onnx"]["sha256"],
        bundle_dir / "actor.onnx",
        files["actor.onnx"]["sha256"],
        threads=threads,
    )
    rng = np.random.default_rng(seed)

    def act(pixels: np.ndarray, nav: np.ndarray):
        start = time.perf_counter()
        action, mean = policy.act(pixels, nav, rng, sigma, False)
        return action, mean, {"inference": time.perf_counter() - start}

    return act


def bundle_episodes(
    env_cfg: EnvConfig, bundle_dir: Path, sigma: float, first_seed: int, episodes: int, keep_frames: bool,
    wrap_env=None, wrap_policy=None,
) -> Iterator[tuple[int, Episode]]:
    """``episodes`` episodes from the route's start, episode k on seed ``first_seed + k``, driven by the
    bundle on host onnxruntime sampling with ``sigma`` (its generator seeded with ``first_seed``)."""
    policy = host_policy(bundle_dir, sigma, first_seed)
    if wrap_policy is not None:
        policy = wrap_policy(policy)
    env = DriveEnv(env_cfg, training=False)
    if wrap_env is not None:
        env = wrap_env(env)
    try:
        for ep in range(episodes):
            yield ep, drive_episode(env, policy, seed=first_seed + ep, keep_frames=keep_frames)
    finally:
        env.close()


def evaluation_episodes(
    cfg: Config, bundle_dir: Path, keep_frames: bool, wrap_env=None, wrap_policy=None
) -> Iterator[tuple[int, Episode]]:
    """The evaluation episodes (``dataset.episodes`` from the route's start, episode k on seed
    ``dataset.seed + k``, sampling with ``dataset.sigma``) driven by the bundle on host onnxruntime. One
    definition for generate_dataset and for anything compared with it (the seed study, the replay, which
    passes ``wrap_env`` / ``wrap_policy`` to watch the env and the policy)."""
    d = cfg.dataset
    return bundle_episodes(cfg.env, bundle_dir, d.sigma, d.seed, d.episodes, keep_frames, wrap_env, wrap_policy)


def write_episode(directory: Path, index: int, episode: Episode) -> dict:
    name = f"episode-{index:03d}.npz"
    with atomic.target(directory / name, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **episode.arrays)
    return {"file": name, "steps": int(episode.summary["steps"])}


def load_dataset(directory: str | Path) -> tuple[dict, list[dict[str, np.ndarray]]]:
    """The index and every episode's arrays, each file checked against the index's sha256."""
    from edgedrive.train.shards import checked_file

    directory = Path(directory)
    index_path = directory / INDEX
    if not index_path.is_file():
        raise FileNotFoundError(f"evaluation dataset not found: {index_path} (run the generate_dataset stage)")
    index = json.loads(index_path.read_text())
    episodes = []
    for entry in index["episodes"]:
        path = checked_file(directory, entry, index_path, "dataset episode", StageError)
        with np.load(path, allow_pickle=False) as data:
            episodes.append({k: data[k] for k in data.files})
    return index, episodes


def generate_dataset_stage(cfg: Config) -> None:
    """DVC stage ``generate_dataset``."""
    from edgedrive.core.hashing import sha256_file

    d = cfg.dataset
    bundle_dir = Path(cfg.paths.onnx) / "fp32"
    with tracking.stage_run("generate_dataset", cfg):
        import mlflow

        rows = []
        with atomic.directory(cfg.paths.dataset) as tmp:
            entries = []
            for ep, episode in evaluation_episodes(cfg, bundle_dir, keep_frames=True):
                entry = write_episode(tmp, ep, episode)
                entry["sha256"] = sha256_file(tmp / entry["file"])
                entries.append(entry)
                row = {"episode": ep, **episode.summary}
                rows.append(row)
                mlflow.log_metrics(
                    {f"episode/{k}": float(v) for k, v in row.items() if isinstance(v, (int, float))}, step=ep
                )
                log.info("episode %d: %s", ep, {k: row[k] for k in ("distance_m", "reward", "outcome", "steps")})
            atomic.write_json(
                tmp / INDEX,
                {
                    "format": "edgedrive.eval-dataset/1",
                    "episodes": entries,
                    "seed": d.seed,
                    "sigma": d.sigma,
                    "bundle": bundle.read_bundle(bundle_dir)["files"],
                    "host_machine": platform.machine(),
                },
            )
        means = table_means(rows, TABLE_56)
        metrics = {
            "episodes": rows,
            "mean": means,
            "completed": int(sum(int(r["completed"]) for r in rows)),
            "collisions": int(sum(int(r["collision"]) for r in rows)),
        }
        atomic.write_json(Path(cfg.paths.metrics) / "generate_dataset.json", metrics)
        mlflow.log_metrics({f"host/{k}": v for k, v in means.items()})
        mlflow.log_metrics({"host/completed": metrics["completed"], "host/collisions": metrics["collisions"]})
        log.info("host fp32 (Table 5.6 columns, means over %d episodes): %s", d.episodes, means)
