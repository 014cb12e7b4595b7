"""The SB3 comparison benchmark (edgedrive.bench.sb3): its reward summary (known answers) and one real
tiny run of both trainers on the shared env wrapper. Behaviour only: the frames/s figures are printed
and logged, not asserted against a target."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from edgedrive.bench.sb3 import late_reward

REPO = Path(__file__).resolve().parents[1]


def test_late_reward_weights_by_episodes_and_keeps_the_last_quarter() -> None:
    ends = [(100.0, -5.0, 3.0), (800.0, 10.0, 1.0), (900.0, 20.0, 3.0), (1000.0, 99.0, 0.0)]
    # frames > 750 of 1000: (10 x 1 + 20 x 3) / 4; the zero-weight row counts nothing
    assert late_reward(ends, 1000) == pytest.approx(17.5)
    assert late_reward(ends, 1000, share=1.0) == pytest.approx((-15 + 10 + 60) / 7)


def test_late_reward_is_nan_without_late_episodes() -> None:
    assert math.isnan(late_reward([(10.0, 1.0, 1.0)], 1000))
    assert math.isnan(late_reward([], 1000))


@pytest.mark.slow
def test_bench_sb3_trains_both_on_the_same_frames(tmp_path: Path) -> None:
    import mlflow

    (tmp_path / "conf").symlink_to(REPO / "conf")
    db = tmp_path / "mlflow.db"
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{db}", "SDL_VIDEODRIVER": "offscreen"}
    proc = subprocess.run(
        [sys.executable, "-m", "edgedrive.bench.sb3", "--frames", "512", "--frames-per-batch", "256",
         "--overrides", "experiment=smoke"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "steady frames/s ratio ours / SB3" in proc.stdout
    mlflow.set_tracking_uri(f"sqlite:///{db}")
    runs = mlflow.search_runs(experiment_names=["edgedrive"], filter_string="tags.stage = 'bench_sb3'", output_format="list")
    assert len(runs) == 1
    m = runs[0].data.metrics
    assert m["torchrl_frames"] == m["sb3_frames"] == 512
    assert m["torchrl_fps"] > 0 and m["sb3_fps"] > 0
    assert m["ratio_fps"] == pytest.approx(m["torchrl_fps"] / m["sb3_fps"])
    assert m["torchrl_episodes"] >= 1 and m["sb3_episodes"] >= 1


def test_bench_sb3_rejects_bad_sizes(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "edgedrive.bench.sb3", "--frames", "0"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2 and "--frames must be > 0" in proc.stderr
