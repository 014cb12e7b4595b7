"""The model bundle: what the edge node runs, one directory per precision.

``{paths.onnx}/{precision}/`` holds ``encoder.onnx`` (uint8 pixels [N, H, W, 3] → float32 latent mean
[N, latent_dim]; the /255 and NHWC→NCHW are inside), ``actor.onnx`` (float32 latent [N, latent_dim] and
nav [N, 5] → float32 action mean [N, 2]; the latent clip and nav scaling are inside) and
``manifest.json`` (format, precision, sha256 and size of each file, shapes, evaluation σ, and the
sha256 of the torch files it came from).

Standard library and numpy only (no torch, no onnx), so any stage can read and check a bundle cheaply.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from edgedrive.core import atomic
from edgedrive.core.hashing import sha256_file
from edgedrive.core.config import PRECISIONS
from edgedrive.core.stage import StageError

FORMAT = "edgedrive.bundle/1"
ENCODER_FILE = "encoder.onnx"
ACTOR_FILE = "actor.onnx"
MANIFEST_FILE = "manifest.json"
FILES = (ENCODER_FILE, ACTOR_FILE)

ENCODER_INPUT = "pixels"
"""uint8 [N, H, W, 3]"""
ENCODER_OUTPUT = "latent"
"""float32 [N, latent_dim]"""
ACTOR_INPUTS = ("latent", "nav")
"""float32 [N, latent_dim] and float32 [N, nav_dim]"""
ACTOR_OUTPUT = "mean"
"""float32 [N, 2]"""
NAV_DIM = 5

_KEYS = ("format", "precision", "files", "latent_dim", "image_shape", "nav_dim", "eval_sigma", "source")


def bundle_dir(onnx_root: str | Path, precision: str) -> Path:
    """``{onnx_root}/{precision}``; an unknown precision is a StageError."""
    if precision not in PRECISIONS:
        raise StageError(f"unknown precision {precision!r}, expected one of {', '.join(PRECISIONS)}")
    return Path(onnx_root) / precision


def file_entry(path: Path) -> dict[str, Any]:
    """The manifest's record of one file: sha256 and size in bytes."""
    path = Path(path)
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def write_manifest(
    directory: str | Path,
    precision: str,
    latent_dim: int,
    image_shape: list[int],
    eval_sigma: float,
    source: dict[str, str],
) -> dict[str, Any]:
    """Hash the bundle's model files and write its manifest.json (and make the bundle world-readable);
    return the manifest."""
    directory = Path(directory)
    bundle_dir(directory, precision)  # validates the precision
    missing = [name for name in FILES if not (directory / name).is_file()]
    if missing:
        raise StageError(f"bundle {directory}: {', '.join(missing)} missing, cannot write the manifest")
    manifest = {
        "format": FORMAT,
        "precision": precision,
        "files": {name: file_entry(directory / name) for name in FILES},
        "latent_dim": int(latent_dim),
        "image_shape": [int(v) for v in image_shape],
        "nav_dim": NAV_DIM,
        "eval_sigma": float(eval_sigma),
        "source": {"vae_sha256": source["vae_sha256"], "policy_sha256": source["policy_sha256"]},
    }
    atomic.write_json(directory / MANIFEST_FILE, manifest)
    # temporary files and directories are created owner-only; the edge node may read the bundle as
    # another user (inside the emulated Pi or a container), so it is made world-readable
    for path in (directory / MANIFEST_FILE, *(directory / name for name in FILES)):
        path.chmod(0o644)
    directory.chmod(0o755)
    return manifest


def read_bundle(directory: str | Path) -> dict[str, Any]:
    """The bundle's manifest (format and keys checked, files not hashed: see :func:`verify_bundle`)."""
    path = Path(directory) / MANIFEST_FILE
    if not path.is_file():
        raise StageError(f"bundle manifest not found: {path} (run the export / quantize stage)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StageError(f"bundle manifest is corrupt: {path}: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise StageError(f"bundle manifest {path}: format {found!r}, expected {FORMAT!r}")
    missing = [key for key in _KEYS if key not in manifest]
    files = manifest.get("files")
    if missing or not isinstance(files, dict) or set(files) != set(FILES):
        raise StageError(f"bundle manifest {path}: missing keys {missing} or files not {list(FILES)}")
    if manifest["precision"] not in PRECISIONS:
        raise StageError(f"bundle manifest {path}: unknown precision {manifest['precision']!r}")
    return manifest


def verify_bundle(directory: str | Path) -> dict[str, Any]:
    """Read the manifest and recompute every file's sha256 and size; StageError naming the file that is
    missing or differs. Returns the manifest."""
    directory = Path(directory)
    manifest = read_bundle(directory)
    for name, expected in manifest["files"].items():
        path = directory / name
        if not path.is_file():
            raise StageError(f"bundle file missing: {path} (listed in {directory / MANIFEST_FILE})")
        actual = file_entry(path)
        if actual["bytes"] != expected.get("bytes") or actual["sha256"] != expected.get("sha256"):
            raise StageError(f"bundle file corrupt: {path}: sha256/size differ from {directory / MANIFEST_FILE}")
    return manifest
