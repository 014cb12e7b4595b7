"""The emulated Pi, for real: the arm64 root filesystem (built once into the cache, ~5-8 min, then
reused), what a process inside sees, an onnxruntime session inside against the host's, and the cache,
recipe-hash and host-check rules on temporary directories."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper, save_model

from edgedrive.pi import rootfs, runtimes
from edgedrive.core.compose import compose_params
from edgedrive.core.config import EdgeConfig, from_dict
from edgedrive.pi.emulator import EmulatedPi
from edgedrive.pi.rootfs import EmulatorError

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"
REQUIREMENTS = REPO / "docker" / "edge-requirements.txt"


def _pins(text: str) -> dict[str, str]:
    pins = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[name.strip().lower()] = version.strip()
    return pins


@pytest.fixture(scope="module")
def edge_cfg() -> EdgeConfig:
    return from_dict(compose_params()).edge


@pytest.fixture(scope="module")
def pi(edge_cfg: EdgeConfig) -> EmulatedPi:
    """The configured emulated Pi (rootfs, or proot where binfmt_misc is unusable), built if missing."""
    node = EmulatedPi(edge_cfg, SRC)
    node.ensure()
    return node


# ---------------------------------------------------------------------------------------------
# Pure: pins, recipe hash, cache stamps, host checks, mirror discovery


def test_edge_pins_equal_pyproject_pins():
    project = _pins("\n".join(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]))
    edge = _pins(REQUIREMENTS.read_text())
    assert {"numpy", "onnxruntime"} <= set(edge)
    # Every edge pin that the project also pins has the same version (numpy and onnxruntime at least).
    assert {k: edge[k] for k in edge if k in project} == {k: project[k] for k in edge if k in project}
    assert all("==" in line for line in REQUIREMENTS.read_text().splitlines() if line and not line.startswith("#"))


def test_recipe_hash_follows_requirements_and_suite(tmp_path, edge_cfg):
    copy = tmp_path / "edge-requirements.txt"
    copy.write_text(REQUIREMENTS.read_text())
    base = rootfs.recipe_hash(edge_cfg, copy)
    assert re.fullmatch(r"[0-9a-f]{64}", base)
    assert rootfs.recipe_hash(edge_cfg, copy) == base  # deterministic
    assert rootfs.recipe_hash(edge_cfg, REQUIREMENTS) == base  # content, not path
    copy.write_text(REQUIREMENTS.read_text().replace("numpy==", "numpy==0.0.0+"))
    assert rootfs.recipe_hash(edge_cfg, copy) != base
    copy.write_text(REQUIREMENTS.read_text())
    other_suite = dataclasses.replace(edge_cfg, debian_suite="trixie")
    assert rootfs.recipe_hash(other_suite, copy) != base
    # The CPU model is a runtime setting, not part of the root filesystem.
    assert rootfs.recipe_hash(dataclasses.replace(edge_cfg, qemu_cpu="max"), copy) == base


def test_cache_dir_is_outside_the_repo_and_keyed_by_hash(tmp_path, edge_cfg, monkeypatch):
    monkeypatch.setenv("EDGEDRIVE_CACHE", str(tmp_path / "cache"))
    node = EmulatedPi(edge_cfg, SRC)
    assert node.rootfs == tmp_path / "cache" / f"pi-rootfs-{node.recipe_hash[:16]}"
    monkeypatch.delenv("EDGEDRIVE_CACHE")
    default = EmulatedPi(edge_cfg, SRC).rootfs
    assert default.parent == Path.home() / ".cache" / "edgedrive"
    assert REPO not in default.parents


def test_half_built_rootfs_is_not_used(tmp_path, edge_cfg):
    node = EmulatedPi(edge_cfg, SRC, cache_dir=tmp_path)
    # An interrupted build: the directory without its stamp, and a stray temp dir beside it.
    (node.rootfs / "usr" / "bin").mkdir(parents=True)
    stray = tmp_path / f".{node.rootfs.name}.x1y2.tmp"
    (stray / "etc").mkdir(parents=True)
    other = tmp_path / "pi-rootfs-0123456789abcdef"  # another recipe's build: not ours to touch
    other.mkdir()
    assert node.stamp() is None
    assert sorted(node.discard_incomplete()) == sorted([node.rootfs, stray])
    assert not node.rootfs.exists() and not stray.exists() and other.exists()
    # A stamp that is not valid JSON (cut off mid-write) does not count either.
    node.rootfs.mkdir()
    (node.rootfs / ".complete").write_text('{"recipe_hash": "1d4f')
    assert node.stamp() is None
    (node.rootfs / ".complete").write_text(json.dumps({"recipe_hash": "0" * 64}))  # another recipe's
    assert node.stamp() is None
    # A complete one is used as is: ensure() returns it without building.
    (node.rootfs / ".complete").write_text(json.dumps({"recipe_hash": node.recipe_hash}))
    assert node.stamp() == {"recipe_hash": node.recipe_hash}
    if node.runtime != "host":
        assert node.ensure() == node.rootfs


def test_binfmt_missing_is_a_clear_error(tmp_path):
    with pytest.raises(EmulatorError, match=r"binfmt_misc is not mounted.*mount -t binfmt_misc"):
        rootfs.check_binfmt(tmp_path / "no-binfmt")
    fake = tmp_path / "binfmt_misc"
    fake.mkdir()
    (fake / "status").write_text("enabled\n")
    with pytest.raises(EmulatorError, match=r"qemu-aarch64 is not registered.*update-binfmts --enable qemu-aarch64"):
        rootfs.check_binfmt(fake)
    (fake / "qemu-aarch64").write_text("disabled\ninterpreter /usr/libexec/qemu-binfmt/aarch64-binfmt-P\n"
                                       "flags: PF\n")
    with pytest.raises(EmulatorError, match=r"disabled.*update-binfmts --enable qemu-aarch64"):
        rootfs.check_binfmt(fake)
    (fake / "qemu-aarch64").write_text("enabled\ninterpreter /usr/bin/qemu-aarch64\nflags: P\n")
    with pytest.raises(EmulatorError, match=r"without the F \(fix-binary\) flag"):
        rootfs.check_binfmt(fake)
    (fake / "qemu-aarch64").write_text("enabled\ninterpreter /usr/libexec/qemu-binfmt/aarch64-binfmt-P\n"
                                       "flags: PF\noffset 0\n")
    rootfs.check_binfmt(fake)  # a usable registration passes


def test_unusable_binfmt_falls_back_to_proot_or_says_what_is_missing(tmp_path, edge_cfg):
    nowhere = tmp_path / "no-binfmt"
    neither = EmulatedPi(edge_cfg, SRC, cache_dir=tmp_path, binfmt_dir=nowhere, proot_bin="no-such-proot")
    with pytest.raises(EmulatorError, match=r"binfmt_misc is not mounted.*proot is not installed"):
        neither.runtime
    with pytest.raises(EmulatorError, match=r"binfmt_misc is not mounted"):
        neither.command(["-c", "1"])
    fallback = EmulatedPi(edge_cfg, SRC, cache_dir=tmp_path, binfmt_dir=nowhere)
    assert fallback.runtime == "proot"  # proot is part of the machine's setup (scripts/dev)
    remote = EmulatedPi(dataclasses.replace(edge_cfg, runtime="remote"), SRC, cache_dir=tmp_path)
    with pytest.raises(EmulatorError, match="real Pi"):
        remote.runtime


def _usable_binfmt(tmp_path: Path) -> Path:
    fake = tmp_path / "binfmt_misc"
    fake.mkdir()
    (fake / "status").write_text("enabled\n")
    (fake / "qemu-aarch64").write_text("enabled\ninterpreter /usr/libexec/qemu-binfmt/aarch64-binfmt-P\n"
                                       "flags: PF\n")
    return fake


def test_each_runtime_name_gives_its_class(tmp_path, edge_cfg):
    cache = rootfs.RootfsCache(edge_cfg, tmp_path)
    binfmt = _usable_binfmt(tmp_path)

    def make(name: str, **kwargs) -> runtimes.Runtime:
        return runtimes.make_runtime(dataclasses.replace(edge_cfg, runtime=name), SRC, cache, binfmt_dir=binfmt,
                                     **kwargs)

    host = make("host")
    assert type(host) is runtimes.HostRuntime and (host.name, host.emulated, host.label) == ("host", False, "host")
    if rootfs.find_proot_tools() is not None:
        proot = make("proot")
        assert type(proot) is runtimes.ProotRuntime and (proot.emulated, proot.label) == (True, "emulated")
        assert proot.tools == rootfs.find_proot_tools() and proot.cache is cache
    with pytest.raises(EmulatorError, match=r"edge.runtime=proot needs proot and qemu-aarch64-static"):
        make("proot", proot_bin="no-such-proot")
    if os.geteuid() == 0:
        assert type(make("rootfs")) is runtimes.RootfsRuntime
    if shutil.which(edge_cfg.container_engine):
        assert type(make("container")) is runtimes.ContainerRuntime
    with pytest.raises(EmulatorError, match=r"edge.runtime=container: unknown container engine 'lxc'"):
        runtimes.make_runtime(dataclasses.replace(edge_cfg, runtime="container", container_engine="lxc"), SRC,
                              cache, binfmt_dir=binfmt)
    with pytest.raises(EmulatorError, match=r"^edge.runtime is remote \(a real Pi at edge.host\): there is nothing"):
        make("remote")
    with pytest.raises(EmulatorError, match=r"^unknown edge.runtime 'qemu': one of rootfs, proot, host, container or "
                                            r"remote$"):
        make("qemu")
    assert runtimes.RUNTIMES == ("rootfs", "proot", "host", "container")


def test_which_runtimes_are_emulated():
    assert {name: runtimes.is_emulated(name) for name in (*runtimes.RUNTIMES, "remote")} == {
        "rootfs": True, "proot": True, "container": True, "host": False, "remote": False}
    assert {name: runtimes.timing_label(name) for name in (*runtimes.RUNTIMES, "remote")} == {
        "rootfs": "emulated", "proot": "emulated", "container": "emulated", "host": "host", "remote": "pi"}
    with pytest.raises(EmulatorError, match="unknown edge.runtime 'qemu'"):
        runtimes.is_emulated("qemu")


def test_debian_mirror_from_apt_sources(tmp_path):
    apt = tmp_path / "apt"
    (apt / "sources.list.d").mkdir(parents=True)
    assert rootfs.debian_mirror("bookworm", apt) == (None, None)
    (apt / "sources.list").write_text("# a comment\ndeb-src http://src.example/debian bookworm main\n"
                                      "deb [arch=amd64 signed-by=/k.gpg] http://one.example/debian bookworm main\n")
    assert rootfs.debian_mirror("bookworm", apt) == ("http://one.example/debian", None)
    (apt / "sources.list.d" / "debian.sources").write_text(
        "Types: deb\n# a comment\nURIs: http://mirror.example/debian-security\nSuites: bookworm-security\n"
        "Components: main\n\n"
        "Types: deb deb-src\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\n"
        "Components: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n")
    assert rootfs.debian_mirror("bookworm", apt) == (
        "http://mirror.example/debian", "/usr/share/keyrings/debian-archive-keyring.gpg")
    assert rootfs.debian_mirror("trixie", apt) == (None, None)


def test_binds_are_read_only_unless_marked_rw(tmp_path):
    (tmp_path / "m").mkdir()
    binds = rootfs.parse_binds({tmp_path / "m": "/models", tmp_path: "/out:rw"})
    assert binds == [rootfs.Bind(tmp_path / "m", "/models", False), rootfs.Bind(tmp_path, "/out", True)]
    with pytest.raises(ValueError, match="absolute"):
        rootfs.parse_binds({tmp_path: "models"})
    with pytest.raises(FileNotFoundError):
        rootfs.parse_binds({tmp_path / "missing": "/x"})


def test_host_runtime_runs_the_host_python_on_the_repo_src(tmp_path, edge_cfg):
    node = EmulatedPi(dataclasses.replace(edge_cfg, runtime="host"), SRC, cache_dir=tmp_path)
    assert node.ensure() == Path("/")
    assert node.guest_path(tmp_path / "a.onnx", {tmp_path: "/models"}) == str(tmp_path / "a.onnx")
    proc = node.run(["-c", "import sys, os, edgedrive.edge.protocol as p; "
                           "print(sys.executable, os.environ['PYTHONPATH'], os.environ['EXTRA'], p.__file__)"],
                    env={"EXTRA": "yes"}, check=True)
    exe, pythonpath, extra, protocol = proc.stdout.split()
    assert (exe, pythonpath, extra) == (sys.executable, str(SRC), "yes")
    assert Path(protocol).is_relative_to(SRC)
    assert not (tmp_path / "pi-rootfs").exists()  # nothing was built


# ---------------------------------------------------------------------------------------------
# Real: inside the emulated Pi

_INSIDE = r"""
import importlib.util, json, platform
import numpy, onnxruntime
from edgedrive.edge import protocol
frame = protocol.encode_hello(7, "hi")
print(json.dumps({
    "machine": platform.machine(),
    "cpuinfo": open("/proc/cpuinfo").read(),
    "numpy": numpy.__version__,
    "onnxruntime": onnxruntime.__version__,
    "hello": protocol.decode_hello(frame),
    "protocol_file": protocol.__file__,
    "torch": importlib.util.find_spec("torch") is not None,
    "qemu_cpu": __import__("os").environ.get("QEMU_CPU"),
}))
"""


@pytest.mark.slow
def test_inside_is_a_pi4_with_the_pinned_edge_stack(pi, edge_cfg):
    proc = pi.run(["-c", _INSIDE], timeout=300)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["machine"] == "aarch64"
    parts = re.findall(r"^CPU part\s*:\s*(\S+)", info["cpuinfo"], re.M)
    assert parts == ["0xd08"] * 4
    assert re.findall(r"^CPU implementer\s*:\s*(\S+)", info["cpuinfo"], re.M) == ["0x41"] * 4
    pins = _pins(REQUIREMENTS.read_text())
    assert (info["numpy"], info["onnxruntime"]) == (pins["numpy"], pins["onnxruntime"])
    assert info["hello"] == [7, "hi"]
    assert info["protocol_file"] == f"{rootfs.GUEST_EDGE}/protocol.py"  # the checkout's, bind-mounted
    assert info["torch"] is False
    assert info["qemu_cpu"] == edge_cfg.qemu_cpu
    assert "Error in cpuinfo" not in proc.stderr and "warning" not in proc.stderr.lower(), proc.stderr


_INFER = r"""
import json, sys, time
import numpy as np, onnxruntime as ort
opts = ort.SessionOptions(); opts.intra_op_num_threads = 1
t0 = time.perf_counter()
sess = ort.InferenceSession(sys.argv[1], opts, providers=["CPUExecutionProvider"])
t1 = time.perf_counter()
x = np.load(sys.argv[2])
y = sess.run(None, {"x": x})[0]
times = []
for _ in range(20):
    s = time.perf_counter(); sess.run(None, {"x": x}); times.append(time.perf_counter() - s)
