"""The deployment benchmark (figures, not tests), in one run:

  * protocol overhead: serialise + loopback round trip of one 80x160x3 frame against an edge server with a
    trivial model on the host (target ≤ 1 ms per step), over a plain and an authenticated link (edge.auth:
    every frame sealed), alternated in blocks, and their ratio;
  * for each precision's bundle (``paths.onnx``, from ``dvc repro``): encoder + actor latency per frame on
    the emulated Pi and on the host, and the emulated INT8/FP32 and FP16/FP32 ratios;
  * the instruction counter (:mod:`edgedrive.pi.insn_count`) on the INT8 bundle: guest instructions per frame
    of the encoder and the actor, their spread across processes, and the counter's overhead (counted
    against uncounted guest processes, alternated, as a ratio of median wall times).

    python -m edgedrive.bench.edge [--steps 500] [--frames 20] [--count-processes 3] [--params params.yaml]
                                   [--no-bundles]

Logged to MLflow as run ``bench_edge``. Emulated figures are labelled emulated: they are not Pi timings.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from edgedrive.deploy import bundle
from edgedrive.core.config import Config, load
from edgedrive.evaluate.edge_node import EdgeNode, client_for
from edgedrive.train.shards import load_frames
from edgedrive.core.stats import median_spread
from edgedrive.core.sampling import evenly_spaced
from edgedrive.core.source import SRC_DIR

TARGET_PROTOCOL_MS = 1.0


def protocol_overhead(cfg: Config, steps: int, block: int = 50) -> dict[str, float]:
    """Median ms per step of serialise / round trip / edge compute / communication against a trivial model,
    over a plain link and an authenticated one (handshake done, every frame sealed): the two servers run
    side by side and the steps alternate between them in blocks, so the machine's load falls on both
    alike; the cost of authentication is their ratio in this one run."""
    from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="bench-edge-") as tmp:
        root = Path(tmp)
        save(encoder_graph(rng), root / bundle.ENCODER_FILE)
        save(actor_graph(rng), root / bundle.ACTOR_FILE)
        bundle.write_manifest(root, "fp32", 95, [80, 160, 3], 0.2, {"vae_sha256": "trivial", "policy_sha256": "trivial"})
        edge = dataclasses.replace(cfg.edge, runtime="host", port=0)
        pixels = rng.integers(0, 256, (80, 160, 3), dtype=np.uint8)
        nav = rng.normal(size=5).astype(np.float32)
        timings: dict[str, dict[str, list[float]]] = {"plain": {}, "auth": {}}
        with contextlib.ExitStack() as stack:
            clients = {}
            for mode in ("plain", "auth"):
                node = stack.enter_context(EdgeNode(edge, root, sigma=0.2, seed=0, deterministic=True,
                                                    authenticate=mode == "auth"))
                clients[mode] = stack.enter_context(client_for(node, edge))
            for client in clients.values():  # warm-up steps are not counted
                for _ in range(20):
                    client.request(pixels, nav)
            rounds = max(1, -(-steps // block))
            for r in range(rounds):
                for mode in (("plain", "auth") if r % 2 == 0 else ("auth", "plain")):
                    for _ in range(block):
                        _, _, t = clients[mode].request(pixels, nav)
                        for key, value in t.items():
                            timings[mode].setdefault(key, []).append(value * 1e3)
    out = {f"protocol/{k}_ms_median": float(np.median(v)) for k, v in timings["plain"].items()}
    out.update({f"protocol/auth_{k}_ms_median": float(np.median(v)) for k, v in timings["auth"].items()})
    out["protocol/auth_cost_ratio"] = out["protocol/auth_loop_ms_median"] / out["protocol/loop_ms_median"]
    out["protocol/auth_added_ms"] = out["protocol/auth_loop_ms_median"] - out["protocol/loop_ms_median"]
    return out


def bundle_latencies(cfg: Config, pixels: np.ndarray, nav: np.ndarray, frames: int) -> dict[str, float]:
    """Per precision: median ms per frame (3 timed passes over ``frames`` of collect's frames, evenly
    spread) emulated and on the host."""
    from edgedrive.evaluate.edge_eval import run_batch
    from edgedrive.pi.runtimes import timing_label

    pick = evenly_spaced(len(pixels), frames)
    out: dict[str, float] = {}
    label = timing_label(cfg.edge.runtime)
    with tempfile.TemporaryDirectory(prefix="bench-edge-") as tmp:
        work = Path(tmp)
        np.savez(work / "in.npz", pixels=pixels[pick], nav=nav[pick], episode=np.zeros(frames, np.int32))
        for precision in bundle.PRECISIONS:
            bundle_dir = Path(cfg.paths.onnx) / precision
            for name, edge in ((label, cfg.edge), ("host", dataclasses.replace(cfg.edge, runtime="host"))):
                result = run_batch(dataclasses.replace(edge, latency_frames=0), bundle_dir, work, precision, repeats=3)
                per_repeat = np.median(result["encoder_s"] + result["actor_s"], axis=1) * 1e3
                spread = median_spread(per_repeat)
                out[f"{precision}/ms_per_frame_{name}"] = spread["median"]
                out[f"{precision}/ms_per_frame_{name}_rel_spread"] = spread["rel_spread"]
    for precision in ("fp16", "int8"):
        for name in (label, "host"):
            out[f"ratio/{precision}_over_fp32_{name}"] = out[f"{precision}/ms_per_frame_{name}"] / out[f"fp32/ms_per_frame_{name}"]
    return out


def counting(cfg: Config, pixels: np.ndarray, nav: np.ndarray, frames: int, processes: int) -> dict[str, float]:
    """The instruction counter on the INT8 bundle: counts per frame, spread, overhead (see insn_count)."""
    from edgedrive.pi import insn_count

    src = SRC_DIR
    prefix, rootfs, plugin = insn_count.setup_counter(cfg.edge, src)
    with tempfile.TemporaryDirectory(prefix="bench-edge-count-") as tmp:
        inputs = insn_count.write_inputs(Path(tmp) / "in.npz", pixels, nav, frames)
        figures = insn_count.counting_overhead(prefix, rootfs, plugin, Path(cfg.paths.onnx) / "int8", inputs, src,
                                               frames, processes)
    return {f"count/int8_{key}": float(value) for key, value in figures.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.bench.edge", description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=500, help="round trips for the protocol overhead")
    parser.add_argument("--frames", type=int, default=20, help="frames per timed pass for each bundle")
    parser.add_argument("--count-processes", type=int, default=3,
                        help="counted (and as many uncounted) guest processes for the instruction counter; 0: skip")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--no-bundles", action="store_true", help="only the protocol overhead")
    args = parser.parse_args(argv)
    cfg = load(args.params)
    figures = protocol_overhead(cfg, args.steps)
    if not args.no_bundles:
        missing = [p for p in bundle.PRECISIONS if not (Path(cfg.paths.onnx) / p / bundle.MANIFEST_FILE).is_file()]
        if missing:
            print(f"error: bundles missing for {missing} in {cfg.paths.onnx}: run `dvc repro quantize` first", file=sys.stderr)
            return 1
        pixels, nav = load_frames(cfg.paths.frames, with_nav=True)  # once, for both
        figures.update(bundle_latencies(cfg, pixels, nav, args.frames))
        if args.count_processes > 0:
            figures.update(counting(cfg, pixels, nav, args.frames, args.count_processes))
    width = max(len(k) for k in figures)
    print(f"{'figure':<{width}}  value")
    for key, value in figures.items():
        print(f"{key:<{width}}  {value:10.4f}")
    overhead = figures["protocol/loop_ms_median"]
    print(f"protocol overhead per step (host loopback): {overhead:.3f} ms, target <= {TARGET_PROTOCOL_MS} ms: "
          f"{'met' if overhead <= TARGET_PROTOCOL_MS else 'NOT met'}")
    print(f"authenticated link: {figures['protocol/auth_loop_ms_median']:.3f} ms per step, "
          f"{figures['protocol/auth_cost_ratio']:.2f}x the plain link in this run "
          f"(+{figures['protocol/auth_added_ms']:.3f} ms)")
    print("(emulated = qemu-user Cortex-A72 on this host: not Raspberry Pi timings; count/ = arm64 guest "
          "instructions under qemu, which the host's load does not move)")
    import mlflow

    from edgedrive.core.tracking import tracking_uri

    mlflow.set_tracking_uri(tracking_uri(cfg))
    mlflow.set_experiment(cfg.tracking.experiment)
    with mlflow.start_run(run_name="bench_edge", tags={"stage": "bench_edge"}):
        mlflow.log_metrics(figures)
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
