"""Known answers of the real-time PIL summaries (edgedrive.pil_realtime); the stage itself runs for real
in the smoke pipeline (test_pipeline.py)."""

from __future__ import annotations

import pytest

from edgedrive.pil_realtime import markdown, summarise_rate


def _report(rows, distance_ratio=0.5, reward_ratio=0.25):
    return {"episodes": rows, "distance_ratio": distance_ratio, "reward_ratio": reward_ratio,
            "latency": {"round_trip_ms_median": 12.0}}


ROWS = [
    {"steps": 100, "deadline_misses": 10, "distance_m": 200.0, "reward": 50.0, "completed": 0, "outcome": "off_lane"},
    {"steps": 300, "deadline_misses": 0, "distance_m": 500.0, "reward": 150.0, "completed": 1, "outcome": "route_complete"},
]


def test_summarise_rate_counts_misses_over_all_steps() -> None:
    lock = [{"distance_m": 400.0}, {"distance_m": 300.0}, {"distance_m": 1.0}]
    row = summarise_rate(_report(ROWS), 20.0, 5, lock)
    assert row["deadline_ms"] == 50.0 and row["speedup_vs_wall_clock"] == 4.0
    assert row["steps"] == 400 and row["deadline_misses"] == 10 and row["deadline_miss_rate"] == 0.025
    assert row["distance_m"] == 350.0 and row["reward"] == 100.0 and row["completed"] == 1
    assert row["outcomes"] == {"off_lane": 1, "route_complete": 1}
    assert row["distance_ratio_vs_host"] == 0.5 and row["reward_ratio_vs_host"] == 0.25
    assert row["distance_ratio_vs_lockstep"] == pytest.approx(350.0 / 350.0)  # the same two episodes


def test_summarise_rate_without_lockstep_has_no_lockstep_ratio() -> None:
    assert "distance_ratio_vs_lockstep" not in summarise_rate(_report(ROWS), 5.0, 5, None)
    assert "distance_ratio_vs_lockstep" not in summarise_rate(_report(ROWS), 5.0, 5, [{"distance_m": 1.0}])


def test_markdown_row() -> None:
    row = summarise_rate(_report(ROWS), 20.0, 5, None)
    text = markdown([row], "int8", "emulated")
    assert "| 20 Hz (50 ms) | 4x | 10 of 400 | 2.5% | 350.0 m | 50.0% | – | 1 of 2 | 25.0% |" in text
