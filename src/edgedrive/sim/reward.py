"""The thesis's dense reward and episode terminations as pure functions of the car's state."""

from __future__ import annotations

import math
from dataclasses import dataclass

from edgedrive.core.config import EnvConfig

KMH_PER_MS = 3.6


@dataclass(frozen=True)
class RewardParams:
    min_speed_kmh: float
    target_speed_kmh: float
    max_speed_kmh: float
    max_lane_offset_m: float
    max_heading_error_rad: float
    failure_penalty: float
    speed_grace_steps: int

    @classmethod
    def from_env(cls, env: EnvConfig) -> "RewardParams":
        return cls(
            min_speed_kmh=env.min_speed_kmh,
            target_speed_kmh=env.target_speed_kmh,
            max_speed_kmh=env.max_speed_kmh,
            max_lane_offset_m=env.max_lane_offset_m,
            max_heading_error_rad=math.radians(env.max_heading_error_deg),
            failure_penalty=env.failure_penalty,
            speed_grace_steps=env.speed_grace_steps,
        )


def speed_factor(speed_kmh: float, p: RewardParams) -> float:
    """1 between the band's lower edge and the target speed; a linear ramp up from 0 below it and down to
    0 at the band's upper edge above it."""
    if speed_kmh < p.min_speed_kmh:
        return max(speed_kmh / p.min_speed_kmh, 0.0)
    if speed_kmh > p.target_speed_kmh:
        return max(1.0 - (speed_kmh - p.target_speed_kmh) / (p.max_speed_kmh - p.target_speed_kmh), 0.0)
    return 1.0


def centring_factor(offset_m: float, p: RewardParams) -> float:
    """1 on the lane centre, 0 at the lane-deviation limit."""
    return max(1.0 - abs(offset_m) / p.max_lane_offset_m, 0.0)


def heading_factor(heading_error_rad: float, p: RewardParams) -> float:
    """1 aligned with the lane, 0 at max_heading_error and beyond (driving backwards earns nothing)."""
    return max(1.0 - abs(heading_error_rad) / p.max_heading_error_rad, 0.0)


def step_reward(speed_kmh: float, offset_m: float, heading_error_rad: float, p: RewardParams) -> float:
    """The thesis's dense reward: speed factor x centring factor x heading factor, in [0, 1]."""
    return speed_factor(speed_kmh, p) * centring_factor(offset_m, p) * heading_factor(heading_error_rad, p)


FAILURES = ("collision", "off_road", "off_lane", "speed_low", "speed_high")


def failure_reason(
    *, crashed: bool, on_road: bool, offset_m: float, speed_kmh: float, steps_since_start: int, p: RewardParams
) -> str | None:
    """Why the episode fails at this step, or None. The speed band is enforced only after the grace
    period that follows a (re)start."""
    if crashed:
        return "collision"
    if not on_road:
        return "off_road"
    if abs(offset_m) > p.max_lane_offset_m:
        return "off_lane"
    if steps_since_start >= p.speed_grace_steps:
        if speed_kmh < p.min_speed_kmh:
            return "speed_low"
        if speed_kmh > p.max_speed_kmh:
            return "speed_high"
    return None
