"""Gate verdicts against hand-built figures: thresholds, the real-time budget from the estimated Pi 4
band and measured communication, the champion-relative gates, medians over runs, too few runs; and
that emulated milliseconds are recorded but never decide a verdict."""

from __future__ import annotations

import math

import pytest

from edgedrive.config import GatesConfig
from edgedrive.gates import Champion, champion_from_tags, check, gate_markdown, informational, verdicts

GATES = GatesConfig(
    int8_rmse_max=0.005,
    rmse_vs_champion_max_increase=0.001,
    insns_vs_champion_margin=0.03,
    policy_period_ms=200.0,
    realtime_margin=0.5,
    distance_ratio_min=0.98,
    distance_ratio_vs_champion_max_drop=0.01,
    runs=3,
)
CHAMPION = Champion("4", insns_per_frame=6_000_000.0, rmse_vs_fp32=0.004, distance_ratio=0.995)


def figures(rmse=0.003, insns=6_100_000.0, pessimistic_ms=20.0, comm=(0.3, 0.4, 0.5), ratio=0.99, edge_ms=80.0,
            loop=(120.0, 125.0, 500.0)):
    edge_eval = {
        "label": "emulated",
        "precisions": {
            "int8": {
                "rmse_mean": rmse,
                "rmse_per_episode": [rmse] * 3,
                "edge_ms_per_frame": {"median": edge_ms, "n": 3},
            }
        },
    }
    edge_count = {
        "processes": 3,
        "precisions": {"int8": {"insns_per_frame": insns, "pi4_ms": {"optimistic": pessimistic_ms / 4, "pessimistic": pessimistic_ms}}},
    }
    pil = {
        "per_episode_median_ms": {"loop": list(loop), "comm": list(comm)},
        "distance_ratio": ratio,
        "episodes": [{}, {}, {}],
    }
    return edge_eval, edge_count, pil


def by_gate(results):
    return {v.gate: v for v in results}


def test_without_a_champion_only_the_absolute_gates_apply():
    results = by_gate(verdicts(GATES, *figures()))
    assert set(results) == {"int8_rmse", "pi4_step_ms_pessimistic", "distance_ratio"}
    assert all(v.passed for v in results.values())
    step = results["pi4_step_ms_pessimistic"]
    assert step.value == pytest.approx(20.0 + 0.4)  # pessimistic compute + the median run's communication
    assert step.threshold == pytest.approx(100.0)  # 200 ms period x (1 - 0.5)


def test_with_a_champion_the_relative_gates_apply():
    results = by_gate(verdicts(GATES, *figures(), CHAMPION))
    assert {"insns_vs_champion", "rmse_vs_champion", "distance_ratio_vs_champion"} <= set(results)
    assert all(v.passed for v in results.values())
    assert results["insns_vs_champion"].threshold == pytest.approx(6_180_000.0)
    assert results["rmse_vs_champion"].threshold == pytest.approx(0.005)
    assert results["distance_ratio_vs_champion"].threshold == pytest.approx(0.985)
    assert "champion version 4" in results["insns_vs_champion"].text()


@pytest.mark.parametrize(
    ("change", "gate"),
    [
        ({"rmse": 0.0051}, "int8_rmse"),
        ({"pessimistic_ms": 99.7}, "pi4_step_ms_pessimistic"),  # 99.7 + 0.4 > 100
        ({"comm": (90.0, 95.0, 0.2)}, "pi4_step_ms_pessimistic"),  # a slow link eats the budget
        ({"comm": (0.3, 0.4)}, "pi4_step_ms_pessimistic"),  # a median of 2 runs is not enough
        ({"ratio": 0.97}, "distance_ratio"),
    ],
)
def test_each_absolute_gate_fails_on_its_own(change, gate):
    results = by_gate(verdicts(GATES, *figures(**change)))
    assert not results[gate].passed
    assert all(v.passed for name, v in results.items() if name != gate)


@pytest.mark.parametrize(
    ("change", "gate"),
    [
        ({"insns": 6_180_001.0}, "insns_vs_champion"),  # 3 % over the champion's count
        ({"rmse": 0.00501 - 0.00002}, None),  # within the champion's 0.004 + 0.001 and the 0.005 gate
        ({"ratio": 0.9849}, "distance_ratio_vs_champion"),  # above 0.98, but 0.0101 below the champion
    ],
)
def test_each_champion_gate_fails_on_its_own(change, gate):
    results = by_gate(verdicts(GATES, *figures(**change), CHAMPION))
    failed = {name for name, v in results.items() if not v.passed}
    assert failed == ({gate} if gate else set())


def test_rmse_worse_than_the_champion_fails_inside_the_absolute_gate():
    champion = Champion("2", 6e6, rmse_vs_fp32=0.002, distance_ratio=0.99)
    results = by_gate(verdicts(GATES, *figures(rmse=0.0031), champion))
    assert results["int8_rmse"].passed and not results["rmse_vs_champion"].passed


def test_a_champion_without_counts_fails_closed():
    champion = champion_from_tags("1", {"rmse_vs_fp32": "0.004", "distance_ratio": "0.99"})  # registered before counting
    assert math.isnan(champion.insns_per_frame)
    results = by_gate(verdicts(GATES, *figures(), champion))
    assert not results["insns_vs_champion"].passed
    assert results["rmse_vs_champion"].passed


def test_emulated_milliseconds_are_recorded_not_gated():
    slow = figures(edge_ms=5000.0, loop=(4000.0, 4100.0, 4200.0))
    assert all(v.passed for v in verdicts(GATES, *slow))
    info = informational(slow[0], slow[2])
    assert info["inference_ms"] == 5000.0 and info["loop_ms"] == 4100.0 and info["comm_ms"] == 0.4
    assert "not gated" in info["label"]


def test_check_boundaries_nan_and_report():
    assert check("x", 1.0, "<=", 1.0, 3, 3).passed
    assert not check("x", 1.0, ">=", 1.01, 3, 3).passed
    assert not check("x", 1.0, "<=", float("nan"), 3, 3).passed
    assert not check("x", float("nan"), ">=", 0.0, 3, 3).passed
    md = gate_markdown(verdicts(GATES, *figures(ratio=0.5)))
    assert "| distance_ratio | 0.5 | >= 0.98 | 3 | FAIL |" in md
    assert "no champion in the registry" in md
    assert "Gated against: champion version 4." in gate_markdown(verdicts(GATES, *figures(), CHAMPION), CHAMPION)
