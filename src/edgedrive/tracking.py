"""MLflow at the edge of every stage: one run per stage, tagged with the stage and the git commit, and
nested under one parent run per pipeline run (one ``dvc repro``), so the stages of a run stay together.

The embedded default is a local SQLite store (``sqlite:///mlflow.db``); ``MLFLOW_TRACKING_URI`` in the
environment overrides it (a team server).

A pipeline run is named by ``EDGEDRIVE_PIPELINE_RUN`` when set, else by the ``dvc`` process that started
the stage (its start time and pid: every stage of one ``dvc repro`` shares it), else by the stage's own
process (a stage run by hand is a pipeline run of one stage). Run names say which: ``gate · <key>``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

from edgedrive.config import Config, flatten

PIPELINE_RUN_ENV = "EDGEDRIVE_PIPELINE_RUN"
PIPELINE_TAG = "edgedrive.pipeline_run"
KIND_TAG = "edgedrive.kind"
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
"""Opens the experiment on its runs in the MLflow UI (3.x), not on the GenAI traces page."""


def tracking_uri(cfg: Config) -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or cfg.tracking.tracking_uri


def git_commit(cwd: Path | None = None) -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True, timeout=10
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _is_dvc(cmdline: list[str]) -> bool:
    names = [Path(a).name for a in cmdline[:3]]
    return "dvc" in names or (len(cmdline) > 2 and cmdline[1:3] == ["-m", "dvc"])


def dvc_ancestor(proc: Path = Path("/proc"), pid: int | None = None, depth: int = 8) -> tuple[int, float] | None:
    """(pid, start time as a Unix time) of the nearest ``dvc`` process above this one, or None."""
    try:
        boot = next(float(line.split()[1]) for line in (proc / "stat").read_text().splitlines() if line.startswith("btime"))
        ticks = os.sysconf("SC_CLK_TCK")
        pid = os.getppid() if pid is None else pid
        for _ in range(depth):
            if pid <= 1:
                return None
            stat = (proc / str(pid) / "stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
            cmdline = (proc / str(pid) / "cmdline").read_bytes().split(b"\0")
            if _is_dvc([a.decode(errors="replace") for a in cmdline if a]):
                return pid, boot + int(fields[19]) / ticks  # field 22: starttime in clock ticks since boot
            pid = int(fields[1])  # field 4: ppid
    except (OSError, ValueError, StopIteration):
        return None
    return None


@functools.cache
def pipeline_key() -> str:
    """The name of the pipeline run this process belongs to (see the module's docstring)."""
    if os.environ.get(PIPELINE_RUN_ENV):
        return os.environ[PIPELINE_RUN_ENV]
    found = dvc_ancestor()
    pid, started = found if found else (os.getpid(), time.time())
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime(started)) + f"-{pid}"


def pipeline_tags() -> dict[str, str]:
    return {PIPELINE_TAG: pipeline_key()}


def _pipeline_parent(client, experiment_id: str, cfg: Config, commit: str) -> str:
    """The id of this pipeline run's parent run, created (finished at once) by its first stage."""
    key = pipeline_key()
    found = client.search_runs([experiment_id], f"tags.`{PIPELINE_TAG}` = '{key}' and tags.`{KIND_TAG}` = 'pipeline'",
                               max_results=1)
    if found:
        return found[0].info.run_id
    run = client.create_run(experiment_id, run_name=f"pipeline · {key}", tags={
        PIPELINE_TAG: key, KIND_TAG: "pipeline", "git_commit": commit, "experiment_name": cfg.experiment_name,
        "mlflow.note.content": f"The stages of one pipeline run ({cfg.experiment_name}, commit {commit[:12]}): "
                               "its child runs."})
    client.set_terminated(run.info.run_id)
    return run.info.run_id


@contextlib.contextmanager
def stage_run(stage: str, cfg: Config, extra_tags: dict[str, str] | None = None) -> Iterator["mlflow.ActiveRun"]:  # noqa: F821
    """An MLflow run for one pipeline stage, with the composed config logged as flat params."""
    import mlflow

    mlflow.set_tracking_uri(tracking_uri(cfg))
    experiment = mlflow.set_experiment(cfg.tracking.experiment)
    client = mlflow.MlflowClient()
    if experiment.tags.get(EXPERIMENT_KIND[0]) != EXPERIMENT_KIND[1]:
        client.set_experiment_tag(experiment.experiment_id, *EXPERIMENT_KIND)
    commit = git_commit()
    tags = {"stage": stage, "git_commit": commit, "experiment_name": cfg.experiment_name, KIND_TAG: "stage",
            **pipeline_tags()}
    if Path(cfg.paths.metrics).is_relative_to(cfg.paths.seeds):  # a seed-study run (edgedrive.seeds.seed_config)
        tags["seed_study"] = str(cfg.ppo.seed)
    tags.update(extra_tags or {})
    parent = _pipeline_parent(client, experiment.experiment_id, cfg, commit)
    with mlflow.start_run(run_name=f"{stage} · {pipeline_key()}", tags=tags, parent_run_id=parent) as run:
        params = {k: str(v) for k, v in flatten(cfg).items()}
        items = list(params.items())
        for i in range(0, len(items), 100):  # MLflow caps a batch at 100 params
            mlflow.log_params(dict(items[i : i + 100]))
        yield run
