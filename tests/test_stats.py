"""Known answers for the evaluation statistics."""

import numpy as np
import pytest

from edgedrive.core.stats import median_spread, rmse_vs_reference


def test_rmse_known_answers():
    assert rmse_vs_reference([0.0, 0.0], [0.0, 0.0]) == 0.0
    assert rmse_vs_reference([3.0, 4.0], [0.0, 0.0]) == pytest.approx(np.sqrt(12.5))
    assert rmse_vs_reference(np.ones((10, 2)) * 0.01, np.zeros((10, 2))) == pytest.approx(0.01)


def test_rmse_refuses_mismatched_or_empty():
    with pytest.raises(ValueError, match="shapes differ"):
        rmse_vs_reference(np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="nothing"):
        rmse_vs_reference(np.zeros((0, 2)), np.zeros((0, 2)))


def test_median_spread():
    s = median_spread([10.0, 12.0, 11.0])
    assert s == {"median": 11.0, "min": 10.0, "max": 12.0, "n": 3, "rel_spread": pytest.approx(2 / 11)}
    with pytest.raises(ValueError):
        median_spread([])
