"""The benchmark command: its figures are computed, printed and logged — behaviour, not speed (no
thresholds here; the figures depend on the machine and its load)."""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import pytest

from edgedrive.bench import training as bench
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict

FIGURES = (
    "sim_steps_per_s",
    "sim_physics_ms_per_step",
    "sim_render_ms_per_step",
    "ppo_fps_2w",
    "ppo_fps_incl_first_2w",
    "ppo_fps_incl_startup_2w",
    "ppo_collect_fps_2w",
    "ppo_fps_1w",
    "ppo_fps_incl_first_1w",
    "ppo_fps_incl_startup_1w",
    "ppo_collect_fps_1w",
    "ppo_cpu_share_2w",
    "ppo_cpu_share_1w",
    "ppo_fps_ratio_2w_1w",
    "encoder_ms_median",
    "encoder_ms_p95",
)


def test_fps_figures_known_answer():
    # iteration 1: 100 frames in 10 s (start-up), then 100 frames in 1 s and in 2 s, collection half of it
    history = [
        {"frames": 100, "frames_per_s": 10.0, "collect_frames_per_s": 20.0},
        {"frames": 200, "frames_per_s": 100.0, "collect_frames_per_s": 200.0},
        {"frames": 300, "frames_per_s": 50.0, "collect_frames_per_s": 100.0},
    ]
    f = bench.fps_figures(history, seconds_total=15.0)
    assert f["fps"] == pytest.approx(200 / 3)
    assert f["fps_incl_first"] == pytest.approx(300 / 13)
    assert f["fps_incl_startup"] == pytest.approx(20.0)
    assert f["collect_fps"] == pytest.approx(200 / 1.5)
    assert f["update_s_per_iteration"] == pytest.approx(0.75)
    assert f["iterations"] == 3
    # one iteration: nothing to exclude, the steady figure is that iteration's
    assert bench.fps_figures(history[:1], 12.0)["fps"] == pytest.approx(10.0)


def test_ppo_config_writes_only_under_workdir(tmp_path):
    cfg = from_dict(compose_params(["experiment=smoke"]))
    before = copy.deepcopy(cfg)
    run = bench.ppo_config(cfg, tmp_path, str(tmp_path / "vae.pt"), num_workers=1, frames=512, frames_per_batch=256)
    assert (run.ppo.num_workers, run.ppo.total_frames, run.ppo.frames_per_batch) == (1, 512, 256)
    for key in ("vae", "policy", "ppo_checkpoint", "metrics", "plots", "reports", "frames"):
        assert Path(getattr(run.paths, key)).is_relative_to(tmp_path), key
    assert cfg == before  # the original is untouched


def test_sizes_that_do_not_suit_the_config_fail_before_measuring(capsys):
    # 300 frames per batch is no multiple of the smoke minibatch (64)
    assert bench.main(["--frames-per-batch", "300", "--overrides", "experiment=smoke"]) == 2
    assert "ppo.frames_per_batch" in capsys.readouterr().err
    assert bench.main(["--sim-steps", "0"]) == 2


def parse_table(text: str) -> list[tuple[str, float]]:
    """(label, value) of the printed table's rows (label, value, unit, target), in order."""
    body = text.split("-" * 20, 1)[1]
    rows = []
    for line in body.splitlines():
        m = re.match(r"^(\s*\S.*?)\s{2,}(\S+)\s+\S", line)
        if m:
            rows.append((m.group(1).strip(), float(m.group(2))))
    return rows


@pytest.mark.slow
def test_main_prints_and_logs_positive_figures(tmp_path, monkeypatch, capsys):
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)  # MLflow's default artifact root is relative to the working directory
    out = tmp_path / "metrics" / "bench.json"
    argv = ["--sim-steps", "100", "--frames", "512", "--frames-per-batch", "256", "--encoder-repeats", "20"]
    code = bench.main([*argv, "--out", str(out), "--overrides", "experiment=smoke"])
    assert code == 0

    printed = capsys.readouterr().out
    assert "freshly initialised VAE of the config's sizes" in printed  # no models/vae.pt under tmp_path
    rows = parse_table(printed)
    assert len(rows) >= len(FIGURES)
    for label, value in rows:
        assert math.isfinite(value) and value > 0, (label, value)
    labels = [label for label, _ in rows]
    for label in ("simulator, 1 process (pixels+nav)", "ratio 2 workers / 1 worker", "encoder, 1 frame, 1 thread (median)"):
        assert label in labels

    written = json.loads(out.read_text())
    for key in FIGURES:
        assert math.isfinite(written[key]) and written[key] > 0, key

    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(
        experiment_names=["edgedrive"], filter_string="tags.stage = 'bench'", output_format="list"
    )
    assert len(runs) == 1 and runs[0].info.run_name.startswith("bench · ")
    logged = runs[0].data.metrics
    for key in FIGURES:
        assert logged[key] == pytest.approx(written[key]), key
    # each PPO training is a nested run holding train()'s per-iteration metrics
    children = mlflow.search_runs(
        experiment_names=["edgedrive"],
        filter_string=f"tags.mlflow.parentRunId = '{runs[0].info.run_id}'",
        output_format="list",
    )
    assert sorted(r.info.run_name for r in children) == ["bench/ppo_1_worker", "bench/ppo_2_workers"]
    assert all("charts/SPS" in r.data.metrics for r in children)
    assert not (tmp_path / "models").exists() and not (tmp_path / "checkpoints").exists()


def test_the_stand_in_vae_has_the_configs_sizes(tmp_path):
    """Without a trained VAE the benchmark times one of the configured architecture, not VAE()'s defaults
    (the default config's encoder is half as wide: timing the defaults overstated its cost)."""
    from edgedrive.train.vae import load_vae

    cfg = from_dict(compose_params(["paths.vae=" + str(tmp_path / "absent.pt")]))
    path, source = bench.prepare_vae(cfg, tmp_path)
    vae = load_vae(path)
    assert (vae.channels, vae.hidden) == (tuple(cfg.vae.channels), cfg.vae.hidden)
    assert "config's sizes" in source
