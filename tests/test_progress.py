"""Progress bars only on a terminal; a log file gets a plain line every few seconds."""

from __future__ import annotations

import io
import logging

from edgedrive.core.progress import progress, progress_line


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _clock(step: float):
    t = [0.0]

    def now() -> float:
        t[0] += step
        return t[0]
    return now


def test_a_file_gets_one_line_per_interval_and_no_carriage_returns(caplog) -> None:
    stream = io.StringIO()
    with caplog.at_level(logging.INFO, logger="edgedrive.core.progress"):
        items = list(progress(range(100), "collect", "frame", every_s=10.0, stream=stream, clock=_clock(1.0)))
    assert items == list(range(100))
    assert stream.getvalue() == ""  # nothing drawn on the stream itself
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 10  # one per 10 simulated seconds over 100, the last one at the end
    assert lines[0] == "collect: 10/100 frame (1.0/s)"
    assert all("\r" not in line for line in lines)


def test_a_short_loop_logs_nothing(caplog) -> None:
    with caplog.at_level(logging.INFO, logger="edgedrive.core.progress"):
        assert list(progress([1, 2, 3], "val", "batch", stream=io.StringIO(), clock=_clock(0.1))) == [1, 2, 3]
    assert caplog.records == []


def test_a_terminal_gets_a_bar(caplog) -> None:
    tty = _Tty()
    with caplog.at_level(logging.INFO, logger="edgedrive.core.progress"):
        assert list(progress(range(5), "train", "batch", stream=tty)) == list(range(5))
    assert "train" in tty.getvalue() and "\r" in tty.getvalue()
    assert caplog.records == []


def test_disabled_progress_is_silent_everywhere(caplog) -> None:
    tty = _Tty()
    with caplog.at_level(logging.INFO, logger="edgedrive.core.progress"):
        assert list(progress(range(5), "x", "y", enabled=False, stream=tty, clock=_clock(100.0))) == list(range(5))
    assert tty.getvalue() == "" and caplog.records == []


def test_progress_line_without_a_total() -> None:
    assert progress_line("collect", "frame", 1200, None, 10.0) == "collect: 1,200 frame (120.0/s)"
    assert progress_line("collect", "frame", 1200, 4000, 10.0) == "collect: 1,200/4,000 frame (120.0/s)"
