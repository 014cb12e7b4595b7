"""The edge_eval stage: every precision's encoder + actor run over the evaluation dataset on the edge
node (the emulated Pi by default) and on the host: RMSE of the action means against the fp32 host means
(Table 5.4) and inference time per frame (Table 5.5). FP16 and INT8 run over every frame; fp32, the
reference's own model, over the latency frames only (see ``FULL_PASS``). Emulated times are labelled
emulated."""

from __future__ import annotations

import dataclasses
import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.deploy import bundle
from edgedrive.core.config import Config, EdgeConfig
from edgedrive.deploy.dataset import load_dataset
from edgedrive.core.sampling import evenly_spaced
from edgedrive.core.stage import StageError
from edgedrive.core.stats import median_spread, rmse_vs_reference
from edgedrive.core.source import SRC_DIR
from edgedrive.pi.runtimes import timing_label

log = logging.getLogger(__name__)

PRECISIONS = bundle.PRECISIONS
FULL_PASS = ("fp16", "int8")
"""The precisions the edge runs over every dataset frame: Table 5.4's RMSE and the gate's. fp32 on the
edge is the model the fp32 reference means came from, so its RMSE is only a numerics check (arm64
kernels against x86 ones, about 1e-7); it runs over the ``edge.latency_frames`` evenly spaced frames
that the timed passes use anyway. Its full pass cost 5.7 of the stage's 14 minutes on the emulated Pi
(4,123 frames at 82 ms) and measured nothing those frames do not."""
REPO_SRC = SRC_DIR



def run_batch(
    edge: EdgeConfig, bundle_dir: Path, work: Path, precision: str, repeats: int, dataset: str = "in.npz"
) -> dict[str, np.ndarray]:
    """``edgedrive.edge.batch`` on one runtime over ``work / dataset``; the bundle is mounted read-only."""
    from edgedrive.pi.emulator import EmulatedPi

    if edge.runtime == "remote":
        raise StageError("edge_eval needs a runtime it can start (rootfs, proot, container or host); remote serves PIL only")
    files = bundle.verify_bundle(bundle_dir)["files"]
    pi = EmulatedPi(edge, REPO_SRC)
    binds = {bundle_dir.resolve(): "/models", work: "/data:rw"}
    model_dir, data_dir = pi.guest_path(bundle_dir, binds), pi.guest_path(work, binds)
    out_name = f"out-{precision}-{edge.runtime}.npz"
    argv = [
        "-m", "edgedrive.edge.batch",
        "--encoder", f"{model_dir}/encoder.onnx", "--encoder-sha256", files["encoder.onnx"]["sha256"],
        "--actor", f"{model_dir}/actor.onnx", "--actor-sha256", files["actor.onnx"]["sha256"],
        "--dataset", f"{data_dir}/{dataset}", "--out", f"{data_dir}/{out_name}",
        "--repeats", str(repeats), "--latency-frames", str(edge.latency_frames), "--threads", str(edge.threads),
    ]
    proc = pi.run(argv, binds=binds, env={})
    if proc.returncode != 0:
        raise StageError(f"edge batch ({edge.runtime}, {precision}) failed with exit {proc.returncode}: {proc.stderr[-2000:]}")
    with np.load(work / out_name, allow_pickle=False) as out:
        return {k: out[k] for k in out.files}


def summarise(out: dict[str, np.ndarray], reference: np.ndarray, episode: np.ndarray) -> dict:
    """RMSE per episode and averaged over the whole dataset; ms per frame as the median over the timed
    repeats of each repeat's median (with the spread), and per episode from the full pass."""
    full_s = (out["encoder_s"] + out["actor_s"])[0]  # the first (or only) pass over every frame
    repeat_s = out["repeat_encoder_s"] + out["repeat_actor_s"]  # (repeats, K)
    episodes = np.unique(episode)
    rmse = [rmse_vs_reference(out["means"][episode == e], reference[episode == e]) for e in episodes]
    return {
        "rmse_per_episode": rmse,
        "rmse_mean": float(np.mean(rmse)),
        "rmse_all_frames": rmse_vs_reference(out["means"], reference),
        "ms_per_frame": median_spread(np.median(repeat_s, axis=1) * 1e3),
        "ms_per_episode": [float(np.median(full_s[episode == e]) * 1e3) for e in episodes],
        "encoder_ms_median": float(np.median(out["repeat_encoder_s"]) * 1e3),
        "actor_ms_median": float(np.median(out["repeat_actor_s"]) * 1e3),
    }