np.save(sys.argv[3], y)
try:
    open(sys.argv[1] + ".tamper", "w")
    models_writable = True
except OSError:
    models_writable = False
print(json.dumps({"session_s": t1 - t0, "run_ms_median": 1e3 * sorted(times)[10], "models_writable": models_writable}))
"""


def _tiny_model(path: Path, rng: np.random.Generator) -> None:
    w = rng.standard_normal((16, 8)).astype(np.float32)
    b = rng.standard_normal(8).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["xw"]), helper.make_node("Add", ["xw", "b"], ["z"]),
         helper.make_node("Relu", ["z"], ["y"])],
        "tiny",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 8])],
        initializer=[numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
    )
    save_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9), path)


@pytest.mark.slow
def test_onnxruntime_inside_matches_the_host(pi, tmp_path):
    models, out = tmp_path / "models", tmp_path / "out"
    models.mkdir()
    out.mkdir()
    rng = np.random.default_rng(0)
    _tiny_model(models / "tiny.onnx", rng)
    x = rng.standard_normal((4, 16)).astype(np.float32)
    np.save(out / "x.npy", x)
    binds = {models: "/models", out: "/out:rw"}
    argv = ["-c", _INFER, pi.guest_path(models / "tiny.onnx", binds), pi.guest_path(out / "x.npy", binds),
            pi.guest_path(out / "y.npy", binds)]
    proc = pi.run(argv, binds=binds, timeout=300)
    assert proc.returncode == 0, proc.stderr
    timing = json.loads(proc.stdout.strip().splitlines()[-1])
    inside = np.load(out / "y.npy")
    host = ort.InferenceSession(str(models / "tiny.onnx"), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert inside.shape == (4, 8) and (inside >= 0).all() and (inside > 0).any()
    np.testing.assert_allclose(inside, host, rtol=1e-5, atol=1e-6)
    assert timing["models_writable"] is (pi.runtime == "proot")  # proot has no read-only binds
    print(f"\n[{pi.runtime}, emulated] session {timing['session_s'] * 1e3:.0f} ms, "
          f"run median {timing['run_ms_median']:.3f} ms")


@pytest.mark.slow
def test_proot_runs_the_same_rootfs_rootless(pi, edge_cfg, tmp_path):
    node = EmulatedPi(edge_cfg, SRC, binfmt_dir=tmp_path / "no-binfmt")
    assert node.runtime == "proot" and node.rootfs == pi.rootfs
    info = node.check()
    assert (info["machine"], info["cpu_part"], info["torch_importable"]) == ("aarch64", ["0xd08"], False)


@pytest.mark.slow
def test_killed_process_leaves_no_mounts_on_the_host(pi):
    if pi.runtime != "rootfs":
        pytest.skip("only the rootfs runtime mounts anything")
    proc = pi.popen(["-c", "import time; print('up', flush=True); time.sleep(120)"])
    try:
        assert proc.stdout.readline().strip() == "up"
        # Every wrapper execs: the Popen pid is the emulated Python itself, in its own mount namespace.
        assert os.readlink(f"/proc/{proc.pid}/ns/mnt") != os.readlink("/proc/self/ns/mnt")
    finally:
        proc.kill()
        proc.wait()
    assert str(pi.rootfs) not in Path("/proc/self/mounts").read_text()


def _state(pid: int) -> str:
    """A process's state letter ('Z' a zombie, which runs nothing), or 'gone'."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return "gone"


