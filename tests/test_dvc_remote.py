"""The team's DVC remote and CI's gate job (edgedrive.team), against a real remote server.

The remote is a WebDAV server (wsgidav under cheroot, ``python -m edgedrive.team.webdav_remote``) that
DVC talks to over HTTP with its dvc-webdav plugin: the server the repository's remote "local" names. The
team stack's MinIO does not run here (no S3 server installs on this machine); what is checked of remote
"team" is where its requests go.

The slow tests start from the session's reproduced smoke pipeline: it is committed, pushed, cloned
fresh, pulled, and gated by the CI job's own code (``python -m edgedrive ci-gate``), then gated again
after a deliberately worse quantization recipe."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
import yaml

from conftest import committed_smoke_copy, dvc_env, free_port, git
from edgedrive.team import ci_gate, webdav_remote

ROOT = Path(__file__).resolve().parents[1]
PASSWORD = "remote-test-password"


# --- the job's pure parts --------------------------------------------------------------------------------

DVC_OUTPUT = """\
'data/frames.dvc' didn't change, skipping
Stage 'collect' didn't change, skipping
Running stage 'quantize':
> python pipeline/quantize.py
Stage 'edge_eval' is cached - skipping run, checking out outputs
Running stage 'gate':
> python pipeline/gate.py
ERROR: failed to reproduce 'gate': failed to run: python pipeline/gate.py, exited with 1
"""


def test_the_files_moved_are_read_from_dvcs_summary_line():
    assert ci_gate.files_transferred("52 files pushed\n") == 52
    assert ci_gate.files_transferred("A       models/\n1 file fetched and 3 files added\n") == 1
    assert ci_gate.files_transferred("Everything is up to date.\n") == 0
    assert ci_gate.files_transferred("2 files added\n") == 0  # a checkout from the cache moves nothing


def test_the_stages_run_and_the_failed_one_are_read_from_dvcs_output():
    assert ci_gate.stages_run(DVC_OUTPUT) == ["quantize", "gate"]
    assert ci_gate.failed_stage(DVC_OUTPUT) == "gate"
    assert ci_gate.stages_restored(DVC_OUTPUT) == ["edge_eval"]
    assert ci_gate.stages_run("Data and pipelines are up to date.\n") == []
    assert ci_gate.failed_stage("Data and pipelines are up to date.\n") is None


@pytest.mark.parametrize("repro_ok, failed, record, expected", [
    (True, None, {"passed": True}, True),           # the gate ran and passed, or nothing re-ran
    (False, "gate", {"passed": False}, False),      # the gate decided: fail
    (False, "quantize", {"passed": True}, None),    # an earlier stage failed: the committed verdict is not this change's
    (False, "gate", {"passed": True}, None),        # the gate crashed after an old passing record
    (True, None, None, None),                       # no gate record at all
    (True, None, {"passed": "yes"}, None),          # not the gate's format
])
def test_the_verdict_is_the_gates_own_or_none(repro_ok, failed, record, expected):
    assert ci_gate.verdict(repro_ok, failed, record) is expected


def test_the_summary_says_the_verdict_the_table_the_stages_and_the_times():
    record = ci_gate.JobRecord(remote="local (webdav://h/)", stages_run=["quantize", "gate"], failed_stage="gate",
                               passed=False, seconds={"pull": 1.25, "repro": 60.0})
    text = ci_gate.summary_markdown(record, "**Verdict: FAIL**\n\n| gate | ... |\n")
    assert text.startswith("## edgedrive gate: FAIL")
    assert "| gate | ... |" in text and "`quantize`, `gate`" in text and "stopped at `gate`" in text
    assert "pull 1.2 s" in text and "repro 60.0 s" in text
    assert record.exit_code == ci_gate.GATE_FAILED
    none = ci_gate.JobRecord(remote="r", error="dvc pull from r failed")
    assert none.exit_code == ci_gate.NO_VERDICT
    text = ci_gate.summary_markdown(none, "| stale table |")
    assert "no verdict" in text and "could not gate" in text and "stale table" not in text
    assert "Stages re-run by `dvc repro`: none." in ci_gate.summary_markdown(ci_gate.JobRecord(remote="r", passed=True), "t")
    restored = ci_gate.summary_markdown(ci_gate.JobRecord(remote="r", passed=True, stages_restored=["edge_eval"]), "t")
    assert "run cache" in restored and "`edge_eval`" in restored


def _dvc_repo(path: Path) -> Path:
    path.mkdir(parents=True)
    assert subprocess.run(["git", "init", "-q"], cwd=path).returncode == 0
    assert _dvc(["init", "-q"], path).returncode == 0
    return path


def _dvc(args, cwd, env=None, timeout=900):
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_credentials_go_to_the_untracked_local_config_never_the_committed_one(tmp_path):
    repo = _dvc_repo(tmp_path / "repo")
    assert _dvc(["remote", "add", "-d", "shared", "webdav://127.0.0.1:1/"], repo).returncode == 0
    committed = (repo / ".dvc/config").read_text()
    env = {ci_gate.USER_ENV: "ci", ci_gate.PASSWORD_ENV: "s3cret", ci_gate.URL_ENV: "webdav://127.0.0.1:2/"}
    assert ci_gate.configure_remote(repo, None, env) == "shared"  # DVC's default remote
    assert (repo / ".dvc/config").read_text() == committed
    local = (repo / ".dvc/config.local").read_text()
    assert "s3cret" in local and "user = ci" in local and "webdav://127.0.0.1:2/" in local
    assert ci_gate.remote_url(repo, "shared") == "webdav://127.0.0.1:2/"
    assert "config.local" in (repo / ".dvc/.gitignore").read_text()  # git never sees it


def test_a_missing_remote_is_a_clear_error(tmp_path):
    repo = _dvc_repo(tmp_path / "repo")
    with pytest.raises(ci_gate.JobError, match="no DVC remote"):
        ci_gate.configure_remote(repo, None, {})
    with pytest.raises(ci_gate.JobError, match="no DVC remote named 'nowhere'"):
        ci_gate.configure_remote(repo, "nowhere", {})
    record = ci_gate.run_job(repo, "nowhere", tmp_path / "out", environ={})
    assert record.exit_code == ci_gate.NO_VERDICT and "nowhere" in record.error
    assert json.loads((tmp_path / "out/ci_gate.json").read_text())["error"] == record.error


def test_the_gate_files_are_where_the_validated_params_put_them(tmp_path):
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["paths"].update(metrics="out/m", reports="out/r")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert ci_gate.gate_paths(tmp_path) == (tmp_path / "out/m/gate.json", tmp_path / "out/r/gate.md")
    with pytest.raises(ci_gate.JobError, match="params.yaml.*repository's root"):
        ci_gate.gate_paths(tmp_path / "elsewhere")
    params["paths"].pop("reports")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    with pytest.raises(ci_gate.JobError, match="reports"):  # the stages' own validation, not a silent default
        ci_gate.gate_paths(tmp_path)


def test_the_server_needs_a_user_and_a_password(tmp_path):
    with pytest.raises(ValueError):
        webdav_remote.server_config(tmp_path, "127.0.0.1", 1, "dvc", "")
    proc = subprocess.run([sys.executable, "-m", "edgedrive.team.webdav_remote", "--root", str(tmp_path)],
                          capture_output=True, text=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k != webdav_remote.PASSWORD_ENV})
    assert proc.returncode == 2 and webdav_remote.PASSWORD_ENV in proc.stderr


def test_the_repositorys_remotes():
    """team (default): the stack's MinIO bucket, endpoint and keys from the environment; local: the
    WebDAV server of scripts/dev remote. No credential is committed."""
    from dvc.config import Config

    config = Config(dvc_dir=str(ROOT / ".dvc"), validate=False).load_one("repo")
    assert config["core"]["remote"] == "team"
    assert config["remote"]["team"] == {"url": "s3://edgedrive/dvc"}
    assert config["remote"]["local"] == {"url": "webdav://127.0.0.1:8720/", "user": "dvc"}


# --- a real remote server --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def remote_server(tmp_path_factory):
    """The WebDAV remote on a free loopback port, serving a fresh folder; yields its URL and folder."""
    root = tmp_path_factory.mktemp("webdav-remote")
    port = free_port()
    env = {**os.environ, webdav_remote.PASSWORD_ENV: PASSWORD}
    proc = subprocess.Popen([sys.executable, "-m", "edgedrive.team.webdav_remote", "--root", str(root),
                             "--port", str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, proc.stdout.read()
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            assert time.monotonic() < deadline, "the WebDAV remote did not come up in 60 s"
            time.sleep(0.2)
    yield f"webdav://127.0.0.1:{port}/", root
    proc.terminate()
    proc.wait(timeout=30)


def _with_remote(repo: Path, url: str, password: str = PASSWORD) -> None:
    assert _dvc(["remote", "add", "-f", "-d", "shared", url], repo).returncode == 0
    assert _dvc(["remote", "modify", "shared", "user", "dvc"], repo).returncode == 0
    assert _dvc(["remote", "modify", "--local", "shared", "password", password], repo).returncode == 0


def test_push_and_pull_through_the_server_and_a_wrong_password_is_refused(remote_server, tmp_path):
    url, root = remote_server
    repo = _dvc_repo(tmp_path / "a")
    (repo / "data").mkdir()
    payload = os.urandom(200_000)
    (repo / "data/blob.bin").write_bytes(payload)
    assert _dvc(["add", "-q", "data"], repo).returncode == 0
    (root / "push-pull").mkdir()  # DVC's WebDAV remote writes into an existing collection
    _with_remote(repo, url + "push-pull/")
    pushed = _dvc(["push"], repo)
    assert pushed.returncode == 0, pushed.stdout + pushed.stderr
    assert any((root / "push-pull").rglob("*")), "nothing arrived in the server's folder"
    shutil.rmtree(repo / ".dvc/cache")
    shutil.rmtree(repo / "data")
    _with_remote(repo, url + "push-pull/", password="wrong")
    refused = _dvc(["pull"], repo)
    # dvc-webdav reports the server's 401 on a read as a file the remote lacks: the pull fails either way
    assert refused.returncode != 0
    assert "401" in refused.stderr or "do not exist neither locally nor on remote" in refused.stderr
    assert not (repo / "data/blob.bin").exists()
    # the gate job names the refusal before it pulls
    record = ci_gate.run_job(repo, "shared", tmp_path / "refused", environ={})
    assert record.exit_code == ci_gate.NO_VERDICT and "refused the job" in record.error and "401" in record.error
    assert "pull" not in record.seconds and "wrong" not in json.dumps(asdict(record))
    _with_remote(repo, url + "push-pull/")
    assert _dvc(["pull"], repo).returncode == 0
    assert (repo / "data/blob.bin").read_bytes() == payload
    (root / "empty").mkdir()
    _with_remote(repo, url + "empty/nothing-here/")
    record = ci_gate.run_job(repo, "shared", tmp_path / "empty", environ={})
    assert "holds nothing at" in record.error


def test_the_team_remote_sends_its_requests_to_the_endpoint_the_environment_gives(tmp_path):
    """Remote team as committed: DVC's S3 requests go to AWS_ENDPOINT_URL_S3 (MinIO's address in the
    stack), path-style under bucket edgedrive. The listener reads the first request line and closes:
    this checks the remote's wiring, not S3 itself."""
    repo = _dvc_repo(tmp_path / "repo")
    shutil.copy(ROOT / ".dvc/config", repo / ".dvc/config")
    (repo / "blob.bin").write_bytes(b"x" * 1000)
    assert _dvc(["add", "-q", "blob.bin"], repo).returncode == 0
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        port = listener.getsockname()[1]
        env = {**os.environ, "AWS_ENDPOINT_URL_S3": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "k",
               "AWS_SECRET_ACCESS_KEY": "s", "AWS_MAX_ATTEMPTS": "1"}
        push = subprocess.Popen([sys.executable, "-m", "dvc", "push"], cwd=repo, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        listener.settimeout(1)
        deadline = time.monotonic() + 120
        while True:
            try:
                conn, _ = listener.accept()
                break
            except TimeoutError:
                assert push.poll() is None, "dvc push ended without a request: " + push.stdout.read()[-2000:]
                assert time.monotonic() < deadline, "no request from dvc push in 120 s"
        with conn:
            conn.settimeout(30)
            first = conn.recv(4096).decode("latin-1").split("\r\n")
    push.communicate(timeout=300)
    assert push.returncode != 0  # the listener is not an S3 server
    method, path, _ = first[0].split(" ")
    assert method in ("HEAD", "GET", "PUT") and path.startswith("/edgedrive")
    assert f"Host: 127.0.0.1:{port}" in first


# --- the smoke pipeline through the remote and the CI job ------------------------------------------------


@pytest.mark.slow
def test_pushed_pipeline_pulls_into_a_fresh_clone_that_re_runs_nothing_and_the_ci_job_gates_it(
        smoke_built, remote_server, tmp_path):
    url, root = remote_server
    (root / "smoke").mkdir()
    # the team's repository: the reproduced smoke pipeline, committed and pushed
    team = committed_smoke_copy(smoke_built, tmp_path / "team")
    _with_remote(team, url + "smoke/")
    # as on main: the seed study's committed lock names outputs that no remote holds (the study is not
    # re-run for every candidate); the job pulls and reproduces the main pipeline only
    (team / "seeds").mkdir()
    for name in ("dvc.yaml", "dvc.lock"):
        shutil.copy(ROOT / "seeds" / name, team / "seeds" / name)
    git(["add", "seeds"], team)
    git(["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-am", "the remote"], team)
    started = time.monotonic()
    pushed = _dvc(["push", "dvc.yaml"], team)
    push_s = time.monotonic() - started
    assert pushed.returncode == 0, pushed.stdout + pushed.stderr

    clone = tmp_path / "clone"  # a newcomer's, or CI's: git clone, nothing else
    git(["clone", "-q", str(team), str(clone)], tmp_path)
    assert not (clone / ".dvc/cache").exists() and not (clone / ".dvc/config.local").exists()
    out = tmp_path / "artifacts"
    summary = tmp_path / "summary.md"
    env = {**dvc_env(clone), ci_gate.PASSWORD_ENV: PASSWORD}  # the clone's own code and MLflow store
    job = subprocess.run([sys.executable, "-m", "edgedrive", "ci-gate", "--out", str(out), "--summary", str(summary)],
                         cwd=clone, env=env, capture_output=True, text=True, timeout=1800)
    record = json.loads((out / "ci_gate.json").read_text())
    assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
    assert record["passed"] is True and record["stages_run"] == record["stages_restored"] == [] and record["error"] is None
    assert record["remote"] == f"shared ({url}smoke/)" and PASSWORD not in json.dumps(record)
    assert record["files"]["pull"] > 0 and record["cache_mb"] > 0  # the clone's cache is what it pulled
    assert "Data and pipelines are up to date" in _dvc(["status", "dvc.yaml"], clone).stdout
    assert (clone / "models/policy.pt").read_bytes() == (team / "models/policy.pt").read_bytes()
    table = (team / "reports/gate.md").read_text()
    assert table.strip() in summary.read_text() and "## edgedrive gate: PASS" in summary.read_text()
    assert (out / "gate.md").read_text() == table
    print(f"smoke outputs: push {push_s:.1f} s, pull {record['seconds']['pull']:.1f} s")

    # A deliberately worse candidate (WORSE_RECIPE): a quantization change, so the pulled training
    # outputs stand and only quantize -> gate re-runs
    params = yaml.safe_load((clone / "params.yaml").read_text())
    params["quantize"].update(WORSE_RECIPE)
    (clone / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    worse_out = tmp_path / "worse"
    job = subprocess.run([sys.executable, "-m", "edgedrive", "ci-gate", "--out", str(worse_out)],
                         cwd=clone, env=env, capture_output=True, text=True, timeout=3600)
    record = json.loads((worse_out / "ci_gate.json").read_text())
    assert job.returncode == ci_gate.GATE_FAILED, job.stdout[-3000:] + job.stderr[-3000:]
    assert record["passed"] is False and record["failed_stage"] == "gate"
    assert record["files"]["pull"] == 0  # pulled before: in the clone's cache
    assert record["stages_run"][0] == "quantize" and "gate" in record["stages_run"]
    assert not {"collect", "train_vae", "train_ppo", "export", "generate_dataset"} & set(record["stages_run"])
    gate = json.loads((worse_out / "gate.json").read_text())
    failing = [v["gate"] for v in gate["verdicts"] if not v["passed"]]
    assert "int8_rmse" in failing
    assert "## edgedrive gate: FAIL" in (worse_out / "summary.md").read_text()


WORSE_RECIPE = {"float_output_layer": [], "bias_correction": False, "calibrate_method": "MinMax", "per_channel": False,
                "calibration_frames": 1, "calibration_episodes": 0, "rmse_budget": 0.005,
                "search_episodes": 1, "search_frames": 1}
"""A recipe a hurried change could make: per-tensor min-max ranges from a single collect frame, no bias
correction, and the mixed-precision search judged on one frame at the gate's own threshold. On the smoke
models of the track-distribution training (2026-12-24) the emulated INT8 RMSE on the evaluation dataset
is 0.018, over int8_rmse_max 0.005 (the committed smoke recipe: 0.0019). The recipe before it (16
frames, per-channel) gave 0.0033 there and passed; per-tensor ranges from 2 to 16 frames give 0.0035
to 0.0059, too near the threshold to stand for "worse". The outputs are byte-reproducible, so the
verdict is too; a change to quantization or the smoke models that flips it fails this test."""
