"""Guest instruction counts under qemu: what an inference costs on the emulated Pi, a figure the host's
speed does not enter (how closely the processes of one count agree: docs/deployment.md, "How exact").

The emulated Pi's wall time measures how fast this x86 host translates arm64 code, and moves with the
host's load. The number of arm64 instructions an inference executes does not: qemu's TCG plugin
(:file:`insn_plugin.c`, built here with gcc and cached like the root filesystem) counts them between
markers that the guest program sets (:func:`marker`, a no-op ``lseek`` on fd -1).

Why a second qemu: binfmt_misc runs the emulated Pi with Debian's ``qemu-user-static``, which has no
plugin support. Debian bookworm's dynamic ``qemu-user`` (7.2) has it (Debian's qemu from 9.1 on is
static-only, without plugins: hence bookworm's 7.2). The dynamic qemu is an x86 program with shared
libraries, so it cannot run inside the arm64 chroot; it runs outside with ``-L <prefix>``, where the
prefix is the root filesystem seen through symlinks plus the Pi 4's ``/proc/cpuinfo`` (onnxruntime's
CPU detection crashes on the host's x86 one). Guest paths that do not exist under the prefix fall
through to the host's, so the guest reads the checkout's sources and the bundles where they are.

What moves a count: the process's environment and argv (the guest's stack layout and the libc's
start-up), threads (qemu 7.2's inline counter is shared by all vCPUs) and work on a wall-clock
schedule (onnxruntime's telemetry). :func:`count` runs the guest with a fixed, minimal environment,
telemetry off; count with one onnxruntime thread.

The guest imports this module for :func:`mark`, so it imports only the standard library at the top;
what the host side needs beyond that is imported where it is used.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple
from edgedrive.core.source import SRC_DIR
from edgedrive.pi.lifetime import bound_to_caller

if TYPE_CHECKING:
    from edgedrive.core.config import EdgeConfig

PLUGIN_SOURCE = Path(__file__).with_name("insn_plugin.c")
PLUGIN_HEADER = Path(__file__).with_name("qemu_plugin_v1.h")
"""The plugin API declarations both plugins include (part of every plugin's cache key)."""
CFLAGS = ("-O2", "-shared", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra", "-Werror")
QEMU = "qemu-aarch64"  # Debian bookworm's qemu-user: dynamic, with -plugin
MARK = 0x4544474500000000  # the plugin's EDGEDRIVE_MARK
MAX_TAGS = 256
AARCH64_LSEEK = 62


class CountError(RuntimeError):
    """The instruction counter cannot be built or run, or its output is not a valid count."""


def marker(tag: int, end: bool) -> int:
    """The lseek offset that opens (end=False) or closes region ``tag`` in the plugin."""
    if not 0 <= tag < MAX_TAGS:
        raise ValueError(f"tag must be in [0, {MAX_TAGS}), got {tag}")
    return MARK | (tag << 1) | int(end)


def mark(tag: int, end: bool) -> None:
    """Set a marker from the running (guest) program: lseek(-1, marker, SEEK_SET), which fails with
    EBADF and does nothing else. Outside the counter it costs one failed system call."""
    try:
        os.lseek(-1, marker(tag, end), os.SEEK_SET)
    except OSError:
        pass


@dataclass(frozen=True)
class Counts:
    """One counted process: the instructions of every closed region, by tag, in order; the total."""

    regions: dict[int, list[int]] = field(default_factory=dict)
    total: int = 0


def parse_counts(text: str) -> Counts:
    """The plugin's output file: lines "tag count", then "total count"; an "error ..." line or a
    malformed one raises CountError."""
    regions: dict[int, list[int]] = {}
    total = None
    for number, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "error":
            raise CountError(f"the instruction counter reported: {' '.join(parts[1:])}")
        if len(parts) != 2 or not parts[1].isdigit():
            raise CountError(f"line {number} of the counter's output is not 'tag count': {line!r}")
        if parts[0] == "total":
            total = int(parts[1])
        elif parts[0].isdigit():
            regions.setdefault(int(parts[0]), []).append(int(parts[1]))
        else:
            raise CountError(f"line {number} of the counter's output has an unknown tag: {line!r}")
    if total is None:
        raise CountError("the counter's output has no total: the guest did not exit normally")
    return Counts(regions, total)


def plugin_key(source: bytes, compiler: str, flags: Sequence[str] = CFLAGS) -> str:
    """A built plugin's cache key: its source (with the headers it includes), the flags and the compiler's version."""
    h = hashlib.sha256()
    for part in (source, " ".join(flags).encode(), compiler.encode()):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()[:16]


EXECUTABLE_CFLAGS = ("-O2", "-Wall", "-Wextra", "-Werror")


def build_plugin(cache: Path, source: Path = PLUGIN_SOURCE, extra: Sequence[Path] = (), shared: bool = True) -> Path:
    """A qemu plugin's shared object (or, ``shared=False``, a program) built with gcc from ``source`` into
    ``cache/qemu-<stem>-<key>/`` unless it is there already; the key covers the source, qemu_plugin_v1.h and
    the ``extra`` headers it includes. Written to a temporary name, then renamed: a half-written build is
    never used."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise CountError("gcc not found: the instruction counter's qemu plugin is built with it "
                         "(scripts/dev installs it)")
    version = subprocess.run([gcc, "--version"], capture_output=True, text=True, check=True).stdout
    flags = CFLAGS if shared else EXECUTABLE_CFLAGS
    text = source.read_bytes() + PLUGIN_HEADER.read_bytes() + b"".join(Path(e).read_bytes() for e in extra)
    name = "libinsncount" if source == PLUGIN_SOURCE else source.stem
    out_dir = Path(cache) / f"qemu-{'insn-plugin' if source == PLUGIN_SOURCE else source.stem}-{plugin_key(text, version.splitlines()[0], flags)}"
    built = out_dir / (f"{name}.so" if shared else name)
    if built.is_file():
        return built
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".{built.name}.{os.getpid()}"
    done = subprocess.run([gcc, *flags, "-o", str(tmp), str(source)], capture_output=True, text=True)
    if done.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise CountError(f"building {source.name} failed:\n{done.stderr.strip()}")
    os.replace(tmp, built)
    return built


def check_qemu(qemu: str = QEMU) -> str:
    """The dynamic qemu-aarch64's path, checked to accept -plugin (qemu-user-static does not)."""
    path = shutil.which(qemu)
    if path is None:
        raise CountError(f"{qemu} not found: install Debian bookworm's qemu-user (7.2; scripts/dev does); "
                         "qemu-user-static cannot load plugins")
    help_text = subprocess.run([path, "-h"], capture_output=True, text=True).stdout
    if "-plugin" not in help_text:
        raise CountError(f"{path} does not accept -plugin (a static build?): the counter needs Debian "
                         "bookworm's dynamic qemu-user 7.2")
    return path


def guest_prefix(rootfs: Path, cpuinfo: Path, cache: Path) -> Path:
    """A directory for qemu's ``-L``: every top-level entry of ``rootfs`` as a symlink, except
    ``proc``, which holds only the Pi 4's ``cpuinfo`` (``cpuinfo`` is a host path)."""
    rootfs = Path(rootfs).resolve()
    key = hashlib.sha256(str(rootfs).encode() + Path(cpuinfo).read_bytes()).hexdigest()[:16]
    prefix = Path(cache) / f"qemu-prefix-{key}"
    if (prefix / ".complete").is_file():
        return prefix
    tmp = Path(tempfile.mkdtemp(prefix=f".{prefix.name}.", dir=cache))
    for entry in sorted(rootfs.iterdir()):
        if entry.name not in ("proc", ".complete"):
            (tmp / entry.name).symlink_to(entry)
    (tmp / "proc").mkdir()
    shutil.copyfile(cpuinfo, tmp / "proc" / "cpuinfo")
    (tmp / ".complete").touch()
    try:
        tmp.rename(prefix)
    except OSError:  # another process made it first
        shutil.rmtree(tmp, ignore_errors=True)
    return prefix


class Counter(NamedTuple):
    """What a count needs: qemu's ``-L`` prefix, the root filesystem behind it, the plugin."""

    prefix: Path
    rootfs: Path
    plugin: Path


def setup_counter(edge_cfg: EdgeConfig, src: Path, cache: Path | None = None) -> Counter:
    """The emulated Pi's root filesystem (built if missing), its prefix and the plugin, cached in
    ``cache`` (default: the emulator's cache). The counter runs qemu-user itself on that filesystem
    whatever ``edge.runtime`` says: an edge node on the host, in a container or on a real Pi (remote) is
    still counted and timed on the emulated Pi. CountError when it cannot be built or found here."""
    import dataclasses

    from edgedrive.pi.emulator import EmulatedPi
    from edgedrive.pi.rootfs import GUEST_CPUINFO, EmulatorError, cache_root

    own = edge_cfg if edge_cfg.runtime in ("rootfs", "proot") else dataclasses.replace(edge_cfg, runtime="rootfs")
    try:
        rootfs = EmulatedPi(own, src).ensure()
    except EmulatorError as exc:
        raise CountError(f"the instruction counter needs the emulated Pi's root filesystem: {exc}") from None
    cache = Path(cache) if cache is not None else cache_root()
    return Counter(guest_prefix(rootfs, rootfs / GUEST_CPUINFO.lstrip("/"), cache), rootfs, build_plugin(cache))


def guest_file(rootfs: Path, guest_path: str, max_links: int = 40) -> Path:
    """The host path of ``guest_path`` inside ``rootfs``, following symlinks as the guest would (an
    absolute link target is inside the root filesystem, not the host's)."""
    rootfs = Path(rootfs)
    parts = [p for p in guest_path.split("/") if p]
    resolved: list[str] = []
    links = 0
    while parts:
        part = parts.pop(0)
        if part == ".":
            continue
        if part == "..":
            if resolved:
                resolved.pop()
            continue
        host = rootfs.joinpath(*resolved, part)
        if host.is_symlink():
            links += 1
            if links > max_links:
                raise CountError(f"too many symlinks resolving {guest_path} in {rootfs}")
            target = os.readlink(host)
            if target.startswith("/"):
                resolved = []
            parts = [p for p in target.split("/") if p] + parts
            continue
        resolved.append(part)
    path = rootfs.joinpath(*resolved)
    if not path.exists():
        raise CountError(f"{guest_path} not found in the root filesystem {rootfs}")
    return path


def run_guest(prefix: Path, rootfs: Path, plugin: Path | None, argv: Sequence[str], env: Mapping[str, str],
              cpu: str = "cortex-a72", qemu: str = QEMU, timeout: float = 1800.0,
              cwd: Path | None = None) -> tuple[Counts | None, float]:
    """Run the guest program ``argv`` (argv[0] a guest path) under the dynamic qemu, in exactly the
    environment ``env``, with the plugin (or without it: ``plugin=None``, for the counting overhead);
    return its counts (None without the plugin) and the process's wall seconds. A non-zero exit, a
    plugin that wrote nothing or a timeout raises CountError."""
    qemu_path = check_qemu(qemu)
    program = guest_file(rootfs, argv[0])
    with tempfile.TemporaryDirectory(prefix="edgedrive-count-") as tmp:
        out = Path(tmp) / "counts.txt"
        plugin_args = ["-plugin", f"{plugin},out={out}"] if plugin is not None else []
        cmd = [qemu_path, "-L", str(prefix), "-cpu", cpu, *plugin_args, "-0", argv[0], str(program), *argv[1:]]
        start = time.perf_counter()
        try:
            done = subprocess.run(bound_to_caller(cmd), env=dict(env), capture_output=True, text=True,
                                  timeout=timeout, cwd=cwd or tmp)
        except subprocess.TimeoutExpired:
            raise CountError(f"the counted guest program did not finish in {timeout:.0f} s: {list(argv)}") from None
        seconds = time.perf_counter() - start
        if done.returncode != 0:
            raise CountError(f"the counted guest program exited with {done.returncode}: {list(argv)}\n"
                             f"{done.stderr.strip()[-2000:]}")
        if plugin is None:
            return None, seconds
        if not out.is_file():
            raise CountError(f"the qemu plugin wrote no counts (was it loaded?): {done.stderr.strip()[-2000:]}")
        return parse_counts(out.read_text()), seconds


def count(prefix: Path, rootfs: Path, plugin: Path, argv: Sequence[str], env: Mapping[str, str], **kwargs) -> Counts:
    """The counts of one guest process (:func:`run_guest` with the plugin)."""
    counts, _ = run_guest(prefix, rootfs, plugin, argv, env, **kwargs)
    assert counts is not None
    return counts


# ---------------------------------------------------------------------------------------------
# Counting a bundle: the encoder's and the actor's instructions per frame

REGIONS = {"encoder": 0, "actor": 1}  # insn_guest.py's tags


def guest_env(src: Path) -> dict[str, str]:
    """The fixed environment a counted guest runs in: the checkout's ``src`` on PYTHONPATH and nothing
    of the host's (its size and content move the guest's stack, and with it the count); one guest
    thread: numpy's OpenBLAS otherwise starts a worker that polls while idle, and the plugin's counter
    (shared by all guest threads) counted its polling, more of it when the host was loaded; and
    onnxruntime's telemetry off (:data:`edgedrive.pi.rootfs.NO_TELEMETRY`): its events, batched on a
    wall-clock schedule inside ``run``, made one call in a few thousand instructions heavier and now and
    then a whole process about 1 % heavier, more often on a loaded host (docs/reproducibility.md,
    "Telemetry")."""
    from edgedrive.pi.rootfs import GUEST_VENV, NO_TELEMETRY

    return {"PATH": f"{GUEST_VENV}/bin:/usr/bin:/bin", "HOME": "/root", "LANG": "C.UTF-8", "PYTHONHASHSEED": "0",
            "PYTHONDONTWRITEBYTECODE": "1", "OPENBLAS_NUM_THREADS": "1", **NO_TELEMETRY,
            "PYTHONPATH": str(Path(src).resolve())}


def summarize(runs: Sequence[Counts]) -> dict[str, dict[str, float]]:
    """Per region: the median over every frame of every process, min and max, each process's median,
    and the spread of those medians ((max - min) / min)."""
    out = {}
    for name, tag in REGIONS.items():
        per_process = [sorted(run.regions.get(tag, [])) for run in runs]
        if not all(per_process):
            raise CountError(f"a counted process recorded no {name} region")
        everything = sorted(c for counts in per_process for c in counts)
        medians = [float(statistics.median(counts)) for counts in per_process]
        out[name] = {"median": float(statistics.median(everything)), "min": float(everything[0]),
                     "max": float(everything[-1]), "process_medians": medians,
                     "spread": (max(medians) - min(medians)) / min(medians)}
    return out


def guest_argv(bundle: Path, inputs: Path, src: Path, frames: int) -> list[str]:
    """The guest command that runs :mod:`edgedrive.pi.insn_guest` on a bundle's encoder and actor."""
    from edgedrive.pi.rootfs import GUEST_PYTHON

    bundle = Path(bundle).resolve()
    return [GUEST_PYTHON, str(Path(src).resolve() / "edgedrive" / "pi" / "insn_guest.py"),
            str(bundle / "encoder.onnx"), str(bundle / "actor.onnx"), str(Path(inputs).resolve()), str(frames)]


def write_inputs(path: Path, pixels, nav, frames: int) -> Path:
    """``frames`` frames and their nav features, evenly spread over ``pixels``, as insn_guest.py reads
    them."""
    import numpy as np

    from edgedrive.core.sampling import evenly_spaced

    pick = evenly_spaced(len(pixels), frames)
    np.savez(path, pixels=pixels[pick], nav=nav[pick])
    return Path(path)


def count_bundle(prefix: Path, rootfs: Path, plugin: Path, bundle: Path, inputs: Path, src: Path,
                 frames: int = 20, processes: int = 3) -> dict[str, dict[str, float]]:
    """Instructions per frame of a bundle's encoder and actor on the emulated Pi: ``processes`` guest
    processes, ``frames`` counted frames each (after insn_guest.py's ten warm-up frames)."""
    from edgedrive.deploy.bundle import verify_bundle

    verify_bundle(bundle)
    argv = guest_argv(bundle, inputs, src, frames)
    return summarize([count(prefix, rootfs, plugin, argv, guest_env(src)) for _ in range(processes)])


def counting_overhead(prefix: Path, rootfs: Path, plugin: Path, bundle: Path, inputs: Path, src: Path,
                      frames: int = 20, processes: int = 3) -> dict[str, float]:
    """The counter's cost and spread on one bundle, in one run: ``processes`` counted and as many
    uncounted guest processes, alternated (so that a change in the host's load hits both), their median
    wall seconds and the ratio; and the counts' spread across the counted processes."""
    from edgedrive.deploy.bundle import verify_bundle

    verify_bundle(bundle)
    argv, env = guest_argv(bundle, inputs, src, frames), guest_env(src)
    counted, plain, runs = [], [], []
    for _ in range(processes):
        counts, seconds = run_guest(prefix, rootfs, plugin, argv, env)
        runs.append(counts)
        counted.append(seconds)
        plain.append(run_guest(prefix, rootfs, None, argv, env)[1])
    summary = summarize(runs)
    counted_s, plain_s = statistics.median(counted), statistics.median(plain)
    return {"counted_s_median": counted_s, "uncounted_s_median": plain_s, "overhead_ratio": counted_s / plain_s,
            "encoder_insns_median": summary["encoder"]["median"], "actor_insns_median": summary["actor"]["median"],
            "encoder_spread": summary["encoder"]["spread"], "actor_spread": summary["actor"]["spread"]}


def main(argv: list[str] | None = None) -> int:
    """``python -m edgedrive.pi.insn_count --bundle DIR [--bundle DIR ...]``: count each bundle's encoder
    and actor per frame on the emulated Pi and print (and with --json write) the figures."""
    import argparse
    import json

    from edgedrive.core.compose import compose_params
    from edgedrive.core.config import from_dict
    from edgedrive.train.shards import load_frames

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--bundle", action="append", required=True, type=Path)
    parser.add_argument("--frames-dir", type=Path, default=Path("data/frames"),
                        help="collect's shards: the inputs are frames and nav evenly spread over them")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--processes", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    src = SRC_DIR
    prefix, rootfs, plugin = setup_counter(from_dict(compose_params()).edge, src)
    pixels, nav = load_frames(args.frames_dir, with_nav=True)
    results = {}
    with tempfile.TemporaryDirectory(prefix="edgedrive-count-in-") as tmp:
        inputs = write_inputs(Path(tmp) / "in.npz", pixels, nav, args.frames)
        for bundle in args.bundle:
            results[str(bundle)] = count_bundle(prefix, rootfs, plugin, bundle, inputs, src, args.frames,
                                                args.processes)
            for name, s in results[str(bundle)].items():
                print(f"{bundle} {name}: median {s['median']:,.0f} guest instructions per frame "
                      f"(min {s['min']:,.0f}, max {s['max']:,.0f}; spread across {args.processes} processes "
                      f"{100 * s['spread']:.3f} %)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
