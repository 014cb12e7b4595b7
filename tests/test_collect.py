"""The collect stage's frames cover the route off-centre, slow and fast, and its shards verify."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edgedrive.train import shards
from edgedrive.train.collect import collect_frames
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.core.hashing import sha256_file


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    cfg = from_dict(compose_params(["experiment=smoke", "collect.frames=600", "collect.shard_size=250"]))
    out = tmp_path_factory.mktemp("frames")
    stats = collect_frames(cfg, out, progress=False)
    return cfg, out, stats


def test_manifest_counts_and_checksums(collected):
    _, out, stats = collected
    manifest = json.loads((out / shards.MANIFEST).read_text())
    assert manifest["total_frames"] == 600 == stats["frames"]
    assert [s["count"] for s in manifest["shards"]] == [250, 250, 100]
    for entry in manifest["shards"]:
        assert sha256_file(out / entry["file"]) == entry["sha256"]
    frames, nav = shards.load_frames(out, with_nav=True)
    assert frames.shape == (600, 80, 160, 3) and frames.dtype == np.uint8 and nav.shape == (600, 5)
    # the manifest is hashed with the frames by DVC: no timing in it, only in the stage's metrics
    assert "seconds" in stats and "seconds" not in manifest["stats"] and "steps_per_s" not in manifest["stats"]


def test_frames_cover_off_centre_slow_and_fast_views(collected):
    cfg, out, _ = collected
    _, nav = shards.load_frames(out, with_nav=True)
    speed_kmh, offset = nav[:, 0] * 3.6, nav[:, 3]
    assert (np.abs(offset) > 1.0).mean() > 0.05, "too few off-centre views"
    assert (np.abs(offset) < 0.5).mean() > 0.1, "too few centred views"
    assert (speed_kmh < cfg.env.min_speed_kmh + 2).any() and (speed_kmh > cfg.env.max_speed_kmh - 4).any()
    assert nav[:, 1].std() > 0.2 and nav[:, 2].std() > 0.05  # throttle and steer vary


def test_tampered_shard_is_named(collected, tmp_path):
    _, out, _ = collected
    import shutil

    copy = tmp_path / "frames"
    shutil.copytree(out, copy)
    victim = copy / "shard-00001.npz"
    data = bytearray(victim.read_bytes())
    data[100] ^= 0xFF
    victim.write_bytes(bytes(data))
    with pytest.raises(shards.ShardError, match="shard-00001.npz"):
        shards.load_frames(copy)
    victim.unlink()
    with pytest.raises(shards.ShardError, match="missing.*shard-00001.npz"):
        shards.load_frames(copy)


def test_every_road_of_the_training_set_is_driven(collected):
    cfg, out, stats = collected
    manifest = json.loads((out / shards.MANIFEST).read_text())
    # the smoke training set: two generated tracks; 600 frames of episodes that end early
    assert set(stats["frames_per_road"]) == set(cfg.env.train_set.specs()) == {"generated:1000", "generated:1001"}
    assert sum(stats["frames_per_road"].values()) == 600 and stats["roads"] == 2
    assert manifest["stats"]["frames_per_road"] == stats["frames_per_road"]
