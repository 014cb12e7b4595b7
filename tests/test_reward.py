"""Known answers of the thesis's dense reward and of the termination rules (sim/reward.py), on hand-built
states: no simulator involved."""

from __future__ import annotations

import math

import pytest

from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.sim.reward import (
    FAILURES,
    RewardParams,
    centring_factor,
    failure_reason,
    heading_factor,
    speed_factor,
    step_reward,
)

# The racetrack config's band: 15 / 25 / 35 km/h, 3 m lane limit, 20 degree heading limit.
P = RewardParams(
    min_speed_kmh=15.0,
    target_speed_kmh=25.0,
    max_speed_kmh=35.0,
    max_lane_offset_m=3.0,
    max_heading_error_rad=math.radians(20.0),
    failure_penalty=-10.0,
    speed_grace_steps=10,
)
DEG = math.pi / 180


def test_params_from_the_composed_config_are_the_ones_tested_here() -> None:
    cfg = from_dict(compose_params(["experiment=smoke"]))
    assert RewardParams.from_env(cfg.env) == P


# ---- step_reward -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("speed_kmh", "offset_m", "heading_rad", "expected"),
    [
        # each factor alone
        pytest.param(20.0, 0.0, 0.0, 1.0, id="centre-20kmh-aligned"),
        pytest.param(15.0, 0.0, 0.0, 1.0, id="band-lower-edge"),
        pytest.param(25.0, 0.0, 0.0, 1.0, id="target-speed"),
        pytest.param(20.0, 1.5, 0.0, 0.5, id="offset-1.5m-right"),
        pytest.param(20.0, -1.5, 0.0, 0.5, id="offset-1.5m-left"),
        pytest.param(20.0, 0.75, 0.0, 0.75, id="offset-0.75m"),
        pytest.param(20.0, 3.0, 0.0, 0.0, id="offset-at-limit"),
        pytest.param(20.0, 4.0, 0.0, 0.0, id="offset-beyond-limit"),
        pytest.param(20.0, 0.0, 10 * DEG, 0.5, id="heading-10deg"),
        pytest.param(20.0, 0.0, -10 * DEG, 0.5, id="heading-minus-10deg"),
        pytest.param(20.0, 0.0, 5 * DEG, 0.75, id="heading-5deg"),
        pytest.param(20.0, 0.0, 20 * DEG, 0.0, id="heading-at-limit"),
        pytest.param(20.0, 0.0, math.pi, 0.0, id="backwards"),
        pytest.param(20.0, 0.0, -math.pi / 2, 0.0, id="sideways"),
        pytest.param(10.0, 0.0, 0.0, 2 / 3, id="10kmh-below-band"),
        pytest.param(7.5, 0.0, 0.0, 0.5, id="7.5kmh"),
        pytest.param(0.0, 0.0, 0.0, 0.0, id="standing"),
        pytest.param(-10.0, 0.0, 0.0, 0.0, id="reversing"),
        pytest.param(30.0, 0.0, 0.0, 0.5, id="30kmh-above-target"),
        pytest.param(27.5, 0.0, 0.0, 0.75, id="27.5kmh"),
        pytest.param(35.0, 0.0, 0.0, 0.0, id="band-upper-edge"),
        pytest.param(50.0, 0.0, 0.0, 0.0, id="far-too-fast"),
        # products
        pytest.param(30.0, 1.5, 0.0, 0.25, id="offset-1.5m-and-30kmh"),
        pytest.param(20.0, 1.5, 10 * DEG, 0.25, id="offset-1.5m-and-10deg"),
        pytest.param(30.0, 0.0, -10 * DEG, 0.25, id="30kmh-and-10deg"),
        pytest.param(30.0, -1.5, 10 * DEG, 0.125, id="all-three-halved"),
        pytest.param(10.0, 1.5, 0.0, 1 / 3, id="10kmh-and-1.5m"),
        pytest.param(10.0, 0.75, 5 * DEG, 2 / 3 * 0.75 * 0.75, id="10kmh-0.75m-5deg"),
        pytest.param(30.0, 1.5, math.pi, 0.0, id="backwards-zeroes-everything"),
    ],
)
def test_step_reward_known_answers(speed_kmh: float, offset_m: float, heading_rad: float, expected: float) -> None:
    assert step_reward(speed_kmh, offset_m, heading_rad, P) == pytest.approx(expected, abs=1e-12)


