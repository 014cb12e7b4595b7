"""The training-seed study: is the driver, and the verdict on it, a property of the method or of one
lucky seed?

``train_seed`` trains PPO with one extra seed on the main pipeline's frozen VAE (everything else as
``train_ppo``) and exports its fp32 bundle (parity-checked, as ``export``). Then the main pipeline's own
stages run on that seed's files (:func:`seed_config` moves every path a stage writes under
``<paths.seeds>/<seed>/``): ``generate_dataset`` (the same episode seeds and σ), ``quantize`` (the
mixed-precision search on that seed's policy), ``edge_eval`` and ``pil`` on the emulated Pi, and the
gates (:func:`edgedrive.evaluate.gate_stage.study_gate_stage`: verdicts recorded, nothing registered).
``seeds_table`` puts every seed side by side with ``ppo.seed``'s own main-pipeline results: per seed
the completions, collisions, the episode means of distance, reward, speed and lane offset, the INT8
action-mean RMSE on the (emulated) edge, the layers INT8 kept float, the PIL distance ratio and the gates
passed; across seeds their mean ± sample std (ddof 1). Outputs: ``metrics/seeds.json``,
``reports/seeds.md``, ``reports/seeds_learning_curves.png`` and an MLflow run.

Run with ``dvc repro seeds/dvc.yaml`` (after, or together with, the main pipeline).
"""

from __future__ import annotations

import copy
import importlib
import csv
import json
import logging
import math
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.core.config import DEFAULT_SET, Config, ConfigError, validate
from edgedrive.core.stage import StageError

log = logging.getLogger(__name__)

DRIVING = ("completed", "collisions", "distance_m", "reward", "speed_kmh", "mean_abs_offset_m")
"""Per seed: counts over its evaluation episodes (fp32, host), then episode means."""
VERDICT = ("int8_rmse", "int8_float_layers", "distance_ratio", "gates_passed")
"""Per seed: the quantized model on the edge and the gates on it."""
COLUMNS = DRIVING + VERDICT
LABELS = {
    "completed": "route completed",
    "collisions": "collisions",
    "distance_m": "distance (m)",
    "reward": "reward",
    "speed_kmh": "speed (km/h)",
    "mean_abs_offset_m": "mean abs lane offset (m)",
    "int8_rmse": "INT8 RMSE vs fp32 (edge)",
    "int8_float_layers": "INT8 layers kept float by the search",
    "distance_ratio": "INT8 PIL distance / host",
    "gates_passed": "gates passed",
}
FORMATS = {"completed": "{:.0f}", "collisions": "{:.0f}", "int8_rmse": "{:.5f}", "int8_float_layers": "{:.0f}",
           "distance_ratio": "{:.4f}", "gates_passed": "{:.0f}"}
SEED_STAGES = {
    "generate_dataset": "edgedrive.deploy.dataset:generate_dataset_stage",
    "quantize": "edgedrive.evaluate.quantize_stage:quantize_stage",
    "edge_eval": "edgedrive.evaluate.edge_eval:edge_eval_stage",
    "pil": "edgedrive.evaluate.pil:pil_stage",
    "gate": "edgedrive.evaluate.gate_stage:study_gate_stage",
}
"""The main pipeline's stages that seeds/dvc.yaml runs again on each extra seed's files, by name: each
is imported only by its own seed stage, so a seed stage's code is its stage's (what dvc.yaml hashes)."""


def seed_dir(cfg: Config, seed: int) -> Path:
    return Path(cfg.paths.seeds) / str(seed)


def seed_config(cfg: Config, seed: int) -> Config:
    """``cfg`` with ``ppo.seed = seed`` and every path a training or export writes moved under
    ``<paths.seeds>/<seed>/`` (the VAE and the frames stay the main pipeline's)."""
    if seed not in cfg.seeds.extra:
        raise ConfigError(f"seed {seed} is not in seeds.extra {cfg.seeds.extra}")
    out = copy.deepcopy(cfg)
    out.ppo.seed = seed
    root = seed_dir(cfg, seed)
    p = out.paths
    p.policy = str(root / "model" / "policy.pt")
    p.onnx = str(root / "model" / "onnx")
    p.ppo_checkpoint = str(root / "checkpoints")
    p.metrics, p.plots, p.reports = (str(root / d) for d in ("metrics", "plots", "reports"))
    p.dataset = str(root / "data" / "eval")
    out.seeds.extra = [s for s in cfg.seeds.extra if s != seed] + [cfg.ppo.seed]  # keeps validate's rule
    return validate(out)


