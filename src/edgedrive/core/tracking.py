"""MLflow at the edge of every stage: one run per stage, tagged with the stage and the git commit, and
nested under one parent run per pipeline run (one ``dvc repro``), so the stages of a run stay together.

The embedded default is a local SQLite store (``sqlite:///mlflow.db``); ``MLFLOW_TRACKING_URI`` in the
environment overrides it (a team server).

A pipeline run is named by ``EDGEDRIVE_PIPELINE_RUN`` when set, else by the ``dvc`` process that started
the stage (its start time and pid: every stage of one ``dvc repro`` shares it), else by the stage's own
process (a stage run by hand is a pipeline run of one stage). Run names say which: ``gate · <key>``.

The ``dvc`` process is *identified* exactly (boot id, pid, start time in clock ticks since boot), never by
its wall-clock start time: that is ``btime + ticks / HZ``, and the kernel's ``btime`` in ``/proc/stat`` moves
by a second between reads (it is recomputed from the adjusted clock), so two stages of one ``dvc repro``
could name it ``…-054219-…`` and ``…-054220-…``. The first stage records the identity on the parent run with
its readable key; later stages find the parent by the identity and take the key from it.
"""

from __future__ import annotations

import contextlib
import functools
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

from edgedrive.core.config import Config, flatten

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


ORIGIN_TAG = "edgedrive.pipeline_origin"
"""The exact identity of the process a pipeline run is named for (see the module's docstring)."""


def dvc_ancestor(proc: Path = Path("/proc"), pid: int | None = None, depth: int = 8) -> tuple[int, int] | None:
    """(pid, start time in clock ticks since boot) of the nearest ``dvc`` process above this one, or None."""
    try:
        pid = os.getppid() if pid is None else pid
        for _ in range(depth):
            if pid <= 1:
                return None
            fields = _stat_fields(proc, pid)
            cmdline = (proc / str(pid) / "cmdline").read_bytes().split(b"\0")
            if _is_dvc([a.decode(errors="replace") for a in cmdline if a]):
                return pid, int(fields[19])  # field 22: starttime in clock ticks since boot
            pid = int(fields[1])  # field 4: ppid
    except (OSError, ValueError, IndexError):
        return None
    return None


def _stat_fields(proc: Path, pid: int) -> list[str]:
    """/proc/<pid>/stat after "pid (comm) ", so field n of proc(5) is index n - 3."""
    stat = (proc / str(pid) / "stat").read_text()
    return stat[stat.rindex(")") + 2 :].split()


def wall_time(proc: Path, ticks: int) -> float:
    """A clock-ticks-since-boot time as a Unix time; good to about a second (``btime`` moves), so for names only."""
    try:
        boot = next(float(line.split()[1]) for line in (proc / "stat").read_text().splitlines()
                    if line.startswith("btime"))
    except (OSError, ValueError, StopIteration):
        return time.time()
    return boot + ticks / os.sysconf("SC_CLK_TCK")


def boot_id(proc: Path = Path("/proc")) -> str:
    try:
        return (proc / "sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return "no-boot-id"


@functools.cache
def pipeline_origin(proc: Path = Path("/proc")) -> tuple[str, str]:
    """(exact identity, readable key) of the pipeline run this process belongs to."""
    if os.environ.get(PIPELINE_RUN_ENV):
        return os.environ[PIPELINE_RUN_ENV], os.environ[PIPELINE_RUN_ENV]
    found = dvc_ancestor(proc)
    if found:  # shared by every stage of one dvc repro: exact
        pid, ticks = found
        started, start_id = wall_time(proc, ticks), ticks
    else:  # this process alone: its own clock names it
        pid = os.getpid()
        started = time.time()
        start_id = started
    key = time.strftime("%Y%m%d-%H%M%S", time.gmtime(started)) + f"-{pid}"
    return f"{boot_id(proc)}:{pid}:{start_id}", key


_joined: dict[str, str] = {}
"""origin → key of the pipeline runs this process has joined (the key comes from the parent run)."""


def pipeline_tags(proc: Path = Path("/proc")) -> dict[str, str]:
    """The tag naming this process's pipeline run, as its stage run carries it (for runs nested under it)."""
    origin, key = pipeline_origin(proc)
    return {PIPELINE_TAG: _joined.get(origin, key)}


def _pipeline_parent(client, experiment_id: str, cfg: Config, commit: str,
                     proc: Path = Path("/proc")) -> tuple[str, str]:
    """(run id, key) of this pipeline run's parent run, created (finished at once) by its first stage."""
    origin, key = pipeline_origin(proc)
    found = client.search_runs([experiment_id], f"tags.`{ORIGIN_TAG}` = '{origin}' and tags.`{KIND_TAG}` = 'pipeline'",
                               max_results=1)
    if found:
        _joined[origin] = found[0].data.tags[PIPELINE_TAG]
        return found[0].info.run_id, _joined[origin]
    run = client.create_run(experiment_id, run_name=f"pipeline · {key}", tags={
        PIPELINE_TAG: key, ORIGIN_TAG: origin, KIND_TAG: "pipeline", "git_commit": commit,
        "experiment_name": cfg.experiment_name,
        "mlflow.note.content": f"The stages of one pipeline run ({cfg.experiment_name}, commit {commit[:12]}): "
                               "its child runs."})
    client.set_terminated(run.info.run_id)
    _joined[origin] = key
    return run.info.run_id, key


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
    parent, key = _pipeline_parent(client, experiment.experiment_id, cfg, commit)
    tags = {"stage": stage, "git_commit": commit, "experiment_name": cfg.experiment_name, KIND_TAG: "stage",
            PIPELINE_TAG: key}
    if Path(cfg.paths.metrics).is_relative_to(cfg.paths.seeds):  # a seed-study run (edgedrive.studies.seeds.seed_config)
        tags["seed_study"] = str(cfg.ppo.seed)
    tags.update(extra_tags or {})
    with mlflow.start_run(run_name=f"{stage} · {key}", tags=tags, parent_run_id=parent) as run:
        params = {k: str(v) for k, v in flatten(cfg).items()}
        items = list(params.items())
        for i in range(0, len(items), 100):  # MLflow caps a batch at 100 params
            mlflow.log_params(dict(items[i : i + 100]))
        try:
            yield run
        except Exception as exc:
            # the run ends FAILED (mlflow.start_run's own exit); say why, where someone browsing it looks,
            # unless the stage named a reason itself (pil)
            if "failure_reason" not in mlflow.get_run(run.info.run_id).data.tags:
                mlflow.set_tag("failure_reason", f"{type(exc).__name__}: {exc}"[:5000])
            raise
