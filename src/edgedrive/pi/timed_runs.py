"""Guest programs under the timing plugin: a bundle's encoder and actor calls (:mod:`edgedrive.pi.insn_guest`)
and an ncnn model as benchncnn runs it (:mod:`edgedrive.pi.ncnn_guest`), each in a fixed environment with
the host's address-space randomisation off, so that the same program sees the same addresses and the
simulated caches count the same misses run after run; then each region priced and turned into the
timing model's :class:`~edgedrive.pi.pi4_timing.Activity`.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from edgedrive.pi import insn_count
from edgedrive.pi.block_pricing import BlockPricer
from edgedrive.pi.pi4_timing import Activity, activity, hot_blocks
from edgedrive.pi.timing_profile import Region, TimingError, Uarch, run_timed, run_timed_sections

NCNN_WARMUP_TAG, NCNN_RUN_TAG = 2, 3  # ncnn_guest.py's tags
LINK_REGIONS = {"receive": 4, "reply": 5}  # link_guest.py's
BUNDLE_REGIONS = insn_count.REGIONS   # insn_guest.py's: encoder 0, actor 1


@dataclass(frozen=True)
class TimedGuest:
    """What a timed run needs: the counter's guest (prefix, rootfs), the timing plugin, the simulated
    micro-architecture, qemu's CPU model and the checkout's sources."""

    counter: insn_count.Counter
    plugin: Path
    uarch: Uarch
    cpu: str
    src: Path


def no_aslr(argv: list[str]) -> list[str]:
    """``argv`` run with the host's address-space randomisation off (util-linux ``setarch -R``): qemu-user
    maps the guest where the host's mmap puts it, and randomised addresses would move cache conflicts
    from run to run."""
    setarch = shutil.which("setarch")
    if setarch is None:
        raise TimingError("setarch not found (util-linux): timed guests run without address randomisation")
    return [setarch, "-R", *argv]


def price_region(region: Region, pricer: BlockPricer, coverage: float) -> Activity:
    """A region's activity per call, its hottest blocks (``coverage`` of its instructions) priced."""
    hot = region.blocks[: hot_blocks(region.blocks, coverage)]
    return activity(region, pricer.price([b.code for b in hot]))


def time_bundle(guest: TimedGuest, bundle: Path, inputs: Path, frames: int) -> dict[str, Region]:
    """A bundle's encoder and actor regions over ``frames`` calls each (after insn_guest.py's warm-up)."""
    from edgedrive.deploy.bundle import verify_bundle

    verify_bundle(bundle)
    argv = insn_count.guest_argv(bundle, inputs, guest.src, frames)
    regions = _run(guest, argv, insn_count.guest_env(guest.src))
    missing = [name for name, tag in BUNDLE_REGIONS.items() if tag not in regions]
    if missing:
        raise TimingError(f"the timed bundle {bundle} recorded no {', '.join(missing)} region")
    return {name: regions[tag] for name, tag in BUNDLE_REGIONS.items()}


