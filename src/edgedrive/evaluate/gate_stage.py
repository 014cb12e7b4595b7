"""DVC stage ``gate``: the gates' verdicts on the candidate (:mod:`edgedrive.evaluate.gates`), recorded in
gate.json, gate.md and MLflow, and every precision registered (:mod:`edgedrive.evaluate.registry`); and
the seed study's gate, which registers nothing."""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

from edgedrive.core import atomic, tracking
from edgedrive.core.config import Config
from edgedrive.evaluate import registry
from edgedrive.evaluate.figures import Figure
from edgedrive.evaluate.gates import GATED, Champion, GateFailed, GateInputs, Verdict, gate_markdown, gate_metrics, informational, read_inputs, verdicts

log = logging.getLogger(__name__)


def write_verdicts(cfg: Config, results: list[Verdict], figures: dict[str, Figure], champion: Champion | None,
                   extra: dict | None = None) -> dict:
    """gate.json and gate.md in ``paths.metrics`` / ``paths.reports``; the report written."""
    report = {
        "passed": all(v.passed for v in results),
        "verdicts": [v.record() for v in results],
        "champion": asdict(champion) if champion else None,
        "informational": informational(figures),
        **(extra or {}),
    }
    atomic.write_json(Path(cfg.paths.metrics) / "gate.json", report)
    atomic.write_text(Path(cfg.paths.reports) / "gate.md", gate_markdown(results, champion, figures))
    return report


def _judge(cfg: Config, client, inputs: GateInputs) -> tuple[list[Verdict], dict[str, Figure], Champion | None]:
    figures = inputs.figures(GATED)
    champion = registry.read_champion(client)
    return verdicts(cfg.gates, figures, champion), figures, champion


def _log(results: list[Verdict]) -> None:
    for v in results:
        log.info("gate %-26s %s", v.gate, v.text())


def gate_stage(cfg: Config) -> None:
    """DVC stage ``gate``: the verdicts, every precision registered (:func:`edgedrive.evaluate.registry.register`),
    exit non-zero when a gate fails."""
    import mlflow

    inputs = read_inputs(cfg)
    with tracking.stage_run("gate", cfg) as run:
        client = mlflow.MlflowClient()
        results, figures, champion = _judge(cfg, client, inputs)
        versions = registry.register(cfg, client, run, inputs, results, champion)
        report = write_verdicts(cfg, results, figures, champion, {"registered": versions})
        mlflow.log_artifact(str(Path(cfg.paths.metrics) / "gate.json"))
        mlflow.log_artifact(str(Path(cfg.paths.reports) / "gate.md"))
        registry.log_versions_table(client)
    _log(results)
    if not report["passed"]:
        failed = ", ".join(v.gate for v in results if not v.passed)
        raise GateFailed(f"gates failed: {failed} (see {Path(cfg.paths.metrics) / 'gate.json'}); versions registered as failed")


def study_gate_stage(cfg: Config) -> None:
    """The gates of a seed-study run (``seeds/dvc.yaml``): the same verdicts (against the same
    champion), recorded in its gate.json and MLflow, but nothing registered (a study's models are not
    candidates) and no failure exit, so the study tabulates every seed's verdicts."""
    import mlflow

    inputs = read_inputs(cfg)
    with tracking.stage_run("gate", cfg):
        results, figures, champion = _judge(cfg, mlflow.MlflowClient(), inputs)
        mlflow.log_metrics({**{k: f.value for k, f in figures.items()}, **gate_metrics(results)})
        write_verdicts(cfg, results, figures, champion)
        mlflow.log_artifact(str(Path(cfg.paths.metrics) / "gate.json"))
    _log(results)
