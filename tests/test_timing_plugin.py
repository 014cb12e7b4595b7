"""The timing plugin for real, in the real dynamic qemu on the emulated Pi's root filesystem: it counts what
the instruction counter counts, repeats itself (exactly with ncnn, to parts in a thousand with onnxruntime),
sees weights that do not fit the L2 go to DRAM, and runs the rebuilt ncnn models with the ncnn release that was measured on the Pi. And the rebuilt
models' known answers: VGG16's and MobileNet's weight counts, the Split layers and int8 scale terms
benchncnn's models carry."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.core.source import SRC_DIR
from edgedrive.pi import insn_count, ncnn_models, timed_runs
from edgedrive.pi.ncnn_models import Graph
from edgedrive.pi.reference_runtimes import ensure_reference_runtimes
from edgedrive.pi.rootfs import GUEST_PYTHON
from edgedrive.pi.timing_profile import TIMING_PLUGIN_SOURCE, UARCH_HEADER, Uarch, build_timing_plugin

CFG = from_dict(compose_params())


def _weights(text: str) -> int:
    """The weights a .param declares: convolutions' 6= and fully connected layers' 2=."""
    total = 0
    for line in text.splitlines()[2:]:
        kind = line.split()[0]
        key = {"Convolution": "6", "ConvolutionDepthWise": "6", "InnerProduct": "2"}.get(kind)
        if key:
            total += int(re.search(rf" {key}=(\d+)", line).group(1))
    return total


def test_the_rebuilt_models_have_their_papers_weights():
    assert _weights(ncnn_models.build("vgg16")[0]) == 138_344_128  # VGG16's 138.36 M parameters less biases
    mobilenet = _weights(ncnn_models.build("mobilenet")[0])
    assert 4.20e6 < mobilenet < 4.23e6  # MobileNet v1 1.0: "4.2 million parameters"
    assert ncnn_models.build("squeezenet")[1] == (227, 227, 3) and ncnn_models.build("mobilenet_v2")[1] == (224, 224, 3)
    with pytest.raises(KeyError, match="no rebuilt ncnn model"):
        ncnn_models.build("lenet")


def test_int8_scale_terms_and_splits_as_benchncnn_writes_them():
    text, _ = ncnn_models.build("mobilenet_int8")
    terms = re.findall(r"^(\w+) .* 8=(\d+)", text, re.M)
    assert sorted(set(terms)) == [("Convolution", "102"), ("Convolution", "2"), ("ConvolutionDepthWise", "101"),
                                  ("InnerProduct", "2")]
    assert terms[-2:] == [("Convolution", "2"), ("InnerProduct", "2")]  # the last convolution feeds the pooling
    assert "8=" not in ncnn_models.build("mobilenet")[0]
    assert not re.search(r"^InnerProduct .* 8=", ncnn_models.build("resnet18_int8")[0], re.M)  # float FC there
    g = Graph(8, 8, 4)
    a = g.conv("data", 4, 1)
    g.concat([g.conv(a, 4, 1), g.conv(a, 4, 3, 1, 1)])
    lines = g.param().splitlines()
    assert lines[1] == "6 7"  # Input, conv, the Split ncnn needs (a feeds two convs), two convs, Concat
    assert [line.split()[0] for line in lines[2:]] == ["Input", "Convolution", "Split", "Convolution", "Convolution",
                                                       "Concat"]


def test_the_timing_plugin_is_built_once_and_again_when_its_simulated_uarch_changes(tmp_path, gcc_compiles):
    """The timing plugin's cache key covers its source, the plugin API header and pi4_uarch.h (the simulated
    caches and predictor it compiles in): a second call compiles nothing and returns the same file; the
    same sources elsewhere are the same build; an edited pi4_uarch.h is a new build."""
    cache = tmp_path / "cache"
    so = build_timing_plugin(cache)
    version = subprocess.run(["gcc", "--version"], capture_output=True, text=True, check=True).stdout.splitlines()[0]
    key = insn_count.plugin_key(TIMING_PLUGIN_SOURCE.read_bytes() + insn_count.PLUGIN_HEADER.read_bytes()
                                + UARCH_HEADER.read_bytes(), version)
    assert so == cache / f"qemu-timing_plugin-{key}" / "timing_plugin.so" and len(gcc_compiles()) == 1
    built = so.stat()
    assert build_timing_plugin(cache) == so and len(gcc_compiles()) == 1
    again = so.stat()
    assert (again.st_ino, again.st_mtime_ns) == (built.st_ino, built.st_mtime_ns)  # not rebuilt
    src = tmp_path / "src"
    src.mkdir()
    for path in (TIMING_PLUGIN_SOURCE, UARCH_HEADER, insn_count.PLUGIN_HEADER):
        shutil.copy(path, src / path.name)
    header = src / UARCH_HEADER.name
    assert insn_count.build_plugin(cache, src / TIMING_PLUGIN_SOURCE.name, extra=(header,)) == so
    assert len(gcc_compiles()) == 1
    header.write_bytes(header.read_bytes() + b"\n/* another micro-architecture */\n")
    rebuilt = insn_count.build_plugin(cache, src / TIMING_PLUGIN_SOURCE.name, extra=(header,))
    assert rebuilt != so and rebuilt.is_file() and len(gcc_compiles()) == 2
    kept = so.stat()
    assert (kept.st_ino, kept.st_mtime_ns) == (built.st_ino, built.st_mtime_ns)


@pytest.fixture(scope="module")
def guest(tmp_path_factory):
    cache = tmp_path_factory.mktemp("timing-cache")
    counter = insn_count.setup_counter(CFG.edge, SRC_DIR, cache)
    return timed_runs.TimedGuest(counter, build_timing_plugin(cache), Uarch.from_config(CFG.edge_cost.pi4),
                                 CFG.edge.qemu_cpu, SRC_DIR), cache


@pytest.mark.slow
def test_the_timing_plugin_counts_what_the_counter_counts_and_repeats_itself(guest, tmp_path):
    timed, _ = guest
    rng = np.random.default_rng(0)
    save(encoder_graph(rng), tmp_path / "encoder.onnx")
    save(actor_graph(rng), tmp_path / "actor.onnx")
    np.savez(tmp_path / "in.npz", pixels=rng.integers(0, 256, (3, 80, 160, 3), dtype=np.uint8),
             nav=rng.normal(size=(3, 5)).astype(np.float32))
    argv = [GUEST_PYTHON, str(SRC_DIR / "edgedrive" / "pi" / "insn_guest.py"), str(tmp_path / "encoder.onnx"),
            str(tmp_path / "actor.onnx"), str(tmp_path / "in.npz"), "4"]
    env = insn_count.guest_env(SRC_DIR)
    first, second = timed_runs._run(timed, argv, env), timed_runs._run(timed, argv, env)
    counts = insn_count.count(timed.counter.prefix, timed.counter.rootfs, timed.counter.plugin, argv, env)
    for tag in (0, 1):
        region = first[tag]
        assert region.closings == 4 and len(region.blocks) > 10
        # the counter's rule (a block counts when it starts inside the region); another process, whose
        # first calls differ slightly (insn_guest.py's docstring), so within a small tolerance
        assert abs(region.insns - sum(counts.regions[tag])) / region.insns < 0.005
        assert region.caches["l1d"]["loads"] > 0 and region.branches["cond"] > 0
        # onnxruntime in the guest repeats itself nearly, not exactly: now and then a call a few hundred
        # instructions heavier, and on a loaded host a few lines' shift in where its buffers land (seen in CI:
        # 9 of 30,035 L1D misses). ncnn's runs repeat miss for miss (the test below).
        again = second[tag]
        assert again.closings == region.closings and abs(again.insns - region.insns) <= 1e-3 * region.insns
        for level in ("l1d", "l1i", "l2"):
            for field in ("loads", "misses"):
                a, b = again.caches[level][field], region.caches[level][field]
                assert abs(a - b) <= 5e-3 * max(b, 200), (level, field, a, b)
    assert 2 in first  # the warm-up region, where the simulation starts


@pytest.mark.slow
def test_one_guest_times_many_bundles_in_sections(guest, tmp_path):
    """insn_guest.py --bundles: one section a bundle, in order, each cleared of the one before (two
    copies of a bundle count alike, not the second twice the first: the primer puts the first on the
    second's footing), each counting its bundle's calls about as a process of its own does (which, with
    no primer, runs its Python paths colder)."""
    from edgedrive.bench.trivial_models import C, H, LATENT, W
    from edgedrive.deploy.bundle import write_manifest

    timed, _ = guest
    rng = np.random.default_rng(0)
    dirs = []
    for i in range(2):
        d = tmp_path / f"b{i}"
        d.mkdir()
        save(encoder_graph(np.random.default_rng(0)), d / "encoder.onnx")
        save(actor_graph(np.random.default_rng(1)), d / "actor.onnx")
        write_manifest(d, "fp32", LATENT, [H, W, C], 0.2, {"vae_sha256": "0", "policy_sha256": "0"})
        dirs.append(d)
    inputs = tmp_path / "in.npz"
    np.savez(inputs, pixels=rng.integers(0, 256, (3, H, W, C), dtype=np.uint8), nav=rng.normal(size=(3, 5)).astype(np.float32))
    first, second = timed_runs.time_bundles(timed, dirs, inputs, 2)
    alone = timed_runs.time_bundle(timed, dirs[0], inputs, 2)
    for name in ("encoder", "actor"):
        assert first[name].closings == second[name].closings == 2
        # onnxruntime now and then runs a call a few hundred instructions heavier (docs/pi4-timing-model.md):
        # on these tiny bundles that is a few tenths of a percent, so an absolute slack of 1,000 beside 0.2 %
        assert abs(second[name].insns - first[name].insns) <= 0.002 * first[name].insns + 1000
        assert abs(first[name].insns - alone[name].insns) / alone[name].insns < 0.03
        assert first[name].caches["l1d"]["loads"] > 0
    again = timed_runs.time_bundles(timed, dirs, inputs, 2)  # the same list repeats, to the same slack
    assert [sorted(r) for r in again] == [sorted(first), sorted(second)]
    for was, now in zip((first, second), again):
        for name in ("encoder", "actor"):
            assert abs(now[name].insns - was[name].insns) <= 0.002 * was[name].insns + 1000


@pytest.mark.slow
def test_weights_larger_than_the_l2_are_streamed_from_dram_and_ncnn_runs_the_rebuilt_model(guest):
    """Equal work in the real ncnn, one layer each: a fully connected 4096 -> 512 (2 M weights, which ncnn
    keeps as fp16 on an ARMv8.0 core, as benchncnn's options ask: 4 MB, 4x the L2, read once per inference
    from DRAM) against a 1x1 convolution 64 -> 512 over 64 pixels (the same 2 M multiply-adds on weights
    that stay in the L2)."""
    timed, cache = guest
    runtimes = ensure_reference_runtimes(cache)
    big = Graph(1, 1, 4096)
    big.fc("data", 512)
    small = Graph(8, 8, 64)  # 64 pixels x 64 channels in, 512 out: 64 x 64 x 512 = 2 M multiply-adds
    small.conv("data", 512, 1, act=0)
    regions = {}
    for name, g in (("big", big), ("small", small)):
        path = cache / f"{name}.param"
        path.write_text(g.param())
        regions[name] = timed_runs.time_ncnn(timed, runtimes, path, g.input_shape, 1, 2)
    # with address randomisation off, the same ncnn guest sees the same misses, line for line
    assert timed_runs.time_ncnn(timed, runtimes, cache / "small.param", small.input_shape, 1, 2) == regions["small"]
    big_lines = regions["big"].caches["l2"]["misses"] / regions["big"].closings
    small_lines = regions["small"].caches["l2"]["misses"] / regions["small"].closings
    assert big_lines >= 4096 * 512 * 2 / 64  # every fp16 weight line once (and the stream detector sees it)
    assert regions["big"].caches["l2"]["seq_misses"] > 0.9 * regions["big"].caches["l2"]["misses"]
    assert big_lines > 20 * max(small_lines, 1)
    # the same multiply-adds: the convolution needs fewer instructions for them (it reuses each weight 64
    # times from registers, the fully connected layer converts and loads each one), not 20x fewer
    assert regions["small"].insns > 0.3 * regions["big"].insns


def test_the_reference_runtimes_are_the_pinned_aarch64_wheels(tmp_path):
    runtimes = ensure_reference_runtimes(tmp_path)
    assert (runtimes / ".complete").read_text().strip() == "ncnn==1.0.20230517"
    so = next((runtimes / "ncnn").glob("ncnn.cpython-311-aarch64-linux-gnu.so"))
    header = so.read_bytes()[:20]
    assert header[:4] == b"\x7fELF" and int.from_bytes(header[18:20], "little") == 183  # EM_AARCH64
    assert ensure_reference_runtimes(tmp_path) == runtimes  # cached
