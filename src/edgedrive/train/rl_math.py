"""Pure maths of the thesis's PPO: the exploration-noise schedule and the learning-rate schedule."""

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
