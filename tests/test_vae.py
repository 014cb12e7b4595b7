"""The VAE: shapes, the deterministic mean path, the loss's known answers, checkpoints, and a real
train_vae stage on a small set of structured frames."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from edgedrive.train import shards
from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, from_dict
from edgedrive.core.stage import StageError
from edgedrive.train.vae import VAE, Decoder, Encoder, MeanEncoder, load_vae, save_vae, train_vae_stage, vae_loss

H, W = 80, 160


@pytest.fixture(scope="module")
def smoke_params() -> dict:
    return compose_params(["experiment=smoke"])


def make_frames(n: int, seed: int = 0) -> np.ndarray:
    """Semantic-looking frames: a road band, lane marks and a few coloured vehicle boxes."""
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, H, W, 3), np.uint8)
    frames[:] = (30, 120, 30)
    for f in frames:
        top = int(rng.integers(15, 35))
        f[top : top + 30] = (90, 90, 90)
        f[top + 14 : top + 16, ::12] = (255, 255, 255)
        for _ in range(int(rng.integers(1, 4))):
            y, x = int(rng.integers(top, top + 22)), int(rng.integers(0, W - 20))
            f[y : y + 8, x : x + 18] = rng.integers(0, 256, 3)
        f[top + 10 : top + 18, 40:58] = (200, 30, 30)  # the ego
    return frames


def write_frames(directory: Path, frames: np.ndarray, shard_size: int = 64) -> None:
    entries = [
        shards.write_shard(directory, i, frames[s : s + shard_size], np.zeros((len(frames[s : s + shard_size]), 5)))
        for i, s in enumerate(range(0, len(frames), shard_size))
    ]
    shards.write_manifest(directory, entries, {"source": "test"})


def stage_config(params: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Config:
    cfg = from_dict(params)
    p = cfg.paths
    p.frames, p.vae = str(tmp_path / "data" / "frames"), str(tmp_path / "models" / "vae.pt")
    p.metrics, p.plots, p.reports = (str(tmp_path / d) for d in ("metrics", "plots", "reports"))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.chdir(tmp_path)  # MLflow's default artifact root is relative to the working directory
    return cfg


def test_shapes_for_80x160():
    torch.manual_seed(0)
    model = VAE(95, H, W)
    x = torch.randint(0, 256, (3, H, W, 3), dtype=torch.uint8)
    recon, mu, logvar = model(x)
    assert recon.shape == (3, 3, H, W)
    assert mu.shape == logvar.shape == (3, 95)
    assert 0 <= recon.min() and recon.max() <= 1
    # float input in 0..255 means the same as uint8
    assert torch.allclose(model.encoder(x)[0], model.encoder(x.float())[0], atol=1e-5)


@pytest.mark.parametrize("hw", [(80, 160), (64, 64), (81, 163)])
def test_decoder_output_is_exactly_the_image(hw):
    decoder = Decoder(16, *hw)
    out = decoder(torch.randn(2, 16))
    assert out.shape == (2, 3, *hw)
    assert 0 <= out.min() and out.max() <= 1


def test_mean_encoder_is_deterministic_and_equals_mu():
    torch.manual_seed(0)
    encoder = Encoder(95, H, W)
    x = torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8)
    mean = MeanEncoder(encoder).eval()
    assert torch.equal(mean(x), mean(x))
    assert torch.equal(mean(x), encoder(x)[0])


def test_vae_samples_in_training_and_not_in_eval():
    torch.manual_seed(0)
    model = VAE(95, H, W)
    x = torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8)
    model.eval()
    assert torch.equal(model(x)[0], model(x)[0])
    model.train()
    assert not torch.equal(model(x)[0], model(x)[0])


def test_vae_loss_zero_kl_at_the_prior():
    recon = torch.full((2, 3, 4, 5), 0.5)
    target = torch.zeros(2, 3, 4, 5)
    total, mse, kl = vae_loss(recon, target, torch.zeros(2, 7), torch.zeros(2, 7), kl_weight=1.0)
    assert kl.item() == 0.0
    assert mse.item() == pytest.approx(0.25 * 3 * 4 * 5)  # summed over pixels, averaged over the batch
    assert total.item() == pytest.approx(mse.item())


def test_vae_loss_hand_computed():
    # batch of 2, one pixel value and a 2-d latent each
    recon = torch.tensor([[0.5], [1.0]])
    target = torch.tensor([[0.0], [0.0]])
    mu = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(2.0)], [0.0, 0.0]])
    total, mse, kl = vae_loss(recon, target, mu, logvar, kl_weight=0.5)
    # mse: (0.25 + 1) / 2; kl terms: mu=1 → 0.5, var=2 → 0.5*(2-1-ln2), mu=2 → 2
    expected_kl = (0.5 + 0.5 * (1 - math.log(2.0)) + 2.0) / 2
    assert mse.item() == pytest.approx(0.625)
    assert kl.item() == pytest.approx(expected_kl)
    assert total.item() == pytest.approx(0.625 + 0.5 * expected_kl)


def test_vae_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shape"):
        vae_loss(torch.zeros(1, 3, 4, 4), torch.zeros(1, 4, 4, 3), torch.zeros(1, 2), torch.zeros(1, 2), 1.0)


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    model = VAE(95, H, W).eval()
    path = tmp_path / "models" / "vae.pt"
    save_vae(path, model, {"latent_dim": 95})
    loaded = load_vae(path)
    assert not loaded.training
    x = torch.randint(0, 256, (2, H, W, 3), dtype=torch.uint8)
    assert torch.equal(loaded(x)[0], model(x)[0])
    assert [p.name for p in path.parent.iterdir()] == ["vae.pt"]  # no temp file left beside it


def test_same_weights_give_the_same_file_bytes(tmp_path):
    # DVC hashes the file: a re-run that trains the same weights must not invalidate the stages after it
    torch.manual_seed(0)
    model = VAE(95, H, W)
    save_vae(tmp_path / "a" / "vae.pt", model, {"latent_dim": 95})
    save_vae(tmp_path / "b" / "vae.pt", model, {"latent_dim": 95})
    assert (tmp_path / "a" / "vae.pt").read_bytes() == (tmp_path / "b" / "vae.pt").read_bytes()


def test_load_vae_missing_names_the_path(tmp_path):
    path = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match=str(path)):
        load_vae(path)


def test_load_vae_garbage_and_wrong_format(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all" * 10)
    with pytest.raises(StageError, match=str(garbage)):
        load_vae(garbage)
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": "something/else", "state_dict": {}}, wrong)
    with pytest.raises(StageError, match=str(wrong)):
        load_vae(wrong)


@pytest.mark.slow
def test_train_vae_stage_real_run(smoke_params, tmp_path, monkeypatch):
    import mlflow

    cfg = stage_config(smoke_params, tmp_path, monkeypatch)
    assert (cfg.vae.epochs, cfg.vae.batch_size) == (2, 32)
    write_frames(Path(cfg.paths.frames), make_frames(128))
    train_vae_stage(cfg)

    model = load_vae(cfg.paths.vae)
    assert model.latent_dim == cfg.vae.latent_dim
    png = tmp_path / "reports" / "vae_reconstructions.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (tmp_path / "plots" / "train_vae" / "loss.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["epoch", "train_loss", "val_loss"]
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert float(rows[-1]["val_loss"]) < float(rows[0]["val_loss"])
    metrics = json.loads((tmp_path / "metrics" / "train_vae.json").read_text())
    assert metrics["n_train"] + metrics["n_val"] == 128 and metrics["epochs"] == 2
    assert metrics["val_loss"] == pytest.approx(float(rows[-1]["val_loss"]), rel=1e-4)
    for key in ("train_loss", "val_mse_per_pixel", "seconds"):
        assert math.isfinite(metrics[key])
    leftovers = [p for p in tmp_path.rglob(".*.tmp*")]
    assert not leftovers

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name(cfg.tracking.experiment)
    (run,) = client.search_runs([experiment.experiment_id], "tags.stage = 'train_vae'")
    assert run.info.status == "FINISHED"
    for key in ("train_loss", "val_loss", "val_mse_per_pixel", "train_kl", "vae_frames_per_s"):
        history = client.get_metric_history(run.info.run_id, key)
        assert sorted(m.step for m in history) == [1, 2], key
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"vae_reconstructions.png", "loss.csv", "train_vae.json"} <= artifacts


def test_train_vae_missing_frames_names_manifest(smoke_params, tmp_path, monkeypatch):
    cfg = stage_config(smoke_params, tmp_path, monkeypatch)
    with pytest.raises(shards.ShardError, match=str(Path(cfg.paths.frames) / "manifest.json")):
        train_vae_stage(cfg)
    assert not Path(cfg.paths.vae).exists()


def test_train_vae_corrupt_shard_names_it(smoke_params, tmp_path, monkeypatch):
    cfg = stage_config(smoke_params, tmp_path, monkeypatch)
    write_frames(Path(cfg.paths.frames), make_frames(16), shard_size=8)
    shard = Path(cfg.paths.frames) / "shard-00001.npz"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 4] = bytes(b ^ 0xFF for b in data[len(data) // 2 : len(data) // 2 + 4])
    shard.write_bytes(bytes(data))
    with pytest.raises(shards.ShardError, match=str(shard)):
        train_vae_stage(cfg)
    assert not Path(cfg.paths.vae).exists()


def test_train_vae_frames_of_the_wrong_size(smoke_params, tmp_path, monkeypatch):
    cfg = stage_config(smoke_params, tmp_path, monkeypatch)
    write_frames(Path(cfg.paths.frames), np.zeros((4, 40, 80, 3), np.uint8))
    with pytest.raises(StageError, match="40x80"):
        train_vae_stage(cfg)
    assert not Path(cfg.paths.vae).exists()


def palette_frames(n: int, seed: int = 0) -> np.ndarray:
    """Semantic frames: off-road with a road band, a lane marking and one small car at random places."""
    from edgedrive.sim.palette import LANE_MARKING, OFF_ROAD, ROAD, VEHICLE

    rng = np.random.default_rng(seed)
    f = np.empty((n, H, W, 3), np.uint8)
    f[:] = OFF_ROAD
    for i in range(n):
        top = int(rng.integers(10, H - 30))
        f[i, top : top + 20] = ROAD
        f[i, top + 10, ::4] = LANE_MARKING
        col = int(rng.integers(0, W - 6))
        f[i, top + 2 : top + 5, col : col + 6] = VEHICLE
    return f


def test_train_vae_stage_weights_rare_classes_and_reports_their_error(smoke_params, tmp_path, monkeypatch):
    cfg = stage_config(smoke_params, tmp_path, monkeypatch)
    assert cfg.vae.class_weight_power > 0
    write_frames(Path(cfg.paths.frames), palette_frames(64))
    train_vae_stage(cfg)
    m = json.loads((tmp_path / "metrics" / "train_vae.json").read_text())
    assert m["pixel_weight_vehicle"] > m["pixel_weight_lane_marking"] > m["pixel_weight_road"] > m["pixel_weight_off_road"]
    assert m["pixel_share_ego"] == 0.0 and "val_mse_ego" not in m  # absent class: no error to report
    for name in ("off_road", "road", "lane_marking", "vehicle"):
        assert 0.0 <= m[f"val_mse_{name}"] <= 1.0
    shares = sum(m[f"pixel_share_{n}"] for n in ("off_road", "road", "lane_marking", "ego", "vehicle"))
    assert shares == pytest.approx(1.0)
    weighted_mean = sum(
        m[f"pixel_share_{n}"] * m[f"pixel_weight_{n}"] for n in ("off_road", "road", "lane_marking", "vehicle")
    )
    assert weighted_mean == pytest.approx(1.0)