def _killed_parent_leaves_no_guest(parent_code: str, timeout_s: float = 120) -> None:
    """Run ``parent_code`` in a host Python that prints the pid of the process it started and then
    sleeps; SIGKILL that parent (nothing of it can clean up) and check the child ends with it."""
    import signal
    import subprocess
    import time

    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(SRC)})
    try:
        child = int(parent.stdout.readline())
        assert _state(child) in "RSD", f"the child {child} did not start: {_state(child)}"
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=timeout_s)
        deadline = time.monotonic() + 10
        while _state(child) not in ("Z", "gone") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _state(child) in ("Z", "gone"), f"process {child} outlived the stage that started it"
    finally:
        parent.kill()


def test_bound_to_caller_prefixes_the_parent_death_signal():
    from edgedrive.pi.lifetime import LifetimeError, bound_to_caller

    cmd = bound_to_caller(["qemu-aarch64", "-cpu", "cortex-a72", "prog"])
    assert Path(cmd[0]).name == "setpriv" and cmd[1:] == ["--pdeathsig", "KILL", "--", "qemu-aarch64", "-cpu",
                                                           "cortex-a72", "prog"]
    with pytest.raises(LifetimeError, match="no-such-setpriv .*not on PATH"):
        bound_to_caller(["true"], setpriv="no-such-setpriv")


