"""Gate verdicts against hand-built figures: thresholds, the real-time budget from the estimated Pi 4
inference and link (no wall time), the champion-relative gates on estimated cycles, too few runs; the
figures read from the stage metrics (one value per quantity); the verdict rebuilt from recorded
metrics, never from a recorded pass flag; and that emulated and loopback milliseconds are recorded but
never decide a verdict."""

from __future__ import annotations

import dataclasses
import math

import pytest

from edgedrive.core.config import GatesConfig
from edgedrive.evaluate.figures import Figure, version_figures
from edgedrive.evaluate.gates import (ABSOLUTE, ESTIMATE_FRAMES_MIN, Champion, check, gate_markdown, gate_metrics,
                                      informational, read_inputs, verdicts, verdicts_from_metrics)

GATES = GatesConfig(
    int8_rmse_max=0.005,
    rmse_vs_champion_max_increase=0.001,
    cycles_vs_champion_margin=0.03,
    policy_period_ms=200.0,
    realtime_margin=0.5,
    distance_ratio_min=0.98,
    distance_ratio_vs_champion_max_drop=0.01,
    runs=3,
)
CHAMPION = Champion("4", cycles_per_frame=9_000_000.0, rmse_vs_fp32=0.004, distance_ratio=0.995)


def _ms(estimate: float) -> dict[str, float]:
    return {"optimistic": 0.95 * estimate, "estimate": estimate, "pessimistic": 1.1 * estimate}


def metrics(rmse=0.003, cycles=9_150_000.0, pessimistic_ms=20.0, link_ms=0.4, comm=(0.3, 0.4, 0.5), ratio=0.99,
            edge_ms=80.0, loop=(120.0, 125.0, 500.0), timing_frames=8, insns=6_100_000.0):
    """edge_eval, edge_count, pil and generate_dataset metrics as the stages write them (the keys read)."""
    edge_eval = {"label": "emulated", "frames": 300, "precisions": {"int8": {
        "rmse_mean": rmse, "rmse_per_episode": [rmse] * 3,
        "host_ms_per_frame": {"median": 0.4, "n": 3}, "edge_ms_per_frame": {"median": edge_ms, "n": 3}}}}
    inference = {"ms": _ms(pessimistic_ms / 1.1), "cycles": cycles}
    edge_count = {"processes": 3, "frames": 20, "timing_frames": timing_frames, "clock_ghz": 1.5,
                  "held_out": {"n": 16}, "precisions": {"int8": {
                      "insns_per_frame": insns, "encoder": {"median": insns * 0.9}, "actor": {"median": insns * 0.1},
                      "pi4": {"inference": inference, "encoder": {"ms": _ms(0.9 * pessimistic_ms / 1.1)},
                              "actor": {"ms": _ms(0.1 * pessimistic_ms / 1.1)}}}},
                  "link": {"ms": _ms(link_ms / 1.1), "frames": 8, "network": "gigabit_ethernet"}}
    pil = {"precision": "int8", "per_episode_median_ms": {"loop": list(loop), "comm": list(comm)}, "distance_ratio": ratio,
           "episodes": [{}, {}, {}], "mean": {"distance_m": 495.0, "reward": 300.0}}
    host = {"episodes": [{}] * 3, "mean": {"distance_m": 500.0, "reward": 301.0}}
    return edge_eval, edge_count, pil, host


def figures(**change) -> dict[str, Figure]:
    return version_figures("int8", *metrics(**change))


def by_gate(results):
    return {v.gate: v for v in results}


def test_figures_read_each_quantity_once():
    f = figures()
    step = f["pi4_estimated.step_ms_pessimistic"]
    assert step.value == pytest.approx(20.0 + 0.4)  # pessimistic inference + pessimistic link, both estimated
    assert step.runs == 8  # the frames the timing plugin followed
    assert f["pil_emulated.comm_ms"].value == 0.4 and f["pil_emulated.loop_ms"].value == 125.0
    assert f["emulated.insns_per_frame"].shown() == "6,100,000"
    assert f["pi4_estimated.cycles_per_frame"].value == 9_150_000.0
    assert f["pi4_estimated.ms_optimistic"].value < f["pi4_estimated.ms"].value < f["pi4_estimated.ms_pessimistic"].value
    assert {k.split(".")[0] for k in f} == {"emulated", "host", "pil_emulated", "pi4_estimated"}  # every figure labelled
    assert "host.distance_m" not in f  # the host's closed loop is fp32's figure


