"""A real `mlflow server` (lean settings) as the tracking server and the smoke pipeline's gate stage
registering there: each precision is an MLflow model (signature, ONNX artifacts, figures as metrics,
the gate table as description); ``mlflow.pyfunc.load_model`` acts on a frame in a fresh process; the
version page in headless Chromium shows the verdict, the gate table and the figures, and the alias
after ``promote``; ``promote`` and ``deploy`` recompute the verdict and refuse the bypasses (an alias
set on a failed version through the REST API, a ``gates_passed`` tag edited to true, a copied
version, a metric rewritten after the gate); the next gate compares with the champion."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import _run, copy_smoke_repo, free_port
from edgedrive.core.config import GatesConfig
from edgedrive.edge import auth
from edgedrive.evaluate import registry
from edgedrive.evaluate.figures import Figure
from edgedrive.evaluate.gates import GATED, Champion, gate_metrics, verdicts

# One worker for the whole module under pytest-xdist: its tests share one module-scoped MLflow server and
# build on each other in file order (the browser test promotes the champion the next gate and deploy
# read). Spread over two workers, each worker started its own server, and a fresh-clone CI's next-gate
# test found no champion on its own (HTTP 400).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("registry")]
ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("emulated.rmse_vs_fp32", "host.inference_ms", "emulated.inference_ms", "emulated.insns_per_frame",
           "emulated.encoder_insns_per_frame", "emulated.actor_insns_per_frame", "pi4_estimated.ms",
           "pi4_estimated.ms_optimistic", "pi4_estimated.ms_pessimistic", "pi4_estimated.cycles_per_frame",
           "pi4_estimated.step_ms_pessimistic", "bundle.size_bytes")


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow-server")
    port = free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "mlflow", "server",
            "--backend-store-uri", f"sqlite:///{root / 'mlflow.db'}",
            "--artifacts-destination", str(root / "artifacts"),
            "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
        ],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            if proc.poll() is not None:
                pytest.fail(f"mlflow server exited: {proc.stderr.read()[-2000:]}")
            time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("mlflow server did not become healthy within 120 s")
    yield url
    proc.terminate()
    proc.wait(timeout=30)


def _get(url: str, path: str, **params) -> dict:
    with urllib.request.urlopen(f"{url}{path}?{urllib.parse.urlencode(params)}", timeout=10) as r:
        return json.loads(r.read())


def _post(url: str, path: str, body: dict) -> dict:
    req = urllib.request.Request(
        f"{url}{path}", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _alias(url: str, precision: str, alias: str) -> dict:
    return _get(url, "/api/2.0/mlflow/registered-models/alias", name=f"edgedrive-{precision}", alias=alias)["model_version"]


def _cli(repo: Path, url: str, *args: str):
    return _run([sys.executable, "-m", "edgedrive", *args, "--tracking-uri", url], cwd=repo, timeout=300)


def _gate(repo: Path, url: str):
    return _run([sys.executable, "pipeline/gate.py"], cwd=repo, env={**os.environ, "MLFLOW_TRACKING_URI": url}, timeout=300)


@pytest.fixture(scope="module")
def gated_on_server(smoke_built, mlflow_server, tmp_path_factory):
    repo = tmp_path_factory.mktemp("gate-on-server") / "repo"
    copy_smoke_repo(smoke_built, repo, ignore=shutil.ignore_patterns("mlflow.db", "mlruns"))
    proc = _gate(repo, mlflow_server)
    gate = json.loads((repo / "metrics/gate.json").read_text())
    assert proc.returncode == 0 and gate["passed"], proc.stderr[-2000:]  # the smoke candidate passes its gates
    return repo


def test_versions_are_mlflow_models_with_figures_as_metrics(gated_on_server, mlflow_server):
    import mlflow

    repo = gated_on_server
    gate = json.loads((repo / "metrics/gate.json").read_text())
    mlflow.set_tracking_uri(mlflow_server)  # get_model_info resolves models:/ URIs there (conftest restores it)
    client = mlflow.MlflowClient(tracking_uri=mlflow_server)
    counted = json.loads((repo / "metrics/edge_count.json").read_text())["precisions"]
    for precision in ("fp32", "fp16", "int8"):
        mv = _alias(mlflow_server, precision, "candidate")
        assert gate["registered"][f"edgedrive-{precision}"] == mv["version"]
        assert mv["source"].startswith("models:/m-")  # an MLflow 3 logged model
        model = client.get_logged_model(mv["source"].removeprefix("models:/"))
        metrics = {m.key: m.value for m in model.metrics}
        assert set(FIGURES) <= set(metrics), (precision, sorted(metrics))
        assert metrics["emulated.insns_per_frame"] == pytest.approx(counted[precision]["insns_per_frame"])  # this run's count
        assert (metrics["pi4_estimated.ms_optimistic"] <= metrics["pi4_estimated.ms"]
                <= metrics["pi4_estimated.ms_pessimistic"])
        assert metrics["pi4_estimated.cycles_per_frame"] == pytest.approx(
            counted[precision]["pi4"]["inference"]["cycles"])  # this run's estimate
        info = mlflow.models.get_model_info(f"models:/edgedrive-{precision}/{mv['version']}")
        inputs = {spec.name: (spec.type.name, spec.shape) for spec in info.signature.inputs.inputs}
        assert inputs == {"pixels": ("uint8", (-1, 80, 160, 3)), "nav": ("float32", (-1, 5))}
        assert [(s.name, s.shape) for s in info.signature.outputs.inputs] == [("action_mean", (-1, 2))]
        files = {a.path for a in mlflow.artifacts.list_artifacts(f"models:/edgedrive-{precision}/{mv['version']}/artifacts",
                                                                   tracking_uri=mlflow_server)}
        assert {"artifacts/encoder.onnx", "artifacts/actor.onnx", "artifacts/manifest.json"} <= files
        if precision == "int8":
            for v in gate["verdicts"]:  # one figure per quantity: the metric is the value the gate judged
                assert metrics[v["figure"]] == pytest.approx(v["value"]), v["gate"]
                assert metrics[f"gate.{v['gate']}.threshold"] == pytest.approx(v["threshold"])
            assert metrics["gates_passed"] == 1.0
            assert mv["description"].startswith("**Verdict: PASS** (3 of 3 gates pass)")
            assert "| int8_rmse | `emulated.rmse_vs_fp32` | emulated Pi (qemu) |" in mv["description"]
        else:
            assert not any(k.startswith("gate") for k in metrics)  # int8's gates are not theirs
            assert mv["description"].startswith(f"**Not gated**: {precision}")
    runs = client.search_runs([client.get_experiment_by_name("edgedrive").experiment_id], "tags.stage = 'gate'")
    gate_run = next(r for r in runs if r.data.tags.get("edgedrive.kind") == "stage")
    assert "versions.md" in {a.path for a in client.list_artifacts(gate_run.info.run_id)}


def test_pyfunc_loads_and_acts_on_a_frame_in_a_fresh_process(gated_on_server, mlflow_server, tmp_path):
    """Without this checkout's src/ on the path: the registered model carries the code it runs."""
    repo = gated_on_server
    shard = sorted((repo / "data/eval").glob("*.npz"))[0]
    with np.load(shard) as episode:
        pixels, nav = episode["pixels"][:4], episode["nav"][:4].astype(np.float32)
    np.savez(tmp_path / "frames.npz", pixels=pixels, nav=nav)
    script = ("import sys, numpy as np, mlflow; f = np.load(sys.argv[1]);"
              "m = mlflow.pyfunc.load_model('models:/edgedrive-int8@candidate');"
              "np.save(sys.argv[2], m.predict({'pixels': f['pixels'], 'nav': f['nav']}));"
              "print('edgedrive' in sys.modules and sys.modules['edgedrive'].__file__)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["MLFLOW_TRACKING_URI"] = mlflow_server
    proc = _run([sys.executable, "-c", script, str(tmp_path / "frames.npz"), str(tmp_path / "out.npy")], cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert str(ROOT / "src") not in proc.stdout  # the model's own copy of the code, not this checkout's
    from edgedrive.edge.models import load_policy_pair

    manifest = json.loads((repo / "models/onnx/int8/manifest.json").read_text())["files"]
    bundle = repo / "models/onnx/int8"
    policy = load_policy_pair(bundle / "encoder.onnx", manifest["encoder.onnx"]["sha256"], bundle / "actor.onnx",
                              manifest["actor.onnx"]["sha256"])
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), policy.means(pixels, nav))  # what the edge computes


