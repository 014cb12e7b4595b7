"""The training-seed study (edgedrive.studies.seeds, seeds/dvc.yaml): known answers of its summaries, its
per-seed config, and the real seed pipeline on the smoke config."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import yaml

from edgedrive.core.compose import compose_params
from edgedrive.core.config import ConfigError, from_dict
from edgedrive.studies.seeds import across_seeds, markdown_table, seed_config, seed_row, set_rows

from conftest import _dvc, _run


def _ep(distance, reward, completed, collision, speed, offset):
    return {"distance_m": distance, "reward": reward, "completed": completed, "collision": collision,
            "speed_kmh": speed, "mean_abs_offset_m": offset}


def test_seed_row_counts_and_means() -> None:
    row = seed_row([_ep(500, 200, 1, 0, 24, 0.2), _ep(300, 100, 0, 1, 20, 0.4)])
    assert row == {"episodes": 2.0, "completed": 1.0, "collisions": 1.0, "distance_m": 400.0, "reward": 150.0,
                   "speed_kmh": 22.0, "mean_abs_offset_m": pytest.approx(0.3)}
    with pytest.raises(ValueError):
        seed_row([])


def test_across_seeds_mean_and_sample_std() -> None:
    rows = {s: seed_row([_ep(d, 0, c, 0, 20, 0.3)]) for s, (d, c) in enumerate([(400, 0), (500, 1), (600, 1)])}
    summary = across_seeds(rows)
    assert summary["distance_m"] == {"mean": 500.0, "std": pytest.approx(100.0)}  # ddof 1: sqrt(20000 / 2)
    assert summary["completed"]["mean"] == pytest.approx(2 / 3)
    assert summary["collisions"] == {"mean": 0.0, "std": 0.0}
    assert math.isnan(across_seeds({0: rows[0]})["distance_m"]["std"])


def test_markdown_table_has_a_column_per_seed_and_the_spread() -> None:
    rows = {0: seed_row([_ep(500, 200, 1, 0, 24, 0.2)]), 2: seed_row([_ep(300, 100, 0, 1, 20, 0.4)])}
    table = markdown_table(rows, across_seeds(rows))
    assert "| | seed 0 | seed 2 | mean ± std |" in table
    assert "| distance (m) | 500.00 | 300.00 | 400.00 ± 141.42 |" in table
    assert "| route completed | 1 | 0 | 0.50 ± 0.71 |" in table


def test_each_evaluation_set_gets_its_own_rows_and_table() -> None:
    episodes = [_ep(500, 200, 1, 0, 24, 0.2) | {"set": "loop"}, _ep(100, 10, 0, 1, 20, 0.9) | {"set": "heldout"},
                _ep(300, 100, 0, 0, 22, 0.4) | {"set": "loop"}, _ep(200, 50, 0, 0, 21, 0.7) | {"set": "heldout"}]
    rows = set_rows(episodes)
    assert list(rows) == ["loop", "heldout"]
    assert rows["loop"] == seed_row([episodes[0], episodes[2]])
    assert rows["heldout"]["collisions"] == 1.0 and rows["heldout"]["distance_m"] == 150.0
    assert list(set_rows([_ep(1, 1, 0, 0, 1, 1)])) == ["default"]  # a dataset without sets
    overall = {0: seed_row(episodes), 1: seed_row(episodes)}
    by_set = {name: {0: row, 1: row} for name, row in rows.items()}
    table = markdown_table(overall, across_seeds(overall), by_set)
    assert "### Set `heldout`: 2 episodes per seed" in table
    assert "| distance (m) | 150.00 | 150.00 | 150.00 ± 0.00 |" in table.split("### Set `heldout`")[1]


def test_seed_config_moves_every_written_path_under_the_seed() -> None:
    cfg = from_dict(compose_params([]))
    scfg = seed_config(cfg, 2)
    assert scfg.ppo.seed == 2 and cfg.ppo.seed == 0  # a copy
    root = Path(cfg.paths.seeds) / "2"
    for key in ("policy", "onnx", "ppo_checkpoint", "metrics", "plots", "reports", "dataset"):
        assert Path(getattr(scfg.paths, key)).is_relative_to(root), key
    assert scfg.paths.vae == cfg.paths.vae and scfg.paths.frames == cfg.paths.frames  # the main pipeline's
    with pytest.raises(ConfigError, match="not in seeds.extra"):
        seed_config(cfg, 7)


def test_each_seed_stage_names_its_main_stage_function() -> None:
    from edgedrive.evaluate.quantize_stage import quantize_stage
    from edgedrive.studies.seeds import SEED_STAGES, seed_stage_function

    assert list(SEED_STAGES) == ["generate_dataset", "quantize", "edge_eval", "pil", "gate"]
    assert seed_stage_function("quantize") is quantize_stage
    assert all(callable(seed_stage_function(name)) for name in SEED_STAGES)
    with pytest.raises(ConfigError, match="no seed stage 'train'"):
        seed_stage_function("train")


@pytest.mark.parametrize("extra", [[], [0, 1], [1, 1], [-1]])
def test_seeds_extra_is_validated(extra) -> None:
    with pytest.raises(ConfigError, match="seeds.extra"):
        from_dict(compose_params([f"seeds.extra={extra}".replace(" ", "")]))


@pytest.mark.slow
def test_seed_pipeline_on_smoke(smoke_repo: Path) -> None:
    params = yaml.safe_load((smoke_repo / "params.yaml").read_text())
    extra = params["seeds"]["extra"]
    proc = _dvc("repro", "seeds/dvc.yaml", cwd=smoke_repo, timeout=2400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    table = json.loads((smoke_repo / "metrics" / "seeds.json").read_text())
    seeds = sorted(int(s) for s in table["seeds"])
    assert seeds == sorted([params["ppo"]["seed"], *extra])
    episodes = params["dataset"]["episodes"] * len(params["dataset"]["sets"])  # dataset.episodes per set
    for seed in extra:
        run = smoke_repo / params["paths"]["seeds"] / str(seed)
        assert (run / "model" / "policy.pt").is_file()
        for precision in ("fp32", "fp16", "int8"):
            assert (run / "model" / "onnx" / precision / "manifest.json").is_file()
        assert (run / "data" / "eval" / "episodes.json").is_file()  # the seed's own evaluation dataset
        metrics = {n: json.loads((run / "metrics" / f"{n}.json").read_text())
                   for n in ("generate_dataset", "quantize", "edge_eval", "edge_count", "pil", "gate")}
        assert len(metrics["generate_dataset"]["episodes"]) == episodes
        row = table["seeds"][str(seed)]
        assert row["completed"] == metrics["generate_dataset"]["completed"]
        # the seed's own INT8 bundle, searched on its own policy, judged on its own dataset
        assert row["int8_rmse"] == metrics["edge_eval"]["precisions"]["int8"]["rmse_mean"]
        assert metrics["quantize"]["int8_search"]["met_budget"]
        assert row["int8_float_layers"] == len(metrics["quantize"]["int8_search"]["float_layers"])
        assert row["gates_passed"] == sum(v["passed"] for v in metrics["gate"]["verdicts"])
        # no champion in the smoke repo's registry: the 3 absolute gates
        assert row["gates"] == 3 and row["distance_ratio"] == metrics["pil"]["distance_ratio"]
        assert metrics["edge_count"]["precisions"]["int8"]["spread"] <= 0.005  # the seed's own bundles, counted
        assert (run / "plots" / "train_ppo" / "iterations.csv").is_file()
        assert (run / "reports" / "quantize.md").is_file() and (run / "reports" / "gate.md").is_file()
    # the main seed's row is the main pipeline's own evaluation and verdict
    main = json.loads((smoke_repo / "metrics" / "generate_dataset.json").read_text())
    main_row = table["seeds"][str(params["ppo"]["seed"])]
    assert main_row["completed"] == main["completed"]
    main_gate = json.loads((smoke_repo / "metrics" / "gate.json").read_text())
    assert main_row["gates_passed"] == sum(v["passed"] for v in main_gate["verdicts"])
    assert set(table["across_seeds"]) == {"completed", "collisions", "distance_m", "reward", "speed_kmh", "mean_abs_offset_m",
                                          "int8_rmse", "int8_float_layers", "distance_ratio", "gates_passed"}
    assert "INT8 RMSE vs fp32 (edge)" in (smoke_repo / "reports" / "seeds.md").read_text()
    assert "mean ± std" in (smoke_repo / "reports" / "seeds.md").read_text()
    assert (smoke_repo / "reports" / "seeds_learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    # MLflow holds the table
    script = (
        "import mlflow, json; mlflow.set_tracking_uri('sqlite:///mlflow.db');"
        "r = mlflow.search_runs(experiment_names=['edgedrive'], filter_string=\"tags.stage = 'seeds_table'\", output_format='list');"
        "print(json.dumps(r[0].data.metrics))"
    )
    out = _run([sys.executable, "-c", script], cwd=smoke_repo)
    assert out.returncode == 0, out.stderr
    metrics = json.loads(out.stdout.strip().splitlines()[-1])
    assert metrics["seeds/distance_m_mean"] == pytest.approx(table["across_seeds"]["distance_m"]["mean"])
    # the results report and the README's block render from this repository's files alone
    from edgedrive.evaluate.results import REPORT, render, report

    full = report(smoke_repo)
    assert (smoke_repo / REPORT).read_text() == full  # the report stage wrote it
    for title in ("Table 5.3", "Table 5.4", "Table 5.5", "Table 5.6", "Table 5.7", "INT8 mixed precision", "Gates"):
        assert title in full, title
    block = render(smoke_repo)
    assert "seed 1" in block and f"{table['seeds'][str(seed)]['int8_rmse']:.5f}" in block
    # nothing left to do, and the main pipeline is untouched
    again = _dvc("status", cwd=smoke_repo)
    assert again.returncode == 0 and "up to date" in again.stdout, again.stdout
