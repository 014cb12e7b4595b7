"""The Pi 4 CPI calibration: known answers for its pure parts (the profile's format, llvm-mca's summary,
the weighting, the reference CPI, the band), then the real profile plugin in the real dynamic qemu on
the tiny edge models, priced with the real llvm-mca."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from edgedrive.pi import insn_count
from edgedrive.pi import pi4_calibration as pc
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.pi.rootfs import GUEST_PYTHON
from edgedrive.pi.pi4_calibration import Block, CalibrationError, McaSummary, PricedBlock, Profile
from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save

SRC = Path(__file__).resolve().parents[1] / "src"
NOP, RET = "1f2003d5", "c0035fd6"  # nop; ret (little-endian arm64 encodings)


def test_parse_profile_known_answer():
    text = (f"region 1 2 13\n"
            f"block 400000 2 4 {NOP}{RET}\n"
            f"block 400100 1 3 {NOP}\n"
            f"block 400000 2 0 {NOP}{RET}\n"  # never counted: the plugin does not write it, merging copes
            f"block 400100 1 2 {NOP}\n")  # a retranslation of the same block: merged
    profile = pc.parse_profile(text)
    assert (profile.tag, profile.closings, profile.insns) == (1, 2, 13)
    assert profile.blocks == (Block(0x400000, 2, 4, bytes.fromhex(NOP + RET)),
                              Block(0x400100, 1, 5, bytes.fromhex(NOP)))
    assert [b.executed for b in profile.blocks] == [8, 5]


@pytest.mark.parametrize("text, message", [
    ("error a region was closed that was never opened\nregion 0 0 0\n", "closed that was never opened"),
    (f"block 400000 1 3 {NOP}\n", "no region line"),
    (f"region 0 1 4\nblock 400000 1 3 {NOP}\n", "execute 3 instructions, its region line says 4"),
    (f"region 0 1 6\nblock 400000 2 3 {NOP}\n", "2 instructions in 4 bytes"),
    ("region 0 1 3\nblock 40zz00 1 3 1f\n", "malformed number"),
    ("region 0 1\n", "not 'region TAG CLOSINGS INSNS'"),
    ("tag 0 1\n", "neither region nor block"),
])
def test_parse_profile_rejects(text, message):
    with pytest.raises(CalibrationError, match=message):
        pc.parse_profile(text)


def test_hottest_covers_the_target_with_the_fewest_blocks():
    blocks = tuple(Block(a, 1, c, bytes.fromhex(NOP)) for a, c in ((1, 50), (2, 30), (3, 15), (4, 5)))
    assert [b.vaddr for b in pc.hottest(blocks, 0.5)] == [1]
    assert [b.vaddr for b in pc.hottest(blocks, 0.8)] == [1, 2]
    assert [b.vaddr for b in pc.hottest(blocks, 0.81)] == [1, 2, 3]
    assert [b.vaddr for b in pc.hottest(blocks, 1.0)] == [1, 2, 3, 4]
    with pytest.raises(ValueError, match="coverage"):
        pc.hottest(blocks, 0.0)


def test_mc_input_and_disassembly_text():
    assert pc.mc_input(bytes.fromhex(NOP + RET)) == "0x1f 0x20 0x03 0xd5 0xc0 0x03 0x5f 0xd6\n"
    assert pc.parse_disassembly("\t.text\n\tnop\n\tret // comment\n\n") == ["nop", "ret"]
    source = pc.mca_source({"b0": ["nop"], "b1": ["add x0, x0, #1", "ret"]})
    assert source == ("# LLVM-MCA-BEGIN b0\n\tnop\n# LLVM-MCA-END b0\n"
                      "# LLVM-MCA-BEGIN b1\n\tadd x0, x0, #1\n\tret\n# LLVM-MCA-END b1\n")


MCA_TWO_REGIONS = """
[0] Code Region - b0

Iterations:        200
Instructions:      1800
Total Cycles:      5010
Total uOps:        3400

Dispatch Width:    3
IPC:               0.36

[1] Code Region - b1