def time_bundles(guest: TimedGuest, bundles: list[Path], inputs: Path, frames: int) -> list[dict[str, Region]]:
    """Each bundle's encoder and actor regions, all timed in one guest process (insn_guest.py --bundles:
    one section a bundle, the caches and the predictor carried from one to the next, each bundle's own
    warm-up before its frames). The first bundle runs once more ahead of the list, its section dropped:
    a process's first bundle finds Python's and onnxruntime's own paths colder than the rest do (1.5 %
    more instructions on a trivial model), and no candidate should pay for its place. A bundle's figures
    may differ slightly from its own process's (its arrays land at other addresses); the same list in
    the same order repeats."""
    from edgedrive.deploy.bundle import verify_bundle
    from edgedrive.pi.insn_guest import DEFAULT_WARMUP
    from edgedrive.pi.rootfs import GUEST_PYTHON

    if not bundles:
        return []
    for b in bundles:
        verify_bundle(b)
    argv = [GUEST_PYTHON, str(Path(guest.src).resolve() / "edgedrive" / "pi" / "insn_guest.py"), "--bundles",
            str(Path(inputs).resolve()), str(frames), str(DEFAULT_WARMUP),
            *(str(Path(b).resolve()) for b in [bundles[0], *bundles])]
    sections = run_timed_sections(guest.counter, guest.plugin, guest.uarch, argv, insn_count.guest_env(guest.src),
                                  guest.cpu, wrap=no_aslr)
    if len(sections) != len(bundles) + 1:
        raise TimingError(f"{len(bundles)} bundles (and a primer) timed in one guest wrote {len(sections)} sections")
    sections = sections[1:]
    out = []
    for b, regions in zip(bundles, sections):
        missing = [name for name, tag in BUNDLE_REGIONS.items() if tag not in regions]
        if missing:
            raise TimingError(f"the timed bundle {b} recorded no {', '.join(missing)} region")
        out.append({name: regions[tag] for name, tag in BUNDLE_REGIONS.items()})
    return out


def ncnn_argv(src: Path, param: Path, shape: tuple[int, int, int], warmup: int, runs: int) -> list[str]:
    from edgedrive.pi.rootfs import GUEST_PYTHON

    w, h, c = shape
    return [GUEST_PYTHON, str(Path(src).resolve() / "edgedrive" / "pi" / "ncnn_guest.py"), str(Path(param).resolve()),
            str(w), str(h), str(c), str(warmup), str(runs)]


def ncnn_env(src: Path, runtimes: Path) -> dict[str, str]:
    """The counter's fixed guest environment with the reference runtimes first on the path and OpenMP
    held to one thread."""
    env = insn_count.guest_env(src)
    return {**env, "PYTHONPATH": f"{Path(runtimes).resolve()}:{env['PYTHONPATH']}", "OMP_NUM_THREADS": "1"}


def time_ncnn(guest: TimedGuest, runtimes: Path, param: Path, shape: tuple[int, int, int], warmup: int,
              runs: int) -> Region:
    """The timed inferences' region of an ncnn ``.param`` (empty weights) run as benchncnn runs it."""
    regions = _run(guest, ncnn_argv(guest.src, param, shape, warmup, runs), ncnn_env(guest.src, runtimes))
    if NCNN_RUN_TAG not in regions or regions[NCNN_RUN_TAG].closings != runs:
        raise TimingError(f"the ncnn guest of {param.name} closed {regions.get(NCNN_RUN_TAG) and regions[NCNN_RUN_TAG].closings} "
                          f"timed regions, not {runs}")
    return regions[NCNN_RUN_TAG]


def link_argv(src: Path, image_shape: tuple[int, int], nav_dim: int, frames: int) -> list[str]:
    from edgedrive.pi.rootfs import GUEST_PYTHON

    h, w = image_shape
    return [GUEST_PYTHON, str(Path(src).resolve() / "edgedrive" / "pi" / "link_guest.py"), str(h), str(w), str(nav_dim),
            str(frames)]


def time_link(guest: TimedGuest, image_shape: tuple[int, int], nav_dim: int, frames: int) -> dict[str, Region]:
    """The edge server's receive and reply regions for ``frames`` observations of this size."""
    regions = _run(guest, link_argv(guest.src, image_shape, nav_dim, frames), insn_count.guest_env(guest.src))
    missing = [name for name, tag in LINK_REGIONS.items() if tag not in regions or regions[tag].closings != frames]
    if missing:
        raise TimingError(f"the link guest recorded no complete {', '.join(missing)} region")
    return {name: regions[tag] for name, tag in LINK_REGIONS.items()}


def _run(guest: TimedGuest, argv: list[str], env: Mapping[str, str]) -> dict[int, Region]:
    return run_timed(guest.counter, guest.plugin, guest.uarch, argv, env, guest.cpu, wrap=no_aslr)
