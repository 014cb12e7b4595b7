"""The thesis's PPO on TorchRL, top to bottom: environment with the frozen VAE encoder, actor-critic,
fixed-σ exploration schedule, GAE, clipped loss with entropy bonus, resumable training loop.

TorchRL pieces: ``GymWrapper`` over the gymnasium wrapper that encodes frames in the collector workers
(``edgedrive.train.state_env``: the learner sees only the 100-d state and pixels never cross process
boundaries; the SB3 benchmark trains on the same wrapper), ``MultiSyncCollector``
(``Collector`` with one worker), ``ProbabilisticActor`` over an ``IndependentNormal`` whose scale is the
scheduled σ, ``GAE`` and ``ClipPPOLoss``.

Note on the entropy bonus: with σ fixed by the schedule the Gaussian's entropy does not depend on the
network's parameters, so the bonus is logged but contributes no gradient (as in the thesis's code).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Unbounded
from torchrl.envs import Compose, GymWrapper, RenameTransform, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.weight_update import SharedMemWeightSyncScheme

from edgedrive.core import atomic, tracking
from edgedrive.train.agent import ActorMean, Critic, FixedScale, StateBuilder, build_networks
from edgedrive.core.config import Config, EnvConfig, PpoConfig
from edgedrive.train.model_files import load_checkpoint, save_checkpoint
from edgedrive.train.rl_math import linear_lr, sigma_schedule
from edgedrive.sim.env import DriveEnv
from edgedrive.train.state_env import make_state_env
from edgedrive.train.vae import MeanEncoder, load_vae

log = logging.getLogger(__name__)

INFO_KEYS = ("route_distance", "episode_distance", "mean_abs_offset", "speed_kmh", "route_complete")
POLICY_FORMAT = "edgedrive.policy/1"
CHECKPOINT_FORMAT = "edgedrive.ppo-checkpoint/1"


# ---- environment -------------------------------------------------------------------------------
def make_torchrl_env(env_cfg: EnvConfig, vae_path: str, ppo: PpoConfig, seed: int | None = None):
    """The training env as TorchRL sees it: ``GymWrapper`` over :class:`edgedrive.train.state_env.StateObservation`
    (frames encoded inside the worker process, so the learner sees only the 100-d state). A top-level
    function so collector workers can rebuild it. ``seed`` None leaves seeding to the collector
    (:func:`make_collector`)."""
    base = GymWrapper(make_state_env(env_cfg, vae_path, ppo, training=True))
    # DriveEnv reports these as np.float64; declare them so (the reader's default spec is float32).
    base.set_info_dict_reader(
        default_info_dict_reader(list(INFO_KEYS), spec=[Unbounded((), dtype=torch.float64) for _ in INFO_KEYS])
    )
    env = TransformedEnv(base, Compose(RenameTransform(["observation"], ["state"]), RewardSum(), StepCounter()))
    if seed is not None:
        env.set_seed(seed)
    return env


# ---- policy ------------------------------------------------------------------------------------
@dataclass
class Agent:
    actor_mean: ActorMean
    critic: Critic
    scale: FixedScale
    policy: ProbabilisticActor
    value: ValueOperator


def build_agent(cfg: PpoConfig, latent_dim: int) -> Agent:
    actor_mean, critic = build_networks(cfg, latent_dim)
    scale = FixedScale(cfg.sigma_start)
    params = TensorDictSequential(
        TensorDictModule(actor_mean, in_keys=["state"], out_keys=["loc"]),
        TensorDictModule(scale, in_keys=["loc"], out_keys=["scale"]),
    )
    policy = ProbabilisticActor(
        params,
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )
    value = ValueOperator(critic, in_keys=["state"])
    return Agent(actor_mean, critic, scale, policy, value)


def make_advantage(p: PpoConfig, agent: Agent) -> GAE:
    """GAE(γ, λ) on the critic; terminated stops bootstrapping, truncated (step limit) does not."""
    return GAE(gamma=p.gamma, lmbda=p.lmbda, value_network=agent.value, average_gae=False)


def make_loss(p: PpoConfig, agent: Agent) -> ClipPPOLoss:
    return ClipPPOLoss(
        agent.policy,
        agent.value,
        clip_epsilon=p.clip_epsilon,
        entropy_bonus=True,
        entropy_coeff=p.entropy_coef,
        critic_coeff=p.critic_coef,
        loss_critic_type="smooth_l1",
        normalize_advantage=True,
    )


# ---- bookkeeping -------------------------------------------------------------------------------
def fingerprint(cfg: Config, vae_path: str) -> str:
    """What a checkpoint must match to be resumed: the env, PPO config and the VAE weights."""
    digest = hashlib.sha256(json.dumps({"env": asdict(cfg.env), "ppo": asdict(cfg.ppo)}, sort_keys=True).encode())
    digest.update(Path(vae_path).read_bytes())
    return digest.hexdigest()


def episode_stats(data: TensorDictBase) -> dict[str, float]:
    """Means over the episodes that ended in this batch (nothing when none ended)."""
    done = data["next", "done"].squeeze(-1)
    n = int(done.sum())
    if n == 0:
        return {"episodes_ended": 0.0}
    nxt = data["next"]
    pick = lambda key: nxt[key][done].float().reshape(n)  # noqa: E731
    return {
        "episodes_ended": float(n),
        "episode_reward": float(pick("episode_reward").mean()),
        "episode_distance": float(pick("episode_distance").mean()),
        "lane_deviation": float(pick("mean_abs_offset").mean()),
        "route_completion_rate": float(pick("route_complete").mean()),
        "episode_length": float(data["next", "step_count"][done].float().mean()) if "step_count" in nxt.keys() else math.nan,
    }


class _Stop:
    """SIGTERM → KeyboardInterrupt, so DVC's or a user's kill stops at a clean point."""

    def __enter__(self):
        self._old = signal.signal(signal.SIGTERM, self._raise)
        return self

    @staticmethod
    def _raise(signum, frame):
        raise KeyboardInterrupt

    def __exit__(self, *exc):
        signal.signal(signal.SIGTERM, self._old)
        return False


def save_policy(path: Path, agent: Agent, cfg: Config, latent_dim: int, extra: dict) -> None:
    save_checkpoint(
        {
            "format": POLICY_FORMAT,
            "actor": agent.actor_mean.state_dict(),
            "critic": agent.critic.state_dict(),
            "latent_dim": latent_dim,
            "actor_hidden": list(cfg.ppo.actor_hidden),
            "critic_hidden": list(cfg.ppo.critic_hidden),
            "latent_clip": cfg.ppo.latent_clip,
            "nav_scale": list(cfg.ppo.nav_scale),
            "nav_center": list(cfg.ppo.nav_center),
            "eval_sigma": cfg.ppo.sigma_min,
            **extra,
        },
        path,
    )


def load_policy(path: str | Path) -> dict:
    """The policy file written by train_ppo (weights + what is needed to rebuild the networks)."""
    return load_checkpoint(path, POLICY_FORMAT, "policy file", "train_ppo")


# ---- training ----------------------------------------------------------------------------------
LEARNER_THREADS = 2
"""Torch threads of the learner process (the PPO updates); every collector worker runs on one."""


COLLECTOR_SEED_OFFSET = 1000
"""Collector seeds are drawn from (ppo.seed + this, iteration): apart from every evaluation's seeds."""