Iterations:        200
Instructions:      400
Total Cycles:      204
"""


def test_parse_mca_known_answer():
    summaries = pc.parse_mca(MCA_TWO_REGIONS)
    assert summaries == {"b0": McaSummary(200, 1800, 5010), "b1": McaSummary(200, 400, 204)}
    assert summaries["b0"].cycles_per_iteration == pytest.approx(25.05)
    assert summaries["b0"].instructions_per_iteration == 9
    single = pc.parse_mca("Iterations:        100\nInstructions:      300\nTotal Cycles:      150\n")
    assert single == {"": McaSummary(100, 300, 150)}
    with pytest.raises(CalibrationError, match="lacks a field"):
        pc.parse_mca("[0] Code Region - b0\nIterations: 100\nInstructions: 300\n")


def test_weighted_cpi_is_total_cycles_over_total_instructions():
    # 300 instructions at CPI 2 (600 cycles) and 100 at CPI 1 (100 cycles): 700 / 400
    assert pc.weighted_cpi([(300, 2.0), (100, 1.0)]) == pytest.approx(1.75)
    assert pc.combined_cpi({"encoder": (300, 2.0), "actor": (100, 1.0)}) == pytest.approx(1.75)
    with pytest.raises(CalibrationError, match="no instructions"):
        pc.weighted_cpi([])


def test_reference_cpi_and_estimated_ms_are_inverse():
    # 36.85 ms at 1.5 GHz = 55.275 M cycles; over 27.6375 M instructions: CPI 2
    assert pc.reference_cpi(36.85, 27.6375e6) == pytest.approx(2.0)
    assert pc.estimated_ms(27.6375e6, 2.0) == pytest.approx(36.85)
    assert pc.reference_cpi(1.0, 1.5e6, clock_hz=1.5e9) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        pc.reference_cpi(36.85, 0)


def test_band_rule():
    assert pc.cpi_band(0.8, 2.4) == {"optimistic": 0.8, "pessimistic": 2.4, "reference_below_mca": False}
    # a reference below llvm-mca's steady state: the pessimistic end is the mca CPI, and it says so
    assert pc.cpi_band(1.2, 0.9) == {"optimistic": 1.2, "pessimistic": 1.2, "reference_below_mca": True}


def test_region_cpi_reports_every_share():
    blocks = [Block(1, 4, 10, b"\0" * 16), Block(2, 2, 10, b"\0" * 8), Block(3, 1, 10, b"\0" * 4),
              Block(4, 1, 10, b"\0" * 4)]  # 40 + 20 + 10 + 10 = 80 instructions; the last one cold
    profile = Profile(0, 2, 80, tuple(blocks))
    priced = [PricedBlock(blocks[0], "ok", 8.0), PricedBlock(blocks[1], "ok", 1.0),
              PricedBlock(blocks[2], "rejected", detail="x")]
    r = pc.region_cpi(profile, priced)
    # CPI 2 on 40 instructions, 0.5 on 20: (80 + 10) / 60
    assert r["cpi_mca"] == pytest.approx(1.5)
    assert (r["share_priced"], r["share_rejected"], r["share_undecodable"]) == (0.75, 0.125, 0.0)
    assert r["share_cold_tail"] == pytest.approx(0.125)
    assert r["insns_per_call"] == 40 and r["hot_blocks"] == 3 and r["blocks_executed"] == 4


def test_listed_blocks_keep_the_hottest_and_sum_the_rest():
    blocks = [Block(a, 1, c, bytes.fromhex(NOP)) for a, c in ((1, 6), (2, 3), (3, 1))]
    priced = [PricedBlock(blocks[0], "ok", 2.0), PricedBlock(blocks[1], "ok", 1.0), PricedBlock(blocks[2], "ok", 4.0)]
    out = pc.listed_blocks(priced, 10, listed=1)
    assert [b["vaddr"] for b in out["blocks"]] == ["0x1"] and out["blocks"][0]["share"] == 0.6
    # 3 instructions at CPI 1 and 1 at CPI 4: 7 / 4
    assert out["unlisted_hot_blocks"] == {"blocks": 2, "share": 0.4, "cpi_mca": pytest.approx(1.75)}


def test_bundle_summary_known_answer():
    counts = {"encoder": {"median": 3e6}, "actor": {"median": 1e6}}
    regions = {"encoder": {"cpi_mca": 1.0}, "actor": {"cpi_mca": 2.0}}
    reference = {"int8": {"cpi_ref": 3.0}, "fp16": {"cpi_ref": 4.0}}
    s = pc.bundle_summary("int8", counts, regions, reference)
    assert s["band"]["optimistic"] == pytest.approx(1.25)  # (3 + 2) M cycles over 4 M instructions
    assert s["band"]["pessimistic"] == 3.0 and s["reference"] == "int8"
    assert s["estimated_ms"]["inference"] == pytest.approx([4e6 * 1.25 / 1.5e6, 4e6 * 3.0 / 1.5e6])
    assert pc.bundle_summary("fp32", counts, regions, reference)["band"]["pessimistic"] == 4.0  # FP16's figure


def test_a_reference_bundle_is_reused_only_with_its_recipe(tmp_path):
    params = {"vae": {"channels": [32, 64, 128, 256], "hidden": 1024, "latent_dim": 95},
              "ppo": {"actor_hidden": [500, 300, 100]}, "quantize": {"per_channel": True}, "export": {"opset": 17}}
    recipe = pc.reference_recipe(params, 0, 256, "abc")
    assert recipe["vae"]["hidden"] == 1024 and recipe["seed"] == 0 and recipe["frames_manifest_sha256"] == "abc"
    assert not pc._is_built(tmp_path / "absent", recipe)
    assert pc.reference_recipe(params, 1, 256, "abc") != recipe


def test_missing_tools_raise_clearly(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(CalibrationError, match="llvm-mca not found"):
        pc.require_tool("llvm-mca")
    with pytest.raises(CalibrationError, match="llvm-mc not found"):
        pc.price_blocks([Block(1, 1, 1, bytes.fromhex(NOP))])


def test_undecodable_and_priced_blocks_are_told_apart():
    blocks = [Block(1, 2, 5, bytes.fromhex("ffffffff" + NOP)),  # 0xffffffff: no arm64 instruction
              Block(2, 2, 5, bytes.fromhex("00040091" + RET))]  # add x0, x0, #1; ret
    undecodable, ok = pc.price_blocks(blocks, iterations=100)
    assert undecodable.status == "undecodable" and "invalid instruction encoding" in undecodable.detail
    assert ok.status == "ok" and 0.3 < ok.cpi < 10


def test_profile_plugin_builds_and_is_cached(tmp_path):
    so = pc.build_profile_plugin(tmp_path)
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True,
                             check=True).stdout
    assert " qemu_plugin_install" in symbols and " qemu_plugin_version" in symbols
    assert so != insn_count.build_plugin(tmp_path)  # a cache key of its own source
    assert pc.build_profile_plugin(tmp_path) == so


# ---------------------------------------------------------------------------------------------
# The real profile plugin and llvm-mca on the tiny models


@pytest.fixture(scope="module")
def tiny_profiles(tmp_path_factory):
    """The tiny encoder's and actor's profiles (4 calls each) and their counts from insn_plugin.c, in
    the same guest command and environment."""
    cache = tmp_path_factory.mktemp("insn-cache")
    counter = insn_count.setup_counter(from_dict(compose_params()).edge, SRC, cache)
    plugin = pc.build_profile_plugin(cache)
    work = tmp_path_factory.mktemp("tiny")
    rng = np.random.default_rng(0)
    encoder = save(encoder_graph(rng), work / "encoder.onnx")["path"]
    actor = save(actor_graph(rng), work / "actor.onnx")["path"]
    np.savez(work / "in.npz", pixels=rng.integers(0, 256, (3, 80, 160, 3), dtype=np.uint8),
             nav=rng.normal(size=(3, 5)).astype(np.float32))
    argv = [GUEST_PYTHON, str(SRC / "edgedrive" / "pi" / "insn_guest.py"), encoder, actor, str(work / "in.npz"), "4"]
    env = insn_count.guest_env(SRC)
    profiles = {tag: pc.run_profile(counter, plugin, argv, env, tag) for tag in (0, 1)}
    counts = insn_count.count(counter.prefix, counter.rootfs, counter.plugin, argv, env)
    return profiles, counts


def test_profile_agrees_with_the_counter(tiny_profiles):
    profiles, counts = tiny_profiles
    for tag, profile in profiles.items():
        assert profile.tag == tag and profile.closings == 4 and len(profile.blocks) > 10
        # the same counting rule as insn_plugin.c; a separate process, whose first calls differ slightly
        # (insn_guest.py's docstring), so equal within a small tolerance, not to the instruction
        assert abs(profile.insns - sum(counts.regions[tag])) / profile.insns < 0.005


def test_llvm_mca_prices_the_hot_blocks_of_both_regions(tiny_profiles):
    profiles, _ = tiny_profiles
    for profile in profiles.values():
        r = pc.calibrate_region(profile, 0.9, 50)
        assert r["share_priced"] + r["share_undecodable"] + r["share_rejected"] >= 0.9
        assert r["share_priced"] >= 0.9  # everything onnxruntime runs here is plain ARMv8.0 code
        assert r["hot_blocks"] >= 1 and r["cpi_mca"] is not None
        assert 0.3 < r["cpi_mca"] < 10  # physically plausible for a 3-wide out-of-order core
        assert all(b["status"] == "ok" for b in r["blocks"])
        listed = sum(b["share"] for b in r["blocks"]) + r["unlisted_hot_blocks"]["share"]
        assert listed == pytest.approx(1 - r["share_cold_tail"])
