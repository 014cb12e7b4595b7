"""The training-seed study: is the driver a property of the method or of one lucky seed?

``train_seed`` trains PPO with one extra seed on the main pipeline's frozen VAE (everything else as
``train_ppo``), exports its fp32 bundle (parity-checked, as ``export``) and drives the evaluation episodes
exactly as ``generate_dataset`` does (host onnxruntime, ``dataset.episodes`` episodes, σ = ``dataset.sigma``,
the same episode seeds), without keeping frames. ``seeds_table`` puts those next to ``ppo.seed``'s own
``generate_dataset`` result: per seed the completions, collisions and the episode means of distance,
reward, speed and lane offset; across seeds their mean ± sample std (ddof 1). Outputs:
``metrics/seeds.json``, ``reports/seeds.md``, ``reports/seeds_learning_curves.png`` and an MLflow run.

Run with ``dvc repro seeds/dvc.yaml`` (after, or together with, the main pipeline).
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
from pathlib import Path

import numpy as np

from edgedrive import atomic, tracking
from edgedrive.config import Config, ConfigError, validate
from edgedrive.stage import StageError

log = logging.getLogger(__name__)

COLUMNS = ("completed", "collisions", "distance_m", "reward", "speed_kmh", "mean_abs_offset_m")
"""Per seed: counts over its evaluation episodes, then episode means."""
LABELS = {
    "completed": "route completed",
    "collisions": "collisions",
    "distance_m": "distance (m)",
    "reward": "reward",
    "speed_kmh": "speed (km/h)",
    "mean_abs_offset_m": "mean abs lane offset (m)",
}
EVAL_FILE = "eval.json"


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
    out.seeds.extra = [s for s in cfg.seeds.extra if s != seed] + [cfg.ppo.seed]  # keeps validate's rule
    return validate(out)


# ---- pure summaries ------------------------------------------------------------------------------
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


def across_seeds(rows: dict[int, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and sample standard deviation (ddof 1; NaN for a single seed) of every column over seeds."""
    out: dict[str, dict[str, float]] = {}
    for key in COLUMNS:
        values = np.asarray([r[key] for r in rows.values()], dtype=float)
        out[key] = {"mean": float(values.mean()), "std": float(values.std(ddof=1)) if len(values) > 1 else math.nan}
    return out


def markdown_table(rows: dict[int, dict[str, float]], summary: dict[str, dict[str, float]]) -> str:
    seeds = sorted(rows)
    head = "| | " + " | ".join(f"seed {s}" for s in seeds) + " | mean ± std |"
    lines = [head, "|---" * (len(seeds) + 2) + "|"]
    for key in COLUMNS:
        fmt = "{:.0f}" if key in ("completed", "collisions") else "{:.2f}"
        cells = [fmt.format(rows[s][key]) for s in seeds]
        m = summary[key]
        spread = f"{m['mean']:.2f} ± {m['std']:.2f}"
        lines.append(f"| {LABELS[key]} | " + " | ".join(cells) + f" | {spread} |")
    n = int(next(iter(rows.values()))["episodes"])
    lines.append("")
    lines.append(f"Each seed: {n} evaluation episodes on the host (fp32, σ 0.2); counts are out of {n}.")
    return "\n".join(lines) + "\n"


# ---- stages --------------------------------------------------------------------------------------
def evaluate_bundle(cfg: Config, bundle_dir: Path) -> list[dict]:
    """generate_dataset's episodes (same seeds, σ, episode count) with the bundle in ``bundle_dir``;
    the per-episode rows only."""
    from edgedrive.dataset import evaluation_episodes

    rows = []
    for ep, episode in evaluation_episodes(cfg, bundle_dir, keep_frames=False):
        rows.append({"episode": ep, **episode.summary})
        log.info("episode %d: %s", ep, {k: rows[-1][k] for k in ("distance_m", "reward", "outcome", "steps")})
    return rows


def train_seed_stage(cfg: Config, seed: int) -> None:
    """DVC stage ``train_seed@<seed>``."""
    from edgedrive.export import export_fp32
    from edgedrive.ppo import train_and_record

    if not Path(cfg.paths.vae).is_file():
        raise FileNotFoundError(f"VAE model not found: {cfg.paths.vae} (run the main pipeline's train_vae stage)")
    scfg = seed_config(cfg, seed)
    with tracking.stage_run("train_seed", scfg, {"seed": str(seed)}):
        import mlflow

        train_and_record(scfg)
        export_fp32(scfg)
        rows = evaluate_bundle(scfg, Path(scfg.paths.onnx) / "fp32")
        row = seed_row(rows)
        path = Path(scfg.paths.metrics) / EVAL_FILE
        atomic.write_json(path, {"seed": seed, "episodes": rows, "row": row})
        mlflow.log_metrics({f"eval/{k}": v for k, v in row.items()})
        mlflow.log_artifact(str(path))
        log.info("seed %d: %s", seed, row)


def read_rows(cfg: Config) -> dict[int, dict[str, float]]:
    """ppo.seed's row from generate_dataset's metrics and each extra seed's from its eval.json."""
    sources = {cfg.ppo.seed: Path(cfg.paths.metrics) / "generate_dataset.json"}
    sources.update({s: seed_dir(cfg, s) / "metrics" / EVAL_FILE for s in cfg.seeds.extra})
    rows = {}
    for seed, path in sources.items():
        if not path.is_file():
            stage = "generate_dataset" if seed == cfg.ppo.seed else f"train_seed@{seed}"
            raise FileNotFoundError(f"seed {seed}: {path} not found (run the {stage} stage)")
        try:
            episodes = json.loads(path.read_text())["episodes"]
            rows[seed] = seed_row(episodes)
        except (ValueError, KeyError, TypeError) as exc:
            raise StageError(f"seed {seed}: {path} is not an evaluation record ({type(exc).__name__}: {exc})") from None
    counts = {int(r["episodes"]) for r in rows.values()}
    if len(counts) != 1:
        raise StageError(f"the seeds were evaluated on different episode counts {sorted(counts)}: re-run them")
    return rows


def read_curves(cfg: Config) -> dict[str, list[dict]]:
    """Every seed's per-iteration rows (train_ppo's CSV), empty and NaN cells left out."""
    from edgedrive.ppo import CSV_COLUMNS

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
    from edgedrive.ppo import plot_curves

    rows = read_rows(cfg)
    summary = across_seeds(rows)
    table = markdown_table(rows, summary)
    with tracking.stage_run("seeds_table", cfg):
        import mlflow

        metrics_path = Path(cfg.paths.metrics) / "seeds.json"
        report = Path(cfg.paths.reports) / "seeds.md"
        curves = Path(cfg.paths.reports) / "seeds_learning_curves.png"
        atomic.write_json(metrics_path, {"seeds": {str(s): r for s, r in sorted(rows.items())}, "across_seeds": summary})
        atomic.write_text(report, table)
        plot_curves(read_curves(cfg), curves)
        mlflow.log_metrics({f"seeds/{k}_{stat}": v for k, m in summary.items() for stat, v in m.items() if math.isfinite(v)})
        mlflow.log_metrics({f"seed{s}/{k}": v for s, r in rows.items() for k, v in r.items()})
        for artifact in (metrics_path, report, curves):
            mlflow.log_artifact(str(artifact))
    print(table)
