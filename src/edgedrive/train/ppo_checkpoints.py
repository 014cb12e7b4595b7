"""PPO's files and how a run stops and resumes.

- The policy file (``paths.policy``, train_ppo's output and export's input): actor and critic weights
  plus what is needed to rebuild the networks and the state (:func:`save_policy`, :func:`load_policy`).
- The training checkpoint (``paths.ppo_checkpoint``/last.pt): everything the loop needs to carry on
  bit for bit (weights, optimiser, torch's generator, the loop's state, the selection candidates),
  resumed only by a run with the same config and VAE (:func:`edgedrive.train.ppo_setup.fingerprint`).
- :class:`StopOnSigterm`: DVC's or a user's kill stops the loop at a clean point; the rerun resumes
  from the last checkpoint.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path

import torch

from edgedrive.core.config import Config
from edgedrive.train.model_files import load_checkpoint, save_checkpoint
from edgedrive.train.ppo_setup import Agent

log = logging.getLogger(__name__)

POLICY_FORMAT = "edgedrive.policy/1"
CHECKPOINT_FORMAT = "edgedrive.ppo-checkpoint/1"


# ---- policy file -------------------------------------------------------------------------------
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


# ---- training checkpoint -----------------------------------------------------------------------
def save_training_checkpoint(path: Path, agent: Agent, optim, state: dict, fp: str, candidates: dict[int, dict] | None = None) -> None:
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


def resume_training_checkpoint(path: Path, fp: str, agent: Agent, optim) -> tuple[dict, dict[int, dict]] | None:
    """When ``path`` holds a training checkpoint with fingerprint ``fp``: load its weights into ``agent``,
    its state into ``optim`` and its generator state into torch's, and return the loop's state and
    the selection candidates. None when there is nothing to resume (no file, or another config's)."""
    if not path.is_file():
        return None
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("format") != CHECKPOINT_FORMAT or ckpt.get("fingerprint") != fp:
        log.info("ignoring checkpoint %s: it belongs to another config or VAE", path)
        return None
    agent.actor_mean.load_state_dict(ckpt["actor"])
    agent.critic.load_state_dict(ckpt["critic"])
    optim.load_state_dict(ckpt["optim"])
    torch.set_rng_state(ckpt["torch_rng"])
    state = ckpt["state"]
    log.info("resumed from checkpoint %s at iteration %d (%d frames)", path, state["iteration"], state["frames"])
    return state, ckpt.get("candidates") or {}


# ---- interruption ------------------------------------------------------------------------------
class StopOnSigterm:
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
