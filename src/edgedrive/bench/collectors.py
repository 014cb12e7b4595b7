"""PPO training frames/s with each collector, in one run (figures, not tests): the multiprocess collector
with 2 workers, and TorchRL's RayCollector (``ppo.collector: ray``) with 1 and 2 remote collectors.

The same config, the same frames and the same seed for each; the Ray instance is started once (or
joined, ``--address``) before the first training, so each training's figures include its actors'
start-up (``fps_incl_startup``) but not the cluster's. Ratios are taken within the run, the load that a
shared machine adds being the same for all (``--rounds R`` alternates the order and takes medians).

    python -m edgedrive.bench.collectors [--frames 4096] [--frames-per-batch 1024] [--rounds 1]
        [--address ADDR] [--out reports/bench_collectors.md] [--overrides KEY=VALUE ...]

Logged to MLflow as run ``bench_collectors``; each training is a nested run.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import torch

from edgedrive.bench.training import ppo_config, prepare_vae, timed_train
from edgedrive.core import tracking
from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, ConfigError, from_dict, validate

log = logging.getLogger(__name__)

DEFAULT_FRAMES = 4096
DEFAULT_FRAMES_PER_BATCH = 1024
VARIANTS = (("multiprocess", 2), ("ray", 1), ("ray", 2))
"""(collector, workers) trained by the benchmark, in this order in the first round."""
FIGURES = ("fps", "fps_incl_startup", "collect_fps", "update_s_per_iteration")


def variant_name(collector: str, workers: int) -> str:
    return f"{collector}_{workers}"


def variant_config(cfg: Config, workdir: Path, vae_path: str, collector: str, workers: int, frames: int,
                   frames_per_batch: int) -> Config:
    """:func:`edgedrive.bench.training.ppo_config` with the collector set; a joined Ray instance is the
    benchmark's, so the config names no address."""
    out = ppo_config(cfg, workdir / variant_name(collector, workers), vae_path, workers, frames, frames_per_batch)
    out.ppo.collector, out.ppo.ray_address = collector, ""
    return validate(out)


def ratios(medians: dict[str, dict[str, float]]) -> dict[str, float]:
    """Ray's frames/s against the multiprocess collector's, and 2 remote collectors against 1."""
    out = {}
    for key in ("fps", "fps_incl_startup", "collect_fps"):
        mp, r1, r2 = (medians.get(variant_name(*v), {}).get(key) for v in VARIANTS)
        if mp and r2:
            out[f"ratio_{key}_ray_2_over_multiprocess_2"] = r2 / mp
        if r1 and r2:
            out[f"ratio_{key}_ray_2_over_ray_1"] = r2 / r1
    return out


def run(cfg: Config, frames: int, frames_per_batch: int, rounds: int, address: str) -> dict[str, float]:
    """Every variant ``rounds`` times (order reversed every other round), in the active MLflow run: the
    medians of each variant's figures (``<variant>_<figure>``) and the ratios."""
    import ray

    from edgedrive.train.ray_collection import init_config

    frames = math.ceil(frames / frames_per_batch) * frames_per_batch
    seen: dict[str, dict[str, list[float]]] = {}
    metrics = {"load_avg_1m_start": os.getloadavg()[0], "cpus": float(len(os.sched_getaffinity(0)))}
    with tempfile.TemporaryDirectory(prefix="edgedrive-bench-collectors-") as tmp:
        workdir = Path(tmp)
        vae_path, _ = prepare_vae(cfg, workdir)
        configs = {v: variant_config(cfg, workdir, vae_path, *v, frames, frames_per_batch) for v in VARIANTS}
        ray.init(**init_config(address))
        try:
            for r in range(rounds):
                for variant in VARIANTS if r % 2 == 0 else VARIANTS[::-1]:
                    name = variant_name(*variant)
                    log.info("round %d: %s, %d frames, %d per batch", r + 1, name, frames, frames_per_batch)
                    _, figures = timed_train(configs[variant], f"bench_collectors/{name}", name)
                    for key in FIGURES:
                        seen.setdefault(name, {}).setdefault(key, []).append(figures[key])
        finally:
            ray.shutdown()
    medians = {name: {k: statistics.median(v) for k, v in figs.items()} for name, figs in seen.items()}
    for name, figs in medians.items():
        metrics.update({f"{name}_{k}": v for k, v in figs.items()})
    metrics.update(ratios(medians))
    metrics["load_avg_1m_end"] = os.getloadavg()[0]
    metrics.update(frames=float(frames), frames_per_batch=float(frames_per_batch), rounds=float(rounds))
    return metrics


def format_table(m: dict[str, float]) -> str:
    lines = [f"edgedrive bench_collectors: {int(m['cpus'])} CPUs, {int(m['frames'])} frames, "
             f"{int(m['frames_per_batch'])} per batch, {int(m['rounds'])} round(s), load average "
             f"{m['load_avg_1m_start']:.2f} -> {m['load_avg_1m_end']:.2f}", "",
             f"{'collector':<16} {'frames/s':>9} {'with start-up':>14} {'collection':>11} {'update s/it':>12}"]
    for variant in VARIANTS:
        name = variant_name(*variant)
        if f"{name}_fps" in m:
            lines.append(f"{name:<16} {m[f'{name}_fps']:>9.1f} {m[f'{name}_fps_incl_startup']:>14.1f} "
                         f"{m[f'{name}_collect_fps']:>11.1f} {m[f'{name}_update_s_per_iteration']:>12.2f}")
    lines.append("")
    for key, value in m.items():
        if key.startswith("ratio_"):
            lines.append(f"{key}: {value:.2f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="[bench_collectors] %(levelname)s %(message)s")
    parser = argparse.ArgumentParser(prog="python -m edgedrive.bench.collectors", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES)
    parser.add_argument("--frames-per-batch", type=int, default=DEFAULT_FRAMES_PER_BATCH)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--address", default="", help="a Ray cluster to join (default: start a local instance)")
    parser.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=None, metavar="PATH",
                        help="also write the table as a Markdown file (the README quotes reports/bench_collectors.md)")
    args = parser.parse_args(argv)
    if min(args.frames, args.frames_per_batch, args.rounds) <= 0:
        print("[bench_collectors] error: --frames, --frames-per-batch and --rounds must be > 0", file=sys.stderr)
        return 2
    try:
        cfg = from_dict(compose_params(args.overrides))
        for variant in VARIANTS:  # sizes that do not divide fail now, not after a training
            variant_config(cfg, Path("."), cfg.paths.vae, *variant, args.frames, args.frames_per_batch)
    except ConfigError as exc:
        print(f"[bench_collectors] error: {exc}", file=sys.stderr)
        return 2
    import mlflow

    threads = torch.get_num_threads()
    with tracking.stage_run("bench_collectors", cfg):
        metrics = run(cfg, args.frames, args.frames_per_batch, args.rounds, args.address)
        mlflow.log_metrics(metrics)
    torch.set_num_threads(threads)
    table = format_table(metrics)
    print(table)
    if args.out is not None:
        from edgedrive.core import atomic

        atomic.write_text(args.out, "```\n" + table + "\n```\n")
        print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":  # collector workers are spawned and re-import modules: guard the entry point
    sys.exit(main())