def collector_seed(seed: int, iteration: int) -> int:
    """The seed of a collector started at ``iteration`` (0 for a fresh run, the checkpoint's on resume):
    a pure function of both, so a run and its resumption from the same checkpoint are reproducible."""
    if iteration < 0:
        raise ValueError(f"iteration must be >= 0, got {iteration}")
    if iteration == 0:
        return seed + COLLECTOR_SEED_OFFSET
    return int(np.random.SeedSequence([seed + COLLECTOR_SEED_OFFSET, iteration]).generate_state(1)[0])


def make_collector(cfg: Config, policy, frames: int, seed: int):
    """The training collector, seeded with ``seed``.

    ``set_seed`` seeds every worker's environment (worker i's seed derived from worker i-1's by TorchRL)
    and, in each worker process, torch's and numpy's global generators, which draw the exploration
    noise there. Unseeded, a spawned worker's torch generator starts from a random seed (torch 2.13),
    so two runs of the same config sampled different actions from the first step on. With one worker
    the policy samples in this process, from the generator ``train`` seeds."""
    p = cfg.ppo
    factories = [functools.partial(make_torchrl_env, cfg.env, cfg.paths.vae, p) for _ in range(p.num_workers)]
    if p.num_workers == 1:
        collector = Collector(
            factories[0],
            policy,
            frames_per_batch=p.frames_per_batch,
            total_frames=frames,
            auto_register_policy_transforms=False,
        )
    else:
        collector = MultiSyncCollector(
            factories,
            policy,
            frames_per_batch=p.frames_per_batch,
            total_frames=frames,
            # stacked in worker order (not arrival order): the same batch whichever worker finishes first
            cat_results="stack",
            auto_register_policy_transforms=False,
            # Workers keep a private copy of the weights (and of the σ buffer) and see new ones only after
            # update_policy_weights_(): no rollout mixes two policy versions.
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        )
    collector.set_seed(seed)
    return collector


