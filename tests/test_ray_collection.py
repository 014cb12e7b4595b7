"""PPO's collection on a real Ray cluster (``ppo.collector: ray``, edgedrive.train.ray_collection).

The cluster is two Ray nodes on loopback, started with ``ray start`` (a head, then a worker that joins
it), one CPU each, so the two remote collectors run on two nodes. The smoke config trains through it,
and the outputs are compared with the session's multiprocess smoke pipeline: the same seed gives the
same batches, so the same policy, byte for byte."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch
import yaml

import edgedrive
from conftest import _run, copy_smoke_repo, dvc_env, free_port
from edgedrive.core.compose import compose_params
from edgedrive.core.config import ConfigError, from_dict
from edgedrive.train import ray_collection

RAY = Path(sys.executable).parent / "ray"
TIMINGS = {"seconds", "frames_per_s_median"}
"""train_ppo.json's wall-clock figures: the only keys allowed to differ between the two collectors."""


# --- the pure parts ----------------------------------------------------------------------------------------


def test_the_runtime_environment_ships_this_checkouts_package_and_the_headless_settings():
    local = ray_collection.init_config("")
    assert local["address"] is None  # ray.init() starts a local instance
    assert local["runtime_env"]["py_modules"] == [str(Path(edgedrive.__file__).resolve().parent)]
    assert local["runtime_env"]["env_vars"]["SDL_VIDEODRIVER"] == "offscreen"
    assert local["runtime_env"]["env_vars"]["OMP_NUM_THREADS"] == "1"
    assert ray_collection.init_config("10.0.0.5:6379")["address"] == "10.0.0.5:6379"


def test_the_collector_choice_is_validated():
    assert from_dict(compose_params(["ppo.collector=ray", "ppo.ray_address=auto"])).ppo.collector == "ray"
    with pytest.raises(ConfigError, match="ppo.collector must be one of multiprocess, ray"):
        from_dict(compose_params(["ppo.collector=threads"]))
    with pytest.raises(ConfigError, match="ppo.ray_address is set"):
        from_dict(compose_params(["ppo.ray_address=auto"]))


def test_the_vae_reaches_a_node_as_its_bytes_and_a_corrupt_transfer_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    data = b"the VAE's bytes"
    digest = hashlib.sha256(data).hexdigest()
    path = ray_collection._node_vae_path(data, digest)
    assert Path(path).read_bytes() == data and Path(path).parent == tmp_path
    assert ray_collection._node_vae_path(data, digest) == path  # once per node
    with pytest.raises(ValueError, match="corrupt"):
        ray_collection._node_vae_path(b"other bytes", "0" * 64)
    assert sorted(p.name for p in tmp_path.iterdir()) == [Path(path).name]  # nothing half-written left


# --- a real cluster ----------------------------------------------------------------------------------------


def _ray(*args: str, env: dict, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([str(RAY), *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture
def ray_cluster():
    """A head node and a worker node on loopback, one CPU each; the GCS address. Stopped afterwards."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths have a length limit
    port = free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    node = ["--num-cpus", "1", "--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
    try:
        head = _ray("start", "--head", "--port", str(port), "--temp-dir", temp, "--include-dashboard=false",
                    *node, env=env)
        assert head.returncode == 0, head.stdout[-2000:] + head.stderr[-2000:]
        worker = _ray("start", "--address", f"127.0.0.1:{port}", *node, env=env)
        assert worker.returncode == 0, worker.stdout[-2000:] + worker.stderr[-2000:]
        yield f"127.0.0.1:{port}"
    finally:
        _ray("stop", "--force", env=env)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture
def random_vae_cfg(tmp_path):
    from edgedrive.train.vae import VAE, save_vae

    torch.manual_seed(123)
    save_vae(tmp_path / "vae.pt", VAE())
    cfg = from_dict(compose_params(["experiment=smoke"]))
    return dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, vae=str(tmp_path / "vae.pt")))


def _two_batches(cfg, kind: str, address: str = ""):
    """Two batches of 2 x 32 frames from a fresh agent, its σ and weights changed between them; and the
    Ray nodes the remote collectors ran on (none for the multiprocess collector)."""
    from edgedrive.train.ppo_setup import build_agent, make_collector

    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_workers=2, frames_per_batch=64,
                                                           collector=kind, ray_address=address))
    torch.manual_seed(0)
    agent = build_agent(cfg.ppo, latent_dim=95)
    collector = make_collector(cfg, agent.policy, frames=64 * 2, seed=7)
    nodes = set()
    try:
        batches = iter(collector)
        first = next(batches)
        agent.scale.set(0.25)
        with torch.no_grad():
            for weight in agent.actor_mean.parameters():
                weight.add_(0.01)
        collector.update_policy_weights_()
        second = next(batches)
        if kind == "ray":
            import ray

            nodes = {ray.get(c.__ray_call__.remote(lambda _: ray.get_runtime_context().get_node_id()))
                     for c in collector.remote_collectors}
    finally:
        collector.shutdown()
    return first, second, nodes


@pytest.mark.slow
def test_through_a_two_node_cluster_the_batches_and_train_ppos_outputs_are_the_multiprocess_ones(
        ray_cluster, smoke_built, random_vae_cfg, tmp_path):
    """One test, so the cluster runs only while it is needed (the smoke pipeline's readers run last)."""
    on_ray = _two_batches(random_vae_cfg, "ray", ray_cluster)
    local = _two_batches(random_vae_cfg, "multiprocess")
    assert len(on_ray[2]) == 2  # one remote collector on each node
    for ray_batch, local_batch in zip(on_ray[:2], local[:2]):
        for key in ("state", "action", "loc", "scale", ("next", "reward"), ("next", "done")):
            assert torch.equal(ray_batch[key], local_batch[key]), key
    # the new σ and weights reached the remote collectors before the second batch
    assert torch.allclose(on_ray[1]["scale"], torch.full_like(on_ray[1]["scale"], 0.25))

    # the smoke config's train_ppo stage through the cluster: the multiprocess run's outputs
    repo = copy_smoke_repo(smoke_built, tmp_path / "on-ray", ignore=shutil.ignore_patterns("checkpoints"))
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["ppo"].update(collector="ray", ray_address=ray_cluster)
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    proc = _run([sys.executable, "pipeline/train_ppo.py"], cwd=repo, env=dvc_env(repo), timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    for rel in ("models/policy.pt", "plots/train_ppo/selection.csv", "plots/train_ppo/finals.csv"):
        assert (repo / rel).read_bytes() == (smoke_built / rel).read_bytes(), rel
    ours, theirs = (json.loads((root / "metrics/train_ppo.json").read_text()) for root in (repo, smoke_built))
    assert ours.keys() == theirs.keys()
    assert {k: v for k, v in ours.items() if k not in TIMINGS} == {k: v for k, v in theirs.items() if k not in TIMINGS}

    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{repo / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name(params["tracking"]["experiment"]).experiment_id],
                              "tags.stage = 'train_ppo'", order_by=["attributes.start_time DESC"])
    on_ray, multiprocess = runs[0], runs[-1]
    assert on_ray.data.params["ppo.collector"] == "ray" and multiprocess.data.params["ppo.collector"] == "multiprocess"
    assert on_ray.data.metrics.keys() == multiprocess.data.metrics.keys()
    assert on_ray.info.status == "FINISHED"
