"""What the timing plugin (:file:`timing_plugin.c`) saw of a guest program's marked regions: each region's
instructions, simulated cache and branch-predictor counts, memory operations, and every translation
block it executed with its executions and misses. Building and running the plugin, and parsing its
output; the maths that turns this into time is :mod:`edgedrive.pi.pi4_timing`.

The plugin simulates the Pi 4's caches and predictor as ``conf/edge_cost`` describes them
(:class:`Uarch`, passed to the plugin as arguments); the simulated code is :file:`pi4_uarch.h`, which
:file:`uarch_replay.c` also runs on a trace so that tests can check it against pycachesim.
"""

from __future__ import annotations

import subprocess
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from edgedrive.pi import insn_count
from edgedrive.pi.lifetime import bound_to_caller

TIMING_PLUGIN_SOURCE = Path(__file__).with_name("timing_plugin.c")
UARCH_HEADER = Path(__file__).with_name("pi4_uarch.h")
REPLAY_SOURCE = Path(__file__).with_name("uarch_replay.c")
LEVELS = ("l1d", "l1i", "l2")
CACHE_FIELDS = ("loads", "stores", "hits", "misses", "evicts", "seq_misses")
BRANCH_FIELDS = ("cond", "cond_miss", "indirect", "indirect_miss", "returns", "return_miss")


class TimingError(RuntimeError):
    """The timing plugin cannot be built or run, or its output is not a valid profile."""


@dataclass(frozen=True)
class Uarch:
    """The simulated parts of the Pi 4 (sizes in bytes): the plugin's arguments."""

    l1d: tuple[int, int]
    l1i: tuple[int, int]
    l2: tuple[int, int]
    line_bytes: int
    predictor_bits: int

    def plugin_args(self) -> list[str]:
        return [f"l1d={self.l1d[0]}:{self.l1d[1]}", f"l1i={self.l1i[0]}:{self.l1i[1]}", f"l2={self.l2[0]}:{self.l2[1]}",
                f"line={self.line_bytes}", f"bp={self.predictor_bits}"]

    @classmethod
    def from_config(cls, pi4) -> Uarch:
        """From ``edge_cost.pi4`` (:class:`edgedrive.core.edge_cost_config.Pi4Config`)."""
        return cls((pi4.l1d.size_bytes, pi4.l1d.ways), (pi4.l1i.size_bytes, pi4.l1i.ways),
                   (pi4.l2.size_bytes, pi4.l2.ways), pi4.line_bytes, pi4.predictor_bits)


@dataclass(frozen=True)
class Block:
    """A translation block executed inside a region: its code, and what it did there."""

    vaddr: int
    n_insns: int
    code: bytes
    count: int
    l1d_misses: int = 0
    l2_misses: int = 0
    branch_misses: int = 0

    @property
    def executed(self) -> int:
        """Guest instructions this block executed inside the region."""
        return self.n_insns * self.count


@dataclass(frozen=True)
class Region:
    """One region tag of one guest process, summed over its closings."""

    tag: int
    closings: int
    insns: int
    caches: Mapping[str, Mapping[str, int]]
    """Per level (l1d, l1i, l2): :data:`CACHE_FIELDS`."""
    branches: Mapping[str, int]
    loads: int
    stores: int
    load_bytes: int
    store_bytes: int
    blocks: tuple[Block, ...]
    """Hottest (most instructions executed) first; one per (address, code)."""

    @property
    def dram_lines(self) -> int:
        """Lines read from and written to main memory: the L2's misses and its dirty evictions."""
        return self.caches["l2"]["misses"] + self.caches["l2"]["evicts"]

    @property
    def mispredicts(self) -> int:
        b = self.branches
        return b["cond_miss"] + b["indirect_miss"] + b["return_miss"]


def _ints(fields: Sequence[str], number: int, line: str) -> list[int]:
    try:
        return [int(f) for f in fields]
    except ValueError:
        raise TimingError(f"line {number} of the timing profile has a malformed number: {line!r}") from None


