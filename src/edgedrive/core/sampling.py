"""Evenly spaced picks: which of ``n`` frames a check or a calibration uses when it uses ``count``."""

from __future__ import annotations

import numpy as np


def evenly_spaced(n: int, count: int) -> np.ndarray:
    """Up to ``count`` distinct indices into ``range(n)``, evenly spaced from the first to the last
    (all of them when ``count >= n``)."""
    if n <= count:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, count).round().astype(np.int64))