def test_the_pil_figures_belong_to_the_precision_pil_drove():
    edge_eval, edge_count, pil, host = metrics()
    for table in (edge_eval, edge_count):
        table["precisions"]["fp32"] = table["precisions"]["int8"]
    fp32 = version_figures("fp32", edge_eval, edge_count, pil, host)
    assert "pil_emulated.distance_ratio" not in fp32 and "pil_emulated.comm_ms" not in fp32
    assert "pi4_estimated.step_ms_pessimistic" in fp32  # an estimate of any bundle, no PIL run behind it
    assert fp32["host.distance_m"].value == 500.0


def test_without_a_champion_only_the_absolute_gates_apply():
    results = by_gate(verdicts(GATES, figures()))
    assert tuple(results) == ABSOLUTE
    assert all(v.passed for v in results.values())
    step = results["pi4_step_ms_pessimistic"]
    assert step.value == pytest.approx(20.4) and step.threshold == pytest.approx(100.0)  # 200 ms x (1 - 0.5)
    assert step.margin == pytest.approx(79.6)
    assert results["distance_ratio"].margin == pytest.approx(0.01)  # >=: value - threshold


def test_the_real_time_budget_is_the_period_less_the_margin():
    """With realtime_margin 0.25 (not 0.5, where 1 - m and m are the same number) the budget is
    200 ms x 0.75 = 150 ms: a 120.4 ms step passes it and fails the 100 ms of the default margin."""
    quarter = dataclasses.replace(GATES, realtime_margin=0.25)
    step = by_gate(verdicts(quarter, figures(pessimistic_ms=120.0)))["pi4_step_ms_pessimistic"]
    assert step.threshold == pytest.approx(150.0) and step.passed and step.margin == pytest.approx(150.0 - 120.4)
    assert not by_gate(verdicts(GATES, figures(pessimistic_ms=120.0)))["pi4_step_ms_pessimistic"].passed


def test_each_gate_asks_its_own_number_of_runs():
    """gates.runs (5 here, not ESTIMATE_FRAMES_MIN's 3) is asked of the real-time estimate only; the cycles
    comparison asks ESTIMATE_FRAMES_MIN frames; the RMSE and distance gates one run each."""
    five = dataclasses.replace(GATES, runs=5)
    results = by_gate(verdicts(five, figures(), CHAMPION))
    assert {name: v.min_runs for name, v in results.items()} == {
        "int8_rmse": 1, "pi4_step_ms_pessimistic": 5, "distance_ratio": 1,
        "cycles_vs_champion": ESTIMATE_FRAMES_MIN, "rmse_vs_champion": 1, "distance_ratio_vs_champion": 1}
    assert {name: v.runs for name, v in results.items()} == {
        "int8_rmse": 3, "pi4_step_ms_pessimistic": 8, "distance_ratio": 3,
        "cycles_vs_champion": 8, "rmse_vs_champion": 3, "distance_ratio_vs_champion": 3}
    assert all(v.passed for v in results.values())


@pytest.mark.parametrize("driven", ["fp16", "fp32"])
def test_the_gates_read_the_stage_metrics_and_refuse_a_pil_run_of_another_precision(tmp_path, driven):
    import json

    from edgedrive.core.compose import compose_params
    from edgedrive.core.config import from_dict
    from edgedrive.core.stage import StageError

    cfg = from_dict(compose_params([]))
    cfg = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, metrics=str(tmp_path)))
    tables = dict(zip(("edge_eval", "edge_count", "pil", "generate_dataset"), metrics()))
    for name, table in tables.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(table))
    assert read_inputs(cfg).figures("int8") == figures()  # every figure the gates read, from the four files
    (tmp_path / "pil.json").write_text(json.dumps({**tables["pil"], "precision": driven}))
    with pytest.raises(StageError, match=f"the gates judge int8, but the PIL stage drove '{driven}'"):
        read_inputs(cfg)


