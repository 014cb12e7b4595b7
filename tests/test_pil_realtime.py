"""Known answers of the real-time PIL summaries (edgedrive.evaluate.pil_realtime); the stage itself runs for real
in the smoke pipeline (test_pipeline.py)."""

from __future__ import annotations

import dataclasses

import pytest

from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.evaluate.pil_realtime import (counted, markdown, realtime_config, stall_config, stall_line, stall_skipped,
                                             summarise_rate, summarise_stall)


def _report(rows, distance_ratio=0.5, reward_ratio=0.25):
    return {"episodes": rows, "distance_ratio": distance_ratio, "reward_ratio": reward_ratio,
            "latency": {"round_trip_ms_median": 12.0}}


ROWS = [
    {"steps": 100, "deadline_misses": 10, "safe_steps": 4, "stale_replies": 3, "distance_m": 200.0, "reward": 50.0,
     "completed": 0, "outcome": "off_lane"},
    {"steps": 300, "deadline_misses": 6, "safe_steps": 2, "stale_replies": 1, "distance_m": 500.0, "reward": 150.0,
     "completed": 1, "outcome": "route_complete"},
]
"""Two episodes whose every count differs, so that a figure taken from one episode, or a rate averaged per
episode ((10/100 + 6/300) / 2 = 6 %) instead of over all steps (16/400 = 4 %), gives another number."""


def test_summarise_rate_counts_misses_over_all_steps() -> None:
    # lock-step drove the same two episodes 400 m and 600 m (mean 500 m; a third row it drove beyond them is
    # not compared): real time is 350 / 500 = 70 % of it. Inverted (500 / 350) or over all three lock-step
    # rows (350 / 333.7) the ratio is another number.
    lock = [{"distance_m": 400.0}, {"distance_m": 600.0}, {"distance_m": 1.0}]
    row = summarise_rate(_report(ROWS), 20.0, 5, lock)
    assert row["rate_hz"] == 20.0 and row["deadline_ms"] == 50.0 and row["speedup_vs_wall_clock"] == 4.0
    assert row["episodes"] == 2 and row["steps"] == 400 and row["deadline_misses"] == 16
    assert row["deadline_miss_rate"] == pytest.approx(16 / 400)
    assert row["safe_steps"] == 6 and row["stale_replies"] == 4
    assert row["distance_m"] == 350.0 and row["reward"] == 100.0 and row["completed"] == 1
    assert row["outcomes"] == {"off_lane": 1, "route_complete": 1}
    assert row["distance_ratio_vs_host"] == 0.5 and row["reward_ratio_vs_host"] == 0.25
    assert row["round_trip_ms_median"] == 12.0
    assert row["distance_ratio_vs_lockstep"] == pytest.approx(350.0 / 500.0)  # real time over lock-step


def test_summarise_rate_without_lockstep_has_no_lockstep_ratio() -> None:
    assert "distance_ratio_vs_lockstep" not in summarise_rate(_report(ROWS), 5.0, 5, None)
    assert "distance_ratio_vs_lockstep" not in summarise_rate(_report(ROWS), 5.0, 5, [{"distance_m": 1.0}])


def test_markdown_row() -> None:
    row = summarise_rate(_report(ROWS), 20.0, 5, None)
    text = markdown([row], "int8", "emulated", 400.0)
    assert "| 20 Hz (50 ms) | 4x | 16 of 400 | 4.0% | 6 | 350.0 m | 50.0% | – | 1 of 2 | 25.0% |" in text
    with_lock = summarise_rate(_report(ROWS), 20.0, 5, [{"distance_m": 400.0}, {"distance_m": 600.0}])
    assert "| 350.0 m | 50.0% | 70.0% | 1 of 2 |" in markdown([with_lock], "int8", "emulated", 400.0)
    # a late answer no longer holds the last action for good: it is dropped, and the safe action follows
    assert "holds the last action" not in text and "after 400 ms without one the car brakes" in text


def _cfg(**pil):
    cfg = from_dict(compose_params([]))
    return dataclasses.replace(cfg, pil=dataclasses.replace(cfg.pil, **pil))


