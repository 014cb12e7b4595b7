"""Judging PPO policies by driving: seeded evaluation episodes (:func:`evaluate`, on the project's one
episode loop, ``edgedrive.sim.episodes``) and the selection tournament that decides which iteration's
policy train_ppo keeps.

Selection: every ``select_every_iterations`` the current policy drives ``select_episodes`` episodes (a
round, :func:`selection_round`); rounds rank by routes completed, then mean reward (:func:`round_rank`).
With finals (:func:`run_finals`) the ``select_finalists`` best rounds' policies each drive the same
fresh ``select_final_episodes`` episodes and the best of those wins. Every evaluation has its own seed
range (the ``*_SEED_OFFSET`` constants), apart from each other's and the collector's.
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

from edgedrive.core.config import Config
from edgedrive.sim.env import DriveEnv
from edgedrive.sim.episodes import EpisodeSpec, drive_episode, training_specs
from edgedrive.train.agent import StateBuilder
from edgedrive.train.ppo_setup import Agent
from edgedrive.train.vae import MeanEncoder

log = logging.getLogger(__name__)

EVAL_SEED_OFFSET = 10**6
"""train_ppo's final evaluation uses seeds ppo.seed + this + k."""

SELECTION_SEED_OFFSET = 2 * 10**6
"""Selection episodes use seeds ppo.seed + this + k: disjoint from the final evaluation's (ppo.seed +
10**6 + k) and from generate_dataset's (dataset.seed + k)."""

FINALS_SEED_OFFSET = 3 * 10**6
"""Finals episodes use seeds ppo.seed + this + k, the same for every finalist (a paired comparison)."""


# ---- evaluation episodes -----------------------------------------------------------------------
def episode_noise(seed: int, k: int) -> np.random.Generator:
    """The exploration noise of evaluation ``seed``'s episode ``k``: a stream of its own, so an episode
    drives the same whichever process drives it and whatever was driven before it."""
    return np.random.default_rng([seed, k])


@torch.no_grad()
def _drive(cfg: Config, actor_mean, encoder: MeanEncoder, sigma: float, seed: int, jobs: list[tuple[int, EpisodeSpec]],
           env: DriveEnv | None = None) -> list[tuple[int, dict]]:
    """Drive ``jobs`` (episode number, spec) in order; (episode number, its row) for each."""
    own = env is None
    env = DriveEnv(cfg.env, training=False) if own else env
    builder = StateBuilder.from_config(cfg.ppo)
    rows = []
    for k, spec in jobs:
        rng = episode_noise(seed, k)

        def policy(pixels: np.ndarray, nav: np.ndarray):
            state = builder(encoder(torch.from_numpy(pixels[None])), torch.from_numpy(nav[None]))
            mean = actor_mean(state)[0].numpy()
            return mean + sigma * rng.standard_normal(2).astype(np.float32), mean, {}

        summary = drive_episode(env, policy, spec.seed, keep_frames=False, options=spec.options()).summary
        rows.append((k, {
            # Reward and mean |offset| are the env's own running totals (float64, summed step by step), as
            # train_ppo has always reported them; the episode summary's np.sum of the rewards (pairwise)
            # and mean of the float32 nav offsets differ from them in the last bits.
            "reward": env.episode_reward,
            "distance_m": summary["distance_m"],
            "completed": summary["completed"],
            "mean_abs_offset_m": env.abs_offset_sum / env.steps,
            "steps": summary["steps"],
        }))
    if own:
        env.close()
    return rows


_WORKER_ENV: dict[str, DriveEnv] = {}


def _drive_in_worker(cfg: Config, actor_mean, encoder: MeanEncoder, sigma: float, seed: int,
                     jobs: list[tuple[int, EpisodeSpec]]) -> list[tuple[int, dict]]:
    """A pool process's share: one torch thread, and the env (its roads built once) kept between calls."""
    torch.set_num_threads(1)
    key = repr(cfg.env)
    if key not in _WORKER_ENV:
        _WORKER_ENV.clear()
        _WORKER_ENV[key] = DriveEnv(cfg.env, training=False)
    return _drive(cfg, actor_mean.eval(), encoder.eval(), sigma, seed, jobs, env=_WORKER_ENV[key])


_POOL: dict[int, ProcessPoolExecutor] = {}