# ---- pure summaries ------------------------------------------------------------------------------
def verdict_row(edge_eval: dict, quantize: dict, pil: dict, gate: dict) -> dict[str, float]:
    """One seed's quantization and gate figures from its edge_eval, quantize, pil and gate metrics."""
    return {
        "int8_rmse": float(edge_eval["precisions"]["int8"]["rmse_mean"]),
        "int8_float_layers": float(len(quantize["int8_search"]["float_layers"])),
        "distance_ratio": float(pil["distance_ratio"]),
        "gates_passed": float(sum(bool(v["passed"]) for v in gate["verdicts"])),
        "gates": float(len(gate["verdicts"])),
    }


def seed_row(episodes: list[dict]) -> dict[str, float]:
    """One seed's row from its evaluation episodes (generate_dataset's per-episode rows)."""
    if not episodes:
        raise ValueError("no evaluation episodes")
    return {
        "episodes": float(len(episodes)),
        "completed": float(sum(int(e["completed"]) for e in episodes)),
        "collisions": float(sum(int(e["collision"]) for e in episodes)),
        **{k: float(np.mean([float(e[k]) for e in episodes])) for k in ("distance_m", "reward", "speed_kmh", "mean_abs_offset_m")},
    }


def set_rows(episodes: list[dict]) -> dict[str, dict[str, float]]:
    """One seed's row per evaluation set (in the episodes' order), each from that set's episodes."""
    names = dict.fromkeys(str(e.get("set", DEFAULT_SET)) for e in episodes)
    return {name: seed_row([e for e in episodes if str(e.get("set", DEFAULT_SET)) == name]) for name in names}


