"""A pipeline run's name: every stage of one ``dvc repro`` finds the same parent run, even when the kernel's
``btime`` moves by a second between the stages (the CI failure of 999b6d1: two keys, ``…054219…`` and
``…054220…``, for one repro)."""

from __future__ import annotations

import os
import types
from pathlib import Path

import pytest

from edgedrive.core import tracking

DVC_PID = 4242
DVC_TICKS = 123456


def _proc(root: Path, btime: int) -> Path:
    """A /proc tree: this process's parent is a shell whose parent is ``dvc repro``."""
    (root / "sys/kernel/random").mkdir(parents=True, exist_ok=True)
    (root / "sys/kernel/random/boot_id").write_text("b0075e1d-0000-4000-8000-000000000000\n")
    (root / "stat").write_text(f"cpu  1 2 3 4\nbtime {btime}\nprocesses 9\n")
    shell, rest = os.getppid(), " 0" * 40
    for pid, comm, ppid, ticks, argv in [(shell, "sh (x)", DVC_PID, DVC_TICKS + 50, [b"/bin/sh", b"-c", b"python"]),
                                         (DVC_PID, "dvc", 1, DVC_TICKS, [b"/venv/bin/python", b"/venv/bin/dvc", b"repro"])]:
        (root / str(pid)).mkdir(exist_ok=True)
        fields = ["S", str(ppid)] + ["0"] * 17 + [str(ticks)]
        (root / str(pid) / "stat").write_text(f"{pid} ({comm}) {' '.join(fields)}{rest}\n")
        (root / str(pid) / "cmdline").write_bytes(b"\0".join(argv) + b"\0")
    return root


@pytest.fixture(autouse=True)
def _no_env(monkeypatch):
    monkeypatch.delenv(tracking.PIPELINE_RUN_ENV, raising=False)
    tracking.pipeline_origin.cache_clear()
    tracking._joined.clear()
    yield
    tracking.pipeline_origin.cache_clear()
    tracking._joined.clear()


def test_dvc_ancestor_is_the_dvc_process_and_its_start_in_ticks(tmp_path):
    assert tracking.dvc_ancestor(_proc(tmp_path, 1_700_000_000)) == (DVC_PID, DVC_TICKS)


def test_no_dvc_above_is_none(tmp_path):
    proc = _proc(tmp_path, 1_700_000_000)
    (proc / str(DVC_PID) / "cmdline").write_bytes(b"/bin/bash\0")
    assert tracking.dvc_ancestor(proc) is None


def test_the_origin_does_not_move_with_btime_and_the_key_is_readable(tmp_path):
    first = tracking.pipeline_origin(_proc(tmp_path, 1_700_000_000))
    tracking.pipeline_origin.cache_clear()
    second = tracking.pipeline_origin(_proc(tmp_path, 1_700_000_001))
    assert first[0] == second[0] == f"b0075e1d-0000-4000-8000-000000000000:{DVC_PID}:{DVC_TICKS}"
    hz = os.sysconf("SC_CLK_TCK")
    assert first[1].endswith(f"-{DVC_PID}") and first[1] != second[1]  # the readable key alone would split
    import time
    assert first[1].split("-")[:2] == time.strftime("%Y%m%d-%H%M%S", time.gmtime(1_700_000_000 + DVC_TICKS / hz)).split("-")


def test_two_stages_across_a_btime_step_share_one_parent_run_and_key(tmp_path):
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("t", artifact_location=(tmp_path / "art").as_uri())
    cfg = types.SimpleNamespace(experiment_name="t")
    first = tracking._pipeline_parent(client, exp, cfg, "c" * 40, _proc(tmp_path / "p", 1_700_000_000))
    tracking.pipeline_origin.cache_clear()
    second = tracking._pipeline_parent(client, exp, cfg, "c" * 40, _proc(tmp_path / "p", 1_700_000_001))
    assert first == second
    parents = client.search_runs([exp], f"tags.`{tracking.KIND_TAG}` = 'pipeline'")
    assert len(parents) == 1 and parents[0].data.tags[tracking.PIPELINE_TAG] == first[1]


def test_the_environment_names_the_run(tmp_path, monkeypatch):
    monkeypatch.setenv(tracking.PIPELINE_RUN_ENV, "nightly-7")
    assert tracking.pipeline_origin(_proc(tmp_path, 1)) == ("nightly-7", "nightly-7")


def test_runs_nested_in_a_stage_carry_the_key_of_the_parent_it_joined(tmp_path):
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.create_experiment("t", artifact_location=(tmp_path / "art").as_uri())
    cfg = types.SimpleNamespace(experiment_name="t")
    _, key = tracking._pipeline_parent(client, exp, cfg, "c" * 40, _proc(tmp_path / "p", 1_700_000_000))
    tracking.pipeline_origin.cache_clear()
    later = _proc(tmp_path / "p", 1_700_000_001)
    assert tracking.pipeline_tags(later) == {tracking.PIPELINE_TAG: key}  # joined, not its own reading


def test_a_stage_that_fails_leaves_a_failed_run_that_says_why(tmp_path, monkeypatch):
    """Someone browsing MLflow sees why a stage failed (edge_count's refused count, say), not only FAILED;
    a reason the stage set itself (pil's) is kept."""
    import mlflow

    from edgedrive.core.compose import compose_params
    from edgedrive.core.config import from_dict
    from edgedrive.core.stage import StageError

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    cfg = from_dict(compose_params(["experiment=smoke"]))
    with pytest.raises(StageError):
        with tracking.stage_run("edge_count", cfg):
            raise StageError("fp16 actor: guest instruction counts of the 3 processes differ by 1.357 %")
    with pytest.raises(StageError):
        with tracking.stage_run("pil", cfg):
            mlflow.set_tag("failure_reason", "the edge went silent")
            raise StageError("episode 0 failed")
    client = mlflow.MlflowClient(tracking_uri=uri)
    runs = {r.data.tags["stage"]: r for r in client.search_runs(
        [client.get_experiment_by_name(cfg.tracking.experiment).experiment_id], f"tags.`{tracking.KIND_TAG}` = 'stage'")}
    assert runs["edge_count"].info.status == "FAILED"
    assert runs["edge_count"].data.tags["failure_reason"] == (
        "StageError: fp16 actor: guest instruction counts of the 3 processes differ by 1.357 %")
    assert runs["pil"].data.tags["failure_reason"] == "the edge went silent"
