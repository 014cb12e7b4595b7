"""A reference GAE written out step by step: the oracle that TorchRL's GAE, as the training configures
it, is checked against (tests/test_rl_math.py). Not used by the pipeline."""

from __future__ import annotations

import numpy as np


def gae_reference(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    done: np.ndarray,
    gamma: float,
    lmbda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over one trajectory segment (time along axis 0).

    ``terminated`` stops bootstrapping (the next state has no value); ``done`` (terminated or truncated)
    stops the recursion from carrying advantages across an episode boundary. A truncated step still
    bootstraps from ``next_values``. Returns (advantages, value targets).
    """
    rewards, values, next_values = (np.asarray(a, dtype=np.float64) for a in (rewards, values, next_values))
    not_terminated = 1.0 - np.asarray(terminated, dtype=np.float64)
    not_done = 1.0 - np.asarray(done, dtype=np.float64)
    advantages = np.zeros_like(rewards)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] * not_terminated[t] - values[t]
        running = delta + gamma * lmbda * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values