def merge_blocks(blocks: Sequence[Block]) -> tuple[Block, ...]:
    """One block per (address, code), executions and misses summed (qemu may translate a block more than
    once), hottest first; ties by address, so the order is deterministic."""
    merged: dict[tuple[int, bytes], Block] = {}
    for b in blocks:
        key = (b.vaddr, b.code)
        seen = merged.get(key)
        merged[key] = b if seen is None else Block(
            b.vaddr, b.n_insns, b.code, seen.count + b.count, seen.l1d_misses + b.l1d_misses,
            seen.l2_misses + b.l2_misses, seen.branch_misses + b.branch_misses)
    return tuple(sorted(merged.values(), key=lambda b: (-b.executed, b.vaddr, b.code)))


def parse_timing(text: str) -> dict[int, Region]:
    """The timing plugin's output → its regions by tag. An ``error`` line, a malformed line, a block
    whose bytes are not its instructions, or blocks that do not add up to their region's instructions
    raise TimingError."""
    regions: dict[int, dict] = {}
    codes: dict[int, tuple[int, int, bytes]] = {}
    execs: list[tuple[int, int, list[int]]] = []
    for number, line in enumerate(text.splitlines(), 1):
        f = line.split()
        if not f:
            continue
        kind = f[0]
        if kind == "error":
            raise TimingError(f"the timing plugin reported: {' '.join(f[1:])}")
        if kind == "region" and len(f) == 4:
            tag, closings, insns = _ints(f[1:], number, line)
            regions.setdefault(tag, {})["head"] = (closings, insns)
        elif kind == "cache" and len(f) == 9 and f[2] in LEVELS:
            tag = _ints(f[1:2], number, line)[0]
            regions.setdefault(tag, {}).setdefault("caches", {})[f[2]] = dict(zip(CACHE_FIELDS, _ints(f[3:], number, line)))
        elif kind == "branch" and len(f) == 8:
            tag, *values = _ints(f[1:], number, line)
            regions.setdefault(tag, {})["branches"] = dict(zip(BRANCH_FIELDS, values))
        elif kind == "access" and len(f) == 6:
            tag, *values = _ints(f[1:], number, line)
            regions.setdefault(tag, {})["access"] = values
        elif kind == "block" and len(f) == 5:
            block_id, n_insns = _ints([f[1], f[3]], number, line)
            try:
                vaddr, code = int(f[2], 16), bytes.fromhex(f[4])
            except ValueError:
                raise TimingError(f"line {number} of the timing profile has a malformed block: {line!r}") from None
            if len(code) != 4 * n_insns:  # arm64: every instruction is 4 bytes
                raise TimingError(f"line {number} of the timing profile: {n_insns} instructions in {len(code)} bytes")
            codes[block_id] = (vaddr, n_insns, code)
        elif kind == "bexec" and len(f) == 7:
            tag, block_id, *values = _ints(f[1:], number, line)
            execs.append((tag, block_id, values))
        else:
            raise TimingError(f"line {number} of the timing profile is not a known record: {line!r}")
    blocks: dict[int, list[Block]] = {}
    for tag, block_id, (count, l1d, l2, br) in execs:
        if block_id not in codes:
            raise TimingError(f"the timing profile executes block {block_id}, which it never lists")
        vaddr, n_insns, code = codes[block_id]
        blocks.setdefault(tag, []).append(Block(vaddr, n_insns, code, count, l1d, l2, br))
    out = {}
    for tag, r in sorted(regions.items()):
        missing = {"head", "caches", "branches", "access"} - set(r)
        if missing or set(r["caches"]) != set(LEVELS):
            raise TimingError(f"region {tag} of the timing profile lacks {sorted(missing) or 'a cache level'}")
        closings, insns = r["head"]
        merged = merge_blocks(blocks.get(tag, []))
        if sum(b.executed for b in merged) != insns:
            raise TimingError(f"the blocks of region {tag} execute {sum(b.executed for b in merged)} instructions, "
                              f"its region line says {insns}")
        loads, stores, load_bytes, store_bytes = r["access"]
        out[tag] = Region(tag, closings, insns, r["caches"], r["branches"], loads, stores, load_bytes, store_bytes,
                          merged)
    if not out:
        raise TimingError("the timing profile has no region: the guest closed none, or did not exit normally")
    return out