def deterministic_torch(threads: int) -> None:
    """Torch settings under which the same inputs give the same bits: deterministic kernels only (an op
    without one raises instead of varying) and a fixed thread count (a float reduction's order follows
    how it is split over threads)."""
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)


def train(cfg: Config, progress_every: int = 1) -> dict:
    """Train PPO, resuming from ``paths.ppo_checkpoint`` when a matching checkpoint is there; write
    ``paths.policy``, the per-iteration CSV plot and the metrics; return the metrics."""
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
    state = {"iteration": 0, "frames": 0, "episodes": 0, "history": [], "selection": []}
    candidates: dict[int, dict] = {}  # iteration → actor weights of the best select_finalists rounds
    if ckpt_path.is_file():
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ckpt.get("format") == CHECKPOINT_FORMAT and ckpt.get("fingerprint") == fp:
            agent.actor_mean.load_state_dict(ckpt["actor"])
            agent.critic.load_state_dict(ckpt["critic"])
            optim.load_state_dict(ckpt["optim"])
            torch.set_rng_state(ckpt["torch_rng"])
            state = ckpt["state"]
            candidates = ckpt.get("candidates") or {}
            log.info("resumed from checkpoint %s at iteration %d (%d frames)", ckpt_path, state["iteration"], state["frames"])
        else:
            log.info("ignoring checkpoint %s: it belongs to another config or VAE", ckpt_path)
    agent.scale.set(exploration_sigma(p, state))

    state.setdefault("selection", [])
    remaining = p.total_frames - state["frames"]
    import mlflow

    selector = MeanEncoder(load_vae(cfg.paths.vae).encoder).eval() if p.select_every_iterations > 0 else None

    if remaining > 0:
        collector = make_collector(cfg, agent.policy, remaining, collector_seed(p.seed, state["iteration"]))
        # after the collector: with one worker its env is built in this process and sets 1 thread
        deterministic_torch(LEARNER_THREADS)
        t_last = time.perf_counter()
        try:
            with _Stop():
                for data in collector:
                    t_collected = time.perf_counter()
                    frames = data.numel()
                    lr = linear_lr(state["frames"], p.total_frames, p.lr, p.lr_final_fraction)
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
                            for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction"):
                                if key in out.keys():
                                    sums[key] = sums.get(key, 0.0) + float(out[key].detach().mean())
                            n_updates += 1
                    stats = episode_stats(data)
                    state["iteration"] += 1
                    state["frames"] += frames
                    state["episodes"] += int(stats["episodes_ended"])
                    sigma_used = float(agent.scale.sigma)
                    sigma = exploration_sigma(p, state)
                    agent.scale.set(sigma)
                    collector.update_policy_weights_()
                    now = time.perf_counter()
                    row = {
                        "iteration": state["iteration"],
                        "frames": state["frames"],
                        "episodes": state["episodes"],
                        "sigma": sigma_used,
                        "lr": lr,
                        **stats,
                        "policy_loss": sums.get("loss_objective", 0.0) / n_updates,
                        "value_loss": sums.get("loss_critic", 0.0) / n_updates,
                        "entropy_loss": sums.get("loss_entropy", 0.0) / n_updates,
                        "entropy": sums.get("entropy", 0.0) / n_updates,
                        "approx_kl": sums.get("kl_approx", 0.0) / n_updates,
                        "clip_fraction": sums.get("clip_fraction", 0.0) / n_updates,
                        "actor_grad_norm": sums["actor_grad_norm"] / n_updates,
                        "critic_grad_norm": sums["critic_grad_norm"] / n_updates,
                        "collect_frames_per_s": frames / max(t_collected - t_last, 1e-9),
                        "frames_per_s": frames / max(now - t_last, 1e-9),
                    }
                    t_last = now
                    state["history"].append(row)
                    mlflow.log_metrics(_mlflow_names(row), step=state["iteration"])
                    if state["iteration"] % progress_every == 0:
                        log.info(
                            "it %d frames %d episodes %d sigma %.2f reward %.2f distance %.1f fps %.0f",
                            row["iteration"], row["frames"], row["episodes"], sigma_used,
                            row.get("episode_reward", math.nan), row.get("episode_distance", math.nan), row["frames_per_s"],
                        )
                    if selector is not None and state["iteration"] % p.select_every_iterations == 0:
                        candidates = _selection_round(cfg, agent, selector, state, candidates)
                    if state["iteration"] % p.checkpoint_every_iterations == 0:
                        _save_checkpoint(ckpt_path, agent, optim, state, fp, candidates)
        finally:
            collector.shutdown()
    selected = None
    if selector is not None:
        if not state["selection"] or state["selection"][-1]["iteration"] != state["iteration"]:
            candidates = _selection_round(cfg, agent, selector, state, candidates)  # the last policy competes too
        selected = _finals(cfg, agent, selector, state, candidates)
        agent.actor_mean.load_state_dict(candidates[selected["iteration"]])
        log.info("kept the policy of iteration %d (%d frames): selection %d/%d completed, mean reward %.2f, distance %.1f m%s",
                 selected["iteration"], selected["frames"], selected["completed"], p.select_episodes,
                 selected["reward"], selected["distance_m"],
                 f"; finals {selected['final_completed']}/{p.select_final_episodes} completed, mean reward "
                 f"{selected['final_reward']:.2f}" if "final_completed" in selected else "")
    return {"state": state, "agent": agent, "latent_dim": latent_dim, "checkpoint": ckpt_path, "selected": selected}


