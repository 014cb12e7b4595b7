"""The Pi 4 timing model's maths, its validation's bookkeeping and the link estimate, on known answers:
the timing plugin's output format, an activity from a region, the formula's terms, a fit that must recover
the parameters that made its cases, the errors and the band, the fit/held-out split, the published file's
checks, and the network model's bytes and milliseconds."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from edgedrive.pi import pi4_estimate, pi4_timing
from edgedrive.pi import timing_validation as tv
from edgedrive.pi.block_pricing import Price, mca_source, parse_mca
from edgedrive.pi.pi4_timing import Activity, TimingParams
from edgedrive.pi.timing_profile import Block, TimingError, parse_sections, parse_timing

NOP, RET = "1f2003d5", "c0035fd6"  # nop; ret (little-endian arm64)


def _profile(insns=13, extra="") -> str:
    return (f"region 3 2 {insns}\n"
            "cache 3 l1d 100 40 120 20 5 3\ncache 3 l1i 10 0 9 1 0 0\ncache 3 l2 30 5 24 6 2 4\n"
            "branch 3 50 4 2 1 7 0\naccess 3 100 40 800 320\n"
            f"block 7 400000 2 {NOP}{RET}\nblock 9 400100 1 {NOP}\n"
            "bexec 3 7 4 3 1 1\nbexec 3 9 3 0 0 0\nblock 11 400100 1 " + NOP + "\nbexec 3 11 2 1 1 0\n" + extra)


def test_parse_timing_known_answer():
    region = parse_timing(_profile())[3]
    assert (region.tag, region.closings, region.insns) == (3, 2, 13)
    assert region.caches["l2"] == {"loads": 30, "stores": 5, "hits": 24, "misses": 6, "evicts": 2, "seq_misses": 4}
    assert region.dram_lines == 8 and region.mispredicts == 4 + 1 + 0
    # block 11 retranslates block 9's code: merged, hottest first
    assert region.blocks == (Block(0x400000, 2, bytes.fromhex(NOP + RET), 4, 3, 1, 1),
                             Block(0x400100, 1, bytes.fromhex(NOP), 5, 1, 1, 0))
    assert (region.loads, region.stores, region.load_bytes, region.store_bytes) == (100, 40, 800, 320)


@pytest.mark.parametrize("text, message", [
    ("error a region was opened while another was open\n", "opened while another"),
    (_profile(insns=14), "execute 13 instructions, its region line says 14"),
    (_profile(extra="bexec 3 99 1 0 0 0\n"), "block 99, which it never lists"),
    ("region 3 1 1\ncache 3 l1d 1 1 1 1 1 1\n", "lacks"),
    (_profile().replace(f"block 9 400100 1 {NOP}", "block 9 400100 2 1f"), "2 instructions in 1 bytes"),
    ("tag 0 1\n", "not a known record"),
    ("", "no region"),
])
def test_parse_timing_refuses(text, message):
    with pytest.raises(TimingError, match=message):
        parse_timing(text)


def test_parse_sections_splits_a_run_of_many_programs():
    one = parse_timing(_profile())
    assert parse_sections(_profile()) == [one]  # no section line: one section
    two = "section 0\n" + _profile() + "section 1\n" + _profile().replace("region 3 2 13", "region 3 5 13") + "section 2\n"
    first, second = parse_sections(two)  # the guest ended with a marker: nothing after the last
    assert first == one and second[3].closings == 5 and second[3].blocks == one[3].blocks
    with pytest.raises(TimingError, match="is not section 1"):
        parse_sections("section 0\n" + _profile() + "section 2\n" + _profile())
    with pytest.raises(TimingError, match="before its first section"):
        parse_sections(_profile() + "section 0\n" + _profile())
    with pytest.raises(TimingError, match="no region"):
        parse_sections("section 0\nsection 1\n" + _profile())


def test_mca_summary_per_region():
    source = mca_source({"b0": ["nop"], "b1": ["add x0, x0, #1", "ret"]})
    assert source.count("LLVM-MCA-BEGIN") == 2 and "\tadd x0, x0, #1" in source
    text = ("[0] Code Region - b0\n\nIterations:        200\nInstructions:      200\nTotal Cycles:      53\n"
            "[1] Code Region - b1\n\nIterations:        200\nInstructions:      400\nTotal Cycles:      403\n")
    s = parse_mca(text)
    assert s["b0"].cycles_per_iteration == pytest.approx(0.265) and s["b1"].instructions_per_iteration == 2


def _activity(blocks, l2=0.0, dram=0.0, mispredicts=0.0, insns=None) -> Activity:
    insns = sum(n * w for n, w, _ in blocks) if insns is None else insns
    return Activity(insns, tuple(blocks), l2, dram, mispredicts, 1.0)


def test_hot_blocks_takes_the_hottest_blocks_up_to_the_coverage():
    """How many blocks llvm-mca prices: the hottest, until they cover ``coverage`` of the executed
    instructions (a block that reaches it exactly is the last one)."""
    # 50, 30, 15 and 5 executed instructions of 100, hottest first
    blocks = [Block(0x1000 * i, n, bytes.fromhex(NOP) * n, count) for i, (n, count) in
              enumerate([(5, 10), (3, 10), (1, 15), (1, 5)])]
    assert [b.executed for b in blocks] == [50, 30, 15, 5]
    assert [pi4_timing.hot_blocks(blocks, c) for c in (0.3, 0.5, 0.51, 0.8, 0.81, 0.95, 0.96, 1.0)] == [1, 1, 2, 2, 3, 3, 4, 4]
    assert pi4_timing.hot_blocks([], 0.9) == 0
    for bad in (0.0, 1.01):
        with pytest.raises(ValueError, match="coverage"):
            pi4_timing.hot_blocks(blocks, bad)


def test_activity_weighs_the_unpriced_share_at_the_priced_average():
    region = parse_timing(_profile())[3]
    a = pi4_timing.activity(region, [Price("ok", 3.0)])  # only the hottest block priced: 8 of 13 instructions
    assert a.insns == pytest.approx(6.5) and a.priced_share == pytest.approx(8 / 13)
    # 4 executions x 3 cycles = 12 cycles for 8 instructions; 13 instructions at that rate, per closing
    assert a.mca_cycles() == pytest.approx(12 * 13 / 8 / 2)
    assert (a.l2_hits, a.dram_lines, a.mispredicts) == (12.0, 4.0, 2.5)
    with pytest.raises(ValueError, match="priced none"):
        pi4_timing.activity(region, [Price("undecodable", detail="x")])


def test_the_issue_bound_and_the_formula_terms():
    a = _activity([(10, 100.0, 2.0), (4, 50.0, 8.0)], l2=1000, dram=200, mispredicts=30)
    # block 1: max(2, 10 x 0.5) = 5 cycles; block 2: max(8, 4 x 0.5) = 8
    assert a.core_cycles(0.5) == pytest.approx(100 * 5 + 50 * 8)
    assert a.core_cycles(0.1) == pytest.approx(a.mca_cycles()) == pytest.approx(600)
    p = TimingParams(core_scale=2.0, issue_cycles_per_insn=0.5, l2_hit_cycles=10.0, dram_ns_per_line=20.0,
                     mispredict_cycles=15.0)
    parts = pi4_timing.breakdown_ns(a, p, 2.0)
    assert parts == pytest.approx({"core": 2 * 900 / 2, "l2": 10 * 1000 / 2, "branch": 15 * 30 / 2, "dram": 20 * 200})
    assert pi4_timing.predict_ns(a, p, 2.0) == pytest.approx(sum(parts.values()))
    assert pi4_timing.cycles(a, p, 2.0) == pytest.approx(2 * sum(parts.values()))
    # DRAM time does not scale with the clock, the rest does
    slow = pi4_timing.breakdown_ns(a, p, 1.0)
    assert slow["dram"] == parts["dram"] and slow["core"] == 2 * parts["core"]
    both = a.plus(_activity([(1, 10.0, 1.0)], l2=5))
    assert both.l2_hits == 1005 and len(both.blocks) == 3 and both.insns == a.insns + 10


def test_a_bundles_estimate_is_its_encoder_and_actor_with_every_term_known_answer():
    """bundle_estimate by hand: the inference is the encoder and the actor in a row, and every term of the
    formula (core, L2, branch, DRAM) is non-zero in both, so an estimate from one model alone, or from the
    core term alone, is another number."""
    p = TimingParams(core_scale=2.0, issue_cycles_per_insn=0.5, l2_hit_cycles=10.0, dram_ns_per_line=20.0,
                     mispredict_cycles=15.0)
    encoder = Activity(1200.0, ((10, 100.0, 2.0), (4, 50.0, 8.0)), 1000.0, 200.0, 30.0, 0.8)
    actor = Activity(120.0, ((6, 20.0, 1.0),), 100.0, 10.0, 4.0, 0.5)
    band = {"low_ratio": 0.9, "high_ratio": 1.2}
    est = pi4_estimate.bundle_estimate({"encoder": encoder, "actor": actor}, p, band, 2.0)
    # encoder at 2 GHz: core 2 x (100 x max(2, 5) + 50 x max(8, 2)) / 2 = 900 ns, L2 10 x 1000 / 2 = 5000,
    # branch 15 x 30 / 2 = 225, DRAM 20 x 200 = 4000 (not scaled by the clock): 10,125 ns
    assert est["encoder"]["breakdown_ms"] == pytest.approx({"core": 900e-6, "l2": 5000e-6, "branch": 225e-6,
                                                            "dram": 4000e-6})
    assert est["encoder"]["ms"]["estimate"] == pytest.approx(10_125e-6)
    # actor: core 2 x 20 x max(1, 6 x 0.5) / 2 = 60, L2 500, branch 30, DRAM 200: 790 ns
    assert est["actor"]["ms"]["estimate"] == pytest.approx(790e-6)
    assert est["actor"]["cycles"] == pytest.approx(790 * 2.0)
    inference = est["inference"]
    assert inference["breakdown_ms"] == pytest.approx({"core": 960e-6, "l2": 5500e-6, "branch": 255e-6, "dram": 4200e-6})
    assert inference["ms"] == pytest.approx({"optimistic": 0.9 * 10_915e-6, "estimate": 10_915e-6,
                                             "pessimistic": 1.2 * 10_915e-6})
    assert inference["cycles"] == pytest.approx(10_915 * 2.0)  # DRAM's 4,200 ns counted at the clock too
    assert inference["activity"] == pytest.approx({
        "insns": 1320.0, "mca_cycles": 100 * 2 + 50 * 8 + 20 * 1, "l2_hits": 1100.0, "dram_lines": 210.0,
        "mispredicts": 34.0, "priced_share": (0.8 * 1200 + 0.5 * 120) / 1320, "l1d_misses": 0.0, "l1i_misses": 0.0,
        "l2_misses": 0.0})


def test_the_fit_recovers_the_parameters_that_made_its_cases():
    truth = TimingParams(core_scale=0.7, issue_cycles_per_insn=0.55, l2_hit_cycles=12.0, dram_ns_per_line=11.0,
                         mispredict_cycles=15.0)
    cases = []
    for i in range(6):  # port-bound and issue-bound blocks in different mixes, different memory traffic
        a = _activity([(20, 1e5 * (i + 1), 6.0 + i), (40, 3e4 * (6 - i), 30.0)], l2=2e4 * (1 + i % 3),
                      dram=5e3 * (1 + (i * 7) % 4), mispredicts=100 * i)
        clock = 1.8 if i % 2 else 1.5
        cases.append((a, clock, pi4_timing.predict_ns(a, truth, clock)))
    free = {"core_scale": (0.5, 4.0), "issue_cycles_per_insn": (0.334, 1.0), "l2_hit_cycles": (0.0, 40.0),
            "dram_ns_per_line": (0.0, 200.0)}
    got = pi4_timing.fit(cases, free, {"mispredict_cycles": 15.0})
    assert got.issue_cycles_per_insn == pytest.approx(0.55, abs=pi4_timing.ISSUE_GRID_STEP)
    for name in ("core_scale", "l2_hit_cycles", "dram_ns_per_line"):
        assert getattr(got, name) == pytest.approx(getattr(truth, name), rel=1e-3), name
    # a bound binds: with the L2 held at 0, the fit cannot reach the truth
    capped = pi4_timing.fit(cases, {**free, "l2_hit_cycles": (0.0, 0.0)}, {"mispredict_cycles": 15.0})
    assert capped.l2_hit_cycles == 0.0
    with pytest.raises(ValueError, match="free or fixed"):
        pi4_timing.fit(cases, {"core_scale": (0, 1)}, {"mispredict_cycles": 15.0})
    with pytest.raises(ValueError, match="cannot determine"):
        pi4_timing.fit(cases[:2], free, {"mispredict_cycles": 15.0})


def test_errors_quantiles_and_band_known_answer():
    measured = {"a": 100.0, "b": 50.0, "c": 10.0, "d": 20.0}
    predicted = {"a": 110.0, "b": 45.0, "c": 10.0, "d": 25.0, "only-predicted": 1.0}
    e = pi4_timing.errors(measured, predicted, [0.0, 0.5, 1.0])
    assert e.n == 4 and e.mape == pytest.approx((0.1 + 0.1 + 0 + 0.25) / 4)
    assert (e.worst_case, e.worst_error) == ("d", pytest.approx(0.25))
    assert e.mean_signed == pytest.approx((0.1 - 0.1 + 0 + 0.25) / 4)
    ratios = sorted([100 / 110, 50 / 45, 1.0, 20 / 25])
    assert e.ratios["q0"] == pytest.approx(ratios[0]) and e.ratios["q1"] == pytest.approx(ratios[-1])
    assert e.ratios["q0.5"] == pytest.approx((ratios[1] + ratios[2]) / 2)
    assert pi4_timing.quantile([1.0, 2.0, 3.0, 4.0, 5.0], 0.1) == pytest.approx(1.4)
    band = pi4_timing.band(10.0, e, 0.0, 1.0)
    assert band == pytest.approx({"optimistic": 8.0, "estimate": 10.0, "pessimistic": 10.0 * 50 / 45})


def _case(name, ms, precision="fp32", runtime="ncnn 1.0.20230517"):
    return tv.PublishedCase(name, "s", name, precision, ms, 1.8, runtime)


def test_the_split_fits_at_most_one_case_in_every_of_each_precision_and_never_another_runtime():
    cases = ([_case(f"f{i}", float(i + 1)) for i in range(14)] + [_case(f"q{i}", 5.0 + i, "int8") for i in range(6)]
             + [_case("thesis", 50.0, "int8", "TFLite")])
    roles = tv.split_roles(cases, 4)
    fit = sorted(n for n, r in roles.items() if r == "fit")
    assert fit == ["f10", "f2", "f6", "q2"]  # positions 2, 6, 10 of 14 fp32 cases by time; 2 of 6 int8
    assert roles["thesis"] == "other_runtime" and sum(r == "held_out" for r in roles.values()) == 16
    assert len(fit) <= len(cases) / 3


def test_the_published_file_is_checked():
    good = {"sources": {"s": {"clock_ghz": 1.8, "runtime": "ncnn 1"}},
            "cases": [{"name": "a", "source": "s", "model": "m", "precision": "fp32", "ms": 3.0}]}
    (case,) = tv.parse_published(good)
    assert case.same_runtime and case.clock_ghz == 1.8
    for bad, message in [({"cases": []}, "non-empty"),
                         ({**good, "cases": [{"name": "a", "source": "s"}]}, "needs name"),
                         ({**good, "cases": [{**good["cases"][0], "source": "t"}]}, "not listed"),
                         ({**good, "cases": [{**good["cases"][0], "ms": 0}]}, "must be > 0"),
                         ({**good, "cases": good["cases"] * 2}, "names unique")]:
        with pytest.raises(tv.PublishedError, match=message):
            tv.parse_published(bad)


def test_evaluate_reports_held_out_errors_and_a_band_from_them():
    truth = TimingParams(1.0, 0.4, 10.0, 10.0, 15.0)
    cases, acts = [], {}
    for i in range(8):
        a = _activity([(10, 1e6 * (1 + i), 3.0 + i)], l2=1e4 * i, dram=1e3 * (8 - i))
        ms = pi4_timing.predict_ns(a, truth, 1.8) / 1e6 * (1 + 0.02 * (-1) ** i)  # 2 % off, alternately
        cases.append(_case(f"c{i}", ms))
        acts[f"c{i}"] = a
    model = SimpleNamespace(free=["core_scale"], bounds={"core_scale": [0.5, 4.0]}, band_quantiles=[0.0, 1.0],
                            fixed={"core_scale": 1.0, "issue_cycles_per_insn": 0.4, "l2_hit_cycles": 10.0,
                                   "dram_ns_per_line": 10.0})
    roles = tv.split_roles(cases, 4)
    result = tv.evaluate(cases, acts, roles, model, 15.0)
    held = result["errors"]["held_out"]
    assert held["n"] == 6 and held["mape"] < 0.05
    assert result["band"]["low_ratio"] < 1 < result["band"]["high_ratio"]
    assert {r["role"] for r in result["cases"]} == {"fit", "held_out"}
    text = tv.markdown(result, "data/x.yaml")
    assert "Held-out error" in text and "| `core_scale` |" in text and "/tmp" not in text


def test_wire_bytes_and_the_network_model():
    assert pi4_estimate.wire_bytes(0) == 78 and pi4_estimate.wire_bytes(1448) == 1448 + 78
    assert pi4_estimate.wire_bytes(1449) == 1449 + 2 * 78
    # 38,500 bytes up and 100 down at 1000 Mb/s with a 0.2 ms round trip
    up, down = pi4_estimate.wire_bytes(38_500), pi4_estimate.wire_bytes(100)
    assert pi4_estimate.network_ms(38_500, 100, 0.2, 1000.0) == pytest.approx(0.2 + 8 * (up + down) / 1e6)
    with pytest.raises(ValueError):
        pi4_estimate.network_ms(1, 1, -1.0, 10.0)


def test_the_link_and_the_step_add_up_end_by_end():
    p = TimingParams(1.0, 0.334, 0.0, 0.0, 0.0)
    band = {"low_ratio": 0.9, "high_ratio": 1.2}
    receive, reply = _activity([(10, 1.5e5, 10.0)]), _activity([(10, 1.5e5, 10.0)])
    link = pi4_estimate.link_estimate(receive, reply, p, band, 1.5, {"rtt_ms": [0.1, 0.5], "mbps": [900.0, 600.0]},
                                      38_500, 100)
    assert link["compute"]["ms"]["estimate"] == pytest.approx(3e6 / 1.5 / 1e6)
    assert link["compute"]["ms"]["pessimistic"] == pytest.approx(1.2 * link["compute"]["ms"]["estimate"])
    assert link["network_ms"]["optimistic"] < link["network_ms"]["estimate"] < link["network_ms"]["pessimistic"]
    assert link["ms"]["pessimistic"] == pytest.approx(link["compute"]["ms"]["pessimistic"] + link["network_ms"]["pessimistic"])
    step = pi4_estimate.step_ms({"optimistic": 1.0, "estimate": 2.0, "pessimistic": 3.0}, link["ms"])
    assert step["pessimistic"] == pytest.approx(3.0 + link["ms"]["pessimistic"])
    with pytest.raises(ValueError):
        pi4_estimate.banded(math.nan, band)