def _pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes, started on first use and kept for the trainer's life (a
    selection round is a few episodes; starting processes for each would cost seconds every round)."""
    if workers not in _POOL:
        _POOL[workers] = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    return _POOL[workers]


def shutdown_pools() -> None:
    """Stop the evaluation processes (train_ppo calls this when it is done; also at exit)."""
    while _POOL:
        _POOL.popitem()[1].shutdown(cancel_futures=True)


atexit.register(shutdown_pools)


@torch.no_grad()
def evaluate(cfg: Config, agent: Agent, encoder: MeanEncoder, episodes: int, sigma: float, seed: int) -> list[dict]:
    """Episodes ``seed``, ``seed`` + 1, … in evaluation mode (always from the route's start) on the
    training distribution's roads in turn (``training_specs``: never a held-out track), episode k with
    exploration noise ``sigma`` from its own stream (:func:`episode_noise`); per episode its reward,
    distance, completion, mean |lane offset| and steps. ``ppo.eval_workers`` processes drive them (episode
    k in process k mod workers); the rows are the same with any number."""
    jobs = list(enumerate(training_specs(cfg.env, seed, episodes)))
    workers = min(cfg.ppo.eval_workers, len(jobs))
    if workers <= 1:
        rows = _drive(cfg, agent.actor_mean, encoder, sigma, seed, jobs)
    else:
        pool = _pool(workers)
        futures = [pool.submit(_drive_in_worker, cfg, agent.actor_mean, encoder, sigma, seed, jobs[j::workers])
                   for j in range(workers)]
        rows = sorted((row for f in futures for row in f.result()), key=lambda r: r[0])
    return [row for _, row in rows]


# ---- selection tournament ----------------------------------------------------------------------
def selection_score(episodes: list[dict]) -> float:
    """A selection round's score: the mean episode reward (distance, speed, centring and heading in one)."""
    if not episodes:
        raise ValueError("a selection round needs at least one episode")
    return float(np.mean([e["reward"] for e in episodes]))


def round_rank(r: dict) -> tuple[int, float]:
    """How selection rounds compare: routes completed first, then the mean reward. Reward alone favours
    slow drivers (a slower run earns more steps before the finish: a 420 m failure outscored the
    completed routes in one evaluation) while the target is finishing the route."""
    return int(r["completed"]), float(r["reward"])


def best_round(rounds: list[dict]) -> dict | None:
    """The best round by ``round_rank``; the earliest among equals (fewer frames for the same driving)."""
    top = top_rounds(rounds, 1)
    return top[0] if top else None


def top_rounds(rounds: list[dict], k: int) -> list[dict]:
    """The ``k`` best rounds by ``round_rank``, best first; the earlier of equals ranks higher."""
    order = sorted(range(len(rounds)), key=lambda i: (round_rank(rounds[i]), -i), reverse=True)
    return [rounds[i] for i in order[:k]]


def _round_row(state: dict, episodes: list[dict]) -> dict:
    return {
        "iteration": state["iteration"],
        "frames": state["frames"],
        "reward": selection_score(episodes),
        "distance_m": float(np.mean([e["distance_m"] for e in episodes])),
        "completed": int(sum(e["completed"] for e in episodes)),
        "mean_abs_offset_m": float(np.mean([e["mean_abs_offset_m"] for e in episodes])),
    }


@torch.no_grad()
def selection_round(cfg: Config, agent: Agent, encoder: MeanEncoder, state: dict, candidates: dict[int, dict]) -> dict[int, dict]:
    """Drive the selection episodes with the current policy, record the round in ``state["selection"]``
    and return the actor weights of the ``select_finalists`` best rounds so far (by iteration)."""
    import mlflow

    p = cfg.ppo
    episodes = evaluate(cfg, agent, encoder, p.select_episodes, p.sigma_min, seed=p.seed + SELECTION_SEED_OFFSET)
    row = _round_row(state, episodes)
    state["selection"].append(row)
    mlflow.log_metrics({f"select/{k}": float(v) for k, v in row.items() if k not in ("iteration", "frames")},
                       step=state["iteration"])
    keep = {r["iteration"] for r in top_rounds(state["selection"], p.select_finalists)}
    kept = {it: w for it, w in candidates.items() if it in keep}
    if row["iteration"] in keep:
        kept[row["iteration"]] = {k: v.detach().clone() for k, v in agent.actor_mean.state_dict().items()}
    return kept


@torch.no_grad()
def run_finals(cfg: Config, agent: Agent, encoder: MeanEncoder, state: dict, candidates: dict[int, dict]) -> dict:
    """The selection round whose policy is kept. With finals, each of the best ``select_finalists`` rounds'
    policies drives the same ``select_final_episodes`` episodes and the best by ``round_rank`` on them
    wins (the earliest among equals); the returned row carries the winner's ``final_*`` fields and
    ``state["finals"]`` lists every finalist's. A round's screening score is noisy and, for the best of
    many rounds, biased upward: the finals are fresh episodes. ``agent.actor_mean`` is left holding a
    finalist's weights: the caller loads the chosen round's from ``candidates``."""
    import mlflow

    p = cfg.ppo
    finalists = top_rounds(state["selection"], p.select_finalists)
    if p.select_final_episodes == 0:
        return finalists[0]
    finals = []
    for r in sorted(finalists, key=lambda r: r["iteration"]):
        agent.actor_mean.load_state_dict(candidates[r["iteration"]])
        episodes = evaluate(cfg, agent, encoder, p.select_final_episodes, p.sigma_min, seed=p.seed + FINALS_SEED_OFFSET)
        final = _round_row({"iteration": r["iteration"], "frames": r["frames"]}, episodes)
        finals.append(final)
        log.info("finals: iteration %d completed %d/%d, mean reward %.2f, distance %.1f m",
                 final["iteration"], final["completed"], p.select_final_episodes, final["reward"], final["distance_m"])
        mlflow.log_metrics({f"finals/{k}": float(v) for k, v in final.items() if k not in ("iteration", "frames")},
                           step=r["iteration"])
    state["finals"] = finals
    winner = best_round(finals)
    chosen = next(r for r in state["selection"] if r["iteration"] == winner["iteration"])
    return {**chosen, "final_completed": winner["completed"], "final_reward": winner["reward"],
            "final_distance_m": winner["distance_m"], "final_mean_abs_offset_m": winner["mean_abs_offset_m"]}
