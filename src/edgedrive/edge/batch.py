"""Offline inference over an evaluation dataset on the edge node: action means and per-frame timings.

    python -m edgedrive.edge.batch --encoder E --encoder-sha256 H --actor A --actor-sha256 H \\
        --dataset IN.npz --out OUT.npz [--repeats 3] [--latency-frames 0] [--threads 1] [--warmup 5]

IN.npz holds ``pixels`` uint8 [N,H,W,3] and ``nav`` float32 [N,K] (other arrays, e.g. ``episode``, are
ignored). Frames run one at a time (batch 1, as in the closed loop), encoder then actor, each timed
with ``time.perf_counter``; ``--warmup`` untimed frames come first. Every repeat must give exactly the
same means (onnxruntime on one thread is deterministic), else the run fails. OUT.npz (written to a
temporary name, then renamed) holds ``means`` float32 [N,2], ``encoder_s`` and ``actor_s`` float64 [R,N].
With ``--latency-frames K`` (0 < K < N) the whole dataset is run once (``means``, ``encoder_s`` and
``actor_s`` are then [1,N]) and the ``--repeats`` timed passes run over K evenly spaced frames only:
``repeat_index`` [K], ``repeat_encoder_s`` and ``repeat_actor_s`` [R,K]. Without it the repeat arrays
are the full passes. Emulated fp32 costs hundreds of ms a frame, so repeating the whole dataset is
out of reach there, while the spread of a latency needs only a sample.
One line of JSON goes to stdout: median milliseconds per frame and the machine. Used by the edge_eval
stage inside the emulated Pi, so: numpy, onnxruntime and the standard library only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from edgedrive.edge.models import EdgePolicy, add_model_arguments, load_policy_pair, resolve_model_arguments


class DatasetError(ValueError):
    """An evaluation dataset that lacks an array or has the wrong shapes for the models."""


def load_dataset(path: str | os.PathLike, policy: EdgePolicy) -> tuple[np.ndarray, np.ndarray]:
    """(pixels, nav) of an evaluation npz, checked against the models' shapes."""
    with np.load(path, allow_pickle=False) as data:
        missing = {"pixels", "nav"} - set(data.files)
        if missing:
            raise DatasetError(f"{path}: missing {sorted(missing)} (has {sorted(data.files)})")
        pixels, nav = data["pixels"], data["nav"]
    if pixels.dtype != np.uint8 or pixels.ndim != 4 or pixels.shape[1:] != policy.image_shape:
        raise DatasetError(f"{path}: pixels are {pixels.dtype} {list(pixels.shape)}, the encoder takes uint8 "
                           f"[N,{','.join(map(str, policy.image_shape))}]")
    if nav.dtype != np.float32 or nav.shape != (len(pixels), policy.nav_dim):
        raise DatasetError(f"{path}: nav is {nav.dtype} {list(nav.shape)}, expected float32 "
                           f"[{len(pixels)},{policy.nav_dim}]")
    if len(pixels) == 0:
        raise DatasetError(f"{path}: no frames")
    return np.ascontiguousarray(pixels), np.ascontiguousarray(nav)


def run_frames(policy: EdgePolicy, pixels: np.ndarray, nav: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(means [N,2], encoder seconds [N], actor seconds [N]), one frame at a time."""
    n = len(pixels)
    means = np.empty((n, 2), dtype=np.float32)
    encoder_s = np.empty(n, dtype=np.float64)
    actor_s = np.empty(n, dtype=np.float64)
    for i in range(n):
        t0 = time.perf_counter()
        latent = policy.encode(pixels[i:i + 1])
        t1 = time.perf_counter()
        means[i] = policy.actor_means(latent, nav[i:i + 1])[0]
        t2 = time.perf_counter()
        encoder_s[i], actor_s[i] = t1 - t0, t2 - t1
    return means, encoder_s, actor_s


def measure(policy: EdgePolicy, pixels: np.ndarray, nav: np.ndarray, repeats: int, warmup: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(means [N,2], encoder_s [R,N], actor_s [R,N]) over ``repeats`` passes after ``warmup`` untimed frames."""
    for i in range(warmup):
        j = i % len(pixels)
        policy.means(pixels[j:j + 1], nav[j:j + 1])
    means = None
    encoder_s, actor_s = [], []
    for r in range(repeats):
        m, enc, act = run_frames(policy, pixels, nav)
        if means is not None and not np.array_equal(m, means):
            rows = np.flatnonzero((m != means).any(axis=1))
            raise RuntimeError(f"repeat {r} gave different means than repeat 0 at {rows.size} frames "
                               f"(first: {rows[:5].tolist()}); onnxruntime should be deterministic here")
        means = m
        encoder_s.append(enc)
        actor_s.append(act)
    return means, np.stack(encoder_s), np.stack(actor_s)


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Save ``arrays`` to ``path`` through a temporary file in the same directory and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:  # a file object: np.savez would append ".npz" to a name
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def summary(means: np.ndarray, encoder_s: np.ndarray, actor_s: np.ndarray, threads: int) -> dict:
    return {
        "frames": int(means.shape[0]),
        "repeats": int(encoder_s.shape[0]),
        "encoder_ms_median": float(np.median(encoder_s) * 1e3),
        "actor_ms_median": float(np.median(actor_s) * 1e3),
        "total_ms_median": float(np.median(encoder_s + actor_s) * 1e3),
        "threads": threads,
        "machine": platform.machine(),
        "onnxruntime": ort.__version__,
    }


def _at_least(minimum: int):
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return value
    return parse


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.edge.batch", description=__doc__.split("\n\n")[0])
    add_model_arguments(parser)
    parser.add_argument("--dataset", required=True, help="input npz: pixels, nav")
    parser.add_argument("--out", required=True, help="output npz: means, encoder_s, actor_s")
    parser.add_argument("--repeats", type=_at_least(1), default=3, help="timed passes over the dataset")
    parser.add_argument("--latency-frames", type=_at_least(0), default=0,
                        help="time the repeats over this many evenly spaced frames (0: the whole dataset)")
    parser.add_argument("--threads", type=_at_least(1), default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--warmup", type=_at_least(0), default=5, help="untimed frames before the first pass")
    args = parser.parse_args(argv)
    resolve_model_arguments(parser, args)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        policy = load_policy_pair(args.encoder, args.encoder_sha256, args.actor, args.actor_sha256,
                                  threads=args.threads)
        pixels, nav = load_dataset(args.dataset, policy)
    except Exception as exc:  # integrity, contract, missing or malformed input: a message, not a traceback
        print(f"edge batch: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 2
    n = len(pixels)
    if 0 < args.latency_frames < n:
        means, encoder_s, actor_s = measure(policy, pixels, nav, 1, args.warmup)
        index = np.unique(np.linspace(0, n - 1, args.latency_frames).round().astype(np.int64))
        sub_means, rep_enc, rep_act = measure(policy, pixels[index], nav[index], args.repeats, 0)
        if not np.array_equal(sub_means, means[index]):
            raise RuntimeError("the latency passes gave different means than the full pass")
    else:
        means, encoder_s, actor_s = measure(policy, pixels, nav, args.repeats, args.warmup)
        index, rep_enc, rep_act = np.arange(n), encoder_s, actor_s
    write_npz(args.out, means=means, encoder_s=encoder_s, actor_s=actor_s,
              repeat_index=index, repeat_encoder_s=rep_enc, repeat_actor_s=rep_act)
    print(json.dumps(summary(means, encoder_s, actor_s, args.threads)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