def test_with_a_champion_the_relative_gates_apply():
    results = by_gate(verdicts(GATES, figures(), CHAMPION))
    assert {"cycles_vs_champion", "rmse_vs_champion", "distance_ratio_vs_champion"} <= set(results)
    assert all(v.passed for v in results.values())
    assert results["cycles_vs_champion"].threshold == pytest.approx(9_270_000.0)
    assert results["rmse_vs_champion"].threshold == pytest.approx(0.005)
    assert results["distance_ratio_vs_champion"].threshold == pytest.approx(0.985)
    assert "champion version 4" in results["cycles_vs_champion"].text()


def test_an_estimate_from_too_few_frames_fails_the_champion_comparison():
    """The cycles comparison needs ESTIMATE_FRAMES_MIN timed frames of its own, whatever gates.runs asks of the
    real-time gate: with gates.runs at 1, an estimate from 2 frames passes the budget but not the comparison."""
    lenient = dataclasses.replace(GATES, runs=1)
    results = by_gate(verdicts(lenient, figures(timing_frames=2), CHAMPION))
    assert {name for name, v in results.items() if not v.passed} == {"cycles_vs_champion"}
    assert results["cycles_vs_champion"].min_runs == ESTIMATE_FRAMES_MIN == 3 and results["cycles_vs_champion"].runs == 2
    assert all(v.passed for v in verdicts(lenient, figures(timing_frames=3), CHAMPION))


@pytest.mark.parametrize(
    ("change", "gate"),
    [
        ({"rmse": 0.0051}, "int8_rmse"),
        ({"pessimistic_ms": 99.7}, "pi4_step_ms_pessimistic"),  # 99.7 + 0.4 > 100
        ({"link_ms": 85.0}, "pi4_step_ms_pessimistic"),  # a slow link (a congested Wi-Fi) eats the budget
        ({"timing_frames": 2}, "pi4_step_ms_pessimistic"),  # an estimate from 2 frames is not enough
        ({"ratio": 0.97}, "distance_ratio"),
    ],
)
def test_each_absolute_gate_fails_on_its_own(change, gate):
    results = by_gate(verdicts(GATES, figures(**change)))
    assert not results[gate].passed
    assert all(v.passed for name, v in results.items() if name != gate)


@pytest.mark.parametrize(
    ("change", "gate"),
    [
        ({"cycles": 9_270_001.0}, "cycles_vs_champion"),  # 3 % over the champion's estimated cycles
        ({"insns": 9_000_000.0}, None),  # half again the instructions: counts are information, not a gate
        ({"rmse": 0.00501 - 0.00002}, None),  # within the champion's 0.004 + 0.001 and the 0.005 gate
        ({"ratio": 0.9849}, "distance_ratio_vs_champion"),  # above 0.98, but 0.0101 below the champion
    ],
)
def test_each_champion_gate_fails_on_its_own(change, gate):
    results = by_gate(verdicts(GATES, figures(**change), CHAMPION))
    failed = {name for name, v in results.items() if not v.passed}
    assert failed == ({gate} if gate else set())


def test_rmse_worse_than_the_champion_fails_inside_the_absolute_gate():
    champion = Champion("2", 6e6, rmse_vs_fp32=0.002, distance_ratio=0.99)
    results = by_gate(verdicts(GATES, figures(rmse=0.0031), champion))
    assert results["int8_rmse"].passed and not results["rmse_vs_champion"].passed


def test_a_champion_that_does_not_verify_fails_every_comparison():
    champion = Champion("1", math.nan, math.nan, math.nan, "does not verify: int8_rmse FAIL")
    results = by_gate(verdicts(GATES, figures(), champion))
    relative = [v for v in results.values() if v.gate.endswith("_vs_champion")]
    assert len(relative) == 3 and not any(v.passed for v in relative)
    assert "does not verify" in relative[0].note


