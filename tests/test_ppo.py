"""PPO on TorchRL with real collector workers: the scheduled σ reaches the workers, pixels stay in them,
and policy files are checked on load."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.train.ppo_checkpoints import load_policy
from edgedrive.train.ppo_setup import build_agent, make_collector
from edgedrive.core.stage import StageError
from edgedrive.train.vae import VAE, save_vae


@pytest.fixture()
def smoke_cfg(tmp_path):
    cfg = from_dict(compose_params(["experiment=smoke"]))
    vae_path = tmp_path / "vae.pt"
    save_vae(vae_path, VAE())
    return dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, vae=str(vae_path)))


@pytest.mark.parametrize("workers", [1, 2])
def test_scheduled_sigma_reaches_the_workers(smoke_cfg, workers):
    cfg = dataclasses.replace(smoke_cfg, ppo=dataclasses.replace(smoke_cfg.ppo, num_workers=workers, frames_per_batch=64))
    torch.manual_seed(0)
    agent = build_agent(cfg.ppo, latent_dim=95)
    collector = make_collector(cfg, agent.policy, frames=64 * 3, seed=0)
    try:
        batches = iter(collector)
        first = next(batches)
        assert torch.allclose(first["scale"], torch.full_like(first["scale"], 0.4))
        assert first["state"].shape[-1] == 100 and "pixels" not in first.keys()
        assert first["next", "state"].shape[-1] == 100 and "pixels" not in first["next"].keys()
        agent.scale.set(0.25)
        collector.update_policy_weights_()
        second = next(batches)
        assert torch.allclose(second["scale"], torch.full_like(second["scale"], 0.25))
        # the sampled actions spread like the scheduled σ around the actor's mean
        spread = (second["action"] - second["loc"]).std()
        assert 0.15 < float(spread) < 0.35
    finally:
        collector.shutdown()


def test_load_policy_refuses_missing_and_foreign_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_policy(tmp_path / "nope.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(StageError, match="garbage.pt"):
        load_policy(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "something-else"}, foreign)
    with pytest.raises(StageError, match="expected .edgedrive.policy"):
        load_policy(foreign)


def test_finals_keep_the_finalist_that_drove_best_and_its_weights(smoke_cfg, tmp_path, monkeypatch):
    """Real training (2 iterations, a selection round after each), then finals between both rounds'
    policies: the policy left in the agent is the winner's, so it drives its finals episode again to
    the same reward (evaluation is seeded), and the finals rank by completed routes, then reward."""
    import mlflow

    from edgedrive.train.ppo import train
    from edgedrive.train.ppo_eval import FINALS_SEED_OFFSET, evaluate, round_rank
    from edgedrive.train.vae import MeanEncoder, load_vae

    monkeypatch.chdir(tmp_path)  # the resumable checkpoint's relative path lands here
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    mlflow.set_experiment("finals")  # not an experiment id another test left active in this process
    p = dataclasses.replace(smoke_cfg.ppo, select_finalists=2, select_final_episodes=1)
    cfg = dataclasses.replace(smoke_cfg, ppo=p)
    with mlflow.start_run():
        result = train(cfg)
    state, selected = result["state"], result["selected"]
    assert [r["iteration"] for r in state["selection"]] == [1, 2]
    finals = state["finals"]
    assert [f["iteration"] for f in finals] == [1, 2]
    winner = max(finals, key=lambda f: (round_rank(f), -f["iteration"]))
    assert selected["iteration"] == winner["iteration"] and selected["final_reward"] == winner["reward"]
    encoder = MeanEncoder(load_vae(cfg.paths.vae).encoder).eval()
    again = evaluate(cfg, result["agent"], encoder, 1, p.sigma_min, seed=p.seed + FINALS_SEED_OFFSET)
    assert again[0]["reward"] == pytest.approx(winner["reward"], abs=1e-9)


def test_evaluation_rows_do_not_depend_on_how_many_processes_drive_them(smoke_cfg):
    """ppo.eval_workers spawned processes (episode k in process k mod 2) drive the same episodes as the
    trainer's own process: each episode's noise is its own stream, so a process split changes nothing."""
    from edgedrive.train.ppo_eval import evaluate, shutdown_pools
    from edgedrive.train.vae import MeanEncoder, load_vae

    torch.manual_seed(0)
    agent = build_agent(smoke_cfg.ppo, latent_dim=95)
    encoder = MeanEncoder(load_vae(smoke_cfg.paths.vae).encoder).eval()
    rows = {}
    for workers in (1, 2):
        cfg = dataclasses.replace(smoke_cfg, ppo=dataclasses.replace(smoke_cfg.ppo, eval_workers=workers))
        try:
            rows[workers] = evaluate(cfg, agent, encoder, episodes=4, sigma=0.3, seed=11)
        finally:
            shutdown_pools()
    assert len(rows[1]) == 4 and all(r["steps"] > 0 for r in rows[1])
    assert rows[2] == rows[1]
    assert len({r["reward"] for r in rows[1]}) > 1  # four different episodes, not one repeated
