"""The whole DAG for real: `dvc repro` of every stage on experiment=smoke in a temporary copy (the
emulated Pi included), its MLflow runs, an idempotent second repro, an interrupted train_ppo that
resumes, and stages refusing missing inputs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import ROOT, _dvc, _run, copy_smoke_repo
from edgedrive.core.compose import compose_params

pytestmark = pytest.mark.slow
STAGES = {
    "collect", "train_vae", "train_ppo", "export", "generate_dataset", "media", "quantize", "edge_eval", "pi4_timing", "edge_count", "pil", "pil_realtime", "gate", "report",
}
DAG_ORDER = ("collect", "train_vae", "train_ppo", "export", "generate_dataset", "media", "quantize", "edge_eval", "pi4_timing", "edge_count",
             "pil", "pil_realtime", "gate", "report")
SEED_STAGES = {"train_seed", "seeds_table"}  # seeds/dvc.yaml (test_seeds.py) may have run in the same repo


def test_repro_writes_every_declared_output(smoke_repo):
    for rel in (
        "data/frames/manifest.json",
        "models/vae.pt",
        "models/policy.pt",
        "metrics/collect.json",
        "metrics/train_vae.json",
        "metrics/train_ppo.json",
        "plots/train_vae/loss.csv",
        "plots/train_ppo/iterations.csv",
        "reports/vae_reconstructions.png",
        "reports/ppo_learning_curves.png",
        "models/onnx/fp32/manifest.json",
        "models/onnx/fp16/manifest.json",
        "models/onnx/int8/manifest.json",
        "data/eval/episodes.json",
        "metrics/export.json",
        "metrics/generate_dataset.json",
        "reports/media/index.json",
        "metrics/quantize.json",
        "reports/quantize.md",
        "metrics/edge_eval.json",
        "metrics/edge_count.json",
        "metrics/pil.json",
        "metrics/pil_realtime.json",
        "reports/pil_realtime.md",
        "metrics/gate.json",
        "reports/gate.md",
        "reports/results.md",
        "metrics/pi4_timing.json",
        "reports/pi4_timing.md",
        "dvc.lock",
    ):
        assert (smoke_repo / rel).is_file(), rel
    collect = json.loads((smoke_repo / "metrics/collect.json").read_text())
    assert collect["frames"] == 300 and collect["shards"] == 3
    ppo = json.loads((smoke_repo / "metrics/train_ppo.json").read_text())
    assert ppo["frames"] >= 512 and ppo["eval_episodes"] == 1
    gate = json.loads((smoke_repo / "metrics/gate.json").read_text())
    # a fresh registry has no champion: the absolute gates only (RMSE, real-time budget, distance ratio)
    assert gate["passed"] and gate["champion"] is None and len(gate["verdicts"]) == 3
    assert "not a Pi" in gate["informational"]["label"]  # recorded beside the verdicts, not gated
    counted = json.loads((smoke_repo / "metrics/edge_count.json").read_text())
    assert set(counted["precisions"]) == {"fp32", "fp16", "int8"} and counted["processes"] == 3
    for p, c in counted["precisions"].items():
        assert c["spread"] <= 0.005, p  # issue 16's bound, across 3 guest processes
        assert c["encoder"]["min"] <= c["encoder"]["median"] <= c["encoder"]["max"]
        assert c["insns_per_frame"] == c["encoder"]["median"] + c["actor"]["median"] > 0
        ms = c["pi4"]["inference"]["ms"]
        assert 0 < ms["optimistic"] < ms["estimate"] < ms["pessimistic"]
        assert c["pi4"]["inference"]["cycles"] == pytest.approx(ms["estimate"] * 1e6 * counted["clock_ghz"])
        assert c["pi4"]["inference"]["activity"]["insns"] > 0.9 * c["insns_per_frame"]  # the timed run's count
    assert counted["link"]["ms"]["pessimistic"] > counted["link"]["network_ms"]["pessimistic"] > 0
    timing = json.loads((smoke_repo / "metrics/pi4_timing.json").read_text())
    # the smoke set: 4 published cases, 1 fits its one free parameter, 3 check it
    assert {r["role"] for r in timing["cases"]} == {"fit", "held_out"} and timing["errors"]["held_out"]["n"] == 3
    assert timing["free"] == ["core_scale"] and (smoke_repo / "plots/pi4_timing/validation.png").is_file()
    assert "Held-out error" in (smoke_repo / "reports/pi4_timing.md").read_text()
    edge_eval = json.loads((smoke_repo / "metrics/edge_eval.json").read_text())
    assert edge_eval["label"] == "emulated" and set(edge_eval["precisions"]) == {"fp32", "fp16", "int8"}
    # fp16 and int8 over every frame; fp32 (the reference's own model, a numerics check) over the 8 latency frames
    frames = {p: e["frames"] for p, e in edge_eval["precisions"].items()}
    assert frames == {"fp32": 8, "fp16": edge_eval["frames"], "int8": edge_eval["frames"]} and edge_eval["frames"] > 8
    assert edge_eval["precisions"]["fp32"]["rmse_mean"] < 1e-5
    realtime = json.loads((smoke_repo / "metrics/pil_realtime.json").read_text())
    assert [r["rate_hz"] for r in realtime["rates"]] == [50.0, 200.0]
    for r in realtime["rates"]:
        assert r["episodes"] == 1 and 0 <= r["deadline_misses"] <= r["steps"]
        assert r["deadline_miss_rate"] == r["deadline_misses"] / r["steps"]
    # finished: the resumable checkpoint is gone, so the next run starts afresh
    assert not (smoke_repo / "checkpoints/ppo/last.pt").exists()
    rows = (smoke_repo / "plots/train_ppo/iterations.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,frames,episodes,sigma") and len(rows) == 1 + ppo["iterations"]
    # smoke selects every iteration: one round each, and the kept policy is the best round's
    import csv

    with (smoke_repo / "plots/train_ppo/selection.csv").open() as fh:
        rounds = list(csv.DictReader(fh))
    assert [int(r["iteration"]) for r in rounds] == list(range(1, ppo["iterations"] + 1))
    assert ppo["selection_rounds"] == len(rounds)
    # smoke's finals: its 2 rounds both drive 1 finals episode, and the better on it is the one kept
    with (smoke_repo / "plots/train_ppo/finals.csv").open() as fh:
        finals = list(csv.DictReader(fh))
    assert [int(r["iteration"]) for r in finals] == [1, 2] and ppo["finalists"] == 2 and ppo["final_episodes"] == 1
    winner = max(finals, key=lambda r: (int(r["completed"]), float(r["reward"]), -int(r["iteration"])))
    assert ppo["selected_iteration"] == int(winner["iteration"])
    assert ppo["selected_final_reward"] == pytest.approx(float(winner["reward"]), rel=1e-5)
    kept = next(r for r in rounds if r["iteration"] == winner["iteration"])
    assert ppo["selected_reward"] == pytest.approx(float(kept["reward"]), rel=1e-5)


def test_every_evaluation_set_is_driven_and_the_pil_repeats_episodes_of_each(smoke_built):
    """generate_dataset drives dataset.episodes per set (the loop, held-out generated tracks, dense
    traffic), the sets interleaved, and records each episode's road; the PIL drives the first pil.episodes
    of them (so every set) with the same seed, road and traffic, and its ratio compares those episodes."""
    from edgedrive.core.config import load

    cfg = load(smoke_built / "params.yaml")
    host = json.loads((smoke_built / "metrics/generate_dataset.json").read_text())
    n = cfg.dataset.episodes
    assert sorted(host["sets"]) == ["dense", "heldout", "loop"]
    assert [r["set"] for r in host["episodes"]] == ["loop", "heldout", "dense"] * n
    assert [r["seed"] for r in host["episodes"]] == [cfg.dataset.seed + k for k in range(n) for _ in range(3)]
    held = [r for r in host["episodes"] if r["set"] == "heldout"]
    assert [r["track"] for r in held] == [f"generated:{900000 + k}" for k in range(n)]
    assert not {r["track"] for r in held} & set(cfg.env.train_set.specs())  # never trained on
    assert {r["other_vehicles"] for r in host["episodes"] if r["set"] == "dense"} == {6}
    for name, summary in host["sets"].items():
        mine = [r for r in host["episodes"] if r["set"] == name]
        assert summary["episodes"] == n and summary["completed"] == sum(r["completed"] for r in mine)
        assert summary["mean"]["distance_m"] == pytest.approx(sum(r["distance_m"] for r in mine) / n)
    index = json.loads((smoke_built / "data/eval/episodes.json").read_text())
    assert [(e["set"], e["track"], e["seed"]) for e in index["episodes"]] == [
        (r["set"], r["track"], r["seed"]) for r in host["episodes"]]
    pil = json.loads((smoke_built / "metrics/pil.json").read_text())
    assert [r["set"] for r in pil["episodes"]] == ["loop", "heldout", "dense"][: cfg.pil.episodes]
    repeated = host["episodes"][: cfg.pil.episodes]
    assert [(r["track"], r["seed"], r["other_vehicles"]) for r in pil["episodes"]] == [
        (h["track"], h["seed"], h["other_vehicles"]) for h in repeated]
    host_mean = sum(h["distance_m"] for h in repeated) / len(repeated)
    assert pil["host_baseline"]["distance_m"] == pytest.approx(host_mean)
    results = (smoke_built / "reports/results.md").read_text()
    assert "ours: loop (host CPU) | ours: heldout (host CPU) | ours: dense (host CPU)" in results


def test_mlflow_has_one_run_per_stage_with_params_metrics_artifacts(smoke_repo):
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{smoke_repo / 'mlflow.db'}")
    exp = client.get_experiment_by_name("edgedrive")
    every = client.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])
    runs = [r for r in every if r.data.tags.get("edgedrive.kind") == "stage"]
    by_stage = {}  # each stage's latest finished run
    for r in runs:
        if "seed_study" not in r.data.tags and r.info.status == "FINISHED":
            by_stage[r.data.tags["stage"]] = r
    assert STAGES <= set(by_stage) <= STAGES | SEED_STAGES
    for run in runs:
        assert run.data.tags["git_commit"]
        assert run.data.params["ppo.clip_epsilon"] == "0.2"
        assert run.data.params["experiment_name"] == "smoke"
    # one dvc repro = one pipeline run: its stages are children of one parent run, named for it
    dag = [s for s in DAG_ORDER if s in STAGES]
    keys = list(dict.fromkeys(by_stage[s].data.tags["edgedrive.pipeline_run"] for s in dag))
    assert len(keys) == 1, keys
    for stage in dag:
        key = by_stage[stage].data.tags["edgedrive.pipeline_run"]
        (parent,) = [r for r in every if r.data.tags.get("edgedrive.kind") == "pipeline"
                     and r.data.tags["edgedrive.pipeline_run"] == key]
        assert parent.info.run_name == f"pipeline · {key}"
        assert by_stage[stage].info.run_name == f"{stage} · {key}"
        assert by_stage[stage].data.tags["mlflow.parentRunId"] == parent.info.run_id
    # the gate's registrations are nested under the gate run
    registrations = [r for r in every if r.data.tags.get("mlflow.parentRunId") == by_stage["gate"].info.run_id]
    assert sorted(r.data.tags["edgedrive.precision"] for r in registrations) == ["fp16", "fp32", "int8"]
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    vae_epochs = client.get_metric_history(by_stage["train_vae"].info.run_id, "val_loss")
    assert [m.step for m in vae_epochs] == [1, 2] or [m.step for m in vae_epochs] == [0, 1]
    ppo_run = by_stage["train_ppo"].info.run_id
    iterations = json.loads((smoke_repo / "metrics/train_ppo.json").read_text())["iterations"]
    for key in ("charts/sigma", "charts/learning_rate", "charts/SPS", "losses/policy_loss", "losses/value_loss",
                "losses/approx_kl", "losses/clipfrac", "losses/entropy", "losses/actor_grad_norm", "losses/critic_grad_norm"):
        assert len(client.get_metric_history(ppo_run, key)) == iterations, key
    artifacts = {a.path for a in client.list_artifacts(ppo_run)}
    assert {"iterations.csv", "ppo_learning_curves.png", "train_ppo.json"} <= artifacts


def test_replay_reproduces_every_recorded_episode(smoke_built):
    """``python -m edgedrive.evaluate.replay`` drives generate_dataset's episodes again and finds the records."""
    proc = _run([sys.executable, "-m", "edgedrive.evaluate.replay", "--last", "3"], cwd=smoke_built, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    episodes = json.loads((smoke_built / "metrics/generate_dataset.json").read_text())["episodes"]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("episode ")]
    assert len(lines) == len(episodes) and all("reproduces the record" in line for line in lines)
    for line, rec in zip(lines, episodes):
        assert line.startswith(f"episode {rec['episode']}: {rec['outcome']} at {rec['distance_m']:.1f} m")


