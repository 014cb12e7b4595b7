"""Progress for long loops: a tqdm bar on a terminal; in a log file, one plain line every few seconds.

A bar redraws itself with carriage returns, which a file keeps as one endless line; so when stderr is
not a terminal (``dvc repro > log``, CI, a stage's captured output) the loop logs ``desc: done/total
unit (rate/s)`` at most every ``every_s`` seconds, and once at the end of a loop that lasted that long."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")
log = logging.getLogger(__name__)


def on_terminal(stream=None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def progress(items: Iterable[T], desc: str, unit: str, total: int | None = None, *, every_s: float = 10.0,
             enabled: bool = True, stream=None, clock=time.monotonic) -> Iterator[T]:
    """Iterate ``items``, showing progress as described above (nothing when ``enabled`` is false)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    if not enabled:
        yield from items
        return
    if on_terminal(stream):
        from tqdm import tqdm

        yield from tqdm(items, desc=desc, unit=unit, total=total, leave=False, mininterval=0.5, file=stream)
        return
    start = last = clock()
    done = logged = 0
    for item in items:
        yield item
        done += 1
        now = clock()
        if now - last >= every_s:
            last, logged = now, done
            log.info("%s", progress_line(desc, unit, done, total, now - start))
    if done != logged and clock() - start >= every_s:  # a short loop stays quiet
        log.info("%s", progress_line(desc, unit, done, total, clock() - start))


def progress_line(desc: str, unit: str, done: int, total: int | None, seconds: float) -> str:
    """``collect: 1,200/4,000 frame (57.1/s)`` (no ``/total`` when it is unknown)."""
    rate = done / seconds if seconds > 0 else float("inf")
    of = f"/{total:,}" if total is not None else ""
    return f"{desc}: {done:,}{of} {unit} ({rate:.1f}/s)"
