"""Frame shards: ``.npz`` files of uint8 frames (+ nav) with a manifest of counts and sha256 per shard.

Readers verify every shard against the manifest and name the file that is missing or corrupt.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgedrive.core import atomic
from edgedrive.core.hashing import sha256_file
from edgedrive.core.stage import StageError

MANIFEST = "manifest.json"


class ShardError(StageError):
    """A shard or the manifest is missing, corrupt, or does not match the manifest."""


@dataclass(frozen=True)
class ShardEntry:
    file: str
    count: int
    sha256: str


def write_shard(directory: Path, index: int, frames: np.ndarray, nav: np.ndarray) -> ShardEntry:
    """Write one compressed shard atomically and return its manifest entry."""
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}")
    if nav.shape != (frames.shape[0], 5):
        raise ValueError(f"nav must be (N, 5), got {nav.shape}")
    name = f"shard-{index:05d}.npz"
    with atomic.target(directory / name, suffix=".npz") as tmp:
        np.savez_compressed(tmp, frames=frames, nav=nav.astype(np.float32))
    return ShardEntry(name, int(frames.shape[0]), sha256_file(directory / name))


def write_manifest(directory: Path, entries: list[ShardEntry], meta: dict) -> None:
    atomic.write_json(
        directory / MANIFEST,
        {
            "total_frames": sum(e.count for e in entries),
            "shards": [e.__dict__ for e in entries],
            **meta,
        },
    )


def read_manifest(directory: Path) -> dict:
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise ShardError(f"manifest not found: {path} (run the collect stage)")
    try:
        manifest = json.loads(path.read_text())
        _ = [(s["file"], int(s["count"]), s["sha256"]) for s in manifest["shards"]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ShardError(f"manifest is corrupt: {path}: {exc}") from None
    return manifest


def checked_file(directory: Path, entry: dict, listed_in: Path, what: str, error: type[Exception]) -> Path:
    """The file an index entry names, present and with the sha256 the index recorded; else ``error``."""
    path = directory / entry["file"]
    if not path.is_file():
        raise error(f"{what} missing: {path} (listed in {listed_in})")
    if sha256_file(path) != entry["sha256"]:
        raise error(f"{what} corrupt: {path}: sha256 differs from {listed_in}")
    return path


def load_frames(directory: str | Path, with_nav: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """All frames of a collect output, each shard checked against the manifest's count and sha256."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    frames, navs = [], []
    for entry in manifest["shards"]:
        path = checked_file(directory, entry, directory / MANIFEST, "shard", ShardError)
        try:
            with np.load(path, allow_pickle=False) as data:
                f, n = data["frames"], data["nav"]
        except Exception as exc:  # zipfile/npz errors come in many types
            raise ShardError(f"shard unreadable: {path}: {exc}") from None
        if f.shape[0] != entry["count"] or f.dtype != np.uint8:
            raise ShardError(f"shard {path}: {f.shape[0]} frames of {f.dtype}, manifest says {entry['count']} uint8")
        frames.append(f)
        navs.append(n)
    if not frames:
        raise ShardError(f"no shards listed in {directory / MANIFEST}")
    all_frames = np.concatenate(frames)
    return (all_frames, np.concatenate(navs)) if with_nav else all_frames
