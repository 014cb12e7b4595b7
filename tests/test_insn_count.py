"""The guest instruction counter: known answers for its pure parts, then the real plugin in the real
dynamic qemu on the emulated Pi's root filesystem, counting a guest program and the edge models."""

from __future__ import annotations

import dataclasses

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from edgedrive.pi import insn_count
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.pi.rootfs import GUEST_PYTHON, NO_TELEMETRY
from edgedrive.pi.insn_count import CountError, Counts, marker, parse_counts
from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save

SRC = Path(__file__).resolve().parents[1] / "src"
GUEST_ENV = insn_count.guest_env(SRC)


def test_marker_known_answers():
    assert marker(0, False) == 0x4544474500000000
    assert marker(0, True) == 0x4544474500000001
    assert marker(1, False) == 0x4544474500000002
    assert marker(255, True) == 0x45444745000001FF
    for bad in (-1, 256):
        with pytest.raises(ValueError, match="tag"):
            marker(bad, False)


def test_mark_outside_the_counter_does_nothing():
    insn_count.mark(0, False)
    insn_count.mark(0, True)  # a failed lseek on fd -1: no exception, no effect


def test_parse_counts():
    assert parse_counts("0 120\n1 30\n0 121\n\ntotal 9000\n") == Counts({0: [120, 121], 1: [30]}, 9000)
    assert parse_counts("total 5\n") == Counts({}, 5)
    with pytest.raises(CountError, match="closed that was never opened"):
        parse_counts("error a region was closed that was never opened\ntotal 4\n")
    with pytest.raises(CountError, match="no total"):
        parse_counts("0 12\n")
    with pytest.raises(CountError, match="line 1"):
        parse_counts("0 12 13\ntotal 4\n")
    with pytest.raises(CountError, match="unknown tag"):
        parse_counts("enc 12\ntotal 4\n")


def test_summarize_known_answer():
    runs = [Counts({0: [100, 102, 101], 1: [10, 10, 11]}, 1000), Counts({0: [103, 101, 102], 1: [10, 10, 10]}, 1000)]
    s = insn_count.summarize(runs)
    assert s["encoder"]["process_medians"] == [101.0, 102.0]
    assert s["encoder"]["median"] == 101.5 and s["encoder"]["min"] == 100 and s["encoder"]["max"] == 103
    assert s["encoder"]["spread"] == pytest.approx(1 / 101)
    assert s["actor"]["median"] == 10.0 and s["actor"]["spread"] == 0.0
    with pytest.raises(CountError, match="no actor region"):
        insn_count.summarize([Counts({0: [1]}, 5)])


def test_guest_file_follows_symlinks_inside_the_root(tmp_path):
    root = tmp_path / "root"
    (root / "usr" / "bin").mkdir(parents=True)
    (root / "usr" / "bin" / "python3.11").write_text("")
    (root / "usr" / "bin" / "python3").symlink_to("python3.11")  # relative
    (root / "bin").symlink_to("usr/bin")  # merged /usr
    (root / "opt" / "venv" / "bin").mkdir(parents=True)
    (root / "opt" / "venv" / "bin" / "python").symlink_to("/usr/bin/python3")  # absolute: inside the root
    target = root / "usr" / "bin" / "python3.11"
    assert insn_count.guest_file(root, "/opt/venv/bin/python") == target
    assert insn_count.guest_file(root, "/bin/python3") == target
    assert insn_count.guest_file(root, "/opt/venv/../../usr/bin/python3") == target
    with pytest.raises(CountError, match="not found"):
        insn_count.guest_file(root, "/usr/bin/missing")
    (root / "loop").symlink_to("/loop")
    with pytest.raises(CountError, match="too many symlinks"):
        insn_count.guest_file(root, "/loop")


def test_plugin_key_follows_source_and_compiler():
    key = insn_count.plugin_key(b"int x;", "gcc 12")
    assert key == insn_count.plugin_key(b"int x;", "gcc 12") and len(key) == 16
    assert key != insn_count.plugin_key(b"int y;", "gcc 12")
    assert key != insn_count.plugin_key(b"int x;", "gcc 13")


