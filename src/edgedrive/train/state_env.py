"""The agent's view of the driving env as a gymnasium env: ``DriveEnv``'s pixels + nav → the 100-d state
(clip(VAE mean latent) ++ nav / scale), encoded with the frozen VAE inside the env's own process.

One wrapper for both trainers: TorchRL's collector workers (``edgedrive.train.ppo_setup``) and stable-baselines3's
``SubprocVecEnv`` workers (``edgedrive.bench.sb3``) build exactly this env, so the frames/s comparison
is between the two PPO implementations, not between two environments. Pixels never leave the worker:
only the 100-d state crosses a process boundary.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from edgedrive.train.agent import StateBuilder, state_dim
from edgedrive.core.config import EnvConfig, PpoConfig
from edgedrive.sim.env import DriveEnv
from edgedrive.train.vae import MeanEncoder, load_vae

class StateObservation(gym.ObservationWrapper):
    """Observation: the float32 state, shape (latent_dim + 5,); reward, terminations and info unchanged."""

    def __init__(self, env: DriveEnv, encoder: MeanEncoder, builder: StateBuilder, latent_dim: int) -> None:
        super().__init__(env)
        self.encoder = encoder.eval().requires_grad_(False)
        self.builder = builder
        self.observation_space = spaces.Box(-np.inf, np.inf, (state_dim(latent_dim),), np.float32)

    @torch.no_grad()
    def observation(self, observation: dict) -> np.ndarray:
        latent = self.encoder(torch.from_numpy(np.ascontiguousarray(observation["pixels"]))[None])
        nav = torch.from_numpy(np.asarray(observation["nav"], np.float32))[None]
        return self.builder(latent, nav)[0].numpy()


def make_state_env(env_cfg: EnvConfig, vae_path: str, ppo: PpoConfig, training: bool = True) -> StateObservation:
    """The wrapped env on one torch thread (one core per worker process). Top-level, so worker
    processes of either trainer can rebuild it from a picklable partial."""
    torch.set_num_threads(1)
    vae = load_vae(vae_path)
    return StateObservation(
        DriveEnv(env_cfg, training=training), MeanEncoder(vae.encoder), StateBuilder.from_config(ppo), vae.latent_dim
    )
