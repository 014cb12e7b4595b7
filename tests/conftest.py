"""Shared fixtures: the smoke pipeline reproduced once per test session in a temporary copy."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from edgedrive.core.compose import compose_params

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A loopback TCP port nobody listens on now (bound, then released): for a test's own server, or
    as a closed port to connect to."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(args, cwd, timeout=900, env=None):
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def dvc_env(repo: Path) -> dict[str, str]:
    """The environment of a DVC command in ``repo``: the stages log to that repository's own MLflow store
    (the embedded default), and, when it has its own ``src/``, run that code, the files its dvc.lock
    hashes, rather than the test checkout's copy (the emulated Pi's counted guest then gets that path too)."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    if (Path(repo) / "src" / "edgedrive").is_dir():
        env["PYTHONPATH"] = str(Path(repo) / "src")
    return env


def _dvc(*args, cwd, timeout=900):
    """``dvc ARGS`` in ``cwd``, in that repository's own environment (:func:`dvc_env`). A ``repro`` is not
    retried: a count that edge_count refuses is a failure (the cause of the refusals of 2026-12-16/17,
    onnxruntime's telemetry, is off in the guest: docs/reproducibility.md, "Telemetry")."""
    return _run([sys.executable, "-m", "dvc", *args], cwd=cwd, timeout=timeout, env=dvc_env(cwd))


@pytest.fixture
def gcc_compiles(tmp_path, monkeypatch):
    """The real gcc behind a wrapper first on PATH that records every call: returns a function giving the
    argument lines of the calls since that compiled something (``-o``; a ``gcc --version`` is not one),
    for the build caches' tests (a cached build compiles nothing)."""
    real = shutil.which("gcc")
    if real is None:
        pytest.skip("gcc is not installed (scripts/dev installs it)")
    wrapper_dir = tmp_path / "gcc-wrapper"
    wrapper_dir.mkdir()
    log = wrapper_dir / "calls.log"
    (wrapper_dir / "gcc").write_text(f'#!/bin/sh\nprintf "%s\\n" "$*" >> {shlex.quote(str(log))}\n'
                                     f'exec {shlex.quote(real)} "$@"\n')
    (wrapper_dir / "gcc").chmod(0o755)
    monkeypatch.setenv("PATH", f"{wrapper_dir}{os.pathsep}{os.environ['PATH']}")

    def compiles() -> list[str]:
        calls = log.read_text().splitlines() if log.exists() else []
        return [c for c in calls if "-o" in c.split()]

    return compiles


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
    (repo / "data").mkdir()
    shutil.copy(ROOT / "data" / "pi4_published.yaml", repo / "data")  # pi4_timing's published measurements
    (repo / "seeds").mkdir()
    shutil.copy(ROOT / "seeds" / "dvc.yaml", repo / "seeds" / "dvc.yaml")  # the seed study's pipeline
    (repo / "params.yaml").write_text(yaml.safe_dump(compose_params(["experiment=smoke"]), sort_keys=False))
    assert _run(["git", "init", "-q"], cwd=repo).returncode == 0
    assert _dvc("init", "-q", cwd=repo).returncode == 0
    return repo


