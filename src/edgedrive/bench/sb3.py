"""Our TorchRL PPO against stable-baselines3's PPO, in one run (figures, not tests).

Both train on the same environment wrapper (``edgedrive.train.state_env.StateObservation``: frames encoded by
the frozen VAE inside each worker process), with the same number of workers (TorchRL
``MultiSyncCollector`` / SB3 ``SubprocVecEnv``), the same frames, the same rollout length and the same
PPO settings from ``conf/ppo`` (epochs, minibatch, learning rate, γ, λ, clip, entropy and value
coefficients, gradient clip, 500-300-100 Tanh networks). What differs is what each library does by
design: SB3 learns its Gaussian's log-std (started at our σ_start) where ours follows the thesis's
σ schedule, SB3 initialises its layers orthogonally, and SB3 clips actions to the box where our actor's
mean is tanh-squashed.

    python -m edgedrive.bench.sb3 [--frames 8192] [--frames-per-batch 2048] [--rounds 1] [--overrides ...]

Printed per trainer: frames/s over the whole training (worker start-up included) and in steady state
(first iteration excluded), and the mean episode reward of the episodes that ended in the last quarter
of the frames; then ours / SB3. With ``--rounds R`` the pair runs R times in alternating order (ours
first, then SB3 first, ...) so a load that drifts through the run does not favour one side; ratios use
the medians. Logged to MLflow as run ``bench_sb3``. stable-baselines3 is a benchmark-only extra
(``pip install .[bench]``): nothing in the pipeline imports it.
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from edgedrive.core import tracking
from edgedrive.bench.training import _cpu_seconds, cpu_share, ppo_config, prepare_vae, timed_train
from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, ConfigError, from_dict
from edgedrive.train.rl_math import linear_lr

log = logging.getLogger(__name__)

TARGET_RATIO = 1.25
"""Ours / SB3 frames/s (steady state) that issue 4 asks for."""
DEFAULT_FRAMES = 8192
DEFAULT_FRAMES_PER_BATCH = 2048
LAST_SHARE = 0.25
"""The reward 'reached' is the mean over episodes that ended in this last share of the frames."""


def late_reward(ends: Sequence[tuple[float, float, float]], total_frames: int, share: float = LAST_SHARE) -> float:
    """Mean episode reward over the (frame, reward, weight) ends at frame > (1 - share) * total; weights
    count episodes (a per-iteration mean of n episodes has weight n). NaN when no episode ended there."""
    late = [(r, w) for f, r, w in ends if f > (1.0 - share) * total_frames and w > 0]
    weight = sum(w for _, w in late)
    return sum(r * w for r, w in late) / weight if weight else math.nan


# ---- ours ----------------------------------------------------------------------------------------
def run_ours(cfg: Config) -> dict[str, float]:
    """``edgedrive.train.ppo.train`` on ``cfg`` (a :func:`edgedrive.bench.training.ppo_config`), in a nested run."""
    result, fps = timed_train(cfg, "bench_sb3/torchrl", "torchrl")
    history = result["state"]["history"]
    ends = [(r["frames"], r["episode_reward"], r["episodes_ended"]) for r in history if "episode_reward" in r]
    return {
        "fps": fps["fps"],
        "fps_incl_startup": fps["fps_incl_startup"],
        "frames": float(result["state"]["frames"]),
        "episodes": float(result["state"]["episodes"]),
        "late_reward": late_reward(ends, cfg.ppo.total_frames),
        "cpu_share": fps["cpu_share"],
    }


# ---- stable-baselines3 ---------------------------------------------------------------------------
def _sb3_env(cfg: Config, seed: int):
    """One SB3 worker's env: the shared wrapper under SB3's Monitor (episode returns for the report)."""
    from stable_baselines3.common.monitor import Monitor

    from edgedrive.train.state_env import make_state_env

    p = cfg.ppo
    env = Monitor(make_state_env(cfg.env, cfg.paths.vae, p, training=True))
    env.reset(seed=seed)
    return env


def run_sb3(cfg: Config) -> dict[str, float]:
    """SB3 PPO with the same settings, workers and frames as ``cfg``."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    p = cfg.ppo

    class Timeline(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollout_starts: list[float] = []
            self.ends: list[tuple[float, float, float]] = []

        def _on_rollout_start(self) -> None:
            self.rollout_starts.append(time.perf_counter())

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.ends.append((float(self.num_timesteps), float(info["episode"]["r"]), 1.0))
            return True

    threads = torch.get_num_threads()
    cpu0, t0 = _cpu_seconds(), time.perf_counter()
    # distinct seeded worker envs (ours are seeded by TorchRL's set_seed, edgedrive.train.ppo_setup.make_collector; the
    # throughput comparison does not need the same episodes), and TorchRL's start method: spawned workers
    # are this process's children, so their CPU time counts in cpu_share (forkserver's would not)
    venv = SubprocVecEnv(
        [functools.partial(_sb3_env, cfg, p.seed + 1000 * (i + 1)) for i in range(p.num_workers)], start_method="spawn"
    )
    try:
        torch.set_num_threads(2)  # as our learner
        model = PPO(
            "MlpPolicy",
            venv,
            n_steps=p.frames_per_batch // p.num_workers,
            batch_size=p.minibatch_size,
            n_epochs=p.ppo_epochs,
            # ours: linear_lr over the frames; SB3 passes the fraction of the run left
            learning_rate=lambda remaining: linear_lr(
                round((1.0 - remaining) * p.total_frames), p.total_frames, p.lr, p.lr_final_fraction
            ),
            gamma=p.gamma,
            gae_lambda=p.lmbda,
            clip_range=p.clip_epsilon,
            ent_coef=p.entropy_coef,
            vf_coef=p.critic_coef,
            max_grad_norm=p.max_grad_norm,
            normalize_advantage=True,
            policy_kwargs={
                "net_arch": {"pi": list(p.actor_hidden), "vf": list(p.critic_hidden)},
                "activation_fn": torch.nn.Tanh,
                "log_std_init": math.log(p.sigma_start),
            },
            seed=p.seed,
            device="cpu",
            verbose=0,
        )
        timeline = Timeline()
        model.learn(total_timesteps=p.total_frames, callback=timeline)
        t_end = time.perf_counter()
        frames = float(model.num_timesteps)
    finally:
        venv.close()
        torch.set_num_threads(threads)
    seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
    marks = [*timeline.rollout_starts, t_end]
    per_iter = np.diff(marks)
    steady = per_iter[1:] if len(per_iter) > 1 else per_iter
    return {
        "fps": p.frames_per_batch * len(steady) / float(np.sum(steady)),
        "fps_incl_startup": frames / (t_end - t0),
        "frames": frames,
        "episodes": float(len(timeline.ends)),
        "late_reward": late_reward(timeline.ends, p.total_frames),
        "cpu_share": cpu_share(cpu, seconds),
    }


# ---- the comparison ------------------------------------------------------------------------------
def run_comparison(cfg: Config, frames: int, frames_per_batch: int, rounds: int) -> dict[str, float]:
    """Both trainers ``rounds`` times, alternating who goes first; medians and ratios. Inside an active
    MLflow run (ours logs its training to a nested run)."""
    frames = math.ceil(frames / frames_per_batch) * frames_per_batch
    runs: dict[str, list[dict[str, float]]] = {"torchrl": [], "sb3": []}
    m: dict[str, float] = {"load_avg_1m_start": os.getloadavg()[0], "frames": float(frames), "rounds": float(rounds)}
    with tempfile.TemporaryDirectory(prefix="edgedrive-bench-sb3-") as tmp:
        workdir = Path(tmp)
        vae_path, _ = prepare_vae(cfg, workdir)
        for r in range(rounds):
            order = ("torchrl", "sb3") if r % 2 == 0 else ("sb3", "torchrl")
            for name in order:
                run_cfg = ppo_config(cfg, workdir / f"{name}-{r}", vae_path, cfg.ppo.num_workers, frames, frames_per_batch)
                log.info("round %d: %s, %d frames, %d per batch, %d workers", r + 1, name, frames, frames_per_batch, cfg.ppo.num_workers)
                runs[name].append(run_ours(run_cfg) if name == "torchrl" else run_sb3(run_cfg))
    for name, results in runs.items():
        for key in results[0]:
            m[f"{name}_{key}"] = float(np.median([res[key] for res in results]))
    m["ratio_fps"] = m["torchrl_fps"] / m["sb3_fps"]
    m["ratio_fps_incl_startup"] = m["torchrl_fps_incl_startup"] / m["sb3_fps_incl_startup"]
    m["load_avg_1m_end"] = os.getloadavg()[0]
    return m


def format_table(m: dict[str, float], workers: int, frames_per_batch: int) -> str:
    rows = [
        ("frames/s, steady (1st iteration excluded)", "fps", "frames/s"),
        ("frames/s, whole training (with start-up)", "fps_incl_startup", "frames/s"),
        ("frames trained", "frames", ""),
        ("episodes ended", "episodes", ""),
        (f"mean episode reward, last {LAST_SHARE:.0%} of frames", "late_reward", ""),
        ("share of all cores used", "cpu_share", "fraction"),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [
        f"PPO: ours (TorchRL) vs stable-baselines3, {int(m['frames'])} frames, {frames_per_batch} per batch, "
        f"{workers} workers, {int(m['rounds'])} round(s); load average {m['load_avg_1m_start']:.2f} -> {m['load_avg_1m_end']:.2f}",
        "",
        f"{'figure':<{width}}  {'ours':>10}  {'SB3':>10}  {'ours/SB3':>8}",
        "-" * (width + 36),
    ]
    for label, key, _ in rows:
        ours, sb3 = m[f"torchrl_{key}"], m[f"sb3_{key}"]
        ratio = f"{ours / sb3:8.2f}" if key.startswith("fps") and sb3 else ""
        lines.append(f"{label:<{width}}  {ours:>10.2f}  {sb3:>10.2f}  {ratio}".rstrip())
    verdict = "met" if m["ratio_fps"] >= TARGET_RATIO else "NOT met"
    lines += ["", f"steady frames/s ratio ours / SB3: {m['ratio_fps']:.2f}x (target >= {TARGET_RATIO}x: {verdict})"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="[bench_sb3] %(levelname)s %(message)s")
    parser = argparse.ArgumentParser(prog="python -m edgedrive.bench.sb3", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames per training (rounded up to whole batches)")
    parser.add_argument("--frames-per-batch", type=int, default=DEFAULT_FRAMES_PER_BATCH, help="frames per PPO iteration")
    parser.add_argument("--rounds", type=int, default=1, help="runs of the pair, alternating order")
    parser.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE", help="Hydra overrides, e.g. experiment=smoke")
    args = parser.parse_args(argv)
    for name in ("frames", "frames_per_batch", "rounds"):
        if getattr(args, name) <= 0:
            print(f"[bench_sb3] error: --{name.replace('_', '-')} must be > 0", file=sys.stderr)
            return 2
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("[bench_sb3] error: stable-baselines3 is not installed: pip install '.[bench]'", file=sys.stderr)
        return 2
    try:
        cfg = from_dict(compose_params(args.overrides))
        ppo_config(cfg, Path("."), cfg.paths.vae, cfg.ppo.num_workers, args.frames, args.frames_per_batch)
    except ConfigError as exc:
        print(f"[bench_sb3] error: {exc}", file=sys.stderr)
        return 2
    import mlflow

    with tracking.stage_run("bench_sb3", cfg):
        m = run_comparison(cfg, args.frames, args.frames_per_batch, args.rounds)
        mlflow.log_metrics(m)
    print(format_table(m, cfg.ppo.num_workers, args.frames_per_batch))
    return 0


if __name__ == "__main__":  # workers are spawned and re-import modules: guard the entry point
    sys.exit(main())
