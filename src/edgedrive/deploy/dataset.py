"""The generate_dataset stage: the fp32 agent (ONNX, host onnxruntime) drives the evaluation episodes;
per step the frame, nav, predicted mean and sampled action are kept (the reference every quantized model
is compared against), per episode the thesis's Table 5.6 row.

The dataset (``paths.dataset``: one .npz per episode and the index) holds only data, the same bytes for
the same bundle, params and seed: each episode's spec and driving summary are in the index (the host
table the PIL compares against, :func:`host_rows`). What the wall clock measured, the host inference
latency per step and each episode's wall time, goes to the stage's metrics file only, in the rows
labelled ``timing_label: host``."""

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
from edgedrive.core.config import DEFAULT_SET, Config, EnvConfig
from edgedrive.edge.models import load_policy_pair
from edgedrive.sim.episodes import Episode, EpisodeSpec, drive_episode, evaluation_specs, table_means
from edgedrive.sim.env import DriveEnv
from edgedrive.core.stage import StageError

log = logging.getLogger(__name__)

INDEX = "episodes.json"
INDEX_FORMAT = "edgedrive.eval-dataset/2"
"""/2: each episode's entry carries its spec and driving summary; no timings in the index or the files."""
TIMING_LABEL = "host"
"""Whose clock the metrics rows' timings (``inference_ms``, ``wall_time_s``) are: the host's wall time."""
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
    env_cfg: EnvConfig, bundle_dir: Path, sigma: float, first_seed: int, episodes: int | list[EpisodeSpec],
    keep_frames: bool, wrap_env=None, wrap_policy=None,
) -> Iterator[tuple[int, Episode]]:
    """Episodes from the route's start driven by the bundle on host onnxruntime sampling with ``sigma``
    (its generator seeded with ``first_seed``): the given specs in order, or, for a count, episode k on
    seed ``first_seed + k`` on ``env_cfg``'s road and traffic."""
    specs = episodes if isinstance(episodes, list) else [EpisodeSpec(first_seed + k) for k in range(episodes)]
    policy = host_policy(bundle_dir, sigma, first_seed)
    if wrap_policy is not None:
        policy = wrap_policy(policy)
    env = DriveEnv(env_cfg, training=False)
    if wrap_env is not None:
        env = wrap_env(env)
    try:
        for ep, spec in enumerate(specs):
            yield ep, drive_episode(env, policy, seed=spec.seed, keep_frames=keep_frames, options=spec.options())
    finally:
        env.close()


def evaluation_episodes(
    cfg: Config, bundle_dir: Path, keep_frames: bool, wrap_env=None, wrap_policy=None
) -> Iterator[tuple[int, Episode]]:
    """The evaluation episodes (:func:`~edgedrive.sim.episodes.evaluation_specs`: ``dataset.episodes``
    per evaluation set, sampling with ``dataset.sigma``) driven by the bundle on host onnxruntime. One
    definition for generate_dataset and for anything compared with it (the seed study, the replay, which
    passes ``wrap_env`` / ``wrap_policy`` to watch the env and the policy)."""
    d = cfg.dataset
    specs = evaluation_specs(d, cfg.env)
    return bundle_episodes(cfg.env, bundle_dir, d.sigma, d.seed, specs, keep_frames, wrap_env, wrap_policy)


def set_summaries(rows: list[dict]) -> dict[str, dict]:
    """Per evaluation set (in the rows' order): the Table 5.6 means, routes completed and collisions,
    over that set's episodes."""
    out: dict[str, dict] = {}
    for name in dict.fromkeys(str(r.get("set", DEFAULT_SET)) for r in rows):
        mine = [r for r in rows if str(r.get("set", DEFAULT_SET)) == name]
        out[name] = {
            "episodes": len(mine),
            "tracks": sorted({str(r["track"]) for r in mine if r.get("track") is not None}),
            "mean": table_means(mine, TABLE_56),
            "completed": int(sum(int(r["completed"]) for r in mine)),
            "collisions": int(sum(int(r["collision"]) for r in mine)),
        }
    return out


