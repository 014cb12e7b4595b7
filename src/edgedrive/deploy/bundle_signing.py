"""``manifest.mac``: what lets an edge node holding the link's key trust a bundle's manifest.

An edge server started with ``--key-file`` takes the models' sha256 from ``--bundle DIR``'s manifest
only when ``DIR/manifest.mac`` (or ``--manifest-mac FILE``) holds that manifest's MAC under the same key
(``edgedrive.edge.auth``): whoever can change the models' folder can change the manifest too. The MAC is
written only after the bundle's files are checked against the manifest, so a signature never vouches
for files that do not match. The MAC is not secret (it is made world-readable, for an edge node that
runs as another user); the key is never printed, only its ``key_id``.
"""

from __future__ import annotations

from pathlib import Path

from edgedrive.core import atomic
from edgedrive.deploy import bundle
from edgedrive.edge import auth
from edgedrive.edge.files import FileTooLarge, NotRegularFile, is_symlink_refusal, read_regular_file
from edgedrive.edge.models import MAX_MANIFEST_BYTES
from edgedrive.core.stage import StageError


def load_signing_key(key_file: str | Path) -> bytes:
    """The key of ``key_file``; StageError naming the file when it is missing, unsafe or malformed."""
    try:
        return auth.load_key(key_file)
    except auth.KeyFileError as exc:
        raise StageError(str(exc)) from None


def write_manifest_mac(directory: str | Path, key: bytes, out: str | Path | None = None) -> Path:
    """Check the bundle's files against its manifest, then write the manifest's MAC under ``key`` to
    ``out`` (default ``directory/manifest.mac``), atomically; StageError when the bundle does not verify.
    Returns the path written."""
    directory = Path(directory)
    manifest_path = directory / bundle.MANIFEST_FILE
    signed = _read_manifest(manifest_path)
    bundle.verify_bundle(directory)
    # what is signed must be what was verified: a manifest rewritten meanwhile is refused
    if _read_manifest(manifest_path) != signed:
        raise StageError(f"bundle manifest {manifest_path} changed while it was being signed")
    out = directory / auth.MANIFEST_MAC if out is None else Path(out)
    with atomic.target(out) as tmp:
        tmp.write_text(auth.manifest_mac(key, signed) + "\n")
        tmp.chmod(0o644)
    return out


def sign_bundle(directory: str | Path, key_file: str | Path, out: str | Path | None = None) -> str:
    """``write_manifest_mac`` with the key of ``key_file``; returns one line saying what was signed, where
    the MAC went and the key's fingerprint (never the key)."""
    key = load_signing_key(key_file)
    written = write_manifest_mac(directory, key, out)
    return (f"signed {Path(directory) / bundle.MANIFEST_FILE} (files match it) with key {auth.key_id(key)}: "
            f"MAC in {written}")


def _read_manifest(path: Path) -> bytes:
    """The manifest's bytes as the edge will read them (a regular file, not followed through a link)."""
    try:
        return read_regular_file(path, MAX_MANIFEST_BYTES)
    except FileNotFoundError:
        raise StageError(f"bundle manifest not found: {path} (run the export / quantize stage)") from None
    except NotRegularFile as exc:
        raise StageError(f"bundle manifest {path} is {exc.kind}") from None
    except FileTooLarge:
        raise StageError(f"bundle manifest {path} is over {MAX_MANIFEST_BYTES} bytes") from None
    except OSError as exc:
        if is_symlink_refusal(exc):
            raise StageError(f"bundle manifest {path} is a symbolic link: refused, the edge would refuse it too "
                             "(sign a copy; with DVC, cache.type copy)") from None
        raise StageError(f"bundle manifest {path}: {exc.strerror}") from None
