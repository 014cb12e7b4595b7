"""The generate_dataset stage for real on a tiny config (a trivial fp32 bundle, three short episodes), run
twice into two folders: data/eval holds only data (byte-identical files, the same index, no timing
array anywhere), the host timings go to metrics/generate_dataset.json, and the PIL's host table is read
from the dataset's index."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save
from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, from_dict
from edgedrive.core.hashing import sha256_file
from edgedrive.deploy import bundle, dataset

pytestmark = pytest.mark.slow  # a real stage: three episodes of a few steps on host onnxruntime

STEPS = 6


def _fp32_bundle(root: Path) -> Path:
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    save(encoder_graph(rng), root / bundle.ENCODER_FILE)
    save(actor_graph(rng), root / bundle.ACTOR_FILE)
    bundle.write_manifest(root, "fp32", 95, [80, 160, 3], 0.2, {"vae_sha256": "t", "policy_sha256": "t"})
    return root


def _config(root: Path, onnx: Path, tracking_uri: str) -> Config:
    """The smoke config with one episode per evaluation set (three in all) of STEPS steps, writing under
    ``root``."""
    cfg = from_dict(copy.deepcopy(compose_params(["experiment=smoke"])))
    return dataclasses.replace(
        cfg,
        env=dataclasses.replace(cfg.env, max_steps=STEPS),
        dataset=dataclasses.replace(cfg.dataset, episodes=1),
        paths=dataclasses.replace(cfg.paths, onnx=str(onnx), dataset=str(root / "data" / "eval"),
                                  metrics=str(root / "metrics")),
        tracking=dataclasses.replace(cfg.tracking, tracking_uri=tracking_uri),
    )


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[Config, Config]:
    """The stage run twice on the same bundle and config, each into its own folder."""
    root = tmp_path_factory.mktemp("generate_dataset")
    onnx = root / "onnx"
    _fp32_bundle(onnx / "fp32")
    mp = pytest.MonkeyPatch()
    mp.delenv("MLFLOW_TRACKING_URI", raising=False)  # the config's store, not a caller's
    try:
        cfgs = tuple(_config(root / run, onnx, f"sqlite:///{root / 'mlflow.db'}") for run in ("first", "second"))
        for cfg in cfgs:
            dataset.generate_dataset_stage(cfg)
    finally:
        mp.undo()
    return cfgs


def test_the_dataset_is_the_same_bytes_from_every_run(two_runs):
    first, second = (Path(cfg.paths.dataset) for cfg in two_runs)
    files = _files(first)
    assert dataset.INDEX in files and len(files) == 1 + 3  # the index and one file per episode
    assert files == _files(second)
    index, again = (json.loads((d / dataset.INDEX).read_text()) for d in (first, second))
    assert index["format"] == dataset.INDEX_FORMAT
    assert [e["sha256"] for e in index["episodes"]] == [e["sha256"] for e in again["episodes"]]
    for entry in index["episodes"]:
        assert sha256_file(first / entry["file"]) == entry["sha256"]


def test_no_timing_is_kept_in_the_dataset(two_runs):
    directory = Path(two_runs[0].paths.dataset)
    index, episodes = dataset.load_dataset(directory)
    assert len(episodes) == 3
    for arrays in episodes:
        assert not [k for k in arrays if k.endswith("_s")], sorted(arrays)
        assert {"pixels", "nav", "mean", "action", "reward"} <= set(arrays)
    for entry in index["episodes"]:
        assert not [k for k in entry if k.endswith("_ms") or k == "wall_time_s"], sorted(entry)


def test_the_metrics_carry_the_host_timings_the_dataset_does_not(two_runs):
    cfg = two_runs[0]
    metrics = json.loads((Path(cfg.paths.metrics) / "generate_dataset.json").read_text())
    rows = metrics["episodes"]
    assert len(rows) == 3
    for row in rows:
        assert row["timing_label"] == dataset.TIMING_LABEL == "host"
        assert row["inference_ms"] > 0 and row["wall_time_s"] > 0
    assert metrics["mean"]["inference_ms"] > 0  # the README's Table 5.6 latency
    # the PIL's host table: the metrics rows without what was measured, read from the dataset
    measured = {"inference_ms", "wall_time_s", "timing_label"}
    host = dataset.host_rows(cfg.paths.dataset)
    assert host == [{k: v for k, v in row.items() if k not in measured} for row in rows]
    assert {"seed", "set", "track", "steps", "distance_m", "reward", "outcome", "completed", "collision",
            "speed_kmh", "mean_abs_offset_m"} <= set(host[0])
    assert [r["set"] for r in host] == list(cfg.dataset.sets)  # the sets interleaved: episode 0 of each
