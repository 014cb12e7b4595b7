"""Per-class pixel weights for the VAE's reconstruction loss (pure functions).

A semantic frame is 71 % off-road, 22 % road, 6 % lane marking and 0.15 % other cars (measured on the
default collect stage's 12,000 frames). Summed squared error weighs every pixel alike, so a VAE can
drop the cars and the dashed centre line and lose almost nothing; the agent then cannot see them.
Weighting a pixel by its class's frequency to the power ``-power`` (0 = the thesis's plain MSE,
1 = full inverse frequency), normalised so the average pixel weight over the frames stays 1, keeps the
loss's scale and makes rare classes count.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

MIN_FREQUENCY = 1e-6
"""Floor on a class's frequency, so a class absent from the frames gets a finite weight."""


def rgb_codes(rgb):
    """One int per RGB triple of the last axis (r * 65536 + g * 256 + b), for an int64 numpy array or
    torch tensor."""
    return rgb[..., 0] * 65536 + rgb[..., 1] * 256 + rgb[..., 2]


def colour_codes(palette: Sequence[Sequence[int]]) -> np.ndarray:
    """One int per palette colour."""
    return rgb_codes(np.asarray(palette, dtype=np.int64).reshape(-1, 3))


def class_frequencies(frames: np.ndarray, palette: Sequence[Sequence[int]], chunk: int = 512) -> np.ndarray:
    """Share of the pixels of ``frames`` (N, H, W, 3 uint8) that have each palette colour; pixels of no
    palette colour count for none of them, so the shares may sum below 1."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (N, H, W, 3), got {frames.shape}")
    codes = colour_codes(palette)
    counts = np.zeros(len(codes), dtype=np.int64)
    for start in range(0, len(frames), chunk):
        pix = rgb_codes(frames[start : start + chunk].astype(np.int64))
        counts += (pix[..., None] == codes).sum(axis=tuple(range(pix.ndim)))
    total = frames.shape[0] * frames.shape[1] * frames.shape[2]
    return counts / max(total, 1)


def class_weights(frequencies: Sequence[float], power: float) -> np.ndarray:
    """w_k ∝ f_k ** -power, scaled so that Σ f_k w_k = Σ f_k (the average pixel weight is unchanged)."""
    if power < 0:
        raise ValueError(f"class_weight_power must be ≥ 0, got {power}")
    f = np.asarray(frequencies, dtype=np.float64)
    if f.ndim != 1 or (f < 0).any() or f.sum() > 1 + 1e-9:
        raise ValueError(f"frequencies must be non-negative shares summing to at most 1, got {f.tolist()}")
    if f.sum() == 0:  # no pixel of any class: every pixel keeps weight 1
        return np.ones_like(f)
    raw = np.maximum(f, MIN_FREQUENCY) ** -power
    return raw * f.sum() / float((f * raw).sum())


def pixel_weights(frames: torch.Tensor, codes: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """(B, H, W) weight of each pixel of ``frames`` (B, H, W, 3 uint8): its class's weight, or 1 for a
    colour outside the palette."""
    pix = rgb_codes(frames.to(torch.int64))
    match = pix.unsqueeze(-1) == codes  # (B, H, W, K)
    known = match.any(-1)
    w = (match.to(weights.dtype) * weights).sum(-1)
    return torch.where(known, w, torch.ones_like(w))


def per_class_squared_error(
    recon: torch.Tensor, frames: torch.Tensor, codes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum of squared error per class over its pixels and channels, pixel count per class); recon is
    (B, 3, H, W) in [0, 1], frames (B, H, W, 3) uint8."""
    target = frames.permute(0, 3, 1, 2).to(recon.dtype) / 255.0
    err = (recon - target).pow(2).sum(1)  # (B, H, W)
    pix = rgb_codes(frames.to(torch.int64))
    match = (pix.unsqueeze(-1) == codes).to(err.dtype)  # (B, H, W, K)
    return (match * err.unsqueeze(-1)).sum((0, 1, 2)), match.sum((0, 1, 2))
