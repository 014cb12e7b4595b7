"""The estimated Pi 4 latency: known answers."""

from __future__ import annotations

import pytest

from edgedrive.pi.pi4_estimate import estimate_band, estimate_ms, loop_band


def test_estimate_ms_known_answers():
    assert estimate_ms(1_500_000, 1.0, 1.5) == pytest.approx(1.0)  # 1.5 M cycles at 1.5 GHz
    assert estimate_ms(6_000_000, 0.5, 1.5) == pytest.approx(2.0)
    assert estimate_ms(0, 2.0, 1.5) == 0.0


def test_band_and_loop():
    band = estimate_band(3_000_000, 0.75, 3.0, 1.5)
    assert band == {"optimistic": pytest.approx(1.5), "pessimistic": pytest.approx(6.0)}
    assert loop_band(band, 0.5) == {"optimistic": pytest.approx(2.0), "pessimistic": pytest.approx(6.5)}


@pytest.mark.parametrize(("args", "match"), [
    ((-1, 1.0, 1.5), "instructions"), ((float("nan"), 1.0, 1.5), "instructions"),
    ((1, 0.0, 1.5), "cpi"), ((1, 1.0, 0.0), "cpi"),
])
def test_estimate_ms_rejects_nonsense(args, match):
    with pytest.raises(ValueError, match=match):
        estimate_ms(*args)


def test_band_rejects_an_inverted_band_and_loop_a_bad_comm():
    with pytest.raises(ValueError, match="exceeds"):
        estimate_band(1, 2.0, 1.0, 1.5)
    with pytest.raises(ValueError, match="comm_ms"):
        loop_band({"optimistic": 1.0}, float("nan"))
