"""Shared fixtures: the smoke pipeline reproduced once per test session in a temporary copy."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from edgedrive.core.compose import compose_params

ROOT = Path(__file__).resolve().parents[1]


def _run(args, cwd, timeout=900, env=None):
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def _dvc(*args, cwd):
    """DVC in ``cwd`` with the stages logging to that repository's own store (the embedded default)."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    return _run([sys.executable, "-m", "dvc", *args], cwd=cwd, env=env)


@pytest.fixture(autouse=True)
def _restore_tracking_uri():
    """MLflow 3's ``mlflow.set_tracking_uri`` also sets MLFLOW_TRACKING_URI in ``os.environ``: a test that
    calls it in-process (a stage or benchmark run in the test's process) would point every later
    subprocess at its temporary store. Put the variable back as it was after every test."""
    before = os.environ.get("MLFLOW_TRACKING_URI")
    yield
    if before is None:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    else:
        os.environ["MLFLOW_TRACKING_URI"] = before


def make_smoke_repo(repo: Path) -> Path:
    """A copy of the project's pipeline files in ``repo`` with params.yaml composed for experiment=smoke,
    git and DVC initialised, not yet reproduced."""
    repo.mkdir(parents=True, exist_ok=True)
    for name in ("dvc.yaml", ".dvcignore", "pipeline", "conf", "docker"):
        src = ROOT / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, repo / name)
    shutil.copytree(ROOT / "src", repo / "src")  # stage deps (code) are paths inside the repo
    (repo / "seeds").mkdir()
    shutil.copy(ROOT / "seeds" / "dvc.yaml", repo / "seeds" / "dvc.yaml")  # the seed study's pipeline
    (repo / "params.yaml").write_text(yaml.safe_dump(compose_params(["experiment=smoke"]), sort_keys=False))
    assert _run(["git", "init", "-q"], cwd=repo).returncode == 0
    assert _dvc("init", "-q", cwd=repo).returncode == 0
    return repo


@pytest.fixture(scope="session")
def smoke_repo(tmp_path_factory) -> Path:
    """A copy of the project's pipeline files with params.yaml composed for experiment=smoke, reproduced."""
    repo = make_smoke_repo(tmp_path_factory.mktemp("smoke-repo"))
    # 40 min: on a machine's first run, edge_eval also builds the emulated Pi's root filesystem (packages
    # installed under qemu), beside the edge image's build in the other test process; 15 min was
    # exceeded that way on a fresh machine (CI of 2f9c87d, 2026-12-17)
    proc = _run([sys.executable, "-m", "dvc", "repro"], cwd=repo, timeout=2400,
                env={k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return repo


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (scripts/dev test runs two processes, --dist loadgroup), every test that uses the
    reproduced smoke pipeline runs in the same process: the pipeline is reproduced once, and no two
    tests run DVC in that one repository at the same time."""
    for item in items:
        if "smoke_repo" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("smoke_pipeline"))


def pytest_configure(config):
    """Print the 40 slowest tests on every run, CI's included (unless asked otherwise with --durations), so
    the test budget is watched where it is spent. Here, not in pyproject.toml: that file is part of the
    pipeline image's dependency layer, and a change to it reinstalls every dependency in that image."""
    if config.option.durations is None:
        config.option.durations = 40
