"""The edge_count stage: what every precision's bundle costs a Raspberry Pi 4, from the emulated guest.

- **Counts** (``emulated.``): guest arm64 instructions per frame of the encoder and the actor, counted by
  the project's qemu plugin (:mod:`edgedrive.pi.insn_count`) in ``edge_cost.processes`` processes of
  ``edge_cost.frames`` frames; processes that disagree by more than ``edge_cost.max_spread`` fail the
  stage. Information: the gates compare estimated cycles.
- **Estimate** (``pi4_estimated.``): the timing plugin follows ``edge_cost.timing_frames`` frames of each
  bundle, the three in one guest process (its blocks, simulated caches and branch predictor:
  :mod:`edgedrive.pi.timed_runs`), and the timing model the pi4_timing stage fitted on published Pi 4
  measurements (``paths.timing_model``) turns them into milliseconds at ``edge_cost.pi4.clock_ghz``, each
  with the band of the model's held-out error (:mod:`edgedrive.pi.pi4_estimate`).
- **Link** (``pi4_estimated.``): the edge server's receive / seal / reply path per frame, timed the same
  way, plus the network model of ``edge_cost.link``. No wall time enters any figure here.

Nothing falls back to wall time: a count or a timed run that cannot be made fails the stage.

Why medians over 20 frames for the counts: an occasional actor call executed a few thousand
instructions more than its neighbours (onnxruntime's telemetry, off in the guest since: see
docs/reproducibility.md, "Telemetry"); the median keeps one odd call out of the figure."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.core.config import Config, EdgeCostConfig
from edgedrive.core.source import SRC_DIR
from edgedrive.core.stage import StageError
from edgedrive.deploy import bundle
from edgedrive.deploy.dataset import load_dataset
from edgedrive.pi import insn_count, pi4_estimate
from edgedrive.pi.bundle_timing import BundleTimer, BundleTimingError
from edgedrive.pi.pi4_timing import TimingParams

log = logging.getLogger(__name__)

PRECISIONS = bundle.PRECISIONS
REPO_SRC = SRC_DIR
LABEL = ("guest arm64 instructions per frame under qemu-user (Cortex-A72), 1 onnxruntime thread: the host's "
         "speed does not enter it; its processes agree within edge_cost.max_spread or the stage fails")
PI4_LABEL = ("estimated Pi 4 = the timing model (llvm-mca core cycles with an issue bound, simulated L1/L2 caches "
             "and DRAM, branch mispredictions) fitted on published Raspberry Pi 4 measurements; band = the "
             "model's held-out error (reports/pi4_timing.md): an estimate, not a Pi measurement")


def checked_counts(counts: dict[str, dict], cost: EdgeCostConfig, precision: str) -> dict:
    """One precision's counts (insn_count.summarize's) and their sum per frame; raises StageError when the
    processes disagree beyond max_spread."""
    for name, s in counts.items():
        if s["spread"] > cost.max_spread:
            raise StageError(
                f"{precision} {name}: guest instruction counts of the {len(s['process_medians'])} processes "
                f"differ by {100 * s['spread']:.3f} % (> edge_cost.max_spread {100 * cost.max_spread:.3f} %): "
                f"the count is not reproducible here, refusing it ({s['process_medians']})"
            )
    return {"encoder": counts["encoder"], "actor": counts["actor"],
            "insns_per_frame": counts["encoder"]["median"] + counts["actor"]["median"],
            "spread": max(s["spread"] for s in counts.values())}


def observation_bytes(image_shape: tuple[int, int], nav_dim: int) -> tuple[int, int]:
    """The sealed OBSERVATION's and ACTION's sizes on the PIL link (the protocol's own encoders)."""
    from edgedrive.edge import auth
    from edgedrive.edge import protocol as p

    h, w = image_shape
    request = p.encode_observation(1, np.zeros((h, w, 3), np.uint8), np.zeros(nav_dim, np.float32))
    reply = p.encode_action(1, np.zeros(2, np.float32), 0.0, np.zeros(2, np.float32))
    return len(request) + auth.TAG_BYTES, len(reply) + auth.TAG_BYTES


def count_precisions(cfg: Config) -> dict:
    """Every precision's bundle counted and estimated, over frames evenly spread over the evaluation
    dataset, and the link's estimate."""
    cost = cfg.edge_cost
    _, episodes = load_dataset(cfg.paths.dataset)
    pixels = np.concatenate([e["pixels"] for e in episodes])
    nav = np.concatenate([e["nav"] for e in episodes])
    try:
        with BundleTimer.open(cfg.edge, cost, Path(cfg.paths.timing_model), REPO_SRC, pixels, nav) as timer, \
                tempfile.TemporaryDirectory(prefix="edge-count-") as tmp:
            inputs = insn_count.write_inputs(Path(tmp) / "in.npz", pixels, nav, cost.frames)
            report = _count_and_estimate(cfg, timer, inputs)
    except BundleTimingError as exc:
        raise StageError(str(exc)) from None
    fp32 = report["precisions"]["fp32"]
    report["ratios"] = {}
    for p in ("fp16", "int8"):
        r = report["precisions"][p]
        report["ratios"][f"{p}_over_fp32_insns"] = r["insns_per_frame"] / fp32["insns_per_frame"]
        report["ratios"][f"{p}_over_fp32_pi4_ms"] = (r["pi4"]["inference"]["ms"]["estimate"]
                                                     / fp32["pi4"]["inference"]["ms"]["estimate"])
    return report


def count_all(counter, bundles: dict[str, Path], inputs: Path, cost: EdgeCostConfig) -> dict[str, dict]:
    """Every bundle's counts (insn_count.summarize's) from its ``cost.processes`` guest processes, one
    process at a time: run two at a time, the int8 actor's process medians spread up to 0.50 % (one
    process's calls ~1,300 instructions heavier), one at a time 0.002 % (docs/reproducibility.md).
    StageError names the precision whose count failed."""
    out = {}
    for precision, directory in bundles.items():
        try:
            out[precision] = insn_count.count_bundle(counter.prefix, counter.rootfs, counter.plugin, directory, inputs,
                                                     REPO_SRC, cost.frames, cost.processes)
        except (insn_count.CountError, ValueError) as exc:
            raise StageError(f"counting the {precision} bundle failed: {exc}") from None
    return out


def _count_and_estimate(cfg: Config, timer, inputs: Path) -> dict:
    cost, model = cfg.edge_cost, timer.model
    report: dict = {"label": LABEL, "pi4_label": PI4_LABEL, "processes": cost.processes, "frames": cost.frames,
                    "timing_frames": cost.timing_frames, "clock_ghz": cost.pi4.clock_ghz,
                    "timing_model": model.params.as_dict(), "band": model.band,
                    "held_out": {k: model.held_out[k] for k in ("n", "mape", "worst_case", "worst_error")},
                    "precisions": {}}
    dirs = {precision: Path(cfg.paths.onnx) / precision for precision in PRECISIONS}
    counts = count_all(timer.guest.counter, dirs, inputs, cost)
    try:
        # one guest process for the three bundles, in this order (timed_runs.time_bundles: a primer run
        # ahead, so that no bundle pays for finding the process cold)
        estimates = dict(zip(dirs, timer.estimate_many(list(dirs.values()))))
    except BundleTimingError as exc:
        raise StageError(f"estimating the bundles ({', '.join(dirs)}) failed: {exc}") from None
    image_shape = None
    for precision, bundle_dir in dirs.items():
        figures = checked_counts(counts[precision], cost, precision)
        figures["pi4"] = estimates[precision]
        report["precisions"][precision] = figures
        image_shape = tuple(bundle.read_bundle(bundle_dir)["image_shape"][:2])
        ms = figures["pi4"]["inference"]["ms"]
        c = counts[precision]
        log.info("%s: encoder %s + actor %s guest instructions per frame (spread %.3f %%); estimated Pi 4 %.2f ms "
                 "(%.2f-%.2f)", precision, f"{c['encoder']['median']:,.0f}", f"{c['actor']['median']:,.0f}",
                 100 * figures["spread"], ms["estimate"], ms["optimistic"], ms["pessimistic"])
    report["link"] = link_figures(cfg, timer.guest, timer.pricer, model.params, model.band, image_shape)
    return report


def link_figures(cfg: Config, guest, pricer, params: TimingParams, band: dict, image_shape) -> dict:
    """The Pi's side of a PIL step besides the inference, on ``edge_cost.link.network``."""
    from edgedrive.pi import timed_runs
    from edgedrive.pi.block_pricing import PricingError
    from edgedrive.pi.timing_profile import TimingError

    cost = cfg.edge_cost
    try:
        regions = timed_runs.time_link(guest, image_shape, bundle.NAV_DIM, cost.link.frames)
        acts = {name: timed_runs.price_region(r, pricer, cost.model.coverage) for name, r in regions.items()}
    except (TimingError, PricingError, ValueError) as exc:
        raise StageError(f"timing the edge server's link path failed: {exc}") from None
    request, reply = observation_bytes(image_shape, bundle.NAV_DIM)
    net = cost.link.networks[cost.link.network]
    out = pi4_estimate.link_estimate(acts["receive"], acts["reply"], params, band, cost.pi4.clock_ghz,
                                     {"rtt_ms": list(net.rtt_ms), "mbps": list(net.mbps)}, request, reply)
    out["network"], out["frames"] = cost.link.network, cost.link.frames
    log.info("link on %s: Pi compute %.3f ms, network %.2f-%.2f ms per step", cost.link.network,
             out["compute"]["ms"]["estimate"], out["network_ms"]["optimistic"], out["network_ms"]["pessimistic"])
    return out


def edge_count_stage(cfg: Config) -> None:
    """DVC stage ``edge_count``."""
    with tracking.stage_run("edge_count", cfg, {"count_label": LABEL, "pi4_label": PI4_LABEL}):
        import mlflow

        report = count_precisions(cfg)
        for precision, r in report["precisions"].items():
            ms = r["pi4"]["inference"]["ms"]
            mlflow.log_metrics({
                f"{precision}/encoder_insns_per_frame": r["encoder"]["median"],
                f"{precision}/actor_insns_per_frame": r["actor"]["median"],
                f"{precision}/insns_per_frame": r["insns_per_frame"],
                f"{precision}/insns_spread": r["spread"],
                f"{precision}/pi4_ms_estimated": ms["estimate"],
                f"{precision}/pi4_ms_optimistic_estimated": ms["optimistic"],
                f"{precision}/pi4_ms_pessimistic_estimated": ms["pessimistic"],
                f"{precision}/pi4_cycles_estimated": r["pi4"]["inference"]["cycles"],
            })
        mlflow.log_metrics({**report["ratios"], "link/pi4_ms_pessimistic_estimated": report["link"]["ms"]["pessimistic"]})
        path = Path(cfg.paths.metrics) / "edge_count.json"
        atomic.write_json(path, report)
        mlflow.log_artifact(str(path))