def test_a_host_process_bound_to_its_caller_dies_with_a_killed_caller():
    _killed_parent_leaves_no_guest(
        "import subprocess, time\n"
        "from edgedrive.pi.lifetime import bound_to_caller\n"
        "p = subprocess.Popen(bound_to_caller(['sleep', '300']))\n"
        # setpriv sets the signal, then execs: report the child once it runs sleep, not in that instant
        "import os\n"
        "while not os.readlink(f'/proc/{p.pid}/exe').endswith('sleep'): time.sleep(0.01)\n"
        "print(p.pid, flush=True); time.sleep(300)\n")


@pytest.mark.slow
def test_a_guest_dies_with_a_killed_stage(pi):
    # what a killed edge_eval or pil left behind before: the emulated Python under PID 1, for ever
    _killed_parent_leaves_no_guest(
        "import time\n"
        "from edgedrive.core.compose import compose_params\n"
        "from edgedrive.core.config import from_dict\n"
        "from edgedrive.pi.emulator import EmulatedPi\n"
        "from pathlib import Path\n"
        f"pi = EmulatedPi(from_dict(compose_params()).edge, Path({str(SRC)!r}))\n"
        "proc = pi.popen(['-c', 'import time; print(1, flush=True); time.sleep(300)'])\n"
        "assert proc.stdout.readline().strip() == '1'\n"
        "print(proc.pid, flush=True); time.sleep(300)\n")


