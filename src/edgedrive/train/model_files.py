"""The pipeline's own torch files: saved atomically with bytes that depend on their contents only, and
loaded weights-only (nothing in them can execute code) with errors that name the file."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from edgedrive.core import atomic
from edgedrive.core.stage import StageError


def save_checkpoint(data: dict, path: str | Path) -> None:
    """``torch.save`` ``data`` to ``path`` atomically. Through an open file, not a path: given a path,
    torch names the archive's inner folder after it, and the atomic write's temporary name is random, so
    the same weights gave a new file hash (and DVC re-ran every stage downstream) on each run."""
    with atomic.target(path) as tmp, open(tmp, "wb") as f:
        torch.save(data, f)


def load_checkpoint(path: str | Path, expected_format: str, what: str, stage: str) -> dict:
    """The dict saved at ``path`` whose ``format`` is ``expected_format``.

    Missing → FileNotFoundError; unreadable or of another format → StageError; both name the path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path} (run the {stage} stage)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as exc:
        raise StageError(f"{what} unreadable: {path}: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != expected_format:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise StageError(f"{what} {path}: format {found!r}, expected {expected_format!r} (not an edgedrive file?)")
    return data
