"""Small pure statistics of the evaluation: RMSE against a reference, medians with their spread."""

from __future__ import annotations

import numpy as np


def rmse_vs_reference(predicted: np.ndarray, reference: np.ndarray) -> float:
    """Root-mean-square error over every element (the thesis's Table 5.4 figure)."""
    predicted, reference = np.asarray(predicted, np.float64), np.asarray(reference, np.float64)
    if predicted.shape != reference.shape:
        raise ValueError(f"shapes differ: {predicted.shape} vs {reference.shape}")
    if predicted.size == 0:
        raise ValueError("RMSE of nothing")
    return float(np.sqrt(np.mean((predicted - reference) ** 2)))


def median_spread(values: list[float] | np.ndarray) -> dict[str, float]:
    """Median of repeated measurements with min, max and the relative spread (max−min)/median."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        raise ValueError("no measurements")
    med = float(np.median(v))
    return {
        "median": med,
        "min": float(v.min()),
        "max": float(v.max()),
        "n": int(v.size),
        "rel_spread": float((v.max() - v.min()) / med) if med else 0.0,
    }
