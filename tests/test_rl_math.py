"""Known answers for the PPO maths, and TorchRL's GAE as train_ppo configures it against them."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from edgedrive.train.agent import state_dim
from edgedrive.train.ppo import exploration_sigma
from edgedrive.train.ppo_setup import build_agent, make_advantage
from edgedrive.train.rl_math import sigma_schedule
from gae_reference import gae_reference


@pytest.mark.parametrize(
    ("episodes", "expected"),
    [(0, 0.4), (299, 0.4), (300, 0.35), (599, 0.35), (600, 0.3), (900, 0.25), (1200, 0.2), (5000, 0.2)],
)
def test_sigma_schedule_thesis(episodes, expected):
    assert sigma_schedule(episodes, 0.4, 0.05, 300, 0.2) == pytest.approx(expected)


def test_sigma_schedule_floor_and_bad_input():
    assert sigma_schedule(10_000, 0.4, 0.05, 300, 0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="count must be >= 0"):
        sigma_schedule(-1, 0.4, 0.05, 300, 0.2)


@pytest.mark.parametrize(("unit", "expected"), [("episodes", 0.3), ("frames", 0.35)])
def test_exploration_sigma_counts_the_configured_unit(unit, expected):
    p = SimpleNamespace(sigma_start=0.4, sigma_decay=0.05, sigma_min=0.2, sigma_decay_every=1000, sigma_decay_unit=unit)
    # 2,000 episodes (two steps) but 1,500 frames (one step)
    assert exploration_sigma(p, {"episodes": 2000, "frames": 1500}) == pytest.approx(expected)


def test_gae_hand_computed():
    # Three steps, the last terminates. gamma 0.5, lambda 0.5, by hand:
    # delta2 = 1 - 1 = 0 ; delta1 = 1 + .5*1 - 1 = .5 ; delta0 = 1 + .5*1 - 1 = .5
    # A2 = 0 ; A1 = .5 + .25*0 = .5 ; A0 = .5 + .25*.5 = .625
    adv, target = gae_reference(
        rewards=[1, 1, 1], values=[1, 1, 1], next_values=[1, 1, 5], terminated=[0, 0, 1], done=[0, 0, 1],
        gamma=0.5, lmbda=0.5,
    )
    np.testing.assert_allclose(adv, [0.625, 0.5, 0.0])
    np.testing.assert_allclose(target, [1.625, 1.5, 1.0])


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_gae_constant_reward_bootstraps_to_one_over_one_minus_gamma(gamma):
    # With V = 1/(1-gamma) everywhere and reward 1, every TD error is 0 at a truncation (bootstrapped),
    # and A = -gamma/(1-gamma) at a termination (no value after it).
    v = 1.0 / (1.0 - gamma)
    adv, _ = gae_reference([1.0], [v], [v], terminated=[0], done=[1], gamma=gamma, lmbda=0.95)
    assert adv[0] == pytest.approx(0.0)
    adv, _ = gae_reference([1.0], [v], [v], terminated=[1], done=[1], gamma=gamma, lmbda=0.95)
    assert adv[0] == pytest.approx(1.0 - v)


@pytest.mark.parametrize("lmbda", [0.0, 0.95, 1.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_torchrl_gae_as_configured_matches_reference(lmbda, seed):
    from edgedrive.core.compose import compose_params
    from edgedrive.core.config import from_dict

    cfg = from_dict(compose_params(["experiment=smoke", f"ppo.lmbda={lmbda}"]))
    torch.manual_seed(seed)
    agent = build_agent(cfg.ppo, latent_dim=95)
    gae = make_advantage(cfg.ppo, agent)
    rng = np.random.default_rng(seed)
    T = 40
    terminated = np.zeros(T, bool)
    truncated = np.zeros(T, bool)
    terminated[[7, 25]] = True
    truncated[[15]] = True
    state = torch.randn(T, state_dim(95))
    next_state = torch.randn(T, state_dim(95))
    reward = torch.from_numpy(rng.normal(size=(T, 1)).astype(np.float32))
    td = TensorDict(
        {
            "state": state,
            "next": {
                "state": next_state,
                "reward": reward,
                "terminated": torch.from_numpy(terminated)[:, None],
                "truncated": torch.from_numpy(truncated)[:, None],
                "done": torch.from_numpy(terminated | truncated)[:, None],
            },
        },
        batch_size=[T],
    )
    with torch.no_grad():
        gae(td)
        values = agent.critic(state).squeeze(-1).numpy()
        next_values = agent.critic(next_state).squeeze(-1).numpy()
    adv, target = gae_reference(
        reward.squeeze(-1).numpy(), values, next_values, terminated, terminated | truncated, cfg.ppo.gamma, lmbda
    )
    np.testing.assert_allclose(td["advantage"].squeeze(-1).numpy(), adv, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(td["value_target"].squeeze(-1).numpy(), target, rtol=1e-4, atol=1e-4)


def test_selection_score_and_best_round_known_answers():
    from edgedrive.train.ppo_eval import best_round, selection_score

    assert selection_score([{"reward": 10.0}, {"reward": 20.0}, {"reward": 0.0}]) == 10.0
    with pytest.raises(ValueError):
        selection_score([])
    rounds = [{"iteration": 8, "completed": 1, "reward": 5.0}, {"iteration": 16, "completed": 1, "reward": 9.0},
              {"iteration": 24, "completed": 1, "reward": 9.0}, {"iteration": 32, "completed": 1, "reward": 7.0}]
    assert best_round(rounds)["iteration"] == 16  # the earliest of equals
    # completed routes rank first: a slower round that failed near the finish earns more reward
    rounds.append({"iteration": 40, "completed": 2, "reward": 6.0})
    assert best_round(rounds)["iteration"] == 40
    assert best_round([]) is None


def test_top_rounds_known_answers():
    from edgedrive.train.ppo_eval import top_rounds

    rounds = [{"iteration": 12, "completed": 3, "reward": 5.0}, {"iteration": 24, "completed": 5, "reward": 1.0},
              {"iteration": 36, "completed": 3, "reward": 9.0}, {"iteration": 48, "completed": 3, "reward": 5.0},
              {"iteration": 60, "completed": 5, "reward": 2.0}]
    assert [r["iteration"] for r in top_rounds(rounds, 3)] == [60, 24, 36]
    assert [r["iteration"] for r in top_rounds(rounds, 4)] == [60, 24, 36, 12]  # the earlier of equals first
    assert len(top_rounds(rounds, 10)) == 5 and top_rounds([], 3) == []


def test_grad_norm_known_answer():
    import torch

    from edgedrive.train.ppo import grad_norm

    a, b, c = torch.zeros(2, requires_grad=True), torch.zeros(1, requires_grad=True), torch.zeros(3, requires_grad=True)
    a.grad, b.grad = torch.tensor([3.0, 0.0]), torch.tensor([4.0])
    assert grad_norm([a, b, c]) == pytest.approx(5.0)  # c has no gradient yet
    assert grad_norm([c]) == 0.0


def test_linear_lr_known_answers():
    from edgedrive.train.rl_math import linear_lr

    assert linear_lr(0, 1000, 1e-3, 0.1) == pytest.approx(1e-3)
    assert linear_lr(500, 1000, 1e-3, 0.1) == pytest.approx(0.55e-3)
    assert linear_lr(1000, 1000, 1e-3, 0.1) == pytest.approx(1e-4)
    assert linear_lr(1200, 1000, 1e-3, 0.1) == pytest.approx(1e-4)  # a batch past the end stays at the floor
    assert linear_lr(700, 1000, 1e-3, 1.0) == pytest.approx(1e-3)  # 1 keeps it constant
    assert linear_lr(1000, 1000, 1e-3, 0.0) == 0.0
    with pytest.raises(ValueError):
        linear_lr(-1, 1000, 1e-3, 0.1)
    with pytest.raises(ValueError):
        linear_lr(0, 0, 1e-3, 0.1)