def exploration_sigma(p: PpoConfig, state: dict) -> float:
    """The exploration std after ``state``'s episodes or frames (``ppo.sigma_decay_unit``)."""
    return sigma_schedule(state[p.sigma_decay_unit], p.sigma_start, p.sigma_decay, p.sigma_decay_every, p.sigma_min)


def grad_norm(parameters) -> float:
    """The L2 norm of the gradients of ``parameters`` (those without a gradient count as zero)."""
    grads = [q.grad.detach().reshape(-1) for q in parameters if q.grad is not None]
    return float(torch.linalg.vector_norm(torch.cat(grads))) if grads else 0.0


SELECTION_SEED_OFFSET = 2 * 10**6
"""Selection episodes use seeds ppo.seed + this + k: disjoint from the final evaluation's (ppo.seed +
10**6 + k) and from generate_dataset's (dataset.seed + k)."""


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


FINALS_SEED_OFFSET = 3 * 10**6
"""Finals episodes use seeds ppo.seed + this + k, the same for every finalist (a paired comparison)."""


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
def _selection_round(cfg: Config, agent: Agent, encoder: MeanEncoder, state: dict, candidates: dict[int, dict]) -> dict[int, dict]:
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
def _finals(cfg: Config, agent: Agent, encoder: MeanEncoder, state: dict, candidates: dict[int, dict]) -> dict:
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


def _save_checkpoint(path: Path, agent: Agent, optim, state: dict, fp: str, candidates: dict[int, dict] | None = None) -> None:
    save_checkpoint(
        {
            "format": CHECKPOINT_FORMAT,
            "fingerprint": fp,
            "actor": agent.actor_mean.state_dict(),
            "critic": agent.critic.state_dict(),
            "optim": optim.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "state": state,
            "candidates": candidates or {},
        },
        path,
    )


MLFLOW_NAMES = {
    "episode_reward": "charts/episode_reward",
    "episode_distance": "charts/episode_distance",
    "lane_deviation": "charts/lane_deviation",
    "route_completion_rate": "charts/route_completion_rate",
    "episode_length": "charts/episode_length",
    "episodes": "charts/episodes",
    "episodes_ended": "charts/episodes_ended",
    "sigma": "charts/sigma",
    "lr": "charts/learning_rate",
    "frames": "charts/frames",
    "frames_per_s": "charts/SPS",
    "collect_frames_per_s": "charts/collect_SPS",
    "policy_loss": "losses/policy_loss",
    "value_loss": "losses/value_loss",
    "entropy_loss": "losses/entropy_loss",
    "entropy": "losses/entropy",
    "approx_kl": "losses/approx_kl",
    "clip_fraction": "losses/clipfrac",
    "actor_grad_norm": "losses/actor_grad_norm",
    "critic_grad_norm": "losses/critic_grad_norm",
}


