"""The team stack for real, on this machine (docker/compose.yaml's topology without a Docker engine): a
PostgreSQL server (Debian's), an ``mlflow server`` on it with proxied artifact storage, and the smoke
pipeline logging to that server through MLFLOW_TRACKING_URI. Checks that the runs, their artifacts and
the registered model versions arrived, and that they live in the server's stores, not the repository.

The pipeline here is a copy of the session's reproduced smoke pipeline (its local store removed) with
two stages forced again: train_vae (a run with an image artifact) and gate (three registered versions,
nested under the gate run). Every stage logs through the same ``tracking`` code, which test_pipeline.py
checks stage by stage against the embedded store."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from conftest import _run, copy_smoke_repo, free_port

pytestmark = pytest.mark.slow

STAGES = ("train_vae", "gate")


def _postgres_bin() -> Path:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/postgres"))
    assert found, "PostgreSQL is not installed (scripts/dev test installs Debian's postgresql)"
    return found[-1].parent


def _psql() -> str:
    return str(_postgres_bin() / "psql") if (_postgres_bin() / "psql").exists() else "psql"


def _wait(check, what: str, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"{what} exited with {proc.returncode}: {proc.stderr.read()[-2000:] if proc.stderr else ''}")
        if check():
            return
        time.sleep(0.5)
    raise AssertionError(f"{what} not up within {timeout:g} s")


@pytest.fixture(scope="module")
def postgres(tmp_path_factory):
    """A PostgreSQL server on a free loopback port with a database ``mlflow``, run as the postgres user
    (the server refuses root); its data in a temporary folder."""
    bindir = _postgres_bin()
    # directly under /tmp: pytest's own temporary folders are root's (0700), which postgres cannot enter
    top = Path(tempfile.mkdtemp(prefix="edgedrive-pg-"))
    data, sock = top / "data", top / "sock"
    data.mkdir()
    sock.mkdir()
    for d in (top, data, sock):
        shutil.chown(d, "postgres", "postgres")
        d.chmod(0o700)
    as_pg = ["runuser", "-u", "postgres", "--"]
    init = _run([*as_pg, str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8"],
                cwd="/", timeout=120)
    assert init.returncode == 0, init.stderr
    port = free_port()
    proc = subprocess.Popen([*as_pg, str(bindir / "postgres"), "-D", str(data), "-p", str(port), "-k", str(sock),
                             "-c", "listen_addresses=127.0.0.1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait(lambda: _run([str(bindir / "pg_isready"), "-h", "127.0.0.1", "-p", str(port)], cwd="/").returncode == 0,
              "PostgreSQL", 60, proc)
        created = _run([_psql(), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-c", "CREATE DATABASE mlflow"],
                       cwd="/")
        assert created.returncode == 0, created.stderr
        yield {"port": port, "uri": f"postgresql+psycopg2://postgres@127.0.0.1:{port}/mlflow"}
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        shutil.rmtree(top, ignore_errors=True)


@pytest.fixture(scope="module")
def mlflow_server(postgres, tmp_path_factory):
    """``mlflow server`` on PostgreSQL with proxied artifacts (--serve-artifacts), as docker/compose.yaml runs it."""
    artifacts = tmp_path_factory.mktemp("mlartifacts")
    port = free_port()
    cmd = [str(Path(sys.executable).parent / "mlflow"), "server", "--backend-store-uri", postgres["uri"],
           "--serve-artifacts", "--artifacts-destination", str(artifacts), "--host", "127.0.0.1", "--port", str(port),
           "--workers", "1"]
    log = tmp_path_factory.mktemp("mlflow-log") / "server.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, text=True, start_new_session=True)

    def healthy() -> bool:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    try:
        _wait(healthy, f"mlflow server (log: {log})", 180, proc)
        yield {"uri": f"http://127.0.0.1:{port}", "artifacts": artifacts, "log": log}
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=30)


def test_smoke_pipeline_logs_runs_artifacts_and_models_to_the_team_server(mlflow_server, postgres, smoke_built, tmp_path):
    import mlflow

    repo = tmp_path / "repo"
    copy_smoke_repo(smoke_built, repo, symlinks=True)
    shutil.rmtree(repo / "mlruns", ignore_errors=True)
    (repo / "mlflow.db").unlink(missing_ok=True)
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_server["uri"]}
    proc = _run([sys.executable, "-m", "dvc", "repro", "-f", "-s", *STAGES], cwd=repo, env=env, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    client = mlflow.MlflowClient(tracking_uri=mlflow_server["uri"])
    experiment = client.get_experiment_by_name("edgedrive")
    assert experiment is not None
    runs = client.search_runs([experiment.experiment_id])
    by_stage = {r.data.tags.get("stage"): r for r in runs if r.data.tags.get("edgedrive.kind") == "stage"}
    assert set(STAGES) <= set(by_stage), sorted(by_stage)
    assert all(by_stage[s].info.status == "FINISHED" for s in STAGES)
    assert by_stage["train_vae"].data.metrics["val_mse_per_pixel"] > 0

    # artifacts go through the server (proxied) into its own storage, and come back through it
    vae_run = by_stage["train_vae"]
    assert vae_run.info.artifact_uri.startswith("mlflow-artifacts:")
    names = {a.path for a in client.list_artifacts(vae_run.info.run_id)}
    assert "vae_reconstructions.png" in names
    got = Path(client.download_artifacts(vae_run.info.run_id, "vae_reconstructions.png", str(tmp_path)))
    assert got.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = list(Path(mlflow_server["artifacts"]).rglob("vae_reconstructions.png"))
    assert len(stored) == 1 and stored[0].read_bytes() == got.read_bytes()

    # the gate registered a version of each precision in the server's registry, each from a run nested
    # under the gate run, its ONNX files in the server's artifact storage
    for precision in ("fp32", "fp16", "int8"):
        versions = client.search_model_versions(f"name = 'edgedrive-{precision}'")
        assert len(versions) == 1
        registration = client.get_run(versions[0].run_id)
        assert registration.data.tags["mlflow.parentRunId"] == by_stage["gate"].info.run_id

    # nothing went to a local store: no SQLite file, no mlruns folder in the repository
    assert not (repo / "mlflow.db").exists() and not (repo / "mlruns").exists()

    # and the runs are rows in PostgreSQL
    psql = _run([_psql(), "-h", "127.0.0.1", "-p", str(postgres["port"]), "-U", "postgres", "-d", "mlflow", "-tAc",
                 "SELECT count(*) FROM runs WHERE lifecycle_stage = 'active'"], cwd="/")
    assert psql.returncode == 0, psql.stderr
    assert int(psql.stdout.strip()) == len(runs)
