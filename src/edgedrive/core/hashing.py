"""sha256 of a file, streamed: the hash every manifest records (frame shards, bundles, the dataset).

The edge package has its own (edge/models.py): it ships to the Pi alone, with nothing of core/."""

from __future__ import annotations

import hashlib
from pathlib import Path


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()