def test_stamp_round_trip_and_apt_caches_dropped(tmp_path):
    """write_stamp / read_stamp agree on the recipe; drop_apt_caches removes downloads and lists, not
    apt's lock files or its directories."""
    for junk in rootfs.APT_CACHES:
        (tmp_path / junk / "partial").mkdir(parents=True)
        for name in ("lock", "some_1.0_arm64.deb"):
            (tmp_path / junk / name).write_text("x")
    rootfs.drop_apt_caches(tmp_path)
    for junk in rootfs.APT_CACHES:
        assert sorted(p.name for p in (tmp_path / junk).iterdir()) == ["lock", "partial"]
    assert rootfs.read_stamp(tmp_path) is None  # no stamp: half-built
    rootfs.write_stamp(tmp_path, {"recipe_hash": "ab" * 32, "build_s": 1.5})
    assert rootfs.read_stamp(tmp_path, "ab" * 32) == {"recipe_hash": "ab" * 32, "build_s": 1.5}
    assert rootfs.read_stamp(tmp_path, "cd" * 32) is None  # another recipe's


def test_the_build_message_quotes_the_last_measured_build(tmp_path) -> None:
    from edgedrive.pi.rootfs import build_time_hint, write_stamp

    assert build_time_hint(tmp_path) == "expect tens of minutes"
    for name, seconds, at in (("pi-rootfs-aaaa", 600.0, "2026-01-01T00:00:00+0000"), ("pi-rootfs-bbbb", 3604.5, "2026-02-01T00:00:00+0000")):
        (tmp_path / name).mkdir()
        write_stamp(tmp_path / name, {"build_s": seconds, "built_at": at, "recipe_hash": name})
    (tmp_path / "pi-rootfs-half").mkdir()  # no stamp: a half-built directory says nothing
    assert build_time_hint(tmp_path) == "the last build in this cache took 60 min"


def test_every_runtime_the_config_accepts_has_its_class_or_is_the_real_pi() -> None:
    from edgedrive.core.config import EDGE_RUNTIMES
    from edgedrive.pi.runtimes import REMOTE, RUNTIMES

    assert sorted((*RUNTIMES, REMOTE)) == sorted(EDGE_RUNTIMES)
