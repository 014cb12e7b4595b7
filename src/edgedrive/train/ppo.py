"""The thesis's PPO on TorchRL: the training loop and the train_ppo stage around it (as TorchRL's
sota-implementations keep ``ppo.py`` to the loop).

``train``: collect a batch, GAE, ``ppo_epochs`` of clipped-loss minibatch updates, step the fixed-σ
exploration schedule, log, and every so often run a selection round and save a resumable checkpoint;
at the end keep the selected iteration's policy. ``train_and_record`` (the stage) then evaluates it and
writes the policy file, the metrics, the CSVs and the learning curves.

Where the rest lives: the env, agent, GAE, loss and collector are built in
:mod:`edgedrive.train.ppo_setup`; policy file, training checkpoint and SIGTERM handling in
:mod:`edgedrive.train.ppo_checkpoints`; evaluation episodes and the selection tournament in
:mod:`edgedrive.train.ppo_eval`; the per-iteration figures, CSVs and plots in
:mod:`edgedrive.train.ppo_report`.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from edgedrive.core import atomic, tracking
from edgedrive.core.config import Config, PpoConfig
from edgedrive.train.ppo_checkpoints import StopOnSigterm, resume_training_checkpoint, save_policy, save_training_checkpoint
from edgedrive.train.ppo_eval import EVAL_SEED_OFFSET, evaluate, run_finals, selection_round, shutdown_pools
from edgedrive.train.ppo_report import episode_stats, history_csv, mlflow_names, plot_history, selection_csv
from edgedrive.train.ppo_setup import (
    Agent,
    build_agent,
    collector_seed,
    deterministic_torch,
    fingerprint,
    make_advantage,
    make_collector,
    make_loss,
)
from edgedrive.train.rl_math import linear_lr, sigma_schedule
from edgedrive.train.vae import MeanEncoder, load_vae

log = logging.getLogger(__name__)

LEARNER_THREADS = 2
"""Torch threads of the learner process (the PPO updates); every collector worker runs on one."""

LOSS_KEYS = {
    "loss_objective": "policy_loss",
    "loss_critic": "value_loss",
    "loss_entropy": "entropy_loss",
    "entropy": "entropy",
    "kl_approx": "approx_kl",
    "clip_fraction": "clip_fraction",
}
"""ClipPPOLoss's outputs → the per-iteration row's names (means over the iteration's updates)."""


# ---- schedule and gradients --------------------------------------------------------------------
def exploration_sigma(p: PpoConfig, state: dict) -> float:
    """The exploration std after ``state``'s episodes or frames (``ppo.sigma_decay_unit``)."""
    return sigma_schedule(state[p.sigma_decay_unit], p.sigma_start, p.sigma_decay, p.sigma_decay_every, p.sigma_min)


def grad_norm(parameters) -> float:
    """The L2 norm of the gradients of ``parameters`` (those without a gradient count as zero)."""
    grads = [q.grad.detach().reshape(-1) for q in parameters if q.grad is not None]
    return float(torch.linalg.vector_norm(torch.cat(grads))) if grads else 0.0


# ---- the loop ----------------------------------------------------------------------------------
def train(cfg: Config, progress_every: int = 1) -> dict:
    """Train PPO, resuming from ``paths.ppo_checkpoint`` when a matching checkpoint is there; return the
    loop's state, the agent (holding the selected iteration's policy when selection is on), the latent
    size, the checkpoint's path and the selected round (None without selection)."""
    p = cfg.ppo
    if not Path(cfg.paths.vae).is_file():
        raise FileNotFoundError(f"VAE model not found: {cfg.paths.vae} (run the train_vae stage)")
    torch.manual_seed(p.seed)
    latent_dim = load_vae(cfg.paths.vae).latent_dim
    agent = build_agent(p, latent_dim)
    advantage = make_advantage(p, agent)
    loss_module = make_loss(p, agent)
    optim = torch.optim.Adam(loss_module.parameters(), lr=p.lr)

    ckpt_path = Path(cfg.paths.ppo_checkpoint) / "last.pt"
    fp = fingerprint(cfg, cfg.paths.vae)
    fresh = {"iteration": 0, "frames": 0, "episodes": 0, "history": [], "selection": []}
    # candidates: iteration → actor weights of the best select_finalists rounds
    state, candidates = resume_training_checkpoint(ckpt_path, fp, agent, optim) or (fresh, {})
    agent.scale.set(exploration_sigma(p, state))
    state.setdefault("selection", [])
    # after the resume: building the VAE draws from torch's generator, which the checkpoint restores
    selector = MeanEncoder(load_vae(cfg.paths.vae).encoder).eval() if p.select_every_iterations > 0 else None

    remaining = p.total_frames - state["frames"]
    if remaining > 0:
        collector = make_collector(cfg, agent.policy, remaining, collector_seed(p.seed, state["iteration"]))
        # after the collector: with one worker its env is built in this process and sets 1 thread
        deterministic_torch(LEARNER_THREADS)
        t_last = time.perf_counter()
        try:
            with StopOnSigterm():
                for data in collector:
                    t_collected = time.perf_counter()
                    row = _learn_from_batch(p, agent, advantage, loss_module, optim, data, state)
                    collector.update_policy_weights_()  # the new weights and σ, for the next batch
                    now = time.perf_counter()
                    row["collect_frames_per_s"] = data.numel() / max(t_collected - t_last, 1e-9)
                    row["frames_per_s"] = data.numel() / max(now - t_last, 1e-9)
                    t_last = now
                    _record_iteration(row, state, progress_every)
                    if selector is not None and state["iteration"] % p.select_every_iterations == 0:
                        candidates = selection_round(cfg, agent, selector, state, candidates)
                    if state["iteration"] % p.checkpoint_every_iterations == 0:
                        save_training_checkpoint(ckpt_path, agent, optim, state, fp, candidates)
        finally:
            collector.shutdown()
    selected = None if selector is None else _keep_selected(cfg, agent, selector, state, candidates)
    return {"state": state, "agent": agent, "latent_dim": latent_dim, "checkpoint": ckpt_path, "selected": selected}


def _learn_from_batch(p: PpoConfig, agent: Agent, advantage: GAE, loss_module: ClipPPOLoss, optim,
                      data: TensorDictBase, state: dict) -> dict:
    """One iteration's learning from the collected ``data``: PPO updates at the scheduled learning rate,
    then ``state`` advanced by the batch and σ set for the next one. The iteration's row (without its
    timings)."""
    frames = data.numel()
    lr = linear_lr(state["frames"], p.total_frames, p.lr, p.lr_final_fraction)
    losses = _ppo_update(p, agent, advantage, loss_module, optim, data, lr)
    stats = episode_stats(data)
    state["iteration"] += 1
    state["frames"] += frames
    state["episodes"] += int(stats["episodes_ended"])
    sigma_used = float(agent.scale.sigma)
    agent.scale.set(exploration_sigma(p, state))
    return {
        "iteration": state["iteration"],
        "frames": state["frames"],
        "episodes": state["episodes"],
        "sigma": sigma_used,
        "lr": lr,
        **stats,
        **losses,
    }


def _ppo_update(p: PpoConfig, agent: Agent, advantage: GAE, loss_module: ClipPPOLoss, optim,
                data: TensorDictBase, lr: float) -> dict[str, float]:
    """GAE on ``data``, then ``ppo_epochs`` passes of shuffled minibatch updates of the clipped loss at
    learning rate ``lr``; the mean losses and gradient norms over the updates."""
    for group in optim.param_groups:
        group["lr"] = lr
    with torch.no_grad():
        advantage(data)
    flat = data.reshape(-1)
    sums: dict[str, float] = {}
    n_updates = 0
    for _ in range(p.ppo_epochs):
        for idx in torch.randperm(flat.numel()).split(p.minibatch_size):
            out = loss_module(flat[idx])
            loss = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            loss.backward()
            # measured apart before the shared clip: a large value loss shrinks the actor's step
            sums["actor_grad_norm"] = sums.get("actor_grad_norm", 0.0) + grad_norm(agent.actor_mean.parameters())
            sums["critic_grad_norm"] = sums.get("critic_grad_norm", 0.0) + grad_norm(agent.critic.parameters())
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), p.max_grad_norm)
            optim.step()
            for key in LOSS_KEYS:
                if key in out.keys():
                    sums[key] = sums.get(key, 0.0) + float(out[key].detach().mean())
            n_updates += 1
    means = {name: sums.get(key, 0.0) / n_updates for key, name in LOSS_KEYS.items()}
    return {**means, "actor_grad_norm": sums["actor_grad_norm"] / n_updates,
            "critic_grad_norm": sums["critic_grad_norm"] / n_updates}


