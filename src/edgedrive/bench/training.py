"""Throughput figures of this machine, in one run (figures, not timed tests):

1. simulator steps/s, single process, with the pixels + nav observation (``DriveEnv`` in training mode,
   resets counted in), split into physics (``sim.advance``) and rendering (``renderer.render``) ms/step;
2. PPO training frames/s with 2 collector workers (``MultiSyncCollector``) and with 1 (in-process
   ``Collector``), by calling :func:`edgedrive.train.ppo.train` for a fixed number of frames on a config copy
   whose paths point to a temporary directory;
3. the VAE mean encoder's single-frame latency on 1 thread.

``python -m edgedrive.bench.training [--frames N] [--frames-per-batch N] [--sim-steps N] [--out [PATH]]
[--overrides KEY=VALUE ...]``. One MLflow run named ``bench`` (tag ``stage=bench``) holds the figures;
each PPO training is a nested run. On a shared machine the absolute figures move with the load; the
2-worker / 1-worker ratio cancels a steady load but not one that changes between the two trainings, so
each training also reports the share of the cores it got (and the load average is printed).
"""

from __future__ import annotations

import argparse
import copy
import logging
import math
import os
import resource
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edgedrive.core import atomic, tracking
from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, ConfigError, from_dict, validate

log = logging.getLogger(__name__)

# Targets of the thesis's setup on this 2-core machine. They belong in conf/gates once that group exists.
TARGET_SIM_STEPS_PER_S = 150.0
"""Simulator steps per second, single process, pixels + nav observation."""
TARGET_PPO_FPS_2_WORKERS = 150.0
"""PPO training frames per second with 2 collector workers (steady state: first iteration excluded)."""

DEFAULT_FRAMES = 4096
DEFAULT_FRAMES_PER_BATCH = 1024
DEFAULT_SIM_STEPS = 2000
DEFAULT_ENCODER_REPEATS = 200


# ---- simulator ---------------------------------------------------------------------------------
class _Stopwatch:
    """Accumulated wall time of the calls to one function (wrapped on an instance, not on the class)."""

    def __init__(self, fn: Callable) -> None:
        self.fn, self.seconds, self.calls = fn, 0.0, 0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1


def bench_sim(cfg: Config, steps: int, policy: str = "follower", seed: int = 0) -> dict[str, float]:
    """Steps/s of ``DriveEnv`` (training mode) and its physics / rendering ms per step.

    Timed: ``env.step`` and the resets the episodes' ends call for (resets are part of the throughput a
    collector sees); not timed: constructing the env, its first reset and choosing the actions."""
    from edgedrive.sim.controller import LaneFollower
    from edgedrive.sim.env import DriveEnv

    if policy not in ("follower", "random"):
        raise ValueError(f"policy must be 'follower' or 'random', got {policy!r}")
    env = DriveEnv(cfg.env, training=True)
    rng = np.random.default_rng(seed)
    follower = LaneFollower(target_speed_kmh=cfg.env.initial_speed_kmh)
    env.reset(seed=seed)
    physics = env.sim.advance = _Stopwatch(env.sim.advance)
    render = env.renderer.render = _Stopwatch(env.renderer.render)
    env_seconds = 0.0
    resets = 0
    try:
        for _ in range(steps):
            action = follower.act(env) if policy == "follower" else rng.uniform(-1, 1, 2).astype(np.float32)
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
                resets += 1
            env_seconds += time.perf_counter() - t0
    finally:
        env.close()
    ms = 1e3 / steps
    return {
        "sim_steps_per_s": steps / env_seconds,
        "sim_physics_ms_per_step": physics.seconds * ms,
        "sim_render_ms_per_step": render.seconds * ms,
        "sim_other_ms_per_step": (env_seconds - physics.seconds - render.seconds) * ms,
        "sim_resets": float(resets),
        "sim_steps": float(steps),
    }


# ---- encoder -----------------------------------------------------------------------------------
@torch.no_grad()
def bench_encoder(vae_path: str | Path, height: int, width: int, repeats: int, seed: int = 0) -> dict[str, float]:
    """Single-frame latency of the VAE mean encoder (what the agent and the export run), on 1 thread."""
    from edgedrive.train.vae import MeanEncoder, load_vae

    encoder = MeanEncoder(load_vae(vae_path).encoder).eval()
    frame = torch.from_numpy(np.random.default_rng(seed).integers(0, 256, (1, height, width, 3), dtype=np.uint8))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(10):  # warm-up: allocator and kernel selection
            encoder(frame)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            encoder(frame)
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    ms = np.asarray(times) * 1e3
    return {"encoder_ms_median": float(np.median(ms)), "encoder_ms_p95": float(np.percentile(ms, 95))}


