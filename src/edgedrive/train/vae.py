"""The thesis's VAE on 80x160x3 semantic frames and the ``train_vae`` stage that trains it.

The encoder takes raw pixels (B, H, W, 3) in 0..255 and does its own preprocessing (float, /255, NCHW),
so the exported ONNX graph needs none. No BatchNorm: plain conv + ReLU keeps export and int8 simple.
The deterministic path (the mean, :class:`MeanEncoder`) is what the agent and the export use; sampling
belongs to training only.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from edgedrive.core import atomic
from edgedrive.train.class_weights import class_frequencies, class_weights, colour_codes, per_class_squared_error, pixel_weights
from edgedrive.core.config import Config
from edgedrive.core.progress import progress
from edgedrive.sim.palette import CLASSES
from edgedrive.train.model_files import load_checkpoint, save_checkpoint
from edgedrive.core.stage import StageError

log = logging.getLogger(__name__)

FORMAT = "edgedrive.vae/1"
CHANNELS = (32, 64, 128, 256)
"""Conv widths of the thesis's encoder (the decoder mirrors them)."""
KERNELS = (4, 3, 4, 3)
STRIDE = 2
HIDDEN = 1024
"""Width of the encoder's fully connected layer before the mean and log-variance heads."""


def conv_sizes(height: int, width: int) -> list[tuple[int, int]]:
    """Spatial size before and after each encoder conv (no padding), from (height, width) down."""
    sizes = [(height, width)]
    for k in KERNELS:
        h, w = sizes[-1]
        nxt = ((h - k) // STRIDE + 1, (w - k) // STRIDE + 1)
        if min(nxt) < 1:
            raise ValueError(f"image {height}x{width} is too small for the VAE's {len(KERNELS)} convolutions")
        sizes.append(nxt)
    return sizes


def frames_to_unit(x: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) pixels 0..255 → (B, 3, H, W) float in [0, 1]; the reconstruction target's layout."""
    return (x.to(torch.float32) / 255.0).permute(0, 3, 1, 2)


class Encoder(nn.Module):
    """Raw frames (B, H, W, 3), 0..255 → (mu, logvar), each (B, latent_dim)."""

    def __init__(
        self,
        latent_dim: int = 95,
        height: int = 80,
        width: int = 160,
        channels: Sequence[int] = CHANNELS,
        hidden: int = HIDDEN,
    ) -> None:
        super().__init__()
        if len(channels) != len(KERNELS):
            raise ValueError(f"channels must have {len(KERNELS)} widths, got {list(channels)}")
        self.latent_dim, self.height, self.width = latent_dim, height, width
        h, w = conv_sizes(height, width)[-1]
        layers: list[nn.Module] = []
        c_in = 3
        for c_out, k in zip(channels, KERNELS):
            layers += [nn.Conv2d(c_in, c_out, k, stride=STRIDE), nn.ReLU()]
            c_in = c_out
        self.conv = nn.Sequential(*layers, nn.Flatten())
        self.fc = nn.Sequential(nn.Linear(c_in * h * w, hidden), nn.ReLU())
        self.mu = nn.Linear(hidden, latent_dim)
        self.logvar = nn.Linear(hidden, latent_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.fc(self.conv(frames_to_unit(x)))
        return self.mu(h), self.logvar(h)


class MeanEncoder(nn.Module):
    """The deterministic encoder: frames → mu only (what the agent sees and what is exported)."""

    def __init__(self, encoder: Encoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)[0]


class Decoder(nn.Module):
    """Latent (B, latent_dim) → reconstruction (B, 3, H, W) in [0, 1], mirroring the encoder's convs."""

    def __init__(
        self, latent_dim: int = 95, height: int = 80, width: int = 160, channels: Sequence[int] = CHANNELS
    ) -> None:
        super().__init__()
        if len(channels) != len(KERNELS):
            raise ValueError(f"channels must have {len(KERNELS)} widths, got {list(channels)}")
        sizes = conv_sizes(height, width)
        self.base = (channels[-1], *sizes[-1])
        self.fc = nn.Sequential(nn.Linear(latent_dim, int(np.prod(self.base))), nn.ReLU())
        widths = [3, *channels]
        layers: list[nn.Module] = []
        for i in reversed(range(len(KERNELS))):
            k = KERNELS[i]
            # output_padding restores the rows/columns the strided conv dropped, so shapes match exactly
            pad = tuple((n - k) % STRIDE for n in sizes[i])
            layers.append(nn.ConvTranspose2d(widths[i + 1], widths[i], k, stride=STRIDE, output_padding=pad))
            layers.append(nn.ReLU() if i > 0 else nn.Sigmoid())
        self.deconv = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconv(self.fc(z).view(-1, *self.base))


class VAE(nn.Module):
    """Encoder + decoder; ``forward(x) -> (recon, mu, logvar)``, sampling z only in training mode."""

    def __init__(
        self,
        latent_dim: int = 95,
        height: int = 80,
        width: int = 160,
        channels: Sequence[int] = CHANNELS,
        hidden: int = HIDDEN,
    ) -> None:
        super().__init__()
        self.latent_dim, self.height, self.width = latent_dim, height, width
        self.channels, self.hidden = tuple(int(c) for c in channels), int(hidden)
        self.encoder = Encoder(latent_dim, height, width, channels, hidden)
        self.decoder = Decoder(latent_dim, height, width, channels)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu, logvar = self.encoder(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
        return self.decoder(z), mu, logvar


def vae_loss(
    recon: torch.Tensor,
    target: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    kl_weight: float,
    pixel_weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, mse, kl): squared error summed over pixels and KL to N(0, I), each averaged over the batch.
    ``pixel_weight`` (B, H, W), if given, weighs each pixel's error (all its channels alike)."""
    if recon.shape != target.shape:
        raise ValueError(f"recon {tuple(recon.shape)} and target {tuple(target.shape)} differ in shape")
    batch = recon.shape[0]
    sq = (recon - target).pow(2)
    if pixel_weight is not None:
        if pixel_weight.shape != (recon.shape[0], *recon.shape[2:]):
            raise ValueError(f"pixel_weight {tuple(pixel_weight.shape)} does not match recon {tuple(recon.shape)}")
        sq = sq * pixel_weight.unsqueeze(1)
    mse = sq.sum() / batch
    kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum() / batch
    return mse + kl_weight * kl, mse, kl


def save_vae(path: str | Path, model: VAE, cfg_dict: dict[str, Any] | None = None) -> None:
    """Write the checkpoint atomically; ``cfg_dict`` (plain values, e.g. the vae config) is stored with it."""
    checkpoint = {
        "format": FORMAT,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "latent_dim": model.latent_dim,
        "image_shape": [model.height, model.width, 3],
        "channels": list(model.channels),
        "hidden": model.hidden,
        "config": dict(cfg_dict or {}),
    }
    save_checkpoint(checkpoint, path)


def load_vae(path: str | Path) -> VAE:
    """The VAE of a checkpoint written by :func:`save_vae`, in eval mode."""
    checkpoint = load_checkpoint(path, FORMAT, "VAE checkpoint", "train_vae")
    try:
        height, width, _ = checkpoint["image_shape"]
        model = VAE(
            int(checkpoint["latent_dim"]),
            int(height),
            int(width),
            checkpoint.get("channels", CHANNELS),
            checkpoint.get("hidden", HIDDEN),
        )
        model.load_state_dict(checkpoint["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise StageError(f"VAE checkpoint {path} does not hold a valid model: {exc}") from None
    return model.eval()


# --- the train_vae stage -------------------------------------------------------------------------------


@dataclasses.dataclass
class EpochStats:
    epoch: int
    train_loss: float
    train_kl: float
    val_loss: float
    val_mse_per_pixel: float
    frames_per_s: float


@dataclasses.dataclass(frozen=True)
class Weighting:
    """The per-class pixel weights of the reconstruction loss (see :mod:`edgedrive.train.class_weights`)."""

    names: tuple[str, ...]
    codes: torch.Tensor
    frequencies: np.ndarray
    weights: torch.Tensor
    power: float

    @classmethod
    def from_frames(cls, frames: np.ndarray, power: float) -> "Weighting":
        names = tuple(CLASSES)
        palette = [CLASSES[n] for n in names]
        freq = class_frequencies(frames, palette)
        return cls(
            names,
            torch.from_numpy(colour_codes(palette)),
            freq,
            torch.from_numpy(class_weights(freq, power)).float(),
            power,
        )

    def of(self, x: torch.Tensor) -> torch.Tensor | None:
        """(B, H, W) pixel weights of the uint8 batch ``x``, or None when the loss is plain MSE."""
        return pixel_weights(x, self.codes, self.weights) if self.power > 0 else None


@dataclasses.dataclass
class Evaluation:
    loss: float
    """Loss per frame, with the training loss's weighting."""
    mse_per_pixel: float
    """Unweighted squared error per pixel value (comparable across weightings)."""
    mse_per_class: dict[str, float]
    """Squared error per pixel value on the pixels of each class (nan when the class is absent)."""


@torch.no_grad()
def evaluate(
    model: VAE, frames: np.ndarray, index: np.ndarray, batch_size: int, kl_weight: float, weighting: Weighting
) -> Evaluation:
    """Loss, squared error per pixel value and per class over ``frames[index]``, decoding the mean."""
    model.eval()
    total = sq_err = 0.0
    class_err = torch.zeros(len(weighting.names), dtype=torch.float64)
    class_px = torch.zeros(len(weighting.names), dtype=torch.float64)
    for start in range(0, len(index), batch_size):
        x = torch.from_numpy(frames[index[start : start + batch_size]])
        recon, mu, logvar = model(x)
        target = frames_to_unit(x)
        loss, _, _ = vae_loss(recon, target, mu, logvar, kl_weight, weighting.of(x))
        total += loss.item() * len(x)
        sq_err += (recon - target).pow(2).sum().item()
        err, px = per_class_squared_error(recon, x, weighting.codes)
        class_err += err.double()
        class_px += px.double()
    per_class = {
        name: (float(class_err[k] / (3 * class_px[k])) if class_px[k] > 0 else float("nan"))
        for k, name in enumerate(weighting.names)
    }
    return Evaluation(
        total / len(index), sq_err / (len(index) * 3 * frames.shape[1] * frames.shape[2]), per_class
    )


def train_epoch(
    model: VAE,
    optimizer: torch.optim.Optimizer,
    frames: np.ndarray,
    index: np.ndarray,
    batch_size: int,
    kl_weight: float,
    weighting: Weighting,
    generator: torch.Generator,
    desc: str,
) -> tuple[float, float, float]:
    """One pass over ``frames[index]`` in shuffled batches; (loss per frame, KL per frame, frames/s)."""
    model.train()
    order = index[torch.randperm(len(index), generator=generator).numpy()]
    total = kl_sum = 0.0
    started = time.perf_counter()
    for start in progress(range(0, len(order), batch_size), desc, "batch", every_s=30.0):
        # frames stay uint8 in memory; only the batch becomes float
        x = torch.from_numpy(frames[order[start : start + batch_size]])
        recon, mu, logvar = model(x)
        loss, _, kl = vae_loss(recon, frames_to_unit(x), mu, logvar, kl_weight, weighting.of(x))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += loss.item() * len(x)
        kl_sum += kl.item() * len(x)
    seconds = time.perf_counter() - started
    return total / len(order), kl_sum / len(order), len(order) / seconds


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (train, val) index split; at least one frame on each side."""
    if n < 2:
        raise StageError(f"the VAE needs at least 2 frames (one for validation), got {n}")
    n_val = min(max(1, round(n * val_fraction)), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def reconstruction_grid(inputs: np.ndarray, recons: np.ndarray, path: Path) -> None:
    """PNG with the input frames on top and their reconstructions below, written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = len(inputs)
    h, w = inputs.shape[1:3]
    col = 2.0  # inches per image column; rows keep the frame's aspect
    fig = Figure(figsize=(col * n + 0.6, 2 * col * h / w + 0.5))
    FigureCanvasAgg(fig)  # Agg without touching the global pyplot backend
    axes = fig.subplots(2, n, squeeze=False)
    for i in range(n):
        for row, (img, title) in enumerate(((inputs[i], "input"), (recons[i], "reconstruction"))):
            ax = axes[row][i]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_ylabel(title)
    fig.tight_layout()
    with atomic.target(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)


def loss_csv(history: list[EpochStats]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["epoch", "train_loss", "val_loss"])
    for s in history:
        writer.writerow([s.epoch, f"{s.train_loss:.6g}", f"{s.val_loss:.6g}"])
    return out.getvalue()


def train_vae_stage(cfg: Config) -> None:
    """The DVC stage: frames → models/vae.pt, the loss plot, metrics and a reconstruction grid."""
    import mlflow

    from edgedrive.train import shards
    from edgedrive.core import tracking

    v = cfg.vae
    frames = shards.load_frames(cfg.paths.frames)
    assert isinstance(frames, np.ndarray)
    n, height, width = frames.shape[:3]
    if (height, width) != (cfg.env.image.height, cfg.env.image.width):
        raise StageError(
            f"frames in {cfg.paths.frames} are {height}x{width}, env.image says "
            f"{cfg.env.image.height}x{cfg.env.image.width} (re-run the collect stage)"
        )
    train_idx, val_idx = split_indices(n, v.val_fraction, v.seed)
    torch.set_num_threads(v.num_threads)
    torch.manual_seed(v.seed)
    generator = torch.Generator().manual_seed(v.seed)
    model = VAE(v.latent_dim, height, width, tuple(v.channels), v.hidden)
    optimizer = torch.optim.Adam(model.parameters(), lr=v.lr)
    # class shares from the training split only, so validation stays unseen
    weighting = Weighting.from_frames(frames[train_idx], v.class_weight_power)
    log.info("training on %d frames, validating on %d, %d epochs", len(train_idx), len(val_idx), v.epochs)
    log.info(
        "pixel weights (power %.2f): %s", v.class_weight_power,
        ", ".join(f"{n} {f:.4f} → {w:.2f}" for n, f, w in zip(weighting.names, weighting.frequencies, weighting.weights.tolist())),
    )

    plot_csv = Path(cfg.paths.plots) / "train_vae" / "loss.csv"
    metrics_json = Path(cfg.paths.metrics) / "train_vae.json"
    grid_png = Path(cfg.paths.reports) / "vae_reconstructions.png"
    history: list[EpochStats] = []
    started = time.perf_counter()
    with tracking.stage_run("train_vae", cfg):
        for epoch in range(1, v.epochs + 1):
            train_loss, train_kl, fps = train_epoch(
                model, optimizer, frames, train_idx, v.batch_size, v.kl_weight, weighting, generator,
                f"epoch {epoch}/{v.epochs}",
            )
            val = evaluate(model, frames, val_idx, v.batch_size, v.kl_weight, weighting)
            stats = EpochStats(epoch, train_loss, train_kl, val.loss, val.mse_per_pixel, fps)
            history.append(stats)
            mlflow.log_metrics(
                {
                    "train_loss": train_loss,
                    "val_loss": val.loss,
                    "val_mse_per_pixel": val.mse_per_pixel,
                    "train_kl": train_kl,
                    "vae_frames_per_s": fps,
                    **{f"val_mse_{name}": e for name, e in val.mse_per_class.items() if e == e},
                },
                step=epoch,
            )
            log.info(
                "epoch %d/%d train_loss %.2f val_loss %.2f val_mse_per_pixel %.5f (%s) train_kl %.2f, %.1f frames/s",
                epoch, v.epochs, train_loss, val.loss, val.mse_per_pixel,
                " ".join(f"{n} {e:.4f}" for n, e in val.mse_per_class.items()), train_kl, fps,
            )
        seconds = time.perf_counter() - started

        # outputs only now, each renamed into place, so an interrupted run leaves none
        shown = val_idx[: min(v.grid_images, len(val_idx))]
        model.eval()
        with torch.no_grad():
            recon = model(torch.from_numpy(frames[shown]))[0]
        recon_img = (recon.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
        reconstruction_grid(frames[shown], recon_img, grid_png)
        atomic.write_text(plot_csv, loss_csv(history))
        last = history[-1]
        atomic.write_json(
            metrics_json,
            {
                "train_loss": last.train_loss,
                "val_loss": last.val_loss,
                "val_mse_per_pixel": last.val_mse_per_pixel,
                **{f"val_mse_{name}": e for name, e in val.mse_per_class.items() if e == e},
                "class_weight_power": v.class_weight_power,
                **{f"pixel_weight_{n}": w for n, w in zip(weighting.names, weighting.weights.tolist())},
                **{f"pixel_share_{n}": float(f) for n, f in zip(weighting.names, weighting.frequencies)},
                "frames_per_s": last.frames_per_s,
                "n_train": len(train_idx),
                "n_val": len(val_idx),
                "epochs": v.epochs,
                "seconds": round(seconds, 2),
            },
        )
        save_vae(cfg.paths.vae, model, dataclasses.asdict(v))
        for path in (grid_png, plot_csv, metrics_json):
            mlflow.log_artifact(str(path))