def _record_iteration(row: dict, state: dict, progress_every: int) -> None:
    """Add the iteration's row to ``state["history"]``, log it to MLflow and, every ``progress_every``
    iterations, to the console."""
    import mlflow

    state["history"].append(row)
    mlflow.log_metrics(mlflow_names(row), step=state["iteration"])
    if state["iteration"] % progress_every == 0:
        log.info(
            "it %d frames %d episodes %d sigma %.2f reward %.2f distance %.1f fps %.0f",
            row["iteration"], row["frames"], row["episodes"], row["sigma"],
            row.get("episode_reward", math.nan), row.get("episode_distance", math.nan), row["frames_per_s"],
        )


def _keep_selected(cfg: Config, agent: Agent, selector: MeanEncoder, state: dict, candidates: dict[int, dict]) -> dict:
    """The selection's end: the last policy competes too, the finals (if any) decide, and ``agent`` is
    left holding the chosen iteration's actor. The chosen round's row."""
    p = cfg.ppo
    if not state["selection"] or state["selection"][-1]["iteration"] != state["iteration"]:
        candidates = selection_round(cfg, agent, selector, state, candidates)
    selected = run_finals(cfg, agent, selector, state, candidates)
    agent.actor_mean.load_state_dict(candidates[selected["iteration"]])
    log.info("kept the policy of iteration %d (%d frames): selection %d/%d completed, mean reward %.2f, distance %.1f m%s",
             selected["iteration"], selected["frames"], selected["completed"], p.select_episodes,
             selected["reward"], selected["distance_m"],
             f"; finals {selected['final_completed']}/{p.select_final_episodes} completed, mean reward "
             f"{selected['final_reward']:.2f}" if "final_completed" in selected else "")
    return selected