# ---- PPO ---------------------------------------------------------------------------------------
def ppo_config(cfg: Config, workdir: Path, vae_path: str, num_workers: int, frames: int, frames_per_batch: int) -> Config:
    """A copy of ``cfg`` that trains ``frames`` frames with ``num_workers`` workers, reading the VAE at
    ``vae_path`` and writing everything else under ``workdir`` (nothing lands in the repository)."""
    out = copy.deepcopy(cfg)
    p = out.ppo
    p.num_workers, p.frames_per_batch, p.total_frames = num_workers, frames_per_batch, frames
    if p.minibatch_size > frames_per_batch:
        p.minibatch_size = frames_per_batch
    paths = out.paths
    paths.vae = vae_path
    paths.frames = str(workdir / "frames")
    paths.policy = str(workdir / "policy.pt")
    paths.ppo_checkpoint = str(workdir / "checkpoints")
    paths.metrics, paths.plots, paths.reports = (str(workdir / d) for d in ("metrics", "plots", "reports"))
    return validate(out)


def fps_figures(history: list[dict], seconds_total: float) -> dict[str, float]:
    """Frames/s from ``train``'s per-iteration history: steady (first iteration excluded, which carries
    the workers' start-up), over all iterations, and over the whole ``train`` call (``seconds_total``);
    and the steady split into collection (frames/s while collecting) and the update (s per iteration)."""
    if not history:
        raise ValueError("training ran no iteration")
    frames = [r["frames"] - (history[i - 1]["frames"] if i else 0) for i, r in enumerate(history)]
    seconds = [f / r["frames_per_s"] for f, r in zip(frames, history)]
    collect = [f / r["collect_frames_per_s"] for f, r in zip(frames, history)]
    steady = slice(1, None) if len(history) > 1 else slice(None)
    n_steady = len(frames[steady])
    return {
        "fps": sum(frames[steady]) / sum(seconds[steady]),
        "fps_incl_first": sum(frames) / sum(seconds),
        "fps_incl_startup": sum(frames) / seconds_total,
        "collect_fps": sum(frames[steady]) / sum(collect[steady]),
        "update_s_per_iteration": (sum(seconds[steady]) - sum(collect[steady])) / n_steady,
        "iterations": float(len(history)),
    }


def timed_train(cfg: Config, run_name: str, part: str) -> tuple[dict, dict[str, float]]:
    """``edgedrive.train.ppo.train`` on ``cfg`` (a :func:`ppo_config`) in a nested MLflow run: its result and
    its frames/s figures (:func:`fps_figures`) with the share of the cores it got."""
    import mlflow

    from edgedrive.train.ppo import train

    threads = torch.get_num_threads()  # train() and the in-process collector's env set it; put it back
    try:
        with mlflow.start_run(run_name=run_name, nested=True, tags={"bench_part": part}):
            cpu0, t0 = _cpu_seconds(), time.perf_counter()
            result = train(cfg)
            seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
    finally:
        torch.set_num_threads(threads)
    figures = fps_figures(result["state"]["history"], seconds)
    figures["cpu_share"] = cpu_share(cpu, seconds)
    return result, figures


def bench_ppo(cfg: Config, num_workers: int) -> dict[str, float]:
    """Train ``cfg`` (a :func:`ppo_config`) in a nested MLflow run; its frames/s figures."""
    name = f"ppo_{num_workers}_worker{'s' if num_workers > 1 else ''}"
    return timed_train(cfg, f"bench/{name}", name)[1]


def cpu_share(cpu_seconds: float, wall_seconds: float) -> float:
    """How much of the machine a run got: on a shared machine a low share explains a low figure."""
    return cpu_seconds / (wall_seconds * len(os.sched_getaffinity(0)))


