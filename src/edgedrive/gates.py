"""The gate stage: thresholds from conf/gates → verdicts; every precision's bundle registered in the
MLflow model registry with its metrics (guest instruction counts and the estimated Pi 4 band among
them), file hashes and verdicts as tags, alias ``candidate``; exit non-zero when a gate fails.

The gates read figures the host's load cannot move: the INT8 RMSE, the counts of edge_count, the PIL
distance ratio, and the pessimistic estimated Pi 4 step (counted compute + measured communication)
against the policy period. With a ``champion`` in the registry, the candidate's count, RMSE and
distance ratio are also compared with the champion's. Emulated milliseconds are recorded beside the
verdicts, never gated. ``promote`` sets alias ``champion`` and refuses a version whose gates failed.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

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
    note: str = ""

    def text(self) -> str:
        note = f"; {self.note}" if self.note else ""
        return f"{'pass' if self.passed else 'FAIL'}: {self.value:.6g} {self.op} {self.threshold:.6g} ({self.runs} runs{note})"


def check(gate: str, value: float, op: str, threshold: float, runs: int, min_runs: int, note: str = "") -> Verdict:
    """One threshold; too few runs behind a median is a failure, not a pass, and so is a NaN."""
    ok = value <= threshold if op == "<=" else value >= threshold
    return Verdict(gate, float(value), float(threshold), op, bool(ok and runs >= min_runs), runs, note)


@dataclass(frozen=True)
class Champion:
    """What the gates compare a candidate with: the registry's ``champion`` version of the gated
    precision, as its tags record it (NaN where a tag is missing: a comparison with it fails)."""

    version: str
    insns_per_frame: float
    rmse_vs_fp32: float
    distance_ratio: float


def champion_from_tags(version: str, tags: dict[str, str]) -> Champion:
    def number(key: str) -> float:
        try:
            return float(tags[key])
        except (KeyError, ValueError):
            return float("nan")

    return Champion(version, number("insns_per_frame"), number("rmse_vs_fp32"), number("distance_ratio"))


def read_champion(client, precision: str = GATED) -> Champion | None:
    """The champion of ``edgedrive-<precision>`` in the registry ``client`` talks to, or None when that
    model or its alias does not exist yet. Any other registry error propagates: an unreachable
    registry must not read as "no champion"."""
    from mlflow.exceptions import MlflowException

    name = MODEL_PREFIX + precision
    try:
        client.get_registered_model(name)
    except MlflowException as exc:
        if exc.error_code == "RESOURCE_DOES_NOT_EXIST":
            return None
        raise
    try:
        mv = client.get_model_version_by_alias(name, "champion")
    except MlflowException as exc:
        if exc.error_code in ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE") and "alias" in str(exc).lower():
            return None
        raise
    return champion_from_tags(str(mv.version), dict(mv.tags))


def _median(values: list[float]) -> float:
    import numpy as np

    return float(np.median(values)) if values else float("inf")


def informational(edge_eval: dict, pil: dict) -> dict:
    """The emulated milliseconds, recorded beside the verdicts and never gated: they measure this host
    running qemu, and move with its load."""
    q = edge_eval["precisions"][GATED]
    per_episode = pil["per_episode_median_ms"]
    return {
        "label": f"{edge_eval['label']} wall time: this host under qemu, not a Pi; moves with the host's load; not gated",
        "inference_ms": q["edge_ms_per_frame"]["median"],
        "loop_ms": _median(per_episode.get("loop", [])),
        "comm_ms": _median(per_episode.get("comm", [])),
    }


def verdicts(g: GatesConfig, edge_eval: dict, edge_count: dict, pil: dict, champion: Champion | None = None) -> list[Verdict]:
    """Every gate of conf/gates against the figures: the INT8 RMSE, the pessimistic estimated Pi 4 step
    (compute from the counts + the measured communication's median over runs) against the real-time
    budget, the distance ratio; with a champion, the count, RMSE and distance ratio relative to its."""
    q = edge_eval["precisions"][GATED]
    counted = edge_count["precisions"][GATED]
    comm_runs = pil["per_episode_median_ms"].get("comm", [])
    step_ms = counted["pi4_ms"]["pessimistic"] + _median(comm_runs)
    budget = g.policy_period_ms * (1 - g.realtime_margin)
    episodes = len(pil["episodes"])
    results = [
        check("int8_rmse", q["rmse_mean"], "<=", g.int8_rmse_max, len(q["rmse_per_episode"]), 1),
        check("pi4_step_ms_pessimistic", step_ms, "<=", budget, len(comm_runs), g.runs,
              "estimated Pi 4 compute (pessimistic CPI) + measured communication"),
        check("distance_ratio", pil["distance_ratio"], ">=", g.distance_ratio_min, episodes, 1),
    ]
    if champion is not None:
        against = f"champion version {champion.version}"
        results += [
            check("insns_vs_champion", counted["insns_per_frame"], "<=",
                  champion.insns_per_frame * (1 + g.insns_vs_champion_margin), edge_count["processes"], 3, against),
            check("rmse_vs_champion", q["rmse_mean"], "<=", champion.rmse_vs_fp32 + g.rmse_vs_champion_max_increase,
                  len(q["rmse_per_episode"]), 1, against),
            check("distance_ratio_vs_champion", pil["distance_ratio"], ">=",
                  champion.distance_ratio - g.distance_ratio_vs_champion_max_drop, episodes, 1, against),
        ]
    return results


def version_tags(precision: str, manifest: dict, edge_eval: dict, edge_count: dict, pil: dict, host: dict,
                 results: list[Verdict], champion: Champion | None = None) -> dict[str, str]:
    """What a registered version carries: file hashes and sizes, its metrics (counts and the estimated
    Pi 4 band, labelled), the gate verdicts."""
    tags = {"precision": precision, "emulated_label": "emulated = qemu arm64 Cortex-A72 on this host, not Pi timings"}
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
    c = edge_count["precisions"][precision]
    tags["insns_label"] = edge_count["label"]
    tags["insns_per_frame"] = f"{c['insns_per_frame']:.0f}"
    tags["encoder_insns_per_frame"] = f"{c['encoder']['median']:.0f}"
    tags["actor_insns_per_frame"] = f"{c['actor']['median']:.0f}"
    tags["pi4_label"] = edge_count["pi4_label"]
    tags["pi4_ms_estimated_optimistic"] = f"{c['pi4_ms']['optimistic']:.4g}"
    tags["pi4_ms_estimated_pessimistic"] = f"{c['pi4_ms']['pessimistic']:.4g}"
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
        tags["gated_against"] = f"champion version {champion.version}" if champion else "no champion: absolute thresholds only"
    else:
        tags["gates_passed"] = "not gated"
    return tags


def _read(path: Path, stage: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (run the {stage} stage)")
    return json.loads(path.read_text())


class GateInputs(NamedTuple):
    """The metrics the gates read, from ``paths.metrics``."""

    edge_eval: dict
    edge_count: dict
    pil: dict
    host: dict


def read_inputs(cfg: Config) -> GateInputs:
    metrics_dir = Path(cfg.paths.metrics)
    return GateInputs(
        _read(metrics_dir / "edge_eval.json", "edge_eval"),
        _read(metrics_dir / "edge_count.json", "edge_count"),
        _read(metrics_dir / "pil.json", "pil"),
        _read(metrics_dir / "generate_dataset.json", "generate_dataset"),
    )


def write_verdicts(cfg: Config, results: list[Verdict], inputs: GateInputs, champion: Champion | None,
                   extra: dict | None = None) -> dict:
    """gate.json and gate.md in ``paths.metrics`` / ``paths.reports``; the report written."""
    report = {
        "passed": all(v.passed for v in results),
        "verdicts": [asdict(v) for v in results],
        "champion": asdict(champion) if champion else None,
        "informational": informational(inputs.edge_eval, inputs.pil),
        **(extra or {}),
    }
    atomic.write_json(Path(cfg.paths.metrics) / "gate.json", report)
    atomic.write_text(Path(cfg.paths.reports) / "gate.md", gate_markdown(results, champion, report["informational"]))
    return report


def _log_verdicts(results: list[Verdict], champion: Champion | None) -> None:
    import mlflow

    mlflow.log_metrics({f"gate/{v.gate}": v.value for v in results})
    mlflow.log_metrics({f"gate/{v.gate}_passed": float(v.passed) for v in results})
    mlflow.set_tag("gated_against", f"champion version {champion.version}" if champion else "no champion")


def gate_stage(cfg: Config) -> None:
    """DVC stage ``gate``."""
    import mlflow

    metrics_dir = Path(cfg.paths.metrics)
    inputs = read_inputs(cfg)
    with tracking.stage_run("gate", cfg) as run:
        client = mlflow.MlflowClient()
        champion = read_champion(client)
        results = verdicts(cfg.gates, inputs.edge_eval, inputs.edge_count, inputs.pil, champion)
        _log_verdicts(results, champion)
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
                tags=version_tags(precision, manifest, inputs.edge_eval, inputs.edge_count, inputs.pil, inputs.host,
                                  results, champion),
            )
            client.set_registered_model_alias(name, "candidate", mv.version)
            versions[precision] = mv.version
        write_verdicts(cfg, results, inputs, champion, {"registered": {MODEL_PREFIX + p: v for p, v in versions.items()}})
        mlflow.log_artifact(str(metrics_dir / "gate.json"))
    for v in results:
        log.info("gate %-26s %s", v.gate, v.text())
    if not all(v.passed for v in results):
        failed = ", ".join(v.gate for v in results if not v.passed)
        raise GateFailed(f"gates failed: {failed} (see {metrics_dir / 'gate.json'}); versions registered as failed")


def study_gate_stage(cfg: Config) -> None:
    """The gates of a seed-study run (``seeds/dvc.yaml``): the same verdicts (against the same
    champion), recorded in its gate.json and MLflow, but nothing registered (a study's models are not
    candidates) and no failure exit, so the study tabulates every seed's verdicts."""
    import mlflow

    inputs = read_inputs(cfg)
    with tracking.stage_run("gate", cfg):
        champion = read_champion(mlflow.MlflowClient())
        results = verdicts(cfg.gates, inputs.edge_eval, inputs.edge_count, inputs.pil, champion)
        _log_verdicts(results, champion)
        write_verdicts(cfg, results, inputs, champion)
        mlflow.log_artifact(str(Path(cfg.paths.metrics) / "gate.json"))
    for v in results:
        log.info("seed %d gate %-26s %s", cfg.ppo.seed, v.gate, v.text())


def gate_markdown(results: list[Verdict], champion: Champion | None = None, info: dict | None = None) -> str:
    against = f"champion version {champion.version}" if champion else "no champion in the registry: absolute thresholds only"
    lines = [f"Gated against: {against}.", "", "| gate | value | threshold | runs | verdict |", "|---|---|---|---|---|"]
    for v in results:
        lines.append(f"| {v.gate} | {v.value:.4g} | {v.op} {v.threshold:.4g} | {v.runs} | {'pass' if v.passed else 'FAIL'} |")
    if info:
        lines += ["", f"Informational ({info['label']}): INT8 inference {info['inference_ms']:.4g} ms per frame, "
                      f"PIL loop {info['loop_ms']:.4g} ms, communication {info['comm_ms']:.4g} ms (medians)."]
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
