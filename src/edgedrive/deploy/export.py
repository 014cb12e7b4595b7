"""The ``export`` stage: the VAE's mean encoder and the PPO actor → an fp32 ONNX bundle, checked against
torch on real frames.

Both graphs carry their own preprocessing, so the edge node needs nothing but the two files (see
:mod:`edgedrive.deploy.bundle` for the contract): the encoder takes uint8 pixels and does /255 and NHWC→NCHW;
the actor takes the latent and the raw nav features and does the latent clip, the nav scaling and the
concatenation (:class:`~edgedrive.train.agent.StateBuilder`) before the Tanh MLP
(:class:`~edgedrive.train.agent.ActorMean`). The batch dimension is dynamic.

torch's default (dynamo) exporter needs onnxscript, which we do not install; the TorchScript exporter
(``dynamo=False``) handles these plain conv/linear graphs exactly.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn
from torch.nn import functional as F

from edgedrive.core import atomic
from edgedrive.deploy import bundle
from edgedrive.train.agent import NAV_DIM, ActorMean, StateBuilder, state_dim
from edgedrive.core.config import Config
from edgedrive.train.ppo_checkpoints import load_policy
from edgedrive.core.hashing import sha256_file
from edgedrive.core.sampling import evenly_spaced
from edgedrive.core.stage import StageError
from edgedrive.train.vae import VAE, MeanEncoder, load_vae

log = logging.getLogger(__name__)


class EdgeActor(nn.Module):
    """(latent, nav) → action mean: the state building and the actor MLP in one graph.

    The first layer is computed as W_latent · clip(latent) + W_nav · normalise(nav) + b instead of on the
    concatenated state: the same numbers in fp32, but an INT8 quantizer then gives the latent and the nav
    features a scale each. On the concatenation one scale spans the latent's ±5 range and quantizes the
    small nav features (lane offset / 3 m, heading / 0.5 rad) to a few steps: on the evaluation dataset
    that made the INT8 actor's throttle mean 0.0013 lower on average and its RMSE 0.0060 (split: 0.0042,
    no bias)."""

    def __init__(self, builder: StateBuilder, actor: ActorMean) -> None:
        super().__init__()
        self.builder, self.actor = builder, actor
        self.latent_dim = actor.net[0].in_features - NAV_DIM  # a constant: the weight slices fold at export

    def forward(self, latent: torch.Tensor, nav: torch.Tensor) -> torch.Tensor:
        b, net = self.builder, self.actor.net
        first, d = net[0], self.latent_dim
        clipped = latent.clamp(-b.latent_clip, b.latent_clip)
        h = F.linear(clipped, first.weight[:, :d]) + F.linear(b.normalise(nav), first.weight[:, d:], first.bias)
        for layer in list(net)[1:]:
            h = layer(h)
        return torch.tanh(h)  # ActorMean's output squashing


def edge_actor(policy: dict[str, Any]) -> EdgeActor:
    """The exportable actor of a policy file (as written by :func:`edgedrive.train.ppo_checkpoints.save_policy`)."""
    try:
        actor = ActorMean(state_dim(int(policy["latent_dim"])), [int(w) for w in policy["actor_hidden"]])
        actor.load_state_dict(policy["actor"])
        center = policy.get("nav_center")  # policy files before the nav centring: none, i.e. zeros
        builder = StateBuilder(float(policy["latent_clip"]), [float(s) for s in policy["nav_scale"]],
                               None if center is None else [float(c) for c in center])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise StageError(f"policy file does not hold a valid actor: {exc}") from None
    return EdgeActor(builder, actor).eval()


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], output: str, opset: int) -> None:
    dynamic = {name: {0: "N"} for name in [*inputs, output]}
    with warnings.catch_warnings():
        # the TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript (see module doc)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=inputs,
            output_names=[output],
            dynamic_axes=dynamic,
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )
    onnx.checker.check_model(str(path))


def export_encoder(vae: VAE, path: Path, opset: int) -> None:
    """The mean encoder: uint8 "pixels" [N, H, W, 3] → float32 "latent" [N, latent_dim]."""
    example = torch.zeros((2, vae.height, vae.width, 3), dtype=torch.uint8)
    _export(MeanEncoder(vae.encoder).eval(), (example,), path, [bundle.ENCODER_INPUT], bundle.ENCODER_OUTPUT, opset)


def export_actor(actor: EdgeActor, latent_dim: int, path: Path, opset: int) -> None:
    """The actor: float32 "latent" [N, latent_dim], "nav" [N, 5] → float32 "mean" [N, 2]."""
    example = (torch.zeros(2, latent_dim), torch.zeros(2, NAV_DIM))
    _export(actor, example, path, list(bundle.ACTOR_INPUTS), bundle.ACTOR_OUTPUT, opset)


def ort_session(path: str | Path, threads: int = 1) -> ort.InferenceSession:
    """An onnxruntime CPU session with a fixed thread count (the machine is shared; figures stay stable)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # warnings about unused initialisers etc. are not ours to act on
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def run_bundle(
    directory: str | Path, frames: np.ndarray, nav: np.ndarray, batch: int = 64, threads: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """(latents, action means) of a bundle's two models on frames + nav, in batches."""
    directory = Path(directory)
    encoder = ort_session(directory / bundle.ENCODER_FILE, threads)
    actor = ort_session(directory / bundle.ACTOR_FILE, threads)
    latents, means = [], []
    for start in range(0, len(frames), batch):
        latent = encoder.run(None, {bundle.ENCODER_INPUT: frames[start : start + batch]})[0]
        feeds = {bundle.ACTOR_INPUTS[0]: latent, bundle.ACTOR_INPUTS[1]: nav[start : start + batch]}
        latents.append(latent)
        means.append(actor.run(None, feeds)[0])
    return np.concatenate(latents), np.concatenate(means)


@torch.no_grad()
def parity(
    directory: Path, vae: VAE, actor: EdgeActor, frames: np.ndarray, nav: np.ndarray
) -> dict[str, float]:
    """Largest |torch − onnxruntime| of the latent, of the actor alone (same inputs) and end to end."""
    latent_t = MeanEncoder(vae.encoder).eval()(torch.from_numpy(frames))
    mean_t = actor(latent_t, torch.from_numpy(nav))
    latent_o, mean_o = run_bundle(directory, frames, nav)
    actor_o = ort_session(directory / bundle.ACTOR_FILE).run(
        None, {bundle.ACTOR_INPUTS[0]: latent_t.numpy(), bundle.ACTOR_INPUTS[1]: nav}
    )[0]
    return {
        "parity_latent_max_abs": float(np.abs(latent_o - latent_t.numpy()).max()),
        "parity_actor_max_abs": float(np.abs(actor_o - mean_t.numpy()).max()),
        "parity_mean_max_abs": float(np.abs(mean_o - mean_t.numpy()).max()),
    }


def export_fp32(cfg: Config) -> dict:
    """models (``paths.vae`` + ``paths.policy``) → the fp32 bundle in ``paths.onnx``/fp32, renamed into
    place only after the parity check on real frames passed; its metrics (logged to the active run)."""
    import mlflow

    from edgedrive.train import shards

    vae = load_vae(cfg.paths.vae)
    policy = load_policy(cfg.paths.policy)
    if int(policy.get("latent_dim", -1)) != vae.latent_dim:
        raise StageError(
            f"policy {cfg.paths.policy} expects latent_dim {policy.get('latent_dim')}, the VAE {cfg.paths.vae} "
            f"has {vae.latent_dim} (re-run train_ppo)"
        )
    actor = edge_actor(policy)
    frames, nav = shards.load_frames(cfg.paths.frames, with_nav=True)
    image_shape = [vae.height, vae.width, 3]
    if list(frames.shape[1:]) != image_shape:
        raise StageError(f"frames in {cfg.paths.frames} are {frames.shape[1:]}, the VAE expects {image_shape}")
    index = evenly_spaced(len(frames), cfg.export.parity_frames)
    frames, nav = frames[index], nav[index].astype(np.float32)
    source = {"vae_sha256": sha256_file(Path(cfg.paths.vae)), "policy_sha256": sha256_file(Path(cfg.paths.policy))}

    out = bundle.bundle_dir(cfg.paths.onnx, "fp32")
    with atomic.directory(out) as tmp:
        export_encoder(vae, tmp / bundle.ENCODER_FILE, cfg.export.opset)
        export_actor(actor, vae.latent_dim, tmp / bundle.ACTOR_FILE, cfg.export.opset)
        diffs = parity(tmp, vae, actor, frames, nav)
        log.info("parity on %d real frames: %s", len(frames), ", ".join(f"{k} {v:.3g}" for k, v in diffs.items()))
        failed = [f"{k} = {v:.3g}" for k, v in diffs.items() if not v <= cfg.export.parity_atol]  # NaN fails
        if failed:
            raise StageError(
                f"ONNX parity check failed: {', '.join(failed)} > export.parity_atol "
                f"{cfg.export.parity_atol:g} on {len(frames)} frames from {cfg.paths.frames}"
            )
        manifest = bundle.write_manifest(tmp, "fp32", vae.latent_dim, image_shape, float(policy["eval_sigma"]), source)
    metrics = {
        **diffs,
        "parity_frames": len(frames),
        "parity_atol": cfg.export.parity_atol,
        "opset": cfg.export.opset,
        "encoder_bytes": manifest["files"][bundle.ENCODER_FILE]["bytes"],
        "actor_bytes": manifest["files"][bundle.ACTOR_FILE]["bytes"],
    }
    mlflow.log_metrics({k: float(v) for k, v in metrics.items()})
    mlflow.log_artifact(str(out / bundle.MANIFEST_FILE), artifact_path="fp32")
    log.info("fp32 bundle in %s: encoder %d B, actor %d B", out, metrics["encoder_bytes"], metrics["actor_bytes"])
    return metrics


def export_stage(cfg: Config) -> None:
    """The DVC stage: models/vae.pt + models/policy.pt → the fp32 bundle, parity-checked, and its metrics."""
    import mlflow

    from edgedrive.core import tracking

    metrics_json = Path(cfg.paths.metrics) / "export.json"
    with tracking.stage_run("export", cfg):
        metrics = export_fp32(cfg)
        atomic.write_json(metrics_json, metrics)
        mlflow.log_artifact(str(metrics_json))