def test_build_plugin_is_cached_and_exports_the_plugin_api(tmp_path, gcc_compiles):
    cache = tmp_path / "cache"
    so = insn_count.build_plugin(cache)
    assert so.is_file() and so.parent.parent == cache
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True,
                             check=True).stdout
    assert " qemu_plugin_install" in symbols and " qemu_plugin_version" in symbols
    assert len(gcc_compiles()) == 1
    built = so.stat()
    # not rebuilt: the same file (a rebuild renames a new one into place: another inode), gcc compiled nothing
    assert insn_count.build_plugin(cache) == so
    again = so.stat()
    assert (again.st_ino, again.st_mtime_ns, again.st_size) == (built.st_ino, built.st_mtime_ns, built.st_size)
    assert len(gcc_compiles()) == 1


def test_build_plugin_is_keyed_by_the_source_not_its_path(tmp_path, gcc_compiles):
    """A copy of the source builds under its own key once; the same bytes again are the cached build; a
    changed byte is a new build beside the old one, which stays as it was."""
    src = tmp_path / "src"
    src.mkdir()
    for name in (insn_count.PLUGIN_SOURCE.name, insn_count.PLUGIN_HEADER.name):
        shutil.copy(insn_count.PLUGIN_SOURCE.with_name(name), src / name)
    source = src / insn_count.PLUGIN_SOURCE.name
    cache = tmp_path / "cache"
    first = insn_count.build_plugin(cache, source)
    built = first.stat()
    assert len(gcc_compiles()) == 1
    shutil.copy(source, tmp_path / "elsewhere.c")
    source.unlink()
    (tmp_path / "elsewhere.c").rename(source)  # the same bytes in a new file: still the cached build
    assert insn_count.build_plugin(cache, source) == first and len(gcc_compiles()) == 1
    source.write_bytes(source.read_bytes() + b"\n/* one more line */\n")
    second = insn_count.build_plugin(cache, source)
    assert second != first and second.parent.parent == cache and second.is_file()
    assert len(gcc_compiles()) == 2 and str(source) in gcc_compiles()[-1]
    kept = first.stat()
    assert (kept.st_ino, kept.st_mtime_ns) == (built.st_ino, built.st_mtime_ns)  # the old build untouched
    version = subprocess.run(["gcc", "--version"], capture_output=True, text=True, check=True).stdout.splitlines()[0]
    key = insn_count.plugin_key(source.read_bytes() + insn_count.PLUGIN_HEADER.read_bytes(), version)
    assert second.parent.name.endswith(f"-{key}")


def test_build_plugin_reports_compiler_errors(tmp_path):
    broken = tmp_path / "broken.c"
    broken.write_text("int qemu_plugin_version = ;\n")
    with pytest.raises(CountError, match="building broken.c failed"):
        insn_count.build_plugin(tmp_path / "cache", broken)
    assert not [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]  # nothing half-built is left


# ---------------------------------------------------------------------------------------------
# The real counter


@pytest.fixture(scope="module")
def counter(tmp_path_factory):
    """(prefix, rootfs, plugin): the emulated Pi's root filesystem (built if missing) seen by the
    dynamic qemu, and the plugin."""
    return insn_count.setup_counter(from_dict(compose_params()).edge, SRC, tmp_path_factory.mktemp("insn-cache"))


@pytest.mark.parametrize("runtime", ["host", "container", "remote"])
def test_the_counter_counts_on_the_emulated_pi_wherever_the_edge_node_runs(counter, runtime, tmp_path):
    # the host and container runtimes' node sees "/", the remote one (a real Pi) none here: counting and
    # timing still run on the emulated Pi's build, not on the host's own libraries or a traceback
    edge = dataclasses.replace(from_dict(compose_params()).edge, runtime=runtime)
    other = insn_count.setup_counter(edge, SRC, tmp_path)
    assert other.rootfs == counter.rootfs != Path("/")


def _loop_program(n: int) -> list[str]:
    code = ("from edgedrive.pi.insn_count import mark\n"
            "mark(3, False)\n"
            f"s = 0\nfor i in range({n}):\n    s += i * i\n"
            "mark(3, True)\n")
    return [GUEST_PYTHON, "-c", code]


