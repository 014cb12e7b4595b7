"""The gate stage: thresholds from conf/gates → verdicts; every precision's bundle registered in the
MLflow model registry with its metrics, file hashes and verdicts as tags, alias ``candidate``; exit
non-zero when a gate fails. ``promote`` sets alias ``champion`` and refuses a version whose gates failed.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

from edgedrive import atomic, bundle, tracking
from edgedrive.config import Config, GatesConfig
from edgedrive.stage import StageError

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "fp16", "int8")
GATED = "int8"
MODEL_PREFIX = "edgedrive-"


class GateFailed(StageError):
    """At least one gate failed (the versions are registered all the same, tagged as failed)."""


@dataclass(frozen=True)
class Verdict:
    gate: str
    value: float
    threshold: float
    op: str  # "<=" or ">="
    passed: bool
    runs: int

    def text(self) -> str:
        return f"{'pass' if self.passed else 'FAIL'}: {self.value:.6g} {self.op} {self.threshold:.6g} ({self.runs} runs)"


def check(gate: str, value: float, op: str, threshold: float, runs: int, min_runs: int) -> Verdict:
    """One threshold; too few runs behind a median is a failure, not a pass."""
    ok = value <= threshold if op == "<=" else value >= threshold
    return Verdict(gate, float(value), float(threshold), op, bool(ok and runs >= min_runs), runs)


def verdicts(g: GatesConfig, edge_eval: dict, pil: dict) -> list[Verdict]:
    """Every gate of conf/gates against the measured figures (latencies as medians over runs)."""
    q = edge_eval["precisions"][GATED]
    loop_runs = pil["per_episode_median_ms"].get("loop", [])
    comm_runs = pil["per_episode_median_ms"].get("comm", [])
    import numpy as np

    return [
        check("int8_rmse", q["rmse_mean"], "<=", g.int8_rmse_max, len(q["rmse_per_episode"]), 1),
        check(
            "emulated_inference_ms",
            q["edge_ms_per_frame"]["median"],
            "<=",
            g.emulated_inference_ms_max,
            q["edge_ms_per_frame"]["n"],
            g.runs,
        ),
        check("loop_latency_ms", float(np.median(loop_runs)) if loop_runs else float("inf"), "<=", g.loop_latency_ms_max, len(loop_runs), g.runs),
        check("comm_ms", float(np.median(comm_runs)) if comm_runs else float("inf"), "<=", g.comm_ms_max, len(comm_runs), g.runs),
        check("distance_ratio", pil["distance_ratio"], ">=", g.distance_ratio_min, len(pil["episodes"]), 1),
    ]


def version_tags(precision: str, manifest: dict, edge_eval: dict, pil: dict, host: dict, results: list[Verdict]) -> dict[str, str]:
    """What a registered version carries: file hashes and sizes, its metrics, the gate verdicts."""
    tags = {"precision": precision, "emulated_label": "emulated = qemu arm64 Cortex-A72, not Pi timings"}
    size = 0
    for name, entry in manifest["files"].items():
        tags[f"sha256.{name}"] = entry["sha256"]
        tags[f"size_bytes.{name}"] = str(entry["bytes"])
        size += int(entry["bytes"])
    tags["size_bytes"] = str(size)
    e = edge_eval["precisions"][precision]
    tags["rmse_vs_fp32"] = f"{e['rmse_mean']:.6g}"
    tags["inference_ms_host"] = f"{e['host_ms_per_frame']['median']:.6g}"
    tags[f"inference_ms_{edge_eval['label']}"] = f"{e['edge_ms_per_frame']['median']:.6g}"
    if precision == pil["precision"]:
        lat = pil["latency"]
        tags["loop_latency_ms"] = f"{lat.get('loop_ms_median', float('nan')):.6g}"
        tags["comm_ms"] = f"{lat.get('comm_ms_median', float('nan')):.6g}"
        tags["distance_m"] = f"{pil['mean']['distance_m']:.6g}"
        tags["reward"] = f"{pil['mean']['reward']:.6g}"
        tags["distance_ratio"] = f"{pil['distance_ratio']:.6g}"
    if precision == "fp32":
        tags["distance_m_host"] = f"{host['mean']['distance_m']:.6g}"
        tags["reward_host"] = f"{host['mean']['reward']:.6g}"
    if precision == GATED:
        for v in results:
            tags[f"gate.{v.gate}"] = v.text()
        tags["gates_passed"] = str(all(v.passed for v in results)).lower()
    else:
        tags["gates_passed"] = "not gated"
    return tags


def _read(path: Path, stage: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (run the {stage} stage)")
    return json.loads(path.read_text())


def evaluate_gates(cfg: Config) -> tuple[list[Verdict], dict, dict, dict]:
    """The verdicts on the metrics in ``paths.metrics`` (edge_eval, pil, generate_dataset), and those three."""
    metrics_dir = Path(cfg.paths.metrics)
    edge_eval = _read(metrics_dir / "edge_eval.json", "edge_eval")
    pil = _read(metrics_dir / "pil.json", "pil")
    host = _read(metrics_dir / "generate_dataset.json", "generate_dataset")
    return verdicts(cfg.gates, edge_eval, pil), edge_eval, pil, host


def write_verdicts(cfg: Config, results: list[Verdict], extra: dict | None = None) -> dict:
    """gate.json and gate.md in ``paths.metrics`` / ``paths.reports``; the report written."""
    report = {"passed": all(v.passed for v in results), "verdicts": [asdict(v) for v in results], **(extra or {})}
    atomic.write_json(Path(cfg.paths.metrics) / "gate.json", report)
    atomic.write_text(Path(cfg.paths.reports) / "gate.md", gate_markdown(results))
    return report


def gate_stage(cfg: Config) -> None:
    """DVC stage ``gate``."""
    import mlflow

    metrics_dir = Path(cfg.paths.metrics)
    results, edge_eval, pil, host = evaluate_gates(cfg)
    passed = all(v.passed for v in results)
    with tracking.stage_run("gate", cfg) as run:
        mlflow.log_metrics({f"gate/{v.gate}": v.value for v in results})
        mlflow.log_metrics({f"gate/{v.gate}_passed": float(v.passed) for v in results})
        client = mlflow.MlflowClient()
        versions = {}
        for precision in PRECISIONS:
            bundle_dir = Path(cfg.paths.onnx) / precision
            manifest = bundle.verify_bundle(bundle_dir)
            mlflow.log_artifacts(str(bundle_dir), f"bundles/{precision}")
            name = MODEL_PREFIX + precision
            try:
                client.get_registered_model(name)
            except mlflow.exceptions.MlflowException:
                client.create_registered_model(name, description=f"edgedrive encoder + actor ONNX bundle, {precision}")
            mv = client.create_model_version(
                name,
                source=f"{run.info.artifact_uri}/bundles/{precision}",
                run_id=run.info.run_id,
                tags=version_tags(precision, manifest, edge_eval, pil, host, results),
            )
            client.set_registered_model_alias(name, "candidate", mv.version)
            versions[precision] = mv.version
        write_verdicts(cfg, results, {"registered": {MODEL_PREFIX + p: v for p, v in versions.items()}})
        mlflow.log_artifact(str(metrics_dir / "gate.json"))
    for v in results:
        log.info("gate %-22s %s", v.gate, v.text())
    if not passed:
        failed = ", ".join(v.gate for v in results if not v.passed)
        raise GateFailed(f"gates failed: {failed} (see {metrics_dir / 'gate.json'}); versions registered as failed")


def study_gate_stage(cfg: Config) -> None:
    """The gates of a seed-study run (``seeds/dvc.yaml``): the same verdicts, recorded in its gate.json
    and MLflow, but nothing registered (a study's models are not candidates) and no failure exit, so
    the study tabulates every seed's verdicts."""
    import mlflow

    results, *_ = evaluate_gates(cfg)
    with tracking.stage_run("gate", cfg):
        mlflow.log_metrics({f"gate/{v.gate}": v.value for v in results})
        mlflow.log_metrics({f"gate/{v.gate}_passed": float(v.passed) for v in results})
        write_verdicts(cfg, results)
        mlflow.log_artifact(str(Path(cfg.paths.metrics) / "gate.json"))
    for v in results:
        log.info("seed %d gate %-22s %s", cfg.ppo.seed, v.gate, v.text())


def gate_markdown(results: list[Verdict]) -> str:
    lines = ["| gate | value | threshold | runs | verdict |", "|---|---|---|---|---|"]
    for v in results:
        lines.append(f"| {v.gate} | {v.value:.4g} | {v.op} {v.threshold:.4g} | {v.runs} | {'pass' if v.passed else 'FAIL'} |")
    return "\n".join(lines) + "\n"


def promote(version: str, precision: str = GATED, tracking_uri: str | None = None) -> str:
    """Set alias ``champion`` on a registered version whose gates passed; refuse otherwise."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    name = MODEL_PREFIX + precision
    try:
        mv = client.get_model_version(name, version)
    except mlflow.exceptions.MlflowException as exc:
        raise StageError(f"no version {version} of {name}: {exc}") from None
    if mv.tags.get("gates_passed") != "true":
        failed = {k: v for k, v in mv.tags.items() if k.startswith("gate.") and not v.startswith("pass")}
        raise StageError(f"refusing to promote {name} version {version}: gates_passed={mv.tags.get('gates_passed')!r} {failed}")
    client.set_registered_model_alias(name, "champion", version)
    return f"{name} version {version} is now champion"