def evaluate(cfg: Config) -> dict:
    _, episodes = load_dataset(cfg.paths.dataset)
    pixels = np.concatenate([e["pixels"] for e in episodes])
    nav = np.concatenate([e["nav"] for e in episodes])
    reference = np.concatenate([e["mean"] for e in episodes])  # fp32 on the host, as driven
    episode = np.concatenate([np.full(len(e["nav"]), i, np.int32) for i, e in enumerate(episodes)])
    label = timing_label(cfg.edge.runtime)
    host_edge = dataclasses.replace(cfg.edge, runtime="host")
    report: dict = {"label": label, "runtime": cfg.edge.runtime, "frames": int(len(nav)), "precisions": {}}
    with tempfile.TemporaryDirectory(prefix="edge-eval-") as tmp:
        work = Path(tmp)
        np.savez(work / "in.npz", pixels=pixels, nav=nav, episode=episode)
        every = (slice(None), "in.npz")
        sampled = every
        if cfg.edge.latency_frames:  # 0: every frame, the sample is the whole set
            sample = evenly_spaced(len(nav), cfg.edge.latency_frames)
            np.savez(work / "in-sample.npz", pixels=pixels[sample], nav=nav[sample], episode=episode[sample])
            sampled = (sample, "in-sample.npz")
        for precision in PRECISIONS:
            bundle_dir = Path(cfg.paths.onnx) / precision
            rows, data = every if precision in FULL_PASS else sampled
            edge_out = run_batch(cfg.edge, bundle_dir, work, precision, cfg.edge.latency_repeats, data)
            host_out = run_batch(host_edge, bundle_dir, work, precision, cfg.edge.latency_repeats, data)
            edge_sum = summarise(edge_out, reference[rows], episode[rows])
            host_sum = summarise(host_out, reference[rows], episode[rows])
            report["precisions"][precision] = {
                "frames": int(len(edge_out["means"])),
                "rmse_per_episode": edge_sum["rmse_per_episode"],
                "rmse_mean": edge_sum["rmse_mean"],
                "rmse_all_frames": edge_sum["rmse_all_frames"],
                "host_rmse_mean": host_sum["rmse_mean"],
                "edge_ms_per_frame": edge_sum["ms_per_frame"],
                "edge_ms_per_episode": edge_sum["ms_per_episode"],
                "edge_encoder_ms": edge_sum["encoder_ms_median"],
                "edge_actor_ms": edge_sum["actor_ms_median"],
                "host_ms_per_frame": host_sum["ms_per_frame"],
                "host_ms_per_episode": host_sum["ms_per_episode"],
            }
            log.info(
                "%s: RMSE vs fp32 %.5f, %s %.2f ms/frame, host %.2f ms/frame",
                precision, edge_sum["rmse_mean"], label, edge_sum["ms_per_frame"]["median"], host_sum["ms_per_frame"]["median"],
            )
    fp32 = report["precisions"]["fp32"]["edge_ms_per_frame"]["median"]
    report["ratios"] = {
        f"{p}_over_fp32_{label}": report["precisions"][p]["edge_ms_per_frame"]["median"] / fp32 for p in ("fp16", "int8")
    }
    return report


def edge_eval_stage(cfg: Config) -> None:
    """DVC stage ``edge_eval``."""
    with tracking.stage_run("edge_eval", cfg, {"edge_runtime": cfg.edge.runtime}):
        import mlflow

        report = evaluate(cfg)
        label = report["label"]
        for precision, r in report["precisions"].items():
            mlflow.log_metrics(
                {
                    f"{precision}/rmse_vs_fp32": r["rmse_mean"],
                    f"{precision}/inference_ms_{label}": r["edge_ms_per_frame"]["median"],
                    f"{precision}/inference_ms_{label}_rel_spread": r["edge_ms_per_frame"]["rel_spread"],
                    f"{precision}/inference_ms_host": r["host_ms_per_frame"]["median"],
                }
            )
        mlflow.log_metrics({k: float(v) for k, v in report["ratios"].items()})
        path = Path(cfg.paths.metrics) / "edge_eval.json"
        atomic.write_json(path, report)
        mlflow.log_artifact(str(path))
        log.info("edge_eval: %s", json.dumps(report["ratios"]))
