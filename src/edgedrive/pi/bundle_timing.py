"""A bundle's estimated Raspberry Pi 4 time, from the emulated guest: the timing plugin follows the
bundle's encoder and actor calls (:mod:`edgedrive.pi.timed_runs`), llvm-mca prices their hottest blocks,
and the timing model the pi4_timing stage fitted (``paths.timing_model``) turns them into milliseconds
with its band (:mod:`edgedrive.pi.pi4_estimate`).

One home for that chain: the edge_count stage estimates every precision's bundle with it, the quantize
stage every candidate INT8 bundle of its search. Side effects: guest processes under qemu, llvm-mca
processes, a temporary inputs file; it reads the timing model's file and nothing else of the repository.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgedrive.core.config import EdgeConfig, EdgeCostConfig
from edgedrive.pi import insn_count, pi4_estimate, timed_runs
from edgedrive.pi.block_pricing import BlockPricer, PricingError, Target
from edgedrive.pi.pi4_timing import TimingParams
from edgedrive.pi.timing_profile import TimingError, Uarch, build_timing_plugin


class BundleTimingError(RuntimeError):
    """The timing model's file, the guest or llvm-mca could not give an estimate."""


@dataclass(frozen=True)
class TimingModel:
    """What the pi4_timing stage wrote: the fitted parameters, the band, the held-out error."""

    params: TimingParams
    band: dict
    held_out: dict

    @classmethod
    def read(cls, path: Path) -> TimingModel:
        path = Path(path)
        try:
            result = json.loads(path.read_text())
            return cls(TimingParams(**result["params"]), result["band"], result["errors"]["held_out"])
        except FileNotFoundError:
            raise BundleTimingError(f"{path} is missing: the pi4_timing stage fits the timing model "
                                    "(dvc repro pi4_timing)") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise BundleTimingError(f"{path} is not a pi4_timing result: {exc}") from None


@dataclass(frozen=True)
class BundleTimer:
    """Estimates bundles on one set of input frames (``cost.timing_frames`` of them, evenly spread)."""

    guest: timed_runs.TimedGuest
    pricer: BlockPricer
    model: TimingModel
    cost: EdgeCostConfig
    inputs: Path

    @classmethod
    @contextmanager
    def open(cls, edge: EdgeConfig, cost: EdgeCostConfig, timing_model: Path, src: Path, pixels: np.ndarray,
             nav: np.ndarray) -> Iterator[BundleTimer]:
        """A timer on ``pixels`` / ``nav`` (the frames the caller may use: the evaluation dataset's for
        edge_count, the search frames for quantize); the emulated Pi's root filesystem built if missing."""
        from edgedrive.pi.rootfs import cache_root

        model = TimingModel.read(timing_model)
        try:
            counter = insn_count.setup_counter(edge, src)
            guest = timed_runs.TimedGuest(counter, build_timing_plugin(cache_root()), Uarch.from_config(cost.pi4),
                                          edge.qemu_cpu, src)
            pricer = BlockPricer(Target(cost.pi4.mcpu, cost.pi4.mattr, cost.model.iterations))
        except (insn_count.CountError, TimingError, PricingError) as exc:
            raise BundleTimingError(f"the timing plugin cannot run: {exc}") from None
        with tempfile.TemporaryDirectory(prefix="edgedrive-timer-") as tmp:
            inputs = insn_count.write_inputs(Path(tmp) / "timed.npz", pixels, nav, cost.timing_frames)
            yield cls(guest, pricer, model, cost, inputs)

    def estimate(self, bundle: Path) -> dict:
        """``bundle``'s estimate per model (``encoder``, ``actor``) and per inference (both in a row):
        milliseconds with the band, cycles, the terms and the activity (:func:`pi4_estimate.bundle_estimate`)."""
        try:
            regions = timed_runs.time_bundle(self.guest, Path(bundle), self.inputs, self.cost.timing_frames)
            return self._estimate(regions)
        except (TimingError, PricingError, ValueError) as exc:
            raise BundleTimingError(f"timing the bundle in {bundle} failed: {exc}") from None

    def estimate_many(self, bundles: list[Path]) -> list[dict]:
        """Each bundle's estimate as :meth:`estimate` gives it, all timed in one guest process
        (:func:`timed_runs.time_bundles`): many candidates for the price of one process start."""
        try:
            timed = timed_runs.time_bundles(self.guest, [Path(b) for b in bundles], self.inputs, self.cost.timing_frames)
            return [self._estimate(regions) for regions in timed]
        except (TimingError, PricingError, ValueError) as exc:
            raise BundleTimingError(f"timing {len(bundles)} bundles in one guest failed: {exc}") from None

    def _estimate(self, regions: dict) -> dict:
        """One bundle's timed regions (encoder, actor) priced by llvm-mca and turned into its estimate."""
        activities = {name: timed_runs.price_region(r, self.pricer, self.cost.model.coverage)
                      for name, r in regions.items()}
        return pi4_estimate.bundle_estimate(activities, self.model.params, self.model.band, self.cost.pi4.clock_ghz)

    def inference_ms_many(self, bundles: list[Path]) -> list[float]:
        """:meth:`inference_ms` of each bundle, all in one guest process."""
        return [float(e["inference"]["ms"]["estimate"]) for e in self.estimate_many(bundles)]

    def inference_ms(self, bundle: Path) -> float:
        """The estimate of one inference (encoder + actor), in estimated Pi 4 milliseconds."""
        return float(self.estimate(bundle)["inference"]["ms"]["estimate"])
