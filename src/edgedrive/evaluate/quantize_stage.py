"""The quantize stage as DVC runs it: :func:`edgedrive.deploy.quantize.quantize_stage` given the bundle's
estimated Raspberry Pi 4 time (:class:`edgedrive.pi.bundle_timing.BundleTimer` on the search frames, the
timing model the pi4_timing stage fitted), so that the INT8 search keeps a layer INT8 only where it pays
on the Pi. The deploy part may not import the pi part (the pi part reads bundles); this module joins
them. Side effects: those of the two it joins."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from edgedrive.core.config import Config
from edgedrive.core.source import SRC_DIR
from edgedrive.core.stage import StageError
from edgedrive.deploy import quantize
from edgedrive.deploy.quantize import BundleCosts, FrameSet


def quantize_stage(cfg: Config) -> None:
    """DVC stage ``quantize``."""
    from edgedrive.pi.bundle_timing import BundleTimer, BundleTimingError

    @contextmanager
    def open_cost(frames: FrameSet) -> Iterator[BundleCosts]:
        try:
            with BundleTimer.open(cfg.edge, cfg.edge_cost, Path(cfg.paths.timing_model), SRC_DIR, frames.frames,
                                  frames.nav) as timer:
                yield timer.inference_ms_many
        except BundleTimingError as exc:  # opening the timer, or timing a pass of candidates inside the search
            raise StageError(str(exc)) from None

    quantize.quantize_stage(cfg, open_cost)