def test_the_version_page_shows_the_verdict_and_after_promote_the_champion(gated_on_server, mlflow_server, tmp_path):
    """Headless Chromium on the MLflow UI: what a person sees."""
    from edgedrive.evaluate.registry_page import browser, page_text, version_url

    repo = gated_on_server
    version = _alias(mlflow_server, "int8", "candidate")["version"]
    url = version_url(mlflow_server, "edgedrive-int8", version)
    with browser() as driver:
        text = page_text(driver, url, "Verdict: PASS")
        for shown in ("3 of 3 gates pass", "int8_rmse", "pi4_step_ms_pessimistic", "distance_ratio", "threshold", "margin",
                      "emulated.rmse_vs_fp32", "pi4_estimated.ms_pessimistic", "pi4_estimated.cycles_per_frame",
                      "emulated.insns_per_frame",
                      "estimated Pi 4", "@ candidate"):
            assert shown in text, shown
        assert "@ champion" not in text
        promoted = _cli(repo, mlflow_server, "promote", version)
        assert promoted.returncode == 0, promoted.stderr
        text = page_text(driver, url, "@ champion", reload=True)
        assert "@ champion" in text
        experiment = _get(mlflow_server, "/api/2.0/mlflow/experiments/get-by-name", experiment_name="edgedrive")["experiment"]
        runs = page_text(driver, f"{mlflow_server}/#/experiments/{experiment['experiment_id']}?workflowType=machine_learning",
                         "pipeline · ")
        assert "Send your first trace" not in runs  # the runs, not the GenAI start page
        driver.save_screenshot(str(tmp_path / "runs.png"))


