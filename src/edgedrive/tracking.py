"""MLflow at the edge of every stage: one run per stage, tagged with the stage and the git commit.

The embedded default is a local SQLite store (``sqlite:///mlflow.db``); ``MLFLOW_TRACKING_URI`` in the
environment overrides it (a team server).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

from edgedrive.config import Config, flatten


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


@contextlib.contextmanager
def stage_run(stage: str, cfg: Config, extra_tags: dict[str, str] | None = None) -> Iterator["mlflow.ActiveRun"]:  # noqa: F821
    """An MLflow run for one pipeline stage, with the composed config logged as flat params."""
    import mlflow

    mlflow.set_tracking_uri(tracking_uri(cfg))
    mlflow.set_experiment(cfg.tracking.experiment)
    tags = {"stage": stage, "git_commit": git_commit(), "experiment_name": cfg.experiment_name}
    if Path(cfg.paths.metrics).is_relative_to(cfg.paths.seeds):  # a seed-study run (edgedrive.seeds.seed_config)
        tags["seed_study"] = str(cfg.ppo.seed)
    tags.update(extra_tags or {})
    with mlflow.start_run(run_name=stage, tags=tags) as run:
        params = {k: str(v) for k, v in flatten(cfg).items()}
        items = list(params.items())
        for i in range(0, len(items), 100):  # MLflow caps a batch at 100 params
            mlflow.log_params(dict(items[i : i + 100]))
        yield run