def _mlflow_names(row: dict) -> dict[str, float]:
    return {MLFLOW_NAMES[k]: float(v) for k, v in row.items() if k in MLFLOW_NAMES and math.isfinite(float(v))}


# ---- evaluation --------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(cfg: Config, agent: Agent, encoder: MeanEncoder, episodes: int, sigma: float, seed: int) -> list[dict]:
    """Episodes in evaluation mode (always from the route's start) with exploration noise ``sigma``."""
    env = DriveEnv(cfg.env, training=False)
    builder = StateBuilder.from_config(cfg.ppo)
    rng = np.random.default_rng(seed)
    results = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        total, steps, done = 0.0, 0, False
        while not done:
            latent = encoder(torch.from_numpy(obs["pixels"][None]))
            state = builder(latent, torch.from_numpy(obs["nav"][None]))
            mean = agent.actor_mean(state)[0].numpy()
            action = mean + sigma * rng.standard_normal(2).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            steps += 1
            done = terminated or truncated
        results.append(
            {
                "reward": total,
                "distance_m": info["route_distance"],
                "completed": info["route_complete"],
                "mean_abs_offset_m": info["mean_abs_offset"],
                "steps": steps,
            }
        )
    env.close()
    return results


CURVES = (("episode_reward", "episode reward"), ("episode_distance", "distance (m)"), ("sigma", "σ"))
"""The learning curves: each of these per training episode."""


def plot_curves(series: dict[str, list[dict]], path: Path) -> None:
    """The learning curves of one or more trainings (label → per-iteration rows) on shared axes, as PNG.
    A row without a key (no episode ended in that iteration) adds no point to that curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3))
    for label, history in series.items():
        for ax, (key, name) in zip(axes, CURVES):
            xs = [r["episodes"] for r in history if key in r]
            ys = [r[key] for r in history if key in r]
            ax.plot(xs, ys, label=label)
            ax.set_xlabel("episodes")
            ax.set_ylabel(name)
    if len(series) > 1:
        axes[0].legend()
    fig.tight_layout()
    with atomic.target(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_history(history: list[dict], path: Path) -> None:
    plot_curves({"": history}, path)


CSV_COLUMNS = ("iteration", "frames", "episodes", "sigma", "episode_reward", "episode_distance", "lane_deviation", "frames_per_s")


def history_csv(history: list[dict]) -> str:
    lines = [",".join(CSV_COLUMNS)]
    for row in history:
        lines.append(",".join("" if row.get(c) is None else f"{row.get(c, math.nan):.6g}" for c in CSV_COLUMNS))
    return "\n".join(lines) + "\n"


SELECTION_COLUMNS = ("iteration", "frames", "reward", "distance_m", "completed", "mean_abs_offset_m")


def selection_csv(rounds: list[dict]) -> str:
    lines = [",".join(SELECTION_COLUMNS)]
    for row in rounds:
        lines.append(",".join(f"{row[c]:.6g}" for c in SELECTION_COLUMNS))
    return "\n".join(lines) + "\n"


TIMING_METRICS = ("seconds", "frames_per_s_median")
"""Metrics measured in wall-clock time: in train_ppo.json and MLflow, never in the policy file."""


def train_and_record(cfg: Config) -> dict:
    """Train (resuming when a checkpoint matches), evaluate, and write the policy, its metrics, the
    per-iteration CSV and the learning-curve PNG; log them to the active MLflow run. The metrics."""
    import mlflow

    start = time.perf_counter()
    result = train(cfg)
    seconds = time.perf_counter() - start
    agent, state = result["agent"], result["state"]
    encoder = MeanEncoder(load_vae(cfg.paths.vae).encoder).eval()
    eval_sigma = cfg.ppo.sigma_min
    episodes = evaluate(cfg, agent, encoder, cfg.ppo.eval_episodes, eval_sigma, seed=cfg.ppo.seed + 10**6)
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
        "eval_sigma": eval_sigma,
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
    plots = Path(cfg.paths.plots) / "train_ppo"
    curves = Path(cfg.paths.reports) / "ppo_learning_curves.png"
    atomic.write_text(plots / "iterations.csv", history_csv(history))
    atomic.write_text(plots / "selection.csv", selection_csv(state["selection"]))
    atomic.write_text(plots / "finals.csv", selection_csv(state.get("finals", [])))
    plot_history(history, curves)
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