def test_step_reward_is_the_product_of_its_factors() -> None:
    for speed in (5.0, 12.0, 18.0, 26.0, 33.0):
        for offset in (-2.0, 0.3, 1.1):
            for heading in (-0.2, 0.05, 0.3):
                expected = speed_factor(speed, P) * centring_factor(offset, P) * heading_factor(heading, P)
                assert step_reward(speed, offset, heading, P) == pytest.approx(expected)


def test_step_reward_lies_in_unit_interval() -> None:
    for speed in range(-20, 60, 3):
        for offset in (-5.0, -2.9, -1.0, 0.0, 0.5, 2.99, 7.0):
            for heading in (-math.pi, -1.0, -0.1, 0.0, 0.2, 2.0, math.pi):
                r = step_reward(float(speed), offset, heading, P)
                assert 0.0 <= r <= 1.0


# ---- failure_reason ----------------------------------------------------------------------------
def reason(
    crashed: bool = False,
    on_road: bool = True,
    offset_m: float = 0.0,
    speed_kmh: float = 20.0,
    steps: int = 50,
) -> str | None:
    return failure_reason(
        crashed=crashed, on_road=on_road, offset_m=offset_m, speed_kmh=speed_kmh, steps_since_start=steps, p=P
    )


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        pytest.param({}, None, id="inside-band"),
        pytest.param({"speed_kmh": 15.0}, None, id="at-lower-edge"),
        pytest.param({"speed_kmh": 35.0}, None, id="at-upper-edge"),
        pytest.param({"offset_m": 3.0}, None, id="offset-at-limit"),
        pytest.param({"offset_m": -2.99}, None, id="offset-just-inside-left"),
        pytest.param({"crashed": True}, "collision", id="collision"),
        pytest.param({"on_road": False}, "off_road", id="off-road"),
        pytest.param({"offset_m": 3.01}, "off_lane", id="off-lane-right"),
        pytest.param({"offset_m": -3.01}, "off_lane", id="off-lane-left"),
        pytest.param({"speed_kmh": 14.9}, "speed_low", id="speed-low"),
        pytest.param({"speed_kmh": -5.0}, "speed_low", id="reversing-is-speed-low"),
        pytest.param({"speed_kmh": 35.1}, "speed_high", id="speed-high"),
        # the grace period after a (re)start: the speed band is not enforced before step 10
        pytest.param({"speed_kmh": 10.0, "steps": 0}, None, id="slow-at-start"),
        pytest.param({"speed_kmh": 10.0, "steps": 9}, None, id="slow-last-grace-step"),
        pytest.param({"speed_kmh": 10.0, "steps": 10}, "speed_low", id="slow-after-grace"),
        pytest.param({"speed_kmh": 40.0, "steps": 9}, None, id="fast-last-grace-step"),
        pytest.param({"speed_kmh": 40.0, "steps": 10}, "speed_high", id="fast-after-grace"),
        # the grace period does not cover the other failures
        pytest.param({"crashed": True, "steps": 0}, "collision", id="collision-during-grace"),
        pytest.param({"on_road": False, "steps": 1}, "off_road", id="off-road-during-grace"),
        pytest.param({"offset_m": 3.5, "steps": 1}, "off_lane", id="off-lane-during-grace"),
        # precedence: collision > off_road > off_lane > speed
        pytest.param(
            {"crashed": True, "on_road": False, "offset_m": 4.0, "speed_kmh": 50.0}, "collision", id="collision-wins"
        ),
        pytest.param({"crashed": True, "speed_kmh": 5.0}, "collision", id="collision-over-speed-low"),
        pytest.param({"on_road": False, "offset_m": 4.0, "speed_kmh": 5.0}, "off_road", id="off-road-over-off-lane"),
        pytest.param({"offset_m": 3.5, "speed_kmh": 50.0}, "off_lane", id="off-lane-over-speed-high"),
        pytest.param({"offset_m": -3.5, "speed_kmh": 5.0}, "off_lane", id="off-lane-over-speed-low"),
    ],
)
def test_failure_reason(kwargs: dict, expected: str | None) -> None:
    assert reason(**kwargs) == expected


def test_every_failure_has_a_name_in_failures() -> None:
    produced = {
        reason(crashed=True),
        reason(on_road=False),
        reason(offset_m=3.01),
        reason(speed_kmh=1.0),
        reason(speed_kmh=99.0),
    }
    assert produced == set(FAILURES)
