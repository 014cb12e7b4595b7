"""Same params and seed, same bytes: collect, train_vae and train_ppo (two collector worker processes)
run again in fresh processes in another directory write exactly the files the smoke `dvc repro` wrote,
so their DVC hashes, and everything downstream, are the same from any clone."""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import pytest
import yaml

from conftest import _run
from edgedrive.train.ppo_setup import COLLECTOR_SEED_OFFSET, collector_seed

pytestmark = pytest.mark.slow

STAGES = ("collect", "train_vae", "train_ppo")
OUTPUTS = ("data/frames", "models/vae.pt", "models/policy.pt")
"""The stages' cached outputs (dvc.yaml `outs`); their metrics carry wall-clock timings and are not compared."""


def digests(root: Path, rel: str) -> dict[str, str]:
    """sha256 of every file under ``root/rel`` (a file or a directory), by path relative to ``root``."""
    base = root / rel
    files = sorted(p for p in base.rglob("*") if p.is_file()) if base.is_dir() else [base]
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def test_training_stages_reproduce_byte_for_byte(smoke_built, tmp_path):
    params = yaml.safe_load((smoke_built / "params.yaml").read_text())
    assert params["ppo"]["num_workers"] == 2  # the multiprocess collector, as on the default config
    again = tmp_path / "again"
    again.mkdir()
    for name in ("pipeline", "src", "conf", "params.yaml"):
        src = smoke_built / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, again / name)
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{again / 'mlflow.db'}"}
    for stage in STAGES:
        proc = _run([sys.executable, f"pipeline/{stage}.py"], cwd=again, env=env)
        assert proc.returncode == 0, stage + ": " + proc.stderr[-3000:]
    for rel in OUTPUTS:
        first, second = digests(smoke_built, rel), digests(again, rel)
        assert first and first == second, rel


def test_collector_seed_known_answers():
    assert collector_seed(0, 0) == COLLECTOR_SEED_OFFSET
    assert collector_seed(7, 0) == 7 + COLLECTOR_SEED_OFFSET
    resumed = collector_seed(0, 5)
    assert resumed == collector_seed(0, 5)  # a pure function: the same resumption, the same seed
    assert len({collector_seed(0, 0), resumed, collector_seed(0, 10), collector_seed(1, 5)}) == 4
    with pytest.raises(ValueError, match="iteration"):
        collector_seed(0, -1)