STALL_ROW = {"outcome": "route_complete", "steps": 440, "safe_steps": 8, "first_safe_after_s": 0.6,
             "blind_distance_m": 9.25, "distance_m": 500.4, "deadline_misses": 11, "stale_replies": 1}


def test_counted_is_singular_for_exactly_one() -> None:
    assert [counted(n, "step") for n in (0, 1, 2)] == ["0 steps", "1 step", "2 steps"]


def test_stall_trial_row_and_line() -> None:
    cfg = _cfg(stall_rate_hz=10.0)  # not the 5 Hz of pil.realtime_hz, the first real-time rate and env.policy_frequency
    stall = summarise_stall({"episodes": [STALL_ROW], "stall": {"episodes_stalled": 1}}, cfg)
    assert stall["rate_hz"] == 10.0 and stall["stall_after_s"] == 20.0 and stall["stall_s"] == 2.0 and stall["stalled"] == 1
    assert stall["safe_steps"] == 8 and stall["first_safe_after_s"] == 0.6 and stall["blind_distance_m"] == 9.25
    assert stall_line(stall) == (
        "Stall trial at 10 Hz, the edge frozen for 2 s after 20 s: the safe action 0.60 s after the last fresh "
        "answer, for 8 steps; 9.2 m driven blind, 1 stale answer dropped; the episode ended route_complete after 500.4 m.")
    one = summarise_stall({"episodes": [{**STALL_ROW, "safe_steps": 1, "stale_replies": 2}], "stall": {"episodes_stalled": 1}}, cfg)
    assert "for 1 step;" in stall_line(one) and "2 stale answers dropped" in stall_line(one)
    early = summarise_stall({"episodes": [{**STALL_ROW, "outcome": "off_lane", "steps": 40, "safe_steps": 0,
                                            "first_safe_after_s": float("nan")}], "stall": {"episodes_stalled": 0}}, cfg)
    assert stall_line(early).endswith("the episode ended (off_lane, 40 steps) before the stall.")
    assert "Stall trial at 10 Hz" in markdown([], "int8", "emulated", 400.0, stall)


def test_stall_trial_is_skipped_when_off_or_not_ours_to_freeze() -> None:
    assert stall_skipped(_cfg()) is None
    assert stall_skipped(_cfg(stall_s=0.0)) == "pil.stall_s is 0"
    cfg = _cfg()
    remote = dataclasses.replace(cfg, edge=dataclasses.replace(cfg.edge, runtime="remote"))
    assert "runtime=remote" in stall_skipped(remote)
    container = dataclasses.replace(cfg, edge=dataclasses.replace(cfg.edge, runtime="container"))
    assert stall_skipped(container) == "runtime=container: the edge process is not ours to freeze"
    for runtime in ("host", "rootfs"):  # edge processes this host started: frozen with SIGSTOP
        assert stall_skipped(dataclasses.replace(cfg, edge=dataclasses.replace(cfg.edge, runtime=runtime))) is None
    assert stall_line({"skipped": "pil.stall_s is 0"}) == "Stall trial: skipped (pil.stall_s is 0)."


def test_each_trial_drives_its_own_rate_and_episodes() -> None:
    """A rate's trial drives pil.realtime_episodes (3, not the lock-step pil.episodes' 10) at that rate; the
    stall trial one episode at pil.stall_rate_hz; the stage's own config is left as it was."""
    cfg = _cfg(stall_rate_hz=10.0)
    assert (cfg.pil.mode, cfg.pil.episodes, cfg.pil.realtime_episodes) == ("lockstep", 10, 3)
    rate = realtime_config(cfg, 20)
    assert (rate.pil.mode, rate.pil.realtime_hz, rate.pil.episodes) == ("realtime", 20.0, 3)
    stall = stall_config(cfg)
    assert (stall.pil.mode, stall.pil.realtime_hz, stall.pil.episodes) == ("realtime", 10.0, 1)
    assert (cfg.pil.mode, cfg.pil.realtime_hz, cfg.pil.episodes) == ("lockstep", 5.0, 10)