def test_counts_a_guest_region_exactly_and_in_proportion(counter):
    prefix, rootfs, plugin = counter
    small = [insn_count.count(prefix, rootfs, plugin, _loop_program(20000), GUEST_ENV) for _ in range(2)]
    large = insn_count.count(prefix, rootfs, plugin, _loop_program(40000), GUEST_ENV)
    (a,), (b,) = small[0].regions[3], small[1].regions[3]
    assert a == b  # one thread, the same environment: the same count, not a sample
    (c,) = large.regions[3]
    # Twice the iterations: about twice the instructions (the loop dominates the region).
    assert 1.9 < c / a < 2.1
    assert small[0].total > a  # the interpreter's start-up is outside the region


def _tiny_models_guest(tmp_path: Path, frames: int) -> list[str]:
    """insn_guest.py's command on the tiny test encoder and actor, with three random frames as inputs."""
    rng = np.random.default_rng(0)
    encoder = save(encoder_graph(rng), tmp_path / "encoder.onnx")["path"]
    actor = save(actor_graph(rng), tmp_path / "actor.onnx")["path"]
    np.savez(tmp_path / "in.npz", pixels=rng.integers(0, 256, (3, 80, 160, 3), dtype=np.uint8),
             nav=rng.normal(size=(3, 5)).astype(np.float32))
    return [GUEST_PYTHON, str(SRC / "edgedrive" / "pi" / "insn_guest.py"), encoder, actor, str(tmp_path / "in.npz"),
            str(frames)]


def test_counts_the_edge_models_per_frame(counter, tmp_path):
    prefix, rootfs, plugin = counter
    guest = _tiny_models_guest(tmp_path, 4)
    runs = [insn_count.count(prefix, rootfs, plugin, guest, GUEST_ENV) for _ in range(2)]
    for run in runs:
        assert len(run.regions[0]) == 4 and len(run.regions[1]) == 4
        assert min(min(counts) for counts in run.regions.values()) > 1000
    for tag in (0, 1):
        # frame i costs the same in both processes (seen: equal to the instruction but for the first
        # frame); frames of one process differ by about 1 % on these tiny models, where onnxruntime's
        # per-call overhead is all there is to count
        for a, b in zip(runs[0].regions[tag], runs[1].regions[tag]):
            assert abs(a - b) / a <= 0.005
    summary = insn_count.summarize(runs)
    for name in ("encoder", "actor"):
        assert summary[name]["spread"] <= 0.005  # across processes: issue 16's bound


def test_onnxruntime_telemetry_is_off_in_the_counted_guest(counter, tmp_path):
    """guest_env turns onnxruntime's telemetry off (rootfs.NO_TELEMETRY), and the guest's onnxruntime
    honours it: with it on, every actor call carries the telemetry's bookkeeping (several hundred guest
    instructions per call; about 480 on the smoke fp16 actor), the work that made counts follow the
    host's timing."""
    prefix, rootfs, plugin = counter
    assert NO_TELEMETRY == {"ORT_DISABLE_TELEMETRY": "1"} and NO_TELEMETRY.items() <= GUEST_ENV.items()
    guest = _tiny_models_guest(tmp_path, 6)
    telemetry_on = {k: v for k, v in GUEST_ENV.items() if k not in NO_TELEMETRY}
    off = insn_count.count(prefix, rootfs, plugin, guest, GUEST_ENV).regions[1]
    on = insn_count.count(prefix, rootfs, plugin, guest, telemetry_on).regions[1]
    assert float(np.median(on)) - float(np.median(off)) > 100


def test_a_missing_plugin_fails_closed(counter, tmp_path):
    prefix, rootfs, _ = counter
    with pytest.raises(CountError, match="exited with"):
        insn_count.count(prefix, rootfs, tmp_path / "absent.so", _loop_program(10), GUEST_ENV)


def test_a_failing_guest_program_raises(counter):
    prefix, rootfs, plugin = counter
    with pytest.raises(CountError, match="exited with 3"):
        insn_count.count(prefix, rootfs, plugin, [GUEST_PYTHON, "-c", "import sys; sys.exit(3)"], GUEST_ENV)


def test_check_qemu_names_a_qemu_without_plugins(tmp_path, monkeypatch):
    static_like = tmp_path / "qemu-aarch64"  # answers -h without -plugin, as qemu-user-static does
    static_like.write_text("#!/bin/sh\necho 'usage: qemu-aarch64 [options] program'\n")
    static_like.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}:{os.environ['PATH']}")
    with pytest.raises(CountError, match="does not accept -plugin"):
        insn_count.check_qemu()
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(CountError, match="not found"):
        insn_count.check_qemu()
