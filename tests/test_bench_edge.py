"""The deployment benchmark runs for real and logs its figures (behaviour, not speed)."""

from __future__ import annotations

import json
import math

import mlflow
import pytest

from edgedrive.bench.edge import main

pytestmark = pytest.mark.slow


def test_bench_edge_prints_and_logs_every_figure(smoke_built, monkeypatch, capsys, tmp_path):
    monkeypatch.chdir(smoke_built)
    uri = f"sqlite:///{tmp_path / 'bench.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    assert main(["--steps", "30", "--frames", "2", "--count-processes", "2"]) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("protocol/loop_ms_median", "protocol/comm_ms_median", "protocol/auth_loop_ms_median",
                "protocol/auth_cost_ratio", "int8/ms_per_frame_emulated",
                "fp32/ms_per_frame_host", "ratio/int8_over_fp32_emulated", "ratio/fp16_over_fp32_emulated",
                "count/int8_encoder_insns_median", "count/int8_actor_insns_median", "count/int8_counted_s_median",
                "count/int8_uncounted_s_median", "count/int8_overhead_ratio"):
        assert key in figures and math.isfinite(figures[key]) and figures[key] > 0, key
    # the ratio is of the two medians measured in this run, not a second measurement
    assert figures["protocol/auth_cost_ratio"] == pytest.approx(
        figures["protocol/auth_loop_ms_median"] / figures["protocol/loop_ms_median"])
    # the counts themselves are exact to far better than issue 16's 0.5 % across processes
    assert 0 <= figures["count/int8_encoder_spread"] <= 0.005 and 0 <= figures["count/int8_actor_spread"] <= 0.005
    runs = mlflow.MlflowClient(tracking_uri=uri).search_runs(
        [mlflow.MlflowClient(tracking_uri=uri).get_experiment_by_name("edgedrive").experiment_id]
    )
    assert runs[0].data.tags["stage"] == "bench_edge"
    assert runs[0].data.metrics["protocol/loop_ms_median"] == pytest.approx(figures["protocol/loop_ms_median"])