def test_the_next_gate_compares_with_the_champion(gated_on_server, mlflow_server):
    """After a promotion, the gate reads that champion from the registry: the same bundle and metrics
    gated again meet the champion-relative gates, and the verdicts name the champion."""
    repo = gated_on_server
    version = _alias(mlflow_server, "int8", "champion")["version"]  # promoted by the browser test
    proc = _gate(repo, mlflow_server)
    gate = json.loads((repo / "metrics/gate.json").read_text())
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert gate["champion"]["version"] == version and gate["champion"]["problem"] == ""
    relative = {v["gate"]: v for v in gate["verdicts"] if v["gate"].endswith("_vs_champion")}
    assert set(relative) == {"cycles_vs_champion", "rmse_vs_champion", "distance_ratio_vs_champion"}
    assert all(v["passed"] for v in relative.values())
    assert f"Gated against: champion version {version}." in (repo / "reports/gate.md").read_text()


def test_deploy_writes_the_champions_checked_bundle(gated_on_server, mlflow_server, tmp_path):
    repo = gated_on_server
    out = tmp_path / "deployed"
    proc = _cli(repo, mlflow_server, "deploy", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    champion = _alias(mlflow_server, "int8", "champion")["version"]
    deployed = json.loads((out / "deployed.json").read_text())
    assert deployed["version"] == champion and len(deployed["verdicts"]) == 3
    for name in ("encoder.onnx", "actor.onnx", "manifest.json"):
        assert (out / name).read_bytes() == (repo / "models/onnx/int8" / name).read_bytes()
    assert not (out / auth.MANIFEST_MAC).exists() and "an edge node holding a key refuses" in proc.stdout
    assert _cli(repo, mlflow_server, "deploy", "--model", "models:/edgedrive-fp32@candidate", "--out", str(tmp_path / "x")).returncode == 1


def test_deploy_with_a_key_signs_the_deployed_manifest(gated_on_server, mlflow_server, tmp_path):
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")
    key = auth.load_key(key_file)
    out = tmp_path / "deployed"
    proc = _cli(gated_on_server, mlflow_server, "deploy", "--out", str(out), "--key-file", str(key_file))
    assert proc.returncode == 0, proc.stderr
    auth.check_manifest_mac(key, (out / "manifest.json").read_bytes(), (out / auth.MANIFEST_MAC).read_text(), "deployed")
    assert (out / auth.MANIFEST_MAC).stat().st_mode & 0o777 == 0o644  # the edge node may run as another user
    assert auth.key_id(key) in proc.stdout and key.hex() not in proc.stdout + proc.stderr
    # a key file others may read is refused before anything is downloaded, and nothing is written
    loose = tmp_path / "loose.key"
    loose.write_text(key.hex() + "\n")
    loose.chmod(0o644)
    refused = _cli(gated_on_server, mlflow_server, "deploy", "--out", str(tmp_path / "x"), "--key-file", str(loose))
    assert refused.returncode == 1 and "chmod 600" in refused.stderr and not (tmp_path / "x").exists()
    assert key.hex() not in refused.stdout + refused.stderr


# ---- sign-bundle: the candidate's MAC, for an edge node holding the key ------------------------------
def _bundle(directory: Path) -> Path:
    """A bundle whose files are stand-ins (verify_bundle hashes them, nothing parses them)."""
    from edgedrive.deploy import bundle

    directory.mkdir(parents=True)
    for name in bundle.FILES:
        (directory / name).write_bytes(os.urandom(256))
    bundle.write_manifest(directory, "int8", 8, [64, 64, 3], 0.2, {"vae_sha256": "0" * 64, "policy_sha256": "1" * 64})
    return directory


def test_sign_bundle_writes_a_mac_the_edge_accepts_and_never_prints_the_key(tmp_path, capsys):
    from edgedrive.__main__ import main

    directory = _bundle(tmp_path / "int8")
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")
    key = auth.load_key(key_file)
    assert main(["sign-bundle", str(directory), "--key-file", str(key_file)]) == 0
    out, err = capsys.readouterr()
    manifest = (directory / "manifest.json").read_bytes()
    auth.check_manifest_mac(key, manifest, (directory / auth.MANIFEST_MAC).read_text(), "signed")
    assert (directory / auth.MANIFEST_MAC).read_text().endswith("\n")
    assert auth.key_id(key) in out and key.hex() not in out + err
    # --out: the candidate's MAC kept beside the key, the bundle (a DVC output) left as it was
    elsewhere = tmp_path / "keys" / "candidate.mac"
    (directory / auth.MANIFEST_MAC).unlink()
    assert main(["sign-bundle", str(directory), "--key-file", str(key_file), "--out", str(elsewhere)]) == 0
    auth.check_manifest_mac(key, manifest, elsewhere.read_text(), "candidate")
    assert sorted(p.name for p in directory.iterdir()) == ["actor.onnx", "encoder.onnx", "manifest.json"]
    assert sorted(p.name for p in elsewhere.parent.iterdir()) == ["candidate.mac", "pil.key"]  # no temporary left
    other = auth.load_key(auth.create_key_file(tmp_path / "other" / "pil.key"))
    with pytest.raises(auth.ManifestNotAuthenticated):
        auth.check_manifest_mac(other, manifest, elsewhere.read_text(), "candidate")
    assert key.hex() not in "".join(capsys.readouterr())


@pytest.mark.parametrize("damage", ["changed file", "missing file", "no manifest", "symlinked manifest"])
def test_sign_bundle_refuses_a_bundle_whose_files_do_not_match(tmp_path, capsys, damage):
    from edgedrive.__main__ import main

    directory = _bundle(tmp_path / "int8")
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")
    if damage == "changed file":
        data = bytearray((directory / "actor.onnx").read_bytes())
        data[0] ^= 0xFF
        (directory / "actor.onnx").write_bytes(bytes(data))
    elif damage == "missing file":
        (directory / "encoder.onnx").unlink()
    elif damage == "no manifest":
        (directory / "manifest.json").unlink()
    else:  # the MAC would sign what the link points at, a file the edge (which refuses links) never reads
        (directory / "manifest.json").rename(tmp_path / "elsewhere.json")
        (directory / "manifest.json").symlink_to(tmp_path / "elsewhere.json")
    assert main(["sign-bundle", str(directory), "--key-file", str(key_file)]) == 1
    out, err = capsys.readouterr()
    assert {"changed file": "actor.onnx", "missing file": "encoder.onnx", "no manifest": "manifest.json",
            "symlinked manifest": "manifest.json is a symbolic link"}[damage] in err
    assert not (directory / auth.MANIFEST_MAC).exists()
    assert auth.load_key(key_file).hex() not in out + err


def test_sign_bundle_refuses_an_unsafe_key_file_without_printing_it(tmp_path, capsys):
    from edgedrive.__main__ import main

    directory = _bundle(tmp_path / "int8")
    key_file = auth.create_key_file(tmp_path / "keys" / "pil.key")
    key_file.chmod(0o640)
    assert main(["sign-bundle", str(directory), "--key-file", str(key_file)]) == 1
    out, err = capsys.readouterr()
    assert "chmod 600" in err and key_file.read_text().strip() not in out + err
    assert not (directory / auth.MANIFEST_MAC).exists()


@pytest.fixture(scope="module")
def failed_version(gated_on_server, mlflow_server, tmp_path_factory):
    """The same candidate gated on a threshold it cannot meet: a version registered as failed."""
    repo = tmp_path_factory.mktemp("gate-strict") / "repo"
    shutil.copytree(gated_on_server, repo)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["gates"]["int8_rmse_max"] = 1e-9
    params["quantize"]["rmse_budget"] = 1e-10  # the config requires the search's budget within the gate
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    proc = _gate(repo, mlflow_server)
    assert proc.returncode == 1 and "gates failed: int8_rmse" in proc.stderr, proc.stderr[-2000:]
    return repo, json.loads((repo / "metrics/gate.json").read_text())["registered"]["edgedrive-int8"]


def test_an_alias_set_on_a_failed_version_is_refused_by_deploy(failed_version, mlflow_server, tmp_path):
    repo, version = failed_version
    _post(mlflow_server, "/api/2.0/mlflow/registered-models/alias", {"name": "edgedrive-int8", "alias": "champion", "version": version})
    assert _alias(mlflow_server, "int8", "champion")["version"] == version  # the registry took it: nothing stops the UI
    out = tmp_path / "deployed"
    refused = _cli(repo, mlflow_server, "deploy", "--out", str(out))
    assert refused.returncode == 1 and "refusing to deploy" in refused.stderr and "int8_rmse" in refused.stderr, refused.stderr
    assert not out.exists()
    table = _cli(repo, mlflow_server, "versions")
    assert table.returncode == 0, table.stderr
    row = next(line for line in table.stdout.splitlines() if line.startswith(f"| edgedrive-int8 | {version} |"))
    assert "@champion" in row and "FAIL" in row and "is champion (does not verify)" in row
    assert "| edgedrive-fp32 |" in table.stdout and "not gated" in table.stdout
    # a gate run against a champion that does not verify fails its comparisons instead of trusting it
    proc = _gate(repo, mlflow_server)
    gate = json.loads((repo / "metrics/gate.json").read_text())
    assert proc.returncode == 1 and "does not verify" in gate["champion"]["problem"]
    assert not any(v["passed"] for v in gate["verdicts"] if v["gate"].endswith("_vs_champion"))


def test_an_edited_gates_passed_tag_or_a_copied_version_is_refused_by_promote(failed_version, mlflow_server):
    import mlflow

    repo, version = failed_version
    _post(mlflow_server, "/api/2.0/mlflow/model-versions/set-tag",
          {"name": "edgedrive-int8", "version": version, "key": "gates_passed", "value": "true"})
    refused = _cli(repo, mlflow_server, "promote", version)
    assert refused.returncode == 1 and "refusing to promote" in refused.stderr and "int8_rmse" in refused.stderr
    assert "tags are display only" in refused.stderr
    # MLflow's "Promote model" button copies a version: the copy keeps its run, so its verdict too
    client = mlflow.MlflowClient(tracking_uri=mlflow_server)
    copy = client.copy_model_version(f"models:/edgedrive-int8/{version}", "edgedrive-int8")
    refused = _cli(repo, mlflow_server, "promote", str(copy.version))
    assert refused.returncode == 1 and "int8_rmse" in refused.stderr, refused.stderr


def test_a_metric_rewritten_after_the_gate_is_refused(gated_on_server, mlflow_server):
    repo = gated_on_server
    version = json.loads((repo / "metrics/gate.json").read_text())["registered"]["edgedrive-int8"]  # passed
    mv = _get(mlflow_server, "/api/2.0/mlflow/model-versions/get", name="edgedrive-int8", version=version)["model_version"]
    assert _cli(repo, mlflow_server, "promote", mv["version"]).returncode == 0
    _post(mlflow_server, "/api/2.0/mlflow/runs/log-metric", {"run_id": mv["run_id"], "key": "emulated.rmse_vs_fp32",
                                                             "value": 0.0, "timestamp": int(time.time() * 1000), "step": 1})
    refused = _cli(repo, mlflow_server, "promote", mv["version"])
    assert refused.returncode == 1 and "written more than once" in refused.stderr, refused.stderr


def test_scripts_dev_ui_links_open_the_runs_and_the_models(gated_on_server, mlflow_server):
    from edgedrive.evaluate.ui_links import links

    lines = links(mlflow_server, 5000)
    experiment = _get(mlflow_server, "/api/2.0/mlflow/experiments/get-by-name", experiment_name="edgedrive")["experiment"]
    assert f"http://127.0.0.1:5000/#/experiments/{experiment['experiment_id']}?workflowType=machine_learning" in lines[0]
    assert any(line.endswith("/#/models/edgedrive-int8") for line in lines)


# ---- the recomputed verdict against a rewritten figure, threshold or run count -------------------------
# The same registry code (registry.verify, which promote and deploy call) on a local SQLite store: a gate
# run as the gate stage records it (figures, gate_metrics), a version of it, then one metric rewritten.
TAMPER_GATES = GatesConfig(int8_rmse_max=0.005, rmse_vs_champion_max_increase=0.001, cycles_vs_champion_margin=0.03,
                           policy_period_ms=200.0, realtime_margin=0.5, distance_ratio_min=0.98,
                           distance_ratio_vs_champion_max_drop=0.01, runs=3)


@pytest.fixture(scope="module")
def local_registry(tmp_path_factory):
    import mlflow

    uri = f"sqlite:///{tmp_path_factory.mktemp('local-registry') / 'mlflow.db'}"
    client = mlflow.MlflowClient(tracking_uri=uri, registry_uri=uri)
    client.create_experiment("tamper")
    client.create_registered_model(registry.model_name(GATED))
    return client


def _gated_version(client, rmse=0.003, step_ms=40.0, step_frames=8, cycles=9.0e6, champion_cycles=None,
                   tags=None, precision=GATED):
    """A version of ``precision`` (the gated one unless given) whose run holds what the gate stage records:
    the figures the gates read and gate_metrics of their verdicts (against a champion of ``champion_cycles``,
    if given); ``tags`` replace the run's tags (a gate stage's run of that precision)."""
    from mlflow.entities import Metric

    figures = {f.key: f for f in (Figure("emulated.rmse_vs_fp32", rmse, "", 3),
                                  Figure("pi4_estimated.step_ms_pessimistic", step_ms, "", step_frames),
                                  Figure("pi4_estimated.cycles_per_frame", cycles, "", step_frames),
                                  Figure("pil_emulated.distance_ratio", 0.99, "", 3))}
    champion = None if champion_cycles is None else Champion("1", champion_cycles, 0.003, 0.99)
    results = verdicts(TAMPER_GATES, figures, champion)
    recorded = {**{k: f.value for k, f in figures.items()}, **gate_metrics(results)}
    experiment = client.get_experiment_by_name("tamper").experiment_id
    run = client.create_run(experiment, tags=tags or {"stage": "gate", "edgedrive.precision": precision})
    now = int(time.time() * 1000)
    client.log_batch(run.info.run_id, metrics=[Metric(k, v, now, 0) for k, v in recorded.items()])
    client.set_terminated(run.info.run_id)
    mv = client.create_model_version(registry.model_name(precision), f"runs:/{run.info.run_id}/model", run.info.run_id)
    return mv, {v.gate: v for v in results}


def test_an_untouched_version_verifies_as_it_was_gated(local_registry):
    mv, _ = _gated_version(local_registry)
    check = registry.verify(local_registry, mv)
    assert check.passed and check.problems == [] and len(check.verdicts) == 3
    failed, gated = _gated_version(local_registry, rmse=0.009)
    check = registry.verify(local_registry, failed)
    assert not check.passed and check.problems == [] and not gated["int8_rmse"].passed
    assert [v.gate for v in check.verdicts if not v.passed] == ["int8_rmse"]


@pytest.mark.parametrize(("failing", "key", "rewritten"), [
    ({"rmse": 0.009}, "emulated.rmse_vs_fp32", 0.001),  # the figure
    ({"rmse": 0.009}, "gate.int8_rmse.threshold", 0.01),  # the threshold, raised above the figure
    ({"step_ms": 120.0}, "gate.pi4_step_ms_pessimistic.threshold", 150.0),  # the real-time budget
    ({"cycles": 9.5e6, "champion_cycles": 9.0e6}, "gate.cycles_vs_champion.threshold", 9.6e6),  # the champion's
    ({"step_frames": 2}, "gate.pi4_step_ms_pessimistic.runs", 3.0),  # the frames behind the estimate
    ({"step_frames": 2}, "gate.pi4_step_ms_pessimistic.min_runs", 2.0),  # the frames it needs
], ids=["figure", "threshold", "budget", "champion-threshold", "runs", "min-runs"])
def test_a_failed_version_whose_figure_threshold_or_run_count_was_rewritten_does_not_verify(
        local_registry, failing, key, rewritten):
    mv, gated = _gated_version(local_registry, **failing)
    assert not all(v.passed for v in gated.values())  # it failed at the gate
    local_registry.log_metric(mv.run_id, key, rewritten, step=1)
    check = registry.verify(local_registry, mv)
    assert check.metrics[key] == rewritten  # the run now reads the rewritten number ...
    assert all(v.passed for v in check.verdicts)  # ... and a verdict rebuilt from it alone would pass:
    assert not check.passed  # the second write is what refuses it
    assert check.problems == [f"metric {key} of run {mv.run_id} was written more than once (changed after the gate ran)"]
    assert key in check.reason()


@pytest.mark.parametrize("tags", [{"stage": "train", "edgedrive.precision": GATED}, {"stage": "gate", "edgedrive.precision": "fp32"},
                                  {"edgedrive.precision": GATED}], ids=["another-stage", "another-precision", "no-stage"])
def test_a_version_whose_run_is_not_a_gate_run_of_its_precision_does_not_verify(local_registry, tags):
    """Figures and thresholds that would pass, in a run some other stage (or another precision's gate) wrote:
    the version does not verify, and no verdict is rebuilt from that run."""
    mv, gated = _gated_version(local_registry, tags=tags)
    assert all(v.passed for v in gated.values())
    check = registry.verify(local_registry, mv)
    assert not check.passed and check.verdicts == []
    assert check.problems == [f"its run {mv.run_id} is not a gate stage's {GATED} run"]


def test_a_version_of_a_precision_that_is_not_gated_does_not_verify(local_registry):
    """An fp32 version whose own gate run would pass: only edgedrive-int8 is judged and deployed."""
    name = registry.model_name("fp32")
    if not local_registry.search_registered_models(f"name = '{name}'"):
        local_registry.create_registered_model(name)
    mv, gated = _gated_version(local_registry, precision="fp32")
    assert all(v.passed for v in gated.values())
    check = registry.verify(local_registry, mv)
    assert not check.passed and check.verdicts == []
    assert check.problems == [f"{name} is not gated (only {registry.model_name(GATED)} is judged and deployed)"]


def test_a_check_without_verdicts_does_not_pass():
    assert not registry.VersionCheck(registry.model_name(GATED), "1", "run").passed


def test_a_champion_that_does_not_verify_lends_no_figure(local_registry):
    """The champion's figures are read from its run only when its verdict recomputes as a pass: a failed
    version set as champion (as the UI allows) gives NaN figures and says why, which fails every comparison."""
    name = registry.model_name(GATED)
    good, _ = _gated_version(local_registry, cycles=8.5e6)
    bad, _ = _gated_version(local_registry, rmse=0.009, cycles=7.0e6)
    try:
        local_registry.set_registered_model_alias(name, registry.CHAMPION, good.version)
        assert registry.read_champion(local_registry) == Champion(str(good.version), 8.5e6, 0.003, 0.99, "")
        local_registry.set_registered_model_alias(name, registry.CHAMPION, bad.version)
        champion = registry.read_champion(local_registry)
        assert champion.version == str(bad.version)
        assert np.isnan([champion.cycles_per_frame, champion.rmse_vs_fp32, champion.distance_ratio]).all()
        assert champion.problem.startswith("does not verify: int8_rmse FAIL")
    finally:
        local_registry.delete_registered_model_alias(name, registry.CHAMPION)