def test_second_repro_is_up_to_date(smoke_repo):
    proc = _dvc("repro", cwd=smoke_repo)
    assert proc.returncode == 0
    assert "up to date" in (proc.stdout + proc.stderr).lower()


def test_interrupted_train_ppo_leaves_outputs_and_resumes(smoke_built, tmp_path):
    repo = tmp_path / "resume"
    copy_smoke_repo(smoke_built, repo, ignore=shutil.ignore_patterns("mlflow.db", "mlruns", ".dvc"))
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["ppo"]["total_frames"] = 256 * 12
    params["ppo"]["checkpoint_every_iterations"] = 1
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    policy_before = (repo / "models/policy.pt").read_bytes()
    ckpt = repo / "checkpoints/ppo/last.pt"
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{repo / 'mlflow.db'}"}
    proc = subprocess.Popen(
        [sys.executable, "pipeline/train_ppo.py"], cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.monotonic() + 300
    while not ckpt.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert ckpt.exists(), "no checkpoint appeared"
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode != 0, out[-2000:]
    assert "interrupted" in out
    assert (repo / "models/policy.pt").read_bytes() == policy_before  # nothing half-written
    assert not list((repo / "models").glob(".*tmp*"))
    params["ppo"]["total_frames"] = 256 * 12  # same config → the checkpoint is resumed
    resumed = _run([sys.executable, "pipeline/train_ppo.py"], cwd=repo, env=env, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from checkpoint" in resumed.stderr
    metrics = json.loads((repo / "metrics/train_ppo.json").read_text())
    assert metrics["frames"] == 256 * 12
    assert metrics["selection_rounds"] == metrics["iterations"]  # the rounds before the stop were kept
    assert not ckpt.exists()


def test_missing_inputs_fail_clearly_without_outputs(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(compose_params(["experiment=smoke"])))
    proc = _run([sys.executable, str(ROOT / "pipeline/train_vae.py")], cwd=tmp_path)
    assert proc.returncode == 1
    assert "data/frames/manifest.json" in proc.stderr
    proc = _run([sys.executable, str(ROOT / "pipeline/train_ppo.py")], cwd=tmp_path)
    assert proc.returncode == 1
    assert "models/vae.pt" in proc.stderr
    assert not (tmp_path / "models").exists() or not any((tmp_path / "models").iterdir())