def write_episode(directory: Path, index: int, episode: Episode) -> dict:
    """Write the episode's arrays; its index entry's file fields (name and sha256)."""
    from edgedrive.core.hashing import sha256_file

    name = f"episode-{index:03d}.npz"
    with atomic.target(directory / name, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **episode.arrays)
    return {"file": name, "sha256": sha256_file(directory / name)}


def read_index(directory: str | Path) -> tuple[Path, dict]:
    """The dataset's index (its path, its content)."""
    index_path = Path(directory) / INDEX
    if not index_path.is_file():
        raise FileNotFoundError(f"evaluation dataset not found: {index_path} (run the generate_dataset stage)")
    return index_path, json.loads(index_path.read_text())


def host_rows(directory: str | Path) -> list[dict]:
    """The host's episode table from the dataset's index, in order: per episode its index, spec and
    driving summary (nothing measured: the timings are in generate_dataset's metrics)."""
    index_path, index = read_index(directory)
    rows = [{k: v for k, v in entry.items() if k not in ("file", "sha256")} for entry in index["episodes"]]
    if any("distance_m" not in r for r in rows):
        raise StageError(f"{index_path} is an older dataset without the episodes' summaries: run generate_dataset again")
    return rows


def load_dataset(directory: str | Path) -> tuple[dict, list[dict[str, np.ndarray]]]:
    """The index and every episode's arrays, each file checked against the index's sha256."""
    from edgedrive.train.shards import checked_file

    directory = Path(directory)
    index_path, index = read_index(directory)
    episodes = []
    for entry in index["episodes"]:
        path = checked_file(directory, entry, index_path, "dataset episode", StageError)
        with np.load(path, allow_pickle=False) as data:
            episodes.append({k: data[k] for k in data.files})
    return index, episodes


def generate_dataset_stage(cfg: Config) -> None:
    """DVC stage ``generate_dataset``: the dataset (data only) and the metrics (its rows with the host
    timings)."""
    d = cfg.dataset
    bundle_dir = Path(cfg.paths.onnx) / "fp32"
    with tracking.stage_run("generate_dataset", cfg):
        import mlflow

        rows = []
        specs = evaluation_specs(d, cfg.env)
        with atomic.directory(cfg.paths.dataset) as tmp:
            entries = []
            for ep, episode in evaluation_episodes(cfg, bundle_dir, keep_frames=True):
                data = {"episode": ep, **specs[ep].record(), **episode.summary}
                entries.append(write_episode(tmp, ep, episode) | data)
                row = data | episode.timing_summary() | {"timing_label": TIMING_LABEL}
                rows.append(row)
                mlflow.log_metrics(
                    {f"episode/{k}": float(v) for k, v in row.items() if isinstance(v, (int, float))}, step=ep
                )
                log.info("episode %d: %s", ep, {k: row[k] for k in ("set", "track", "distance_m", "reward", "outcome", "steps")})
            atomic.write_json(
                tmp / INDEX,
                {
                    "format": INDEX_FORMAT,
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
            "sets": set_summaries(rows),
        }
        atomic.write_json(Path(cfg.paths.metrics) / "generate_dataset.json", metrics)
        mlflow.log_metrics({f"host/{k}": v for k, v in means.items()})
        mlflow.log_metrics({"host/completed": metrics["completed"], "host/collisions": metrics["collisions"]})
        for name, summary in metrics["sets"].items():
            mlflow.log_metrics({f"host/{name}/{k}": v for k, v in summary["mean"].items()})
            mlflow.log_metrics({f"host/{name}/completed": summary["completed"], f"host/{name}/collisions": summary["collisions"]})
            log.info("host fp32, set %s (%d episodes): %d completed, %d collisions, means %s", name,
                     summary["episodes"], summary["completed"], summary["collisions"], summary["mean"])
