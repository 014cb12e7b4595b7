"""Pure maths of the thesis's PPO: the exploration-noise schedule and a reference GAE."""

from __future__ import annotations

import numpy as np


def sigma_schedule(count: int, start: float, decay: float, every: int, floor: float) -> float:
    """The thesis's exploration std: ``start``, minus ``decay`` after every ``every`` finished episodes
    (the thesis's unit) or collected frames, ``count`` so far; never below ``floor``."""
    if count < 0:
        raise ValueError(f"the episode or frame count must be >= 0, got {count}")
    return max(start - decay * (count // every), floor)


def linear_lr(frames: int, total_frames: int, lr: float, final_fraction: float) -> float:
    """The learning rate after ``frames`` of ``total_frames``: falls linearly from ``lr`` to
    ``lr * final_fraction`` at the end (and stays there); ``final_fraction`` 1 keeps it constant."""
    if frames < 0 or total_frames <= 0:
        raise ValueError(f"need frames >= 0 and total_frames > 0, got {frames}, {total_frames}")
    progress = min(frames / total_frames, 1.0)
    return lr * (1.0 - (1.0 - final_fraction) * progress)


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
