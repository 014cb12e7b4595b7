"""The replay diagnostic's pieces: time to collision (known answers) and the vehicle ahead on the real
racetrack. That a replay reproduces generate_dataset's episodes is checked on the smoke pipeline
(tests/test_pipeline.py)."""

from __future__ import annotations

import math

import pytest

from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.evaluate.replay import LOOK_AHEAD_M, vehicle_ahead, time_to_collision
from edgedrive.sim.env import DriveEnv


def test_time_to_collision_known_answers():
    assert time_to_collision(20.0, 8.0, 6.0) == pytest.approx(10.0)
    assert time_to_collision(20.0, 6.0, 8.0) == math.inf  # the gap opens
    assert time_to_collision(20.0, 6.0, 6.0) == math.inf
    assert time_to_collision(-1.0, 8.0, 6.0) == 0.0  # already touching


@pytest.fixture()
def env():
    e = DriveEnv(from_dict(compose_params(["experiment=smoke"])).env, training=False)
    e.reset(seed=0)
    yield e
    e.close()


def _place(env: DriveEnv, vehicle, ahead_m: float, lateral_m: float = 0.0) -> None:
    pose = env._pose()
    loop_m = (pose.loop_m + ahead_m) % env.route.length
    vehicle.position, vehicle.heading = env.route.point(loop_m, pose.offset_m + lateral_m)
    vehicle.lane_index, _ = env.route.locate(loop_m)  # the edge route.pose measures along
    vehicle.lane = env.sim.road.network.get_lane(vehicle.lane_index)


def test_vehicle_ahead_is_the_nearest_in_the_corridor(env):
    ego, others = env.sim.vehicle, env.sim.road.vehicles[1:]
    for v in others:  # park the traffic out of the way: behind the ego
        _place(env, v, -30.0)
    _place(env, others[0], 25.0)
    _place(env, others[1], 15.0, lateral_m=5.0)  # next lane: not ahead
    others[0].speed = 5.0
    ahead = vehicle_ahead(env.route, ego, env.sim.road.vehicles)
    assert ahead is not None
    assert ahead.gap_m == pytest.approx(25.0 - ego.LENGTH, abs=0.3)  # centre distance minus two half lengths
    assert ahead.speed_kmh == pytest.approx(18.0) and abs(ahead.lateral_m) < 0.3
    me = env.route.pose(ego.position, ego.heading, ego.lane_index)
    assert vehicle_ahead(env.route, ego, env.sim.road.vehicles, me) == ahead  # the caller's pose: the same answer
    _place(env, others[0], LOOK_AHEAD_M + 5.0)
    assert vehicle_ahead(env.route, ego, env.sim.road.vehicles) is None
