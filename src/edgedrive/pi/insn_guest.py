"""Run inside the emulated Pi under the instruction counter: one encoder and one actor call per frame,
each between the counter's markers (:func:`edgedrive.pi.insn_count.mark`).

    python insn_guest.py ENCODER.onnx ACTOR.onnx INPUTS.npz FRAMES [WARMUP]
    python insn_guest.py --bundles INPUTS.npz FRAMES WARMUP BUNDLE_DIR...

The second form runs each bundle directory's encoder.onnx and actor.onnx in turn, as the first form
runs one, and after each a section marker (tag 7, :data:`SECTION`): the timing plugin then writes that
bundle's regions as a section of their own and clears its counts (not its caches), so one guest process
times many candidate bundles (the quantize stage's search).

INPUTS.npz holds ``pixels`` uint8 [N,H,W,3] and ``nav`` float32 [N,K]; frames 0..FRAMES-1 are counted
(cycling through N), after WARMUP uncounted calls (default 10). The first calls of a process execute
more: on the tiny test models the actor's count fell 6 % over its first 8 frames (onnxruntime's arena
and Python's caches warming), then held within 0.3 %; frame i of two processes counted the same.
Tags: 0 the encoder, 1 the actor, 2 the warm-up calls (the timing plugin starts simulating the caches at
the first marker, so that the counted calls find them as warm as the warm-up left them). One onnxruntime
thread: the counter is exact for one thread only.
Imports numpy, onnxruntime and the edge package, as the edge node does.
"""

from __future__ import annotations

import sys

import numpy as np

from edgedrive.edge.models import load_policy_pair, sha256_file
from edgedrive.pi.insn_count import mark

ENCODER, ACTOR, WARMUP, SECTION = 0, 1, 2, 7
DEFAULT_WARMUP = 10


def main(argv: list[str]) -> int:
    if argv[:1] == ["--bundles"] and len(argv) >= 5:
        inputs, frames, warmup = argv[1], int(argv[2]), int(argv[3])
        for directory in argv[4:]:
            run(f"{directory}/encoder.onnx", f"{directory}/actor.onnx", inputs, frames, warmup)
            mark(SECTION, False)
            mark(SECTION, True)
        return 0
    if len(argv) not in (4, 5):
        print(__doc__, file=sys.stderr)
        return 64
    run(argv[0], argv[1], argv[2], int(argv[3]), int(argv[4]) if len(argv) == 5 else DEFAULT_WARMUP)
    return 0


def run(encoder: str, actor: str, inputs: str, frames: int, warmup: int) -> None:
    """One bundle: ``warmup`` uncounted calls (tag 2), then ``frames`` encoder (tag 0) and actor (tag 1) calls."""
    policy = load_policy_pair(encoder, sha256_file(encoder), actor, sha256_file(actor), threads=1)
    with np.load(inputs) as data:
        pixels, nav = data["pixels"], data["nav"].astype(np.float32)
    n = len(pixels)
    mark(WARMUP, False)
    for i in range(warmup):
        policy.actor_means(policy.encode(pixels[i % n: i % n + 1]), nav[i % n: i % n + 1])
    mark(WARMUP, True)
    for i in range(frames):
        frame, features = pixels[i % n: i % n + 1], nav[i % n: i % n + 1]
        mark(ENCODER, False)
        latent = policy.encode(frame)
        mark(ENCODER, True)
        mark(ACTOR, False)
        policy.actor_means(latent, features)
        mark(ACTOR, True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
