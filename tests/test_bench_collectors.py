"""The collectors' benchmark (python -m edgedrive.bench.collectors): it prints and logs figures; it is not
a speed test (the figures are not compared with targets here)."""

from __future__ import annotations

import pytest

from edgedrive.bench import collectors


def test_ratios_compare_ray_with_multiprocess_and_two_remote_collectors_with_one():
    medians = {"multiprocess_2": {"fps": 200.0, "fps_incl_startup": 100.0, "collect_fps": 400.0},
               "ray_1": {"fps": 80.0, "fps_incl_startup": 40.0, "collect_fps": 100.0},
               "ray_2": {"fps": 160.0, "fps_incl_startup": 60.0, "collect_fps": 300.0}}
    out = collectors.ratios(medians)
    assert out["ratio_fps_ray_2_over_multiprocess_2"] == pytest.approx(0.8)
    assert out["ratio_fps_ray_2_over_ray_1"] == pytest.approx(2.0)
    assert out["ratio_collect_fps_ray_2_over_multiprocess_2"] == pytest.approx(0.75)
    assert collectors.ratios({"ray_2": {"fps": 1.0}}) == {}


def test_sizes_that_do_not_divide_fail_before_any_training(capsys):
    assert collectors.main(["--frames", "300", "--frames-per-batch", "75", "--overrides", "experiment=smoke"]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.slow
def test_the_benchmark_trains_every_collector_and_logs_its_figures(tmp_path, monkeypatch, capsys):
    import mlflow

    monkeypatch.chdir(tmp_path)  # the smoke config's MLflow store (sqlite:///mlflow.db) lands here
    assert collectors.main(["--frames", "128", "--frames-per-batch", "64", "--out", "table.md",
                            "--overrides", "experiment=smoke"]) == 0
    table = capsys.readouterr().out
    assert (tmp_path / "table.md").read_text().strip("`\n") in table
    for name in ("multiprocess_2", "ray_1", "ray_2"):
        assert f"\n{name} " in table
    client = mlflow.MlflowClient("sqlite:///mlflow.db")
    run = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.stage = 'bench_collectors'")[0]
    m = run.data.metrics
    for name in ("multiprocess_2", "ray_1", "ray_2"):
        assert m[f"{name}_fps"] > 0 and m[f"{name}_fps_incl_startup"] > 0
    assert m["ratio_fps_ray_2_over_multiprocess_2"] == pytest.approx(m["ray_2_fps"] / m["multiprocess_2_fps"])
    nested = client.search_runs([run.info.experiment_id], f"tags.mlflow.parentRunId = '{run.info.run_id}'")
    assert {r.data.tags["bench_part"] for r in nested} == {"multiprocess_2", "ray_1", "ray_2"}
