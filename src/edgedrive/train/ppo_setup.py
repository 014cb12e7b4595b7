"""What PPO trains with, built from the config (as TorchRL's sota-implementations keep it in ``utils``):
the TorchRL environment, the agent (actor, critic, fixed-σ policy), GAE and the clipped loss, the
seeded collector, and the torch settings and config fingerprint that make a run reproducible and
resumable. The training loop itself is :mod:`edgedrive.train.ppo`.

TorchRL pieces: ``GymWrapper`` over the gymnasium wrapper that encodes frames in the collector workers
(``edgedrive.train.state_env``: the learner sees only the 100-d state and pixels never cross process
boundaries; the SB3 benchmark trains on the same wrapper), ``MultiSyncCollector`` (``Collector`` with
one worker), ``ProbabilisticActor`` over an ``IndependentNormal`` whose scale is the scheduled σ,
``GAE`` and ``ClipPPOLoss``.

Note on the entropy bonus: with σ fixed by the schedule the Gaussian's entropy does not depend on the
network's parameters, so the bonus is logged but contributes no gradient (as in the thesis's code).
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Unbounded
from torchrl.envs import Compose, GymWrapper, RenameTransform, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.weight_update import SharedMemWeightSyncScheme

from edgedrive.core.config import Config, EnvConfig, PpoConfig
from edgedrive.train.agent import ActorMean, Critic, FixedScale, build_networks
from edgedrive.train.state_env import make_state_env

INFO_KEYS = ("route_distance", "episode_distance", "mean_abs_offset", "speed_kmh", "route_complete")
"""DriveEnv's info entries the TorchRL env carries into the collected batches."""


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


# ---- agent, advantage, loss --------------------------------------------------------------------
@dataclass
class Agent:
    """The networks and the TorchRL modules over them: ``policy`` samples N(actor_mean(state), scale.sigma)."""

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


# ---- collector ---------------------------------------------------------------------------------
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
    the policy samples in this process, from the generator ``train`` seeds. With ``ppo.collector: ray``,
    TorchRL's RayCollector with the same seeding (:mod:`edgedrive.train.ray_collection`)."""
    p = cfg.ppo
    if p.collector == "ray":
        from edgedrive.train.ray_collection import make_ray_collector

        collector = make_ray_collector(cfg, make_torchrl_env, policy, frames)
        collector.set_seed(seed)
        return collector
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


# ---- reproducibility ---------------------------------------------------------------------------
def deterministic_torch(threads: int) -> None:
    """Torch settings under which the same inputs give the same bits: deterministic kernels only (an op
    without one raises instead of varying) and a fixed thread count (a float reduction's order follows
    how it is split over threads)."""
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)


def fingerprint(cfg: Config, vae_path: str) -> str:
    """What a checkpoint must match to be resumed: the env, PPO config and the VAE weights."""
    digest = hashlib.sha256(json.dumps({"env": asdict(cfg.env), "ppo": asdict(cfg.ppo)}, sort_keys=True).encode())
    digest.update(Path(vae_path).read_bytes())
    return digest.hexdigest()