# ---- the stage ---------------------------------------------------------------------------------
TIMING_METRICS = ("seconds", "frames_per_s_median")
"""Metrics measured in wall-clock time: in train_ppo.json and MLflow, never in the policy file."""


def _stage_metrics(cfg: Config, result: dict, seconds: float, episodes: list[dict]) -> dict:
    """train_ppo.json: the run's size and speed, the final evaluation's ``episodes`` and the selection."""
    agent, state = result["agent"], result["state"]
    history = state["history"]
    fps = [r["frames_per_s"] for r in history[1:]] or [r["frames_per_s"] for r in history]
    metrics = {
        "frames": state["frames"],
        "iterations": state["iteration"],
        "episodes": state["episodes"],
        "seconds": round(seconds, 1),
        "frames_per_s_median": float(np.median(fps)) if fps else 0.0,
        "final_sigma": float(agent.scale.sigma),
        "eval_episodes": len(episodes),
        "eval_sigma": cfg.ppo.sigma_min,
        "eval_distance_m_mean": float(np.mean([e["distance_m"] for e in episodes])),
        "eval_reward_mean": float(np.mean([e["reward"] for e in episodes])),
        "eval_completed": int(sum(e["completed"] for e in episodes)),
        "eval_mean_abs_offset_m": float(np.mean([e["mean_abs_offset_m"] for e in episodes])),
    }
    selected = result.get("selected")
    if selected is not None:
        metrics.update(
            {
                "selection_rounds": len(state["selection"]),
                "selected_iteration": selected["iteration"],
                "selected_frames": selected["frames"],
                "selected_reward": selected["reward"],
                "selected_distance_m": selected["distance_m"],
            }
        )
        if "final_completed" in selected:
            metrics.update(
                {
                    "finalists": len(state["finals"]),
                    "final_episodes": cfg.ppo.select_final_episodes,
                    "selected_final_completed": selected["final_completed"],
                    "selected_final_reward": selected["final_reward"],
                    "selected_final_distance_m": selected["final_distance_m"],
                    "selected_final_mean_abs_offset_m": selected["final_mean_abs_offset_m"],
                }
            )
    return metrics


def train_and_record(cfg: Config) -> dict:
    """Train (resuming when a checkpoint matches), evaluate, and write the policy, its metrics, the
    per-iteration CSV and the learning-curve PNG; log them to the active MLflow run. The metrics."""
    import mlflow

    start = time.perf_counter()
    try:
        result = train(cfg)
        seconds = time.perf_counter() - start
        agent, state = result["agent"], result["state"]
        encoder = MeanEncoder(load_vae(cfg.paths.vae).encoder).eval()
        episodes = evaluate(cfg, agent, encoder, cfg.ppo.eval_episodes, cfg.ppo.sigma_min,
                            seed=cfg.ppo.seed + EVAL_SEED_OFFSET)
    finally:
        shutdown_pools()  # the evaluation processes, kept from the first selection round to here
    metrics = _stage_metrics(cfg, result, seconds, episodes)
    plots = Path(cfg.paths.plots) / "train_ppo"
    curves = Path(cfg.paths.reports) / "ppo_learning_curves.png"
    atomic.write_text(plots / "iterations.csv", history_csv(state["history"]))
    atomic.write_text(plots / "selection.csv", selection_csv(state["selection"]))
    atomic.write_text(plots / "finals.csv", selection_csv(state.get("finals", [])))
    plot_history(state["history"], curves)
    # the policy file carries the driving figures, not the timings: its bytes (and DVC hash) must follow
    # from the params and seed alone
    driving = {k: v for k, v in metrics.items() if k not in TIMING_METRICS}
    save_policy(Path(cfg.paths.policy), agent, cfg, result["latent_dim"], {"metrics": driving})
    atomic.write_json(Path(cfg.paths.metrics) / "train_ppo.json", metrics)
    mlflow.log_metrics({f"final/{k}": float(v) for k, v in metrics.items()})
    for artifact in (plots / "iterations.csv", plots / "selection.csv", plots / "finals.csv", curves, Path(cfg.paths.metrics) / "train_ppo.json"):
        mlflow.log_artifact(str(artifact))
    result["checkpoint"].unlink(missing_ok=True)  # finished: the next run starts afresh
    log.info("train_ppo done: %s", metrics)
    return metrics


def train_ppo_stage(cfg: Config) -> None:
    """DVC stage ``train_ppo``."""
    with tracking.stage_run("train_ppo", cfg):
        train_and_record(cfg)
