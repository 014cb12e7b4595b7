"""PPO's collection on a Ray cluster (``ppo.collector: ray``): TorchRL's ``RayCollector`` with
``ppo.num_workers`` remote collectors, one Ray actor each, each building its own simulator and frozen
encoder; the learner (the PPO update) stays in the driver process.

What a remote collector is given, so it runs on any node of the cluster:
- this checkout's ``edgedrive`` package (Ray's ``runtime_env`` ``py_modules``: uploaded to the cluster,
  so a node runs the driver's code, never another checkout's); every node needs the project's
  pinned environment (torch, torchrl, highway-env);
- the VAE's bytes (the driver's relative path means nothing on another node, nor in an actor's working
  folder), written once per node to a file named by their hash;
- the environment variables the simulator needs headless.

Reproducibility: the batches are the multiprocess collector's. ``RayCollector(sync=True)`` stacks the
remote collectors' rollouts in collector order, as ``MultiSyncCollector(cat_results="stack")`` stacks its
workers'; :class:`SeededCollector` seeds as that collector's worker processes do (the environment, then
the process's torch and numpy generators, then a reset), and ``RayCollector.set_seed`` chains the seeds
from one collector to the next as ``MultiSyncCollector.set_seed`` does. The policy's weights and the
scheduled σ (a buffer) reach the actors through ``update_policy_weights_()`` (TorchRL's
``RayWeightSyncScheme``), after each batch and before the next is asked for.

Ray is an optional dependency (``pip install .[ray]``): this module imports it only when a collector
is built.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector

from edgedrive.core.config import Config, EnvConfig, PpoConfig

WORKER_ENV = {
    "SDL_VIDEODRIVER": "offscreen",  # highway-env's renderer, headless
    "PYGAME_HIDE_SUPPORT_PROMPT": "1",
    "OMP_NUM_THREADS": "1",  # one core per collector, as the multiprocess workers
    "MKL_NUM_THREADS": "1",
}


class SeededCollector(Collector):
    """A single-env ``Collector`` whose ``set_seed`` does what a ``MultiSyncCollector`` worker does on
    its "seed" message, then what that collector's ``set_seed`` does after: seed the environment (the
    returned seed is the next collector's), seed this process's torch and numpy generators (the
    exploration noise is drawn here) with the same seed, reset the environment."""

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        next_seed = super().set_seed(seed, static_seed=static_seed)
        torch.manual_seed(seed)
        np.random.seed(seed)
        self.reset()
        return next_seed


def _node_vae_path(vae_bytes: bytes, digest: str) -> str:
    """The VAE's bytes as a file on this node (once per node: the name is their hash)."""
    path = Path(tempfile.gettempdir()) / f"edgedrive-vae-{digest[:16]}.pt"
    if not path.is_file():
        if hashlib.sha256(vae_bytes).hexdigest() != digest:
            raise ValueError("the VAE's bytes do not match their hash: the transfer to this node is corrupt")
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(vae_bytes)
        os.replace(tmp, path)
    return str(path)


def remote_env(make_env: Callable, env_cfg: EnvConfig, vae_bytes: bytes, digest: str, ppo: PpoConfig):
    """``make_env(env_cfg, vae_path, ppo)``, the training env, built inside a remote collector with the
    VAE written on its node (top-level: Ray pickles a partial of it)."""
    return make_env(env_cfg, _node_vae_path(vae_bytes, digest), ppo)


def init_config(address: str) -> dict:
    """``ray.init``'s arguments: ``address`` "" starts a local Ray instance in this process; else the
    cluster's address (``auto``, ``HOST:6379``, ``ray://HOST:10001``). The runtime environment ships
    this checkout's package and the headless settings to every actor."""
    import edgedrive

    return {
        "address": address or None,
        "include_dashboard": False,
        "log_to_driver": True,
        "runtime_env": {
            "py_modules": [str(Path(edgedrive.__file__).resolve().parent)],
            "env_vars": dict(WORKER_ENV),
        },
    }


def make_ray_collector(cfg: Config, make_env: Callable, policy, frames: int):
    """``RayCollector`` over ``ppo.num_workers`` remote :class:`SeededCollector`, one CPU each, whose
    environments ``make_env(env_cfg, vae_path, ppo)`` builds (``ppo_setup.make_torchrl_env``); the caller
    seeds it (``set_seed``) as it seeds the multiprocess one."""
    try:
        from torchrl.collectors.distributed import RayCollector
    except ImportError as exc:  # pragma: no cover - torchrl ships it; ray is what may be missing
        raise RuntimeError(f"ppo.collector ray needs torchrl's RayCollector: {exc}") from None
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise RuntimeError("ppo.collector is ray but ray is not installed: pip install '.[ray]' "
                           "(scripts/dev installs it)")
    p = cfg.ppo
    vae_bytes = Path(cfg.paths.vae).read_bytes()
    digest = hashlib.sha256(vae_bytes).hexdigest()
    factory = functools.partial(remote_env, make_env, cfg.env, vae_bytes, digest, p)
    collector = RayCollector(
        [factory] * p.num_workers,
        policy,
        frames_per_batch=p.frames_per_batch,
        total_frames=frames,
        collector_class=SeededCollector,
        collector_kwargs=[{"auto_register_policy_transforms": False} for _ in range(p.num_workers)],
        num_collectors=p.num_workers,
        sync=True,
        ray_init_config=init_config(p.ray_address),
        remote_configs={"num_cpus": 1},
    )
    # connect TorchRL's weight sync to the actors now (the policy they were built with has these weights
    # already), so every later update_policy_weights_() goes through one initialised channel
    collector.update_policy_weights_()
    return collector