def across_seeds(rows: dict[int, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and sample standard deviation (ddof 1; NaN for a single seed) of every column over seeds."""
    out: dict[str, dict[str, float]] = {}
    for key in (k for k in COLUMNS if all(k in r for r in rows.values())):
        values = np.asarray([r[key] for r in rows.values()], dtype=float)
        out[key] = {"mean": float(values.mean()), "std": float(values.std(ddof=1)) if len(values) > 1 else math.nan}
    return out


def _table_lines(rows: dict[int, dict[str, float]], summary: dict[str, dict[str, float]]) -> list[str]:
    seeds = sorted(rows)
    head = "| | " + " | ".join(f"seed {s}" for s in seeds) + " | mean ± std |"
    lines = [head, "|---" * (len(seeds) + 2) + "|"]
    for key in (k for k in COLUMNS if k in summary):
        fmt = FORMATS.get(key, "{:.2f}")
        cells = [fmt.format(rows[s][key]) for s in seeds]
        m = summary[key]
        spread_fmt = "{:.5f}" if key == "int8_rmse" else "{:.4f}" if key == "distance_ratio" else "{:.2f}"
        spread = f"{spread_fmt.format(m['mean'])} ± {spread_fmt.format(m['std'])}"
        lines.append(f"| {LABELS[key]} | " + " | ".join(cells) + f" | {spread} |")
    return lines


def markdown_table(rows: dict[int, dict[str, float]], summary: dict[str, dict[str, float]],
                   sets: dict[str, dict[int, dict[str, float]]] | None = None) -> str:
    """Every seed side by side over all evaluation episodes, then (with ``sets``) the driving figures
    of each evaluation set on its own."""
    lines = _table_lines(rows, summary)
    first = next(iter(rows.values()))
    n = int(first["episodes"])
    lines.append("")
    lines.append(f"Each seed: {n} evaluation episodes on the host (fp32, σ 0.2); counts are out of {n}.")
    if "gates" in first:
        lines.append(f"INT8 on the edge: RMSE over those episodes' frames; gates passed out of {int(first['gates'])}.")
    for name, by_seed in (sets or {}).items():
        m = int(next(iter(by_seed.values()))["episodes"])
        lines += ["", f"### Set `{name}`: {m} episodes per seed", "", *_table_lines(by_seed, across_seeds(by_seed))]
    return "\n".join(lines) + "\n"


# ---- stages --------------------------------------------------------------------------------------
def train_seed_stage(cfg: Config, seed: int) -> None:
    """DVC stage ``train_seed@<seed>``: train_ppo and export on the seed's files."""
    from edgedrive.deploy.export import export_fp32
    from edgedrive.train.ppo import train_and_record

    if not Path(cfg.paths.vae).is_file():
        raise FileNotFoundError(f"VAE model not found: {cfg.paths.vae} (run the main pipeline's train_vae stage)")
    scfg = seed_config(cfg, seed)
    with tracking.stage_run("train_seed", scfg, {"seed": str(seed)}):
        train_and_record(scfg)
        atomic.write_json(Path(scfg.paths.metrics) / "export.json", export_fp32(scfg))


def seed_stage_function(stage: str):
    """The main pipeline's stage function ``stage`` (one of SEED_STAGES), imported."""
    if stage not in SEED_STAGES:
        raise ConfigError(f"no seed stage {stage!r}: one of {', '.join(SEED_STAGES)}")
    module, name = SEED_STAGES[stage].split(":")
    return getattr(importlib.import_module(module), name)


def _metrics(path: Path, seed: int, stage: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"seed {seed}: {path} not found (run the {stage} stage)")
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        raise StageError(f"seed {seed}: {path} is not JSON ({exc})") from None


def read_rows(cfg: Config) -> dict[int, dict[str, float]]:
    """Every seed's row: ppo.seed's from the main pipeline's metrics, each extra seed's from its own."""
    dirs = {cfg.ppo.seed: (Path(cfg.paths.metrics), "")}
    dirs.update({s: (seed_dir(cfg, s) / "metrics", f"_seed@{s}") for s in cfg.seeds.extra})
    rows = {}
    for seed, (metrics, suffix) in dirs.items():
        read = {name: _metrics(metrics / f"{name}.json", seed, name + suffix) for name in SEED_STAGES}
        try:
            rows[seed] = seed_row(read["generate_dataset"]["episodes"]) | verdict_row(
                read["edge_eval"], read["quantize"], read["pil"], read["gate"])
        except (ValueError, KeyError, TypeError) as exc:
            raise StageError(f"seed {seed}: the metrics in {metrics} are not this pipeline's ({type(exc).__name__}: {exc})") from None
    counts = {int(r["episodes"]) for r in rows.values()}
    if len(counts) != 1:
        raise StageError(f"the seeds were evaluated on different episode counts {sorted(counts)}: re-run them")
    return rows


def read_set_rows(cfg: Config) -> dict[str, dict[int, dict[str, float]]]:
    """Per evaluation set, every seed's driving row (from each seed's generate_dataset metrics)."""
    dirs = {cfg.ppo.seed: (Path(cfg.paths.metrics), "")}
    dirs.update({s: (seed_dir(cfg, s) / "metrics", f"_seed@{s}") for s in cfg.seeds.extra})
    out: dict[str, dict[int, dict[str, float]]] = {}
    for seed, (metrics, suffix) in dirs.items():
        episodes = _metrics(metrics / "generate_dataset.json", seed, "generate_dataset" + suffix)["episodes"]
        for name, row in set_rows(episodes).items():
            out.setdefault(name, {})[seed] = row
    if any(len(by_seed) != len(dirs) for by_seed in out.values()):
        raise StageError("the seeds were evaluated on different evaluation sets: re-run them")
    return out


def read_curves(cfg: Config) -> dict[str, list[dict]]:
    """Every seed's per-iteration rows (train_ppo's CSV), empty and NaN cells left out."""
    from edgedrive.train.ppo_report import CSV_COLUMNS

    csvs = {cfg.ppo.seed: Path(cfg.paths.plots) / "train_ppo" / "iterations.csv"}
    csvs.update({s: seed_dir(cfg, s) / "plots" / "train_ppo" / "iterations.csv" for s in cfg.seeds.extra})
    series = {}
    for seed, csv_path in sorted(csvs.items()):
        if not csv_path.is_file():
            raise FileNotFoundError(f"seed {seed}: learning curve {csv_path} not found")
        with csv_path.open() as fh:
            rows = [
                {k: float(v) for k, v in r.items() if k in CSV_COLUMNS and v not in ("", None) and not math.isnan(float(v))}
                for r in csv.DictReader(fh)
            ]
        series[f"seed {seed}"] = rows
    return series


def seeds_table_stage(cfg: Config) -> None:
    """DVC stage ``seeds_table``."""
    from edgedrive.train.ppo_report import plot_curves

    rows = read_rows(cfg)
    summary = across_seeds(rows)
    sets = read_set_rows(cfg)
    table = markdown_table(rows, summary, sets)
    with tracking.stage_run("seeds_table", cfg):
        import mlflow

        metrics_path = Path(cfg.paths.metrics) / "seeds.json"
        report = Path(cfg.paths.reports) / "seeds.md"
        curves = Path(cfg.paths.reports) / "seeds_learning_curves.png"
        atomic.write_json(metrics_path, {
            "seeds": {str(s): r for s, r in sorted(rows.items())}, "across_seeds": summary,
            "sets": {name: {"seeds": {str(s): r for s, r in sorted(by_seed.items())}, "across_seeds": across_seeds(by_seed)}
                     for name, by_seed in sets.items()},
        })
        atomic.write_text(report, table)
        plot_curves(read_curves(cfg), curves)
        mlflow.log_metrics({f"seeds/{k}_{stat}": v for k, m in summary.items() for stat, v in m.items() if math.isfinite(v)})
        mlflow.log_metrics({f"seed{s}/{k}": v for s, r in rows.items() for k, v in r.items()})
        mlflow.log_metrics({f"seeds/{name}/{k}_{stat}": v for name, by_seed in sets.items()
                            for k, m in across_seeds(by_seed).items() for stat, v in m.items() if math.isfinite(v)})
        for artifact in (metrics_path, report, curves):
            mlflow.log_artifact(str(artifact))
    print(table)
