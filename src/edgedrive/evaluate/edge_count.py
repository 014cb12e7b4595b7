"""The edge_count stage: guest (arm64) instructions per frame of every precision's encoder and actor on
the emulated Pi, counted by the project's qemu plugin (:mod:`edgedrive.pi.insn_count`), and the Raspberry
Pi 4 latency band they imply (:mod:`edgedrive.pi.pi4_estimate`).

A count does not move with the host's load: the gates read it (with the champion's, see
:mod:`edgedrive.evaluate.gates`), where the emulated milliseconds of edge_eval are informational. A count that
cannot be made (no dynamic qemu, no plugin, a guest that fails) or whose processes disagree by more
than ``edge_cost.max_spread`` fails the stage: nothing falls back to wall time.

Why medians over 20 frames: an occasional actor call executed a few thousand instructions more than
its neighbours (seen on a tiny test actor of about 86 k instructions per call: 1 or 2 of 20 calls
7-12 k higher, not the same calls in every process; the encoder's calls agree to about 50
instructions in 7.8 M). Over 3 frames that moved one process's median by 3.6 %; over 20 the
per-process medians agreed within 0.06 %. Those calls were onnxruntime's telemetry, off in the guest
since (docs/reproducibility.md, "Telemetry"); the median still keeps one odd call out of the figure."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from edgedrive.deploy import bundle
from edgedrive.core import atomic, tracking
from edgedrive.pi import insn_count
from edgedrive.core.config import Config, EdgeCostConfig
from edgedrive.deploy.dataset import load_dataset
from edgedrive.pi.pi4_estimate import estimate_band
from edgedrive.core.stage import StageError
from edgedrive.core.source import SRC_DIR

log = logging.getLogger(__name__)

PRECISIONS = bundle.PRECISIONS
REPO_SRC = SRC_DIR
LABEL = ("guest arm64 instructions per frame under qemu-user (Cortex-A72), 1 onnxruntime thread: the host's "
         "speed does not enter it; its processes agree within edge_cost.max_spread or the stage fails")
PI4_LABEL = "estimated Pi 4 = guest instructions x CPI band / clock (docs/pi4-cost-model.md): an estimate, not a Pi measurement"


def precision_figures(counts: dict[str, dict], cost: EdgeCostConfig, precision: str) -> dict:
    """One precision's counts (insn_count.summarize's), their sum per frame and the Pi 4 band of the
    encoder, the actor and both; raises StageError when the processes disagree beyond max_spread."""
    for name, s in counts.items():
        if s["spread"] > cost.max_spread:
            raise StageError(
                f"{precision} {name}: guest instruction counts of the {len(s['process_medians'])} processes "
                f"differ by {100 * s['spread']:.3f} % (> edge_cost.max_spread {100 * cost.max_spread:.3f} %): "
                f"the count is not reproducible here, refusing it ({s['process_medians']})"
            )
    band = getattr(cost.cpi, precision)
    per_frame = counts["encoder"]["median"] + counts["actor"]["median"]
    return {
        "encoder": counts["encoder"],
        "actor": counts["actor"],
        "insns_per_frame": per_frame,
        "spread": max(s["spread"] for s in counts.values()),
        "cpi": {"optimistic": band.optimistic, "pessimistic": band.pessimistic},
        "pi4_ms": estimate_band(per_frame, band.optimistic, band.pessimistic, cost.clock_ghz),
        "pi4_encoder_ms": estimate_band(counts["encoder"]["median"], band.optimistic, band.pessimistic, cost.clock_ghz),
        "pi4_actor_ms": estimate_band(counts["actor"]["median"], band.optimistic, band.pessimistic, cost.clock_ghz),
    }


def count_precisions(cfg: Config) -> dict:
    """Every precision's bundle counted over ``edge_cost.frames`` frames evenly spread over the evaluation
    dataset, in ``edge_cost.processes`` guest processes each."""
    cost = cfg.edge_cost
    _, episodes = load_dataset(cfg.paths.dataset)
    pixels = np.concatenate([e["pixels"] for e in episodes])
    nav = np.concatenate([e["nav"] for e in episodes])
    try:
        prefix, rootfs, plugin = insn_count.setup_counter(cfg.edge, REPO_SRC)
    except insn_count.CountError as exc:
        raise StageError(f"the instruction counter cannot run: {exc}") from None
    report: dict = {"label": LABEL, "pi4_label": PI4_LABEL, "processes": cost.processes, "frames": cost.frames,
                    "clock_ghz": cost.clock_ghz, "calibration": cost.calibration, "precisions": {}}
    with tempfile.TemporaryDirectory(prefix="edge-count-") as tmp:
        inputs = insn_count.write_inputs(Path(tmp) / "in.npz", pixels, nav, cost.frames)
        for precision in PRECISIONS:
            bundle_dir = Path(cfg.paths.onnx) / precision
            try:
                counts = insn_count.count_bundle(prefix, rootfs, plugin, bundle_dir, inputs, REPO_SRC,
                                                 cost.frames, cost.processes)
            except insn_count.CountError as exc:
                raise StageError(f"counting the {precision} bundle failed: {exc}") from None
            figures = precision_figures(counts, cost, precision)
            report["precisions"][precision] = figures
            log.info("%s: encoder %s + actor %s guest instructions per frame (spread %.3f %%); estimated Pi 4 %.2f-%.2f ms",
                     precision, f"{counts['encoder']['median']:,.0f}", f"{counts['actor']['median']:,.0f}",
                     100 * figures["spread"], figures["pi4_ms"]["optimistic"], figures["pi4_ms"]["pessimistic"])
    fp32 = report["precisions"]["fp32"]["insns_per_frame"]
    report["ratios"] = {f"{p}_over_fp32_insns": report["precisions"][p]["insns_per_frame"] / fp32 for p in ("fp16", "int8")}
    return report


def edge_count_stage(cfg: Config) -> None:
    """DVC stage ``edge_count``."""
    with tracking.stage_run("edge_count", cfg, {"count_label": LABEL, "pi4_label": PI4_LABEL}):
        import mlflow

        report = count_precisions(cfg)
        for precision, r in report["precisions"].items():
            mlflow.log_metrics({
                f"{precision}/encoder_insns_per_frame": r["encoder"]["median"],
                f"{precision}/actor_insns_per_frame": r["actor"]["median"],
                f"{precision}/insns_per_frame": r["insns_per_frame"],
                f"{precision}/insns_spread": r["spread"],
                f"{precision}/pi4_ms_optimistic_estimated": r["pi4_ms"]["optimistic"],
                f"{precision}/pi4_ms_pessimistic_estimated": r["pi4_ms"]["pessimistic"],
            })
        mlflow.log_metrics(report["ratios"])
        path = Path(cfg.paths.metrics) / "edge_count.json"
        atomic.write_json(path, report)
        mlflow.log_artifact(str(path))
