"""The common shell of a DVC stage entry point: load params.yaml, run, turn known failures into a clear
message and a non-zero exit."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from pathlib import Path

from edgedrive.core.config import Config, ConfigError, load


class StageError(RuntimeError):
    """A stage cannot proceed: a missing input, a bad model file, a failed gate."""


KNOWN_ERRORS = (ConfigError, StageError, FileNotFoundError)


def stage_main(stage: str, run: Callable[[Config], None], params: str | Path = "params.yaml") -> int:
    """Run one stage; return the process exit code (0 ok, 1 known failure, 2 bad config)."""
    logging.basicConfig(level=logging.INFO, format=f"[{stage}] %(levelname)s %(message)s")
    try:
        cfg = load(params)
    except ConfigError as exc:
        print(f"[{stage}] error: {exc}", file=sys.stderr)
        return 2
    try:
        run(cfg)
    except KNOWN_ERRORS as exc:
        print(f"[{stage}] error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"[{stage}] interrupted: no output was written", file=sys.stderr)
        return 130
    return 0