def test_the_verdict_is_rebuilt_from_recorded_figures_and_thresholds():
    f = figures()
    results = verdicts(GATES, f, CHAMPION)
    recorded = {**{k: x.value for k, x in f.items()}, **gate_metrics(results)}
    assert recorded["gates_passed"] == 1.0
    rebuilt = verdicts_from_metrics(recorded)
    def bare(vs):
        return [{**v.record(), "note": ""} for v in vs]

    assert bare(rebuilt) == bare(results)  # the same verdicts (the notes are not recorded)
    # a pass flag says nothing: the figure decides
    worse = {**recorded, "emulated.rmse_vs_fp32": 0.009, "gate.int8_rmse.passed": 1.0, "gates_passed": 1.0}
    assert not by_gate(verdicts_from_metrics(worse))["int8_rmse"].passed
    # a missing absolute gate is a failed one, and so is a missing figure
    missing = {k: v for k, v in recorded.items() if not k.startswith("gate.distance_ratio.")}
    assert not by_gate(verdicts_from_metrics(missing))["distance_ratio"].passed
    no_figure = {k: v for k, v in recorded.items() if k != "pil_emulated.distance_ratio"}
    assert not by_gate(verdicts_from_metrics(no_figure))["distance_ratio"].passed
    # too few runs recorded is a failure too
    few = {**recorded, "gate.pi4_step_ms_pessimistic.runs": 2.0}
    assert not by_gate(verdicts_from_metrics(few))["pi4_step_ms_pessimistic"].passed
    # and so are run counts that were never recorded (no runs: none behind the figure)
    unrecorded = {k: v for k, v in recorded.items() if k not in ("gate.int8_rmse.runs", "gate.int8_rmse.min_runs")}
    assert not by_gate(verdicts_from_metrics(unrecorded))["int8_rmse"].passed
    # a missing figure fails a "<=" gate as it fails a ">=" one: it is not read as 0
    no_rmse = {k: v for k, v in recorded.items() if k != "emulated.rmse_vs_fp32"}
    rmse = by_gate(verdicts_from_metrics(no_rmse))["int8_rmse"]
    assert not rmse.passed and math.isnan(rmse.value) and rmse.note == "figure emulated.rmse_vs_fp32 not recorded"


def test_the_recorded_flags_say_which_gate_failed():
    results = verdicts(GATES, figures(rmse=0.009), CHAMPION)
    recorded = gate_metrics(results)
    assert recorded["gates_passed"] == 0.0  # one failed gate fails the verdict
    assert recorded["gate.int8_rmse.passed"] == 0.0 and recorded["gate.int8_rmse.margin"] == pytest.approx(-0.004)
    assert {k for k, v in recorded.items() if k.endswith(".passed") and v == 0.0} == {"gate.int8_rmse.passed",
                                                                                       "gate.rmse_vs_champion.passed"}
    assert recorded["gate.cycles_vs_champion.runs"] == 8.0 and recorded["gate.cycles_vs_champion.min_runs"] == 3.0


def test_emulated_milliseconds_are_recorded_not_gated():
    slow = figures(edge_ms=5000.0, loop=(4000.0, 4100.0, 4200.0), comm=(90.0, 95.0, 99.0))
    assert all(v.passed for v in verdicts(GATES, slow))  # a loaded host's loopback moves no verdict either
    info = informational(slow)
    assert info["emulated.inference_ms"] == 5000.0 and info["pil_emulated.loop_ms"] == 4100.0
    assert info["pil_emulated.comm_ms"] == 95.0 and "not a Pi" in info["label"]


def test_check_boundaries_nan_and_report():
    assert check("int8_rmse", 1.0, 1.0, 3, 3).passed and not check("int8_rmse", 1.0 + 1e-12, 1.0, 3, 3).passed
    assert check("distance_ratio", 1.0, 1.0, 3, 3).passed  # ">=": the threshold itself passes
    assert not check("int8_rmse", 1.0, 1.0, 2, 3).passed  # one run short
    assert not check("distance_ratio", 1.0, 1.01, 3, 3).passed
    assert not check("int8_rmse", 1.0, float("nan"), 3, 3).passed
    assert not check("distance_ratio", float("nan"), 0.0, 3, 3).passed
    md = gate_markdown(verdicts(GATES, figures(ratio=0.5)), None, figures(ratio=0.5))
    assert "**Verdict: FAIL** (2 of 3 gates pass)" in md
    assert "| distance_ratio | `pil_emulated.distance_ratio` | PIL loop, emulated Pi | 0.5 | >= 0.98 | -0.48 | 3 (min 1) | FAIL |" in md
    assert "no champion in the registry" in md
    assert "Gated against: champion version 4." in gate_markdown(verdicts(GATES, figures(), CHAMPION), CHAMPION)
