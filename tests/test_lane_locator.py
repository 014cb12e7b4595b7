"""The closest-lane search by boxes (``sim.lane_locator``) answers what highway-env's full search answers:
on the loop and on generated tracks, near and far from the road, with and without a heading, for a lane
type it cannot bound, for a lane added after the first search and for a NaN position; and a training
env drives the same frames with either."""

from __future__ import annotations

import hashlib
import math

import gymnasium as gym
import highway_env  # noqa: F401  (registers racetrack-v1)
import numpy as np
import pytest
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from edgedrive.sim import tracks
from edgedrive.sim.lane_locator import LaneLocator, LocatedRoadNetwork, lane_box

from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict


def default_cfg():
    return from_dict(compose_params([]))


def _racetrack() -> RoadNetwork:
    env = gym.make("racetrack-v1")
    env.reset(seed=0)
    return env.unwrapped.road.network


def _points(locator: LaneLocator, rng: np.random.Generator, per_lane: int, lateral_m: float) -> np.ndarray:
    return np.array([lane.position(rng.uniform(-10, lane.length + 10), rng.uniform(-lateral_m, lateral_m))
                     for lane in locator.lanes for _ in range(per_lane)])


def test_a_quarter_circle_box_is_its_extent():
    arc = CircularLane([0.0, 0.0], 10.0, 0.0, math.pi / 2)  # from (10, 0) to (0, 10) anticlockwise in phase
    low, high = lane_box(arc)
    np.testing.assert_allclose(low, [0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(high, [10.0, 10.0], atol=1e-3)
    assert (low <= 0.0).all() and (high >= 10.0).all()  # never smaller than the arc


@pytest.mark.parametrize("track", ["racetrack", "generated:1000", "generated:900003"])
def test_the_same_lane_as_highway_env_near_and_far(track):
    network = _racetrack() if track == "racetrack" else tracks.network(track, default_cfg().env.generator)
    locator = LaneLocator(network)
    rng = np.random.default_rng(7)
    points = np.concatenate([_points(locator, rng, 60, 6.0), _points(locator, rng, 10, 60.0)])
    headings = rng.uniform(-math.pi, math.pi, len(points))
    for p, h in zip(points, headings):
        assert locator.closest(p, h) == RoadNetwork.get_closest_lane_index(network, p, h)
        assert locator.closest(p) == RoadNetwork.get_closest_lane_index(network, p)


def test_ties_go_to_the_first_lane_in_the_network_order():
    network = RoadNetwork()
    for name in ("a", "b"):  # the same line twice: every point is equally close to both
        network.add_lane(name, name + "'", StraightLane([0.0, 0.0], [50.0, 0.0]))
    assert LaneLocator(network).closest(np.array([20.0, 3.0]), 0.0) == ("a", "a'", 0)


def test_an_unbounded_lane_type_is_measured_and_a_lane_added_later_is_found():
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane([0.0, 0.0], [100.0, 0.0]))
    network.add_lane("c", "d", SineLane([0.0, 30.0], [100.0, 30.0], amplitude=2.0, pulsation=0.3, phase=0.0))
    located = LocatedRoadNetwork.of(network)
    p = np.array([40.0, 29.0])
    assert located.get_closest_lane_index(p, 0.0) == RoadNetwork.get_closest_lane_index(network, p, 0.0) == ("c", "d", 0)
    located.add_lane("e", "f", StraightLane([0.0, 29.0], [100.0, 29.0]))
    assert located.get_closest_lane_index(p, 0.0) == ("e", "f", 0)


def test_a_nan_position_gets_highway_envs_answer():
    network = tracks.network("generated:1000", default_cfg().env.generator)
    p = np.array([np.nan, 3.0])
    assert LaneLocator(network).closest(p, 0.1) == RoadNetwork.get_closest_lane_index(network, p, 0.1)


def _frames_digest(monkeypatch, original: bool) -> str:
    from edgedrive.sim.env import DriveEnv

    with monkeypatch.context() as m:
        if original:
            m.setattr(LocatedRoadNetwork, "get_closest_lane_index", RoadNetwork.get_closest_lane_index)
        env = DriveEnv(default_cfg().env, training=True)  # the default training set: the loop and generated roads
        rng, digest = np.random.default_rng(0), hashlib.sha256()
        env.reset(seed=3)
        for _ in range(400):
            obs, reward, term, trunc, _ = env.step(np.array([0.3, rng.uniform(-0.15, 0.15)], np.float32))
            digest.update(obs["pixels"].tobytes() + obs["nav"].tobytes() + np.float64(reward).tobytes())
            if term or trunc:
                env.reset()
        env.close()
    return digest.hexdigest()


def test_a_training_env_drives_the_same_frames_with_either_search(monkeypatch):
    assert _frames_digest(monkeypatch, original=False) == _frames_digest(monkeypatch, original=True)