def _cpu_seconds() -> float:
    """CPU time of this process and of its reaped children (the collector workers, once shut down)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def prepare_vae(cfg: Config, workdir: Path) -> tuple[str, str]:
    """(path, description): ``cfg.paths.vae`` if that file exists, else a freshly initialised VAE saved
    under ``workdir`` (same architecture and sizes, so the throughput is the same)."""
    from edgedrive.train.vae import VAE, save_vae

    if Path(cfg.paths.vae).is_file():
        return str(Path(cfg.paths.vae).resolve()), f"trained ({cfg.paths.vae})"
    torch.manual_seed(cfg.vae.seed)
    path = workdir / "vae.pt"
    save_vae(path, VAE(cfg.vae.latent_dim, cfg.env.image.height, cfg.env.image.width, cfg.vae.channels, cfg.vae.hidden))
    return str(path), f"freshly initialised VAE of the config's sizes ({cfg.paths.vae} not found)"


# ---- the whole benchmark -----------------------------------------------------------------------
@dataclass
class BenchResult:
    metrics: dict[str, float]
    vae_source: str
    info: dict[str, Any]


def run_bench(
    cfg: Config,
    frames: int = DEFAULT_FRAMES,
    frames_per_batch: int = DEFAULT_FRAMES_PER_BATCH,
    sim_steps: int = DEFAULT_SIM_STEPS,
    sim_policy: str = "follower",
    encoder_repeats: int = DEFAULT_ENCODER_REPEATS,
    workers: Sequence[int] = (2, 1),
) -> BenchResult:
    """All figures, in an active MLflow run (``train`` logs to it); see the module docstring."""
    frames = math.ceil(frames / frames_per_batch) * frames_per_batch  # whole iterations only
    m: dict[str, float] = {"load_avg_1m_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="edgedrive-bench-") as tmp:
        workdir = Path(tmp)
        vae_path, vae_source = prepare_vae(cfg, workdir)
        # built (and validated) before anything is measured, so a bad size fails in a second, not minutes
        runs = {n: ppo_config(cfg, workdir / f"ppo_{n}", vae_path, n, frames, frames_per_batch) for n in workers}
        log.info("simulator: %d steps (%s actions)", sim_steps, sim_policy)
        m.update(bench_sim(cfg, sim_steps, sim_policy, seed=cfg.ppo.seed))
        log.info("encoder: %d single-frame passes on 1 thread", encoder_repeats)
        m.update(bench_encoder(vae_path, cfg.env.image.height, cfg.env.image.width, encoder_repeats))
        for n, run_cfg in runs.items():
            log.info("PPO: %d frames, %d per batch, %d worker(s)", frames, frames_per_batch, n)
            for key, value in bench_ppo(run_cfg, n).items():
                m[f"ppo_{key}_{n}w"] = value
    if "ppo_fps_2w" in m and "ppo_fps_1w" in m:
        m["ppo_fps_ratio_2w_1w"] = m["ppo_fps_2w"] / m["ppo_fps_1w"]
        m["ppo_fps_incl_first_ratio_2w_1w"] = m["ppo_fps_incl_first_2w"] / m["ppo_fps_incl_first_1w"]
    m["load_avg_1m_end"] = os.getloadavg()[0]
    info = {
        "frames": frames,
        "frames_per_batch": frames_per_batch,
        "sim_policy": sim_policy,
        "cpus": len(os.sched_getaffinity(0)),
        "torch": torch.__version__,
        "experiment_name": cfg.experiment_name,
    }
    return BenchResult(m, vae_source, info)


def _verdict(value: float, target: float) -> str:
    return f">= {target:g}  {'met' if value >= target else 'NOT met'}"


def format_table(result: BenchResult) -> str:
    """The figures as a readable table: label, value, unit, target."""
    m, i = result.metrics, result.info
    rows: list[tuple[str, str, float, str, str]] = []  # (label, key, value, unit, target)

    def row(label: str, key: str, unit: str, target: str = "") -> None:
        if key in m:
            rows.append((label, key, m[key], unit, target))

    row("simulator, 1 process (pixels+nav)", "sim_steps_per_s", "steps/s", _verdict(m["sim_steps_per_s"], TARGET_SIM_STEPS_PER_S))
    row("  physics (sim.advance)", "sim_physics_ms_per_step", "ms/step")
    row("  rendering (renderer.render)", "sim_render_ms_per_step", "ms/step")
    row("  rest (pose, reward, resets)", "sim_other_ms_per_step", "ms/step")
    for n in (2, 1):
        what = f"PPO training, {n} worker{'s' if n > 1 else ''}"
        target = _verdict(m[f"ppo_fps_{n}w"], TARGET_PPO_FPS_2_WORKERS) if n == 2 and f"ppo_fps_{n}w" in m else ""
        row(f"{what} (1st iteration excluded)", f"ppo_fps_{n}w", "frames/s", target)
        row("  all iterations", f"ppo_fps_incl_first_{n}w", "frames/s")
        row("  whole train() call (with start-up)", f"ppo_fps_incl_startup_{n}w", "frames/s")
        row("  collection only (1st excluded)", f"ppo_collect_fps_{n}w", "frames/s")
        row("  update (GAE + PPO epochs)", f"ppo_update_s_per_iteration_{n}w", "s/iter")
        row("  share of all cores it got (train call)", f"ppo_cpu_share_{n}w", "fraction")
    row("ratio 2 workers / 1 worker", "ppo_fps_ratio_2w_1w", "x")
    row("  all iterations", "ppo_fps_incl_first_ratio_2w_1w", "x")
    row("encoder, 1 frame, 1 thread (median)", "encoder_ms_median", "ms")
    row("  95th percentile", "encoder_ms_p95", "ms")
    width = max(len(r[0]) for r in rows)
    lines = [
        f"edgedrive bench: experiment {i['experiment_name']}, {i['cpus']} CPUs, torch {i['torch']}, "
        f"load average {m['load_avg_1m_start']:.2f} -> {m['load_avg_1m_end']:.2f}",
        f"VAE: {result.vae_source}; PPO: {i['frames']} frames, {i['frames_per_batch']} per batch; "
        f"simulator: {int(m['sim_steps'])} steps, {i['sim_policy']} actions, {int(m['sim_resets'])} resets",
        "",
        f"{'figure':<{width}}  {'value':>10}  {'unit':<8}  target",
        "-" * (width + 36),
    ]
    lines += [f"{label:<{width}}  {value:>10.2f}  {unit:<8}  {target}".rstrip() for label, _, value, unit, target in rows]
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.bench.training", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="PPO frames per training run")
    parser.add_argument("--frames-per-batch", type=int, default=DEFAULT_FRAMES_PER_BATCH, help="PPO frames per iteration")
    parser.add_argument("--sim-steps", type=int, default=DEFAULT_SIM_STEPS, help="simulator steps to time")
    parser.add_argument("--sim-policy", choices=("follower", "random"), default="follower", help="actions of the simulator run")
    parser.add_argument("--encoder-repeats", type=int, default=DEFAULT_ENCODER_REPEATS, help="timed encoder passes")
    parser.add_argument(
        "--out", nargs="?", const="", default=None, metavar="PATH",
        help="also write the figures as JSON (default path: <paths.metrics>/bench.json)",
    )
    parser.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE", help="Hydra overrides, e.g. experiment=smoke")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark, print the table, log to MLflow; the process exit code."""
    logging.basicConfig(level=logging.INFO, format="[bench] %(levelname)s %(message)s")
    args = parse_args(argv)
    for name in ("frames", "frames_per_batch", "sim_steps", "encoder_repeats"):
        if getattr(args, name) <= 0:
            print(f"[bench] error: --{name.replace('_', '-')} must be > 0", file=sys.stderr)
            return 2
    try:
        cfg = from_dict(compose_params(args.overrides))
    except ConfigError as exc:
        print(f"[bench] error: {exc}", file=sys.stderr)
        return 2
    out = None if args.out is None else Path(args.out or Path(cfg.paths.metrics) / "bench.json")
    try:  # the PPO sizes must suit the config (multiples of workers and minibatch): check before the run
        for n in (2, 1):
            ppo_config(cfg, Path("."), cfg.paths.vae, n, args.frames, args.frames_per_batch)
    except ConfigError as exc:
        print(f"[bench] error: {exc}", file=sys.stderr)
        return 2
    import mlflow

    with tracking.stage_run("bench", cfg):
        result = run_bench(cfg, args.frames, args.frames_per_batch, args.sim_steps, args.sim_policy, args.encoder_repeats)
        mlflow.log_metrics(result.metrics)
        mlflow.log_params({f"bench.{k}": str(v) for k, v in {**result.info, "vae": result.vae_source}.items()})
    print(format_table(result))
    if out is not None:
        atomic.write_json(out, {**result.metrics, "vae": result.vae_source, **result.info})
        print(f"\nwritten: {out}")
    return 0


if __name__ == "__main__":  # collector workers are spawned and re-import modules: guard the entry point
    sys.exit(main())