def parse_sections(text: str) -> list[dict[int, Region]]:
    """The output of a run with section markers → each section's regions, in order (a run without
    section lines is one section). The part after the last marker may hold no region (the guest ended
    with a marker); any other section without one raises TimingError, as :func:`parse_timing` does."""
    chunks: list[list[str]] = [[]]
    expected = 0
    for line in text.splitlines():
        f = line.split()
        if f[:1] == ["section"]:
            if len(f) != 2 or f[1] != str(expected):
                raise TimingError(f"the timing profile's section line {line!r} is not section {expected}")
            expected += 1
            if expected == 1:
                if any(l.strip() for l in chunks[0]):
                    raise TimingError("the timing profile has records before its first section line")
                chunks = []
            chunks.append([])
            continue
        chunks[-1].append(line)
    if expected and len(chunks) > 1 and not any(l.strip() for l in chunks[-1]):
        chunks.pop()  # nothing after the last marker
    return [parse_timing("\n".join(c)) for c in chunks]


# ---------------------------------------------------------------------------------------------
# Building and running (side effects)


def build_timing_plugin(cache: Path) -> Path:
    """The timing plugin's shared object, built and cached as the counter is (its key covers the
    simulated micro-architecture's header too)."""
    try:
        return insn_count.build_plugin(cache, TIMING_PLUGIN_SOURCE, extra=(UARCH_HEADER,))
    except insn_count.CountError as exc:
        raise TimingError(str(exc)) from None


def build_replay_tool(cache: Path) -> Path:
    """:file:`uarch_replay.c` built with gcc (the simulated caches and predictor on a trace; for tests)."""
    try:
        return insn_count.build_plugin(cache, REPLAY_SOURCE, extra=(UARCH_HEADER,), shared=False)
    except insn_count.CountError as exc:
        raise TimingError(str(exc)) from None


def run_timed(counter: insn_count.Counter, plugin: Path, uarch: Uarch, argv: Sequence[str], env: Mapping[str, str],
              cpu: str, timeout: float = 3600.0,
              wrap: Callable[[list[str]], list[str]] | None = None) -> dict[int, Region]:
    """Run the guest program ``argv`` (argv[0] a guest path) under the dynamic qemu with the timing plugin,
    qemu's CPU model ``cpu`` (``edge.qemu_cpu``), in exactly the environment ``env`` (the qemu command line
    passed through ``wrap`` if given); its regions by tag. A non-zero exit or a missing output raises
    TimingError."""
    return parse_timing(_timed_output(counter, plugin, uarch, argv, env, cpu, timeout, wrap))


def run_timed_sections(counter: insn_count.Counter, plugin: Path, uarch: Uarch, argv: Sequence[str],
                       env: Mapping[str, str], cpu: str, timeout: float = 3600.0,
                       wrap: Callable[[list[str]], list[str]] | None = None) -> list[dict[int, Region]]:
    """As :func:`run_timed`, for a guest program that writes sections (the plugin's section marker):
    each section's regions, in order."""
    return parse_sections(_timed_output(counter, plugin, uarch, argv, env, cpu, timeout, wrap))


def _timed_output(counter: insn_count.Counter, plugin: Path, uarch: Uarch, argv: Sequence[str],
                  env: Mapping[str, str], cpu: str, timeout: float,
                  wrap: Callable[[list[str]], list[str]] | None) -> str:
    try:
        qemu = insn_count.check_qemu()
        program = insn_count.guest_file(counter.rootfs, argv[0])
    except insn_count.CountError as exc:
        raise TimingError(str(exc)) from None
    with tempfile.TemporaryDirectory(prefix="edgedrive-timing-") as tmp:
        out = Path(tmp) / "timing.txt"
        plugin_arg = ",".join([str(plugin), f"out={out}", *uarch.plugin_args()])
        cmd = [qemu, "-L", str(counter.prefix), "-cpu", cpu, "-plugin", plugin_arg, "-0", argv[0],
               str(program), *argv[1:]]
        if wrap is not None:
            cmd = wrap(cmd)
        try:
            done = subprocess.run(bound_to_caller(cmd), env=dict(env), capture_output=True, text=True,
                                  timeout=timeout, cwd=tmp)
        except subprocess.TimeoutExpired:
            raise TimingError(f"the timed guest program did not finish in {timeout:.0f} s: {list(argv)}") from None
        if done.returncode != 0:
            raise TimingError(f"the timed guest program exited with {done.returncode}: {list(argv)}\n"
                              f"{done.stderr.strip()[-2000:]}")
        if not out.is_file():
            raise TimingError(f"the timing plugin wrote nothing (was it loaded?): {done.stderr.strip()[-2000:]}")
        return out.read_text()
