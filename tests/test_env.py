"""The gymnasium env for real (sim/env.py on highway-env's racetrack): spaces, the semantic frame, action
validation, every termination reached by driving, checkpoint restarts, the reward ordering of reference
drivers, and the TorchRL wrapping (check_env_specs)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, TrackSetConfig, from_dict
from edgedrive.sim import palette
from edgedrive.sim.controller import LaneFollower
from edgedrive.sim.env import OUTCOMES, DriveEnv
from edgedrive.sim.reward import FAILURES
from edgedrive.sim.track import KMH_PER_MS

H, W = 80, 160
EGO_ROW, EGO_COL = 40, 48
SEED = 0


@pytest.fixture(scope="module")
def cfg() -> Config:
    return from_dict(compose_params(["experiment=smoke"]))


ONE_ROAD = TrackSetConfig(tracks=[], generated=0, generated_seed=0, other_vehicles_min=0, other_vehicles_max=0)
"""An empty training set: training mode drives env.track (these tests are about the env on the racetrack;
tests/test_tracks.py covers the training draws)."""


def make_env(cfg: Config, training: bool = True, **env_changes) -> DriveEnv:
    env_changes.setdefault("train_set", ONE_ROAD)
    return DriveEnv(replace(cfg.env, **env_changes), training=training)


def outcome(info: dict) -> str:
    return OUTCOMES[int(info["outcome"])]


Policy = Callable[[DriveEnv, int], np.ndarray]


def drive(env: DriveEnv, policy: Policy, max_steps: int) -> tuple[list[float], list[dict], bool, bool]:
    """Step ``policy`` until the episode ends or ``max_steps``: rewards, infos, terminated, truncated."""
    rewards, infos = [], []
    terminated = truncated = False
    for t in range(max_steps):
        _, reward, terminated, truncated, info = env.step(policy(env, t))
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            break
    return rewards, infos, terminated, truncated


def follow(target_speed_kmh: float = 22.0) -> Policy:
    follower = LaneFollower(target_speed_kmh=target_speed_kmh)
    return lambda env, t: follower.act(env)


def colours(frame: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(c) for c in rgb) for rgb in np.unique(frame.reshape(-1, 3), axis=0)}


# ---- spaces and observations ---------------------------------------------------------------------
def test_spaces_and_first_observation(cfg: Config) -> None:
    env = make_env(cfg)
    pixels_space, nav_space = env.observation_space["pixels"], env.observation_space["nav"]
    assert pixels_space.shape == (H, W, 3) and pixels_space.dtype == np.uint8
    assert nav_space.shape == (5,) and nav_space.dtype == np.float32
    assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, [-1, -1])
    np.testing.assert_array_equal(env.action_space.high, [1, 1])

    obs, info = env.reset(seed=SEED)
    assert set(obs) == {"pixels", "nav"}
    assert obs["pixels"].shape == (H, W, 3) and obs["pixels"].dtype == np.uint8
    assert obs["nav"].shape == (5,) and obs["nav"].dtype == np.float32
    assert env.observation_space.contains(obs)
    # speed (m/s), last throttle, last steer, offset, heading error: at rest on the lane centre at 22 km/h
    np.testing.assert_allclose(obs["nav"], [22.0 / KMH_PER_MS, 0, 0, 0, 0], atol=1e-5)
    assert outcome(info) == "running" and info["route_distance"] == 0.0

    obs, reward, terminated, truncated, info = env.step(np.array([0.3, -0.2], np.float32))
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and not terminated and not truncated
    np.testing.assert_allclose(obs["nav"][1:3], [0.3, -0.2])  # the action last applied
    for key in ("route_distance", "episode_distance", "mean_abs_offset", "speed_kmh", "route_complete", "checkpoint_m"):
        assert isinstance(info[key], np.float64), key


def test_out_of_range_action_is_clipped(cfg: Config) -> None:
    env = make_env(cfg)
    env.reset(seed=SEED)
    obs, *_ = env.step(np.array([5.0, -7.0]))
    np.testing.assert_array_equal(obs["nav"][1:3], [1.0, -1.0])


def test_every_pixel_is_a_palette_colour_and_the_ego_sits_at_its_column(cfg: Config) -> None:
    env = make_env(cfg)
    obs, _ = env.reset(seed=SEED)
    allowed = set(palette.CLASSES.values())
    assert len(allowed) == 5
    frames = [obs["pixels"]]
    follower = follow()
    for t in range(40):  # along the straight and into the first curve
        obs, *_ = env.step(follower(env, t))
        frames.append(obs["pixels"])
    for frame in frames:
        assert colours(frame) <= allowed
        assert tuple(frame[EGO_ROW, EGO_COL]) == palette.EGO
        rows, cols = np.nonzero(np.all(frame == palette.EGO, axis=-1))
        # a 5 m x 2 m car at 2 px/m: about 10 x 4 pixels around (40, 48), whatever the heading error
        assert abs(rows - EGO_ROW).max() <= 6 and abs(cols - EGO_COL).max() <= 6
        assert 20 <= len(rows) <= 80
    first = frames[0]
    assert {palette.OFF_ROAD, palette.ROAD, palette.LANE_MARKING} <= colours(first)
    # aligned on the straight's lane centre: the road runs ahead of the car along row 40
    assert np.all(first[EGO_ROW, EGO_COL + 10 :] == palette.ROAD)


def test_other_vehicle_is_drawn_in_its_colour_ahead_of_the_ego(cfg: Config) -> None:
    env = make_env(cfg)
    env.reset(seed=SEED)
    pose = env._pose()
    other = env.sim.road.vehicles[1]
    other.position, other.heading = env.route.point(pose.loop_m + 15.0)
    frame = env.renderer.render(env.sim.vehicle, env.sim.road.vehicles)
    rows, cols = np.nonzero(np.all(frame == palette.VEHICLE, axis=-1))
    assert len(rows) > 0
    # 15 m ahead at 2 px/m: centred near column 48 + 30, on the ego's row
    assert abs(cols.mean() - (EGO_COL + 30)) < 2 and abs(rows.mean() - EGO_ROW) < 2


def test_image_changes_with_the_heading(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0)
    obs, _ = env.reset(seed=SEED)
    ego = env.sim.vehicle
    aligned = obs["pixels"]
    np.testing.assert_array_equal(env.renderer.render(ego, env.sim.road.vehicles), aligned)  # deterministic
    ego.heading += 0.3
    turned = env.renderer.render(ego, env.sim.road.vehicles)
    assert colours(turned) <= set(palette.CLASSES.values())
    assert tuple(turned[EGO_ROW, EGO_COL]) == palette.EGO  # the ego stays put; the world turns
    changed = np.any(turned != aligned, axis=-1).mean()
    assert changed > 0.05
    # turned 0.3 rad, the lane is 15 m off to one side 50 m ahead
    assert tuple(aligned[EGO_ROW, W - 1]) == palette.ROAD
    assert tuple(turned[EGO_ROW, W - 1]) == palette.OFF_ROAD
    # and the env's own observation after a step shows the new heading as well
    obs, *_ = env.step(np.array([0.0, 0.0], np.float32))
    assert np.any(obs["pixels"] != aligned, axis=-1).mean() > 0.05


@pytest.mark.parametrize(
    "action",
    [
        [math.nan, 0.0],
        [0.0, math.nan],
        [math.inf, 0.0],
        [0.0, -math.inf],
        [0.1, 0.2, 0.3],
        [0.1],
        [],
    ],
    ids=["nan-throttle", "nan-steer", "inf", "-inf", "three", "one", "empty"],
)
def test_invalid_action_raises_value_error_naming_the_action(cfg: Config, action: list[float]) -> None:
    env = make_env(cfg)
    env.reset(seed=SEED)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array(action, dtype=np.float32))


def test_route_start_out_of_range_raises(cfg: Config) -> None:
    env = make_env(cfg)
    for bad in (-1.0, cfg.env.route_length_m):
        with pytest.raises(ValueError, match="route_start_m"):
            env.reset(seed=SEED, options={"route_start_m": bad})


# ---- terminations, each reached by driving -------------------------------------------------------------
def assert_failed(cfg: Config, rewards: list[float], infos: list[dict], terminated: bool, truncated: bool, why: str):
    assert terminated and not truncated, outcome(infos[-1])
    assert outcome(infos[-1]) == why
    assert rewards[-1] == cfg.env.failure_penalty
    assert all(outcome(i) == "running" for i in infos[:-1])
    assert infos[-1]["route_complete"] == 0.0


def test_collision_with_a_stopped_car_ahead(cfg: Config) -> None:
    env = make_env(cfg)
    env.reset(seed=SEED)
    pose = env._pose()
    other = env.sim.road.vehicles[1]
    lane_index, _ = env.route.locate(pose.loop_m + 10.0)
    other.position, other.heading = env.route.point(pose.loop_m + 10.0)
    other.speed = other.target_speed = 0.0
    other.lane_index = other.target_lane_index = lane_index
    other.lane = env.sim.road.network.get_lane(lane_index)
    rewards, infos, terminated, truncated = drive(env, follow(), 30)
    assert_failed(cfg, rewards, infos, terminated, truncated, "collision")
    assert 1 < len(rewards) <= 10  # 5 m of gap at 6 m/s: about a second
    assert env.sim.vehicle.crashed


def test_off_lane_when_steering_hard_towards_the_outer_lane(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0)
    env.reset(seed=SEED)
    rewards, infos, terminated, truncated = drive(env, lambda e, t: np.array([0.0, 1.0], np.float32), 30)
    assert_failed(cfg, rewards, infos, terminated, truncated, "off_lane")
    assert env.sim.vehicle.on_road  # still on the road (the neighbouring lane), but too far from the route lane
    assert env._pose().offset_m > cfg.env.max_lane_offset_m
    assert len(rewards) < cfg.env.speed_grace_steps  # no grace period for leaving the lane


def test_off_road_when_steering_hard_off_the_inside(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0)
    env.reset(seed=SEED)
    rewards, infos, terminated, truncated = drive(env, lambda e, t: np.array([0.0, -1.0], np.float32), 30)
    assert_failed(cfg, rewards, infos, terminated, truncated, "off_road")
    assert not env.sim.vehicle.on_road


def test_speed_low_only_after_the_grace_steps(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0)
    env.reset(seed=SEED)
    grace = cfg.env.speed_grace_steps
    assert grace == 10
    rewards, infos, terminated, truncated = drive(env, lambda e, t: np.array([-1.0, 0.0], np.float32), 30)
    assert_failed(cfg, rewards, infos, terminated, truncated, "speed_low")
    assert len(rewards) == grace
    # below the band for most of the grace period, yet not terminated then
    assert sum(i["speed_kmh"] < cfg.env.min_speed_kmh for i in infos[:-1]) >= grace - 3
    assert infos[-1]["speed_kmh"] < cfg.env.min_speed_kmh


def test_speed_high_on_the_straight(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0)
    env.reset(seed=SEED)
    env.sim.vehicle.speed = 10.0  # 36 km/h: already above the band; full throttle from there
    rewards, infos, terminated, truncated = drive(env, lambda e, t: np.array([1.0, 0.0], np.float32), 30)
    # whichever failure comes first ends the episode; on the straight it is the speed
    assert terminated and outcome(infos[-1]) in FAILURES
    assert_failed(cfg, rewards, infos, terminated, truncated, "speed_high")
    assert len(rewards) == cfg.env.speed_grace_steps
    assert all(i["speed_kmh"] > cfg.env.max_speed_kmh for i in infos)
    assert all(r == 0.0 for r in rewards[:-1])  # too fast earns nothing, even during the grace period


def test_step_limit_truncates(cfg: Config) -> None:
    env = make_env(cfg, max_steps=5)
    env.reset(seed=SEED)
    rewards, infos, terminated, truncated = drive(env, follow(), 50)
    assert truncated and not terminated
    assert len(rewards) == 5
    assert outcome(infos[-1]) == "step_limit"
    assert all(outcome(i) == "running" for i in infos[:-1])
    assert rewards[-1] > 0.5  # an ordinary step's reward, not a penalty


def test_route_completion_with_the_lane_follower(cfg: Config) -> None:
    env = make_env(cfg, route_length_m=60.0, checkpoint_every_m=20.0)
    env.reset(seed=SEED)
    rewards, infos, terminated, truncated = drive(env, follow(), 200)
    assert terminated and not truncated
    assert infos[-1]["route_complete"] == 1.0
    assert outcome(infos[-1]) == "route_complete"
    assert all(i["route_complete"] == 0.0 for i in infos[:-1])
    step_m = 22.0 / KMH_PER_MS / cfg.env.policy_frequency
    assert 60.0 <= infos[-1]["route_distance"] < 60.0 + 1.5 * step_m
    assert len(rewards) == pytest.approx(60.0 / step_m, rel=0.1)
    assert rewards[-1] > 0.5 and min(rewards) > 0.0
    # a finished route restarts from its start, even in training mode
    _, info = env.reset()
    assert info["route_distance"] == 0.0


# ---- checkpoint restarts -------------------------------------------------------------------------------
def fail_after(env: DriveEnv, past_m: float) -> dict:
    """Follow the lane until past ``past_m`` of route, then steer hard until the episode fails."""
    follower = LaneFollower()
    for _ in range(500):
        action = follower.act(env)
        if env.route_distance > past_m:
            action[1] = 1.0
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info
    raise AssertionError("the episode did not end")


@pytest.mark.parametrize(("training", "restart_m"), [(True, 40.0), (False, 0.0)], ids=["training", "evaluation"])
def test_restart_at_the_last_checkpoint_in_training_only(cfg: Config, training: bool, restart_m: float) -> None:
    env = make_env(cfg, training=training, other_vehicles=0, checkpoint_every_m=20.0, max_steps=1000)
    env.reset(seed=SEED)
    info = fail_after(env, 41.0)
    assert outcome(info) == "off_lane"
    assert 41.0 < info["route_distance"] < 60.0
    assert info["checkpoint_m"] == 40.0
    _, info = env.reset()
    assert info["route_distance"] == restart_m
    assert info["episode_distance"] == 0.0
    # the car is really there: the route's start plus the checkpoint, on the lane centre, at 22 km/h
    pose = env._pose()
    assert pose.loop_m == pytest.approx(cfg.env.start_longitudinal_m + restart_m, abs=1e-6)
    assert abs(pose.offset_m) < 1e-6 and abs(pose.heading_error) < 1e-6
    assert info["speed_kmh"] == pytest.approx(cfg.env.initial_speed_kmh)
    # distance keeps counting from the checkpoint
    _, infos, *_ = drive(env, follow(), 10)
    assert infos[-1]["route_distance"] == pytest.approx(restart_m + infos[-1]["episode_distance"])
    assert infos[-1]["episode_distance"] > 10.0
    # the grace period starts again at a restart
    assert all(outcome(i) == "running" for i in infos)


def test_restart_after_a_second_failure_moves_on(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0, checkpoint_every_m=20.0, max_steps=1000)
    env.reset(seed=SEED)
    fail_after(env, 21.0)
    _, info = env.reset()
    assert info["route_distance"] == 20.0
    info = fail_after(env, 41.0)
    assert info["checkpoint_m"] == 40.0
    _, info = env.reset()
    assert info["route_distance"] == 40.0
    # an explicit start overrides the checkpoint
    _, info = env.reset(options={"route_start_m": 0.0})
    assert info["route_distance"] == 0.0


def test_failure_on_the_step_that_reaches_the_route_end_still_resets(cfg: Config) -> None:
    env = make_env(cfg, other_vehicles=0, route_length_m=60.0, checkpoint_every_m=20.0)
    env.reset(seed=SEED)
    follower = LaneFollower()
    for _ in range(200):
        ego = env.sim.vehicle
        if env.route_distance > 60.0 - 1.05 * ego.speed / cfg.env.policy_frequency:
            ego.crashed = True  # crash on the step that crosses the route's end
            ego.speed *= 1.5  # a crashed car brakes: make sure it still reaches the end
        _, _, terminated, truncated, info = env.step(follower.act(env))
        if terminated or truncated:
            break
    assert outcome(info) == "collision" and info["route_distance"] >= 60.0
    _, info = env.reset()  # raises ValueError: route_start_m must lie in [0, 60.0), got 60.0
    assert info["route_distance"] < 60.0


# ---- reward ordering -------------------------------------------------------------------------------
STEPS = 150


def episode_return(cfg: Config, policy: Policy, prepare: Callable[[DriveEnv], None] | None = None):
    """Total reward (failure penalty included) over up to STEPS steps from the same seed, the infos."""
    env = make_env(cfg, training=False, max_steps=10 * STEPS)
    env.reset(seed=SEED)
    if prepare is not None:
        prepare(env)
    rewards, infos, _, _ = drive(env, policy, STEPS)
    return float(sum(rewards)), infos


@pytest.fixture(scope="module")
def follower_return(cfg: Config) -> tuple[float, list[dict]]:
    return episode_return(cfg, follow())


def test_the_lane_follower_drives_the_whole_horizon_well(cfg: Config, follower_return) -> None:
    total, infos = follower_return
    assert len(infos) == STEPS and all(outcome(i) == "running" for i in infos)
    assert total > 0.5 * STEPS
    assert infos[-1]["route_distance"] > 150.0


def spin(env: DriveEnv, t: int) -> np.ndarray:
    action = LaneFollower().act(env)  # hold the speed, turn in circles
    action[1] = 1.0
    return action


def spin_slowly(env: DriveEnv, t: int) -> np.ndarray:
    action = LaneFollower(target_speed_kmh=16.0).act(env)
    action[1] = -1.0
    return action


def forward_throttle_no_steer(env: DriveEnv, t: int) -> np.ndarray:
    action = LaneFollower().act(env)  # throttle holds 22 km/h in the car's own direction
    action[1] = 0.0
    return action


def flip_heading(env: DriveEnv) -> None:
    env.sim.vehicle.heading += math.pi


def stand_still(env: DriveEnv) -> None:
    env.sim.vehicle.speed = 0.0


def reverse(env: DriveEnv, t: int) -> np.ndarray:
    return np.array([-1.0, 0.0], np.float32)


def weave(env: DriveEnv, t: int) -> np.ndarray:
    action = LaneFollower().act(env)
    action[1] = np.clip(action[1] + 0.5 * math.sin(2 * math.pi * t / 10), -1.0, 1.0)
    return action


@pytest.mark.parametrize(
    ("policy", "prepare"),
    [(spin, None), (spin_slowly, None)],
    ids=["full-steer-right", "full-steer-left-slow"],
)
def test_spinning_in_circles_earns_less(cfg: Config, follower_return, policy, prepare) -> None:
    total, infos = episode_return(cfg, policy, prepare)
    assert total < follower_return[0]
    assert infos[-1]["route_distance"] < follower_return[1][-1]["route_distance"] / 4


@pytest.mark.parametrize(
    ("policy", "prepare"),
    [(forward_throttle_no_steer, flip_heading), (reverse, stand_still)],
    ids=["heading-flipped", "reverse-gear"],
)
def test_driving_backwards_earns_less_and_makes_no_progress(cfg: Config, follower_return, policy, prepare) -> None:
    total, infos = episode_return(cfg, policy, prepare)
    assert total < follower_return[0]
    assert total <= 0.0  # backwards earns nothing per step
    distances = [float(i["route_distance"]) for i in infos]
    assert max(distances) <= 1e-6  # never grows
    assert distances[-1] < -2.0  # it shrinks


def test_weaving_earns_less(cfg: Config, follower_return) -> None:
    total, infos = episode_return(cfg, weave)
    assert total < follower_return[0]
    # it still covers the route: less reward per metre, not just fewer metres
    mean_offset = float(infos[-1]["mean_abs_offset"])
    assert mean_offset > float(follower_return[1][-1]["mean_abs_offset"])


# ---- TorchRL ---------------------------------------------------------------------------------------
@pytest.fixture
def torchrl_env(cfg: Config, tmp_path: Path):
    """make_torchrl_env with a freshly initialised VAE (torch threads restored afterwards)."""
    import torch

    from edgedrive.train.ppo_setup import make_torchrl_env
    from edgedrive.train.vae import VAE, save_vae

    threads = torch.get_num_threads()
    torch.manual_seed(0)
    vae_path = tmp_path / "vae.pt"
    save_vae(vae_path, VAE())
    env = make_torchrl_env(cfg.env, str(vae_path), cfg.ppo, seed=0)
    yield env
    env.close()
    torch.set_num_threads(threads)


def test_torchrl_env_check_env_specs(torchrl_env) -> None:
    from torchrl.envs.utils import check_env_specs

    check_env_specs(torchrl_env)


def test_torchrl_env_state_and_no_pixels(cfg: Config, torchrl_env) -> None:
    import torch

    steps = 8
    td = torchrl_env.rollout(steps)  # random actions; may end early
    t = td.batch_size[0]
    assert 1 <= t <= steps
    assert td["state"].shape == (t, 100) and td["state"].dtype == torch.float32
    assert td["next", "state"].shape == (t, 100)
    assert torch.isfinite(td["state"]).all()
    keys = {k if isinstance(k, str) else k[-1] for k in td.keys(include_nested=True, leaves_only=True)}
    assert "pixels" not in keys and "nav" not in keys  # only the 100-d state leaves the worker
    assert "pixels" not in torchrl_env.full_observation_spec.keys(True, True)
    assert "route_distance" in keys and "episode_reward" in keys and "step_count" in keys
    assert torchrl_env.full_observation_spec["state"].shape == (100,)
    assert (td["state"][:, :95].abs() <= cfg.ppo.latent_clip).all()


def test_state_observation_is_clipped_latent_and_scaled_nav(cfg: Config, tmp_path: Path) -> None:
    """The wrapper both trainers use: state = clip(VAE mean of the frame) ++ (nav - nav_center) / nav_scale."""
    import torch

    from edgedrive.train.state_env import make_state_env
    from edgedrive.train.vae import VAE, MeanEncoder, load_vae, save_vae

    threads = torch.get_num_threads()
    torch.manual_seed(0)
    save_vae(tmp_path / "vae.pt", VAE())
    ppo = replace(cfg.ppo, latent_clip=0.05)
    env = make_state_env(cfg.env, str(tmp_path / "vae.pt"), ppo)
    try:
        assert env.observation_space.shape == (100,)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (100,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
        raw, *_ = env.env.step(np.zeros(2, np.float32))  # the inner DriveEnv's own observation
        state = env.observation(raw)
        with torch.no_grad():
            latent = MeanEncoder(load_vae(tmp_path / "vae.pt").encoder)(torch.from_numpy(raw["pixels"])[None])[0]
        np.testing.assert_allclose(state[:95], latent.clamp(-0.05, 0.05).numpy(), atol=1e-6)
        assert np.abs(state[:95]).max() <= 0.05
        center, scale = np.asarray(ppo.nav_center, np.float32), np.asarray(ppo.nav_scale, np.float32)
        assert center[0] > 0  # the speed is centred
        np.testing.assert_allclose(state[95:], (raw["nav"] - center) / scale, rtol=1e-5, atol=1e-6)
    finally:
        env.close()
        torch.set_num_threads(threads)


def test_raw_gym_wrapper_env_specs(cfg: Config) -> None:
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    env = GymWrapper(DriveEnv(cfg.env))
    try:
        check_env_specs(env, seed=0)
        td = env.rollout(5)
        assert td["pixels"].shape[1:] == (H, W, 3)
        assert td["nav"].shape[1:] == (5,)
    finally:
        env.close()


def _braking_behind_a_stopped_car(cls) -> list[float]:
    """A car at 5 m/s, 8 m behind a stopped one on a straight road, 10 s at the simulation's 15 Hz."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    road = Road(network=RoadNetwork.straight_road_network(1), np_random=np.random.default_rng(0))
    car = cls.make_on_lane(road, ("0", "1", 0), longitudinal=0.0, speed=5.0)
    car.target_speed = 5.0
    lead = IDMVehicle.make_on_lane(road, ("0", "1", 0), longitudinal=8.0, speed=0.0)
    lead.target_speed = 0.0
    road.vehicles += [car, lead]
    speeds = []
    for _ in range(150):
        road.act()
        road.step(1 / 15)
        speeds.append(car.speed)
    return speeds


def test_traffic_stops_instead_of_reversing(cfg: Config) -> None:
    """Upstream IDM cars reverse after hard braking (Vehicle.MIN_SPEED is -40 m/s); ours stop, and the
    track places only ours."""
    from highway_env.vehicle.behavior import IDMVehicle

    from edgedrive.sim.track import TrafficVehicle

    assert min(_braking_behind_a_stopped_car(IDMVehicle)) < -0.5  # the upstream behaviour this guards against
    speeds = _braking_behind_a_stopped_car(TrafficVehicle)
    assert min(speeds) == 0.0 and speeds[0] < 5.0  # it braked, down to a standstill, never below
    env = DriveEnv(cfg.env, training=False)
    try:
        env.reset(seed=3)
        others = [v for v in env.sim.road.vehicles if v is not env.sim.vehicle]
        assert len(others) == cfg.env.other_vehicles and all(type(v) is TrafficVehicle for v in others)
    finally:
        env.close()
