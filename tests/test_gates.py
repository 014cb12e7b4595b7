"""Gate verdicts against hand-built figures: thresholds, medians over runs, too few runs."""

from __future__ import annotations

import pytest

from edgedrive.config import GatesConfig
from edgedrive.gates import check, gate_markdown, verdicts

GATES = GatesConfig(
    int8_rmse_max=0.005,
    emulated_inference_ms_max=100.0,
    loop_latency_ms_max=150.0,
    comm_ms_max=1.0,
    distance_ratio_min=0.98,
    runs=3,
)


def figures(rmse=0.003, edge_ms=80.0, edge_runs=3, loop=(120.0, 125.0, 500.0), comm=(0.3, 0.4, 0.5), ratio=0.99):
    edge_eval = {
        "precisions": {
            "int8": {
                "rmse_mean": rmse,
                "rmse_per_episode": [rmse] * 3,
                "edge_ms_per_frame": {"median": edge_ms, "n": edge_runs},
            }
        }
    }
    pil = {
        "per_episode_median_ms": {"loop": list(loop), "comm": list(comm)},
        "distance_ratio": ratio,
        "episodes": [{}, {}, {}],
    }
    return edge_eval, pil


def by_gate(results):
    return {v.gate: v for v in results}


def test_all_pass_and_latency_is_the_median_over_runs():
    results = by_gate(verdicts(GATES, *figures()))
    assert all(v.passed for v in results.values())
    assert results["loop_latency_ms"].value == 125.0  # one slow run (500 ms) does not flap the gate
    assert results["comm_ms"].value == 0.4


@pytest.mark.parametrize(
    ("change", "gate"),
    [
        ({"rmse": 0.0051}, "int8_rmse"),
        ({"edge_ms": 100.1}, "emulated_inference_ms"),
        ({"loop": (151.0, 152.0, 90.0)}, "loop_latency_ms"),
        ({"comm": (1.2, 1.1, 0.2)}, "comm_ms"),
        ({"ratio": 0.97}, "distance_ratio"),
        ({"edge_runs": 2}, "emulated_inference_ms"),  # a median of 2 runs is not enough
        ({"loop": (100.0, 100.0)}, "loop_latency_ms"),
    ],
)
def test_each_gate_fails_on_its_own(change, gate):
    results = by_gate(verdicts(GATES, *figures(**change)))
    assert not results[gate].passed
    assert all(v.passed for name, v in results.items() if name != gate)


def test_check_boundaries_and_report():
    assert check("x", 1.0, "<=", 1.0, 3, 3).passed
    assert not check("x", 1.0, ">=", 1.01, 3, 3).passed
    md = gate_markdown(verdicts(GATES, *figures(ratio=0.5)))
    assert "| distance_ratio | 0.5 | >= 0.98 | 3 | FAIL |" in md
