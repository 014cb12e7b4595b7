"""The route (sim/route.py): angle and loop-position arithmetic, poses and positions on the real racetrack
network, and the route distance the env accumulates while a scripted driver follows the lane."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, from_dict
from edgedrive.sim.controller import LaneFollower
from edgedrive.sim.env import OUTCOMES, DriveEnv
from edgedrive.sim.route import Route, last_checkpoint, wrap_angle, wrap_delta
from edgedrive.sim.track import KMH_PER_MS


@pytest.fixture(scope="module")
def cfg() -> Config:
    return from_dict(compose_params(["experiment=smoke"]))


@pytest.fixture(scope="module")
def route(cfg: Config) -> Route:
    return DriveEnv(cfg.env).route


# ---- pure arithmetic -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (0.5, 0.5),
        (-0.5, -0.5),
        (math.pi, math.pi),
        (-math.pi, math.pi),  # the interval is (-pi, pi]
        (3 * math.pi, math.pi),
        (1.5 * math.pi, -0.5 * math.pi),
        (-1.5 * math.pi, 0.5 * math.pi),
        (2 * math.pi + 0.1, 0.1),
        (-2 * math.pi - 0.1, -0.1),
        (10 * math.pi + 1.0, 1.0),
    ],
)
def test_wrap_angle(angle: float, expected: float) -> None:
    assert wrap_angle(angle) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    ("delta", "loop", "expected"),
    [
        (10.0, 100.0, 10.0),
        (-10.0, 100.0, -10.0),
        (5.0 - 95.0, 100.0, 10.0),  # 95 -> 5 forward across the start: +10
        (95.0 - 5.0, 100.0, -10.0),  # 5 -> 95 backward across the start: -10
        (0.0, 100.0, 0.0),
        (49.0, 100.0, 49.0),
        (51.0, 100.0, -49.0),
        (50.0, 100.0, 50.0),  # the interval is (-L/2, L/2]
        (-50.0, 100.0, 50.0),
        (110.0, 100.0, 10.0),
        (1.25, 348.2, 1.25),
    ],
)
def test_wrap_delta(delta: float, loop: float, expected: float) -> None:
    assert wrap_delta(delta, loop) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    ("distance", "every", "expected"),
    [
        (0.0, 100.0, 0.0),
        (99.9, 100.0, 0.0),
        (100.0, 100.0, 100.0),
        (250.0, 100.0, 200.0),
        (499.99, 100.0, 400.0),
        (41.0, 20.0, 40.0),
        (-5.0, 100.0, 0.0),  # behind the start: still the start
    ],
)
def test_last_checkpoint(distance: float, every: float, expected: float) -> None:
    assert last_checkpoint(distance, every) == expected


# ---- the real racetrack route --------------------------------------------------------------------
def test_route_is_the_closed_loop_of_route_lanes(cfg: Config, route: Route) -> None:
    assert route.edges[0][0] == "a" and route.edges[-1][1] == "a"
    for (_, b), (c, _) in zip(route.edges, route.edges[1:]):
        assert b == c  # consecutive edges meet
    assert len(route.lanes) == len(route.edges) == 9
    assert route.length == pytest.approx(sum(lane.length for lane in route.lanes))
    np.testing.assert_allclose(route.starts, np.cumsum([0.0] + [lane.length for lane in route.lanes[:-1]]))
    # each lane ends about where the next begins: highway-env's racetrack is closed only to ~1 m (its
    # i->a curve overlaps the a->b straight by 1.2 m, h->i ends 0.76 m from i->a's start)
    for k, lane in enumerate(route.lanes):
        nxt = route.lanes[(k + 1) % len(route.lanes)]
        gap = np.linalg.norm(lane.position(lane.length, 0.0) - nxt.position(0.0, 0.0))
        assert gap < 1.5, (route.edges[k], gap)
        assert abs(wrap_angle(lane.heading_at(lane.length) - nxt.heading_at(0.0))) < 0.1
    # the route lane is the configured one
    assert route.lane_id == cfg.env.route_lane
    assert 300.0 < route.length < 400.0


def straight_edges(route: Route) -> list[int]:
    return [k for k, lane in enumerate(route.lanes) if type(lane).__name__ == "StraightLane"]


def test_the_track_has_straight_and_curved_edges(route: Route) -> None:
    assert straight_edges(route) == [0, 2, 5]
    assert len(straight_edges(route)) < len(route.lanes)


@pytest.mark.parametrize("use_lane_index", [True, False], ids=["lane-index", "searched"])
def test_pose_on_the_centre_of_a_straight(route: Route, use_lane_index: bool) -> None:
    k = 0
    lane = route.lanes[k]
    a, b = route.edges[k]
    position = lane.position(10.0, 0.0)
    pose = route.pose(position, lane.heading_at(10.0), (a, b, route.lane_id) if use_lane_index else None)
    assert pose.edge == k
    assert pose.s == pytest.approx(10.0)
    assert pose.offset_m == pytest.approx(0.0, abs=1e-9)
    assert pose.heading_error == pytest.approx(0.0, abs=1e-9)
    assert pose.loop_m == pytest.approx(10.0)


@pytest.mark.parametrize("k", range(9))
@pytest.mark.parametrize("lateral", [1.2, -1.2, 0.0, 2.4])
def test_pose_offset_and_heading_on_every_edge(route: Route, k: int, lateral: float) -> None:
    lane = route.lanes[k]
    a, b = route.edges[k]
    s = min(10.0, lane.length / 2)
    position = lane.position(s, lateral)  # positive lateral: right of the driving direction
    heading = lane.heading_at(s)
    pose = route.pose(position, heading + 0.1, (a, b, route.lane_id))
    assert pose.edge == k
    assert pose.s == pytest.approx(s, abs=1e-6)
    assert pose.offset_m == pytest.approx(lateral, abs=1e-6)
    assert pose.heading_error == pytest.approx(0.1, abs=1e-9)
    assert pose.loop_m == pytest.approx(route.starts[k] + s, abs=1e-6)
    # the other lane of the same edge still measures against the route lane
    other = (a, b, 1 - route.lane_id)
    assert route.pose(position, heading, other).offset_m == pytest.approx(lateral, abs=1e-6)


def test_offset_right_is_positive_in_world_terms(route: Route) -> None:
    # Edge a->b runs along +x; highway-env's y axis points down on screen, so "right" is +y.
    lane = route.lanes[0]
    np.testing.assert_allclose(lane.direction, [1.0, 0.0])
    position = lane.position(10.0, 0.0) + np.array([0.0, 1.2])
    assert route.pose(position, 0.0, None).offset_m == pytest.approx(1.2)


def test_pose_heading_error_of_a_car_driving_backwards(route: Route) -> None:
    lane = route.lanes[0]
    pose = route.pose(lane.position(10.0, 0.0), lane.heading_at(10.0) + math.pi, None)
    assert abs(pose.heading_error) == pytest.approx(math.pi)


@pytest.mark.parametrize("k", range(9))
def test_locate_start_of_each_edge_plus_3m(route: Route, k: int) -> None:
    (a, b, lane_id), s = route.locate(route.starts[k] + 3.0)
    assert (a, b) == route.edges[k]
    assert lane_id == route.lane_id
    assert s == pytest.approx(3.0)


@pytest.mark.parametrize("laps", [1, 2, -1])
def test_locate_and_point_wrap_past_one_lap(route: Route, laps: int) -> None:
    for loop_m in (0.0, 3.0, 70.0, 200.0, route.length - 1.0):
        assert route.locate(loop_m + laps * route.length)[0] == route.locate(loop_m)[0]
        assert route.locate(loop_m + laps * route.length)[1] == pytest.approx(route.locate(loop_m)[1], abs=1e-6)
        p1, h1 = route.point(loop_m + laps * route.length, 0.5)
        p0, h0 = route.point(loop_m, 0.5)
        np.testing.assert_allclose(p1, p0, atol=1e-6)
        assert wrap_angle(h1 - h0) == pytest.approx(0.0, abs=1e-9)


def test_pose_searches_the_nearest_edge_without_a_lane_index(route: Route) -> None:
    # mid-edge, where no other lane is near
    for k, lane in enumerate(route.lanes):
        s = lane.length / 2
        pose = route.pose(lane.position(s, 0.7), lane.heading_at(s), None)
        assert (pose.edge, pose.s, pose.offset_m) == (k, pytest.approx(s, abs=1e-6), pytest.approx(0.7, abs=1e-6))


def test_locate_exactly_one_lap_is_the_start(route: Route) -> None:
    assert route.locate(route.length) == (route.locate(0.0)[0], pytest.approx(0.0, abs=1e-9))


def test_point_and_pose_are_inverse(route: Route) -> None:
    for loop_m in np.linspace(0.5, route.length - 0.5, 37):
        position, heading = route.point(loop_m, -0.8)
        pose = route.pose(position, heading, route.locate(loop_m)[0])
        assert pose.loop_m == pytest.approx(loop_m, abs=1e-6)
        assert pose.offset_m == pytest.approx(-0.8, abs=1e-6)
        assert pose.heading_error == pytest.approx(0.0, abs=1e-9)


# ---- distance along the route, driven for real -----------------------------------------------------
def test_route_distance_of_a_lane_follower(cfg: Config) -> None:
    steps = 300  # about 366 m at 22 km/h: past one lap of the ~348 m loop
    env = DriveEnv(replace(cfg.env, max_steps=10 * steps), training=False)
    route = env.route
    env.reset(seed=0)
    follower = LaneFollower(target_speed_kmh=22.0)
    ego = env.sim.vehicle
    last_loop = route.pose(ego.position, ego.heading, ego.lane_index).loop_m
    last_pos = ego.position.copy()
    arc = path = 0.0
    speeds = []
    dt = 1.0 / cfg.env.policy_frequency
    assert dt == pytest.approx(0.2)
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(follower.act(env))
        assert not (terminated or truncated), OUTCOMES[info["outcome"]]
        ego = env.sim.vehicle
        loop_m = route.pose(ego.position, ego.heading, ego.lane_index).loop_m
        arc += wrap_delta(loop_m - last_loop, route.length)
        last_loop = loop_m
        path += float(np.linalg.norm(ego.position - last_pos))
        last_pos = ego.position.copy()
        speeds.append(float(info["speed_kmh"]))
    distance = float(info["route_distance"])
    assert np.allclose(speeds, 22.0, atol=2.0)  # the follower holds its speed
    assert distance == pytest.approx(arc, rel=0.05)
    assert distance == pytest.approx(22.0 / KMH_PER_MS * dt * steps, rel=0.10)
    assert distance == pytest.approx(path, rel=0.10)  # the car's own path length
    assert distance > route.length  # grows past one lap
    assert float(info["episode_distance"]) == pytest.approx(distance)
    assert float(info["checkpoint_m"]) == last_checkpoint(distance, cfg.env.checkpoint_every_m)