def _shared_root(tmp_path_factory) -> Path:
    """The folder all test processes of this session share: under pytest-xdist each worker's basetemp
    is popen-gwN inside it; without xdist, the basetemp itself."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def _flock(path: Path, mode: int):
    with open(path, "a+") as fh:
        fcntl.flock(fh, mode)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def smoke_built(tmp_path_factory) -> Path:
    """The smoke pipeline, reproduced once per test session for every test process: the first process
    to ask builds it under a file lock, the other waits and shares it (a failed build is recorded, so the
    other fails at once with the same message instead of building again). What this returns is a copy
    taken as the build finished, which no test runs DVC or a stage in: the tests that read it or copy it
    (:func:`copy_smoke_repo`) take this fixture and run in either process, at any time, without waiting
    for the tests that change the repository (``smoke_repo``, the built one itself)."""
    root = _shared_root(tmp_path_factory)
    repo, snapshot = root / "smoke-repo", root / "smoke-built"
    done, failed = root / "smoke-repo.done", root / "smoke-repo.failed"
    with _flock(root / "smoke-repo.build.lock", fcntl.LOCK_EX):
        if failed.exists():
            raise AssertionError(failed.read_text())
        if not done.exists():
            shutil.rmtree(repo, ignore_errors=True)
            shutil.rmtree(snapshot, ignore_errors=True)
            make_smoke_repo(repo)
            # 40 min: on a machine's first run, edge_eval also builds the emulated Pi's root filesystem
            # (packages installed under qemu), beside the edge image's build in the other test process;
            # 15 min was exceeded that way on a fresh machine (CI of 2f9c87d, 2026-12-17)
            proc = _dvc("repro", cwd=repo, timeout=2400)
            if proc.returncode != 0:
                failed.write_text("the smoke pipeline failed:\n" + proc.stdout[-3000:] + proc.stderr[-3000:])
                raise AssertionError(failed.read_text())
            shutil.copytree(repo, snapshot)  # 16 MB (2026-12-25): the readers' copy, before any test runs in repo
            done.touch()
    return snapshot


@pytest.fixture(scope="session")
def smoke_repo(smoke_built) -> Path:
    """The reproduced smoke pipeline itself, for tests that run DVC or a stage inside it: they run in one
    process, one after another (pytest_collection_modifyitems). The readers have their own copy
    (``smoke_built``), so nothing they see changes while these run. Its MLflow store's artifact folder is
    its own ``mlruns/`` (the copy's store names that folder too: MLflow records it absolute)."""
    return smoke_built.parent / "smoke-repo"


def copy_smoke_repo(built: Path, dest: Path, **copytree_args) -> Path:
    """A private copy of the reproduced smoke pipeline (``smoke_built``)."""
    shutil.copytree(built, dest, **copytree_args)
    return dest


def _committable(folder: str, names: list[str]) -> list[str]:
    """copytree's ignore for a committed copy: no local MLflow store, no checkpoints or bytecode, and at
    the top no seed study (seeds/, its own dvc.yaml, is test_seeds.py's, run or not yet)."""
    skip = [n for n in names if n in ("mlflow.db", "mlruns", "mlartifacts", "checkpoints", "__pycache__")]
    at_top = (Path(folder) / ".dvc").is_dir()
    return skip + ([n for n in names if n == "seeds"] if at_top else [])


def git(args, cwd) -> str:
    proc = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def committed_smoke_copy(built: Path, dest: Path) -> Path:
    """A copy of the reproduced smoke pipeline as a team would hold it: its main pipeline, outputs in DVC's
    cache, everything else committed to git (one commit)."""
    copy_smoke_repo(built, dest, ignore=_committable)
    with open(dest / ".gitignore", "a") as fh:  # beside the entries DVC wrote for its outputs
        fh.write("__pycache__/\n/mlflow.db\n/mlruns/\n/mlartifacts/\n/checkpoints/\n/gate-artifacts/\n")
    git(["add", "-A"], dest)
    git(["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "smoke"], dest)
    return dest


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (scripts/dev test runs two processes, --dist loadgroup), every test that runs DVC
    or a stage inside the reproduced smoke pipeline (``smoke_repo``) runs in the same process, one after
    another; the tests that read it or copy it (``smoke_built``) go to either process."""
    for item in items:
        if "smoke_repo" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("smoke_pipeline"))
    # that process starts on the pipeline at once (it builds it), the other on the tests that need no
    # pipeline, and the readers come last, when it is built: no process waits idle on the build (xdist
    # keeps this order with --no-loadscope-reorder, which scripts/dev passes; by default it hands out the
    # biggest groups first, the registry's among them)
    def order(item) -> int:
        names = getattr(item, "fixturenames", ())
        return 0 if "smoke_repo" in names else 2 if "smoke_built" in names else 1

    items.sort(key=order)


def pytest_configure(config):
    """Print the 40 slowest tests on every run, CI's included (unless asked otherwise with --durations), so
    the test budget is watched where it is spent. Here, not in pyproject.toml: that file is part of the
    pipeline image's dependency layer, and a change to it reinstalls every dependency in that image."""
    if config.option.durations is None:
        config.option.durations = 40
