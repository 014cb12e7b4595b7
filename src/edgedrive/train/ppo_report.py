"""What a PPO training reports: each iteration's episode figures (:func:`episode_stats`), their MLflow
names, the per-iteration and selection CSVs (``plots/train_ppo/``) and the learning-curve PNG."""

from __future__ import annotations

import math
from pathlib import Path

from tensordict import TensorDictBase

from edgedrive.core import atomic


# ---- per-iteration figures ---------------------------------------------------------------------
def episode_stats(data: TensorDictBase) -> dict[str, float]:
    """Means over the episodes that ended in this batch (nothing when none ended)."""
    done = data["next", "done"].squeeze(-1)
    n = int(done.sum())
    if n == 0:
        return {"episodes_ended": 0.0}
    nxt = data["next"]
    pick = lambda key: nxt[key][done].float().reshape(n)  # noqa: E731
    return {
        "episodes_ended": float(n),
        "episode_reward": float(pick("episode_reward").mean()),
        "episode_distance": float(pick("episode_distance").mean()),
        "lane_deviation": float(pick("mean_abs_offset").mean()),
        "route_completion_rate": float(pick("route_complete").mean()),
        "episode_length": float(data["next", "step_count"][done].float().mean()) if "step_count" in nxt.keys() else math.nan,
    }


MLFLOW_NAMES = {
    "episode_reward": "charts/episode_reward",
    "episode_distance": "charts/episode_distance",
    "lane_deviation": "charts/lane_deviation",
    "route_completion_rate": "charts/route_completion_rate",
    "episode_length": "charts/episode_length",
    "episodes": "charts/episodes",
    "episodes_ended": "charts/episodes_ended",
    "sigma": "charts/sigma",
    "lr": "charts/learning_rate",
    "frames": "charts/frames",
    "frames_per_s": "charts/SPS",
    "collect_frames_per_s": "charts/collect_SPS",
    "policy_loss": "losses/policy_loss",
    "value_loss": "losses/value_loss",
    "entropy_loss": "losses/entropy_loss",
    "entropy": "losses/entropy",
    "approx_kl": "losses/approx_kl",
    "clip_fraction": "losses/clipfrac",
    "actor_grad_norm": "losses/actor_grad_norm",
    "critic_grad_norm": "losses/critic_grad_norm",
}
"""A per-iteration row's key → its MLflow metric name (CleanRL's charts/ and losses/)."""


def mlflow_names(row: dict) -> dict[str, float]:
    """The finite figures of a per-iteration row under their MLflow names."""
    return {MLFLOW_NAMES[k]: float(v) for k, v in row.items() if k in MLFLOW_NAMES and math.isfinite(float(v))}


# ---- CSVs --------------------------------------------------------------------------------------
CSV_COLUMNS = ("iteration", "frames", "episodes", "sigma", "episode_reward", "episode_distance", "lane_deviation", "frames_per_s")


def history_csv(history: list[dict]) -> str:
    lines = [",".join(CSV_COLUMNS)]
    for row in history:
        lines.append(",".join("" if row.get(c) is None else f"{row.get(c, math.nan):.6g}" for c in CSV_COLUMNS))
    return "\n".join(lines) + "\n"


SELECTION_COLUMNS = ("iteration", "frames", "reward", "distance_m", "completed", "mean_abs_offset_m")


def selection_csv(rounds: list[dict]) -> str:
    lines = [",".join(SELECTION_COLUMNS)]
    for row in rounds:
        lines.append(",".join(f"{row[c]:.6g}" for c in SELECTION_COLUMNS))
    return "\n".join(lines) + "\n"


# ---- learning curves ---------------------------------------------------------------------------
CURVES = (("episode_reward", "episode reward"), ("episode_distance", "distance (m)"), ("sigma", "σ"))
"""The learning curves: each of these per training episode."""


def plot_curves(series: dict[str, list[dict]], path: Path) -> None:
    """The learning curves of one or more trainings (label → per-iteration rows) on shared axes, as PNG.
    A row without a key (no episode ended in that iteration) adds no point to that curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3))
    for label, history in series.items():
        for ax, (key, name) in zip(axes, CURVES):
            xs = [r["episodes"] for r in history if key in r]
            ys = [r[key] for r in history if key in r]
            ax.plot(xs, ys, label=label)
            ax.set_xlabel("episodes")
            ax.set_ylabel(name)
    if len(series) > 1:
        axes[0].legend()
    fig.tight_layout()
    with atomic.target(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_history(history: list[dict], path: Path) -> None:
    plot_curves({"": history}, path)
