"""Scripted drivers with privileged access to the route geometry: the exploration controller that
collects VAE frames, and the reference drivers the reward tests compare. The agent never sees what
they see; it learns from the camera and the navigation features only."""

from __future__ import annotations

import math

import numpy as np

from edgedrive.sim.env import DriveEnv
from edgedrive.sim.route import wrap_angle
from edgedrive.sim.track import KMH_PER_MS

ACCEL_MAX = 5.0  # m/s^2 at throttle 1 (highway-env ContinuousAction default range)
STEER_MAX = math.pi / 4  # rad at steer 1


class LaneFollower:
    """Pure-pursuit-like tracking of a lateral offset from the route lane at a target speed."""

    def __init__(self, target_speed_kmh: float = 22.0, target_offset_m: float = 0.0, lookahead_m: float = 6.0):
        self.target_speed_kmh = target_speed_kmh
        self.target_offset_m = target_offset_m
        self.lookahead_m = lookahead_m

    def act(self, env: DriveEnv) -> np.ndarray:
        ego = env.sim.vehicle
        pose = env.route.pose(ego.position, ego.heading, ego.lane_index)
        ahead, _ = env.route.point(pose.loop_m + self.lookahead_m, self.target_offset_m)
        to_target = ahead - ego.position
        bearing = wrap_angle(math.atan2(to_target[1], to_target[0]) - ego.heading)
        steer = float(np.clip(1.5 * bearing / STEER_MAX, -1.0, 1.0))
        speed_error = self.target_speed_kmh / KMH_PER_MS - ego.speed
        throttle = float(np.clip(speed_error / ACCEL_MAX * 2.0, -1.0, 1.0))
        return np.array([throttle, steer], dtype=np.float32)


class ExplorationController:
    """Drives the route with a wandering target offset and speed, steering noise and occasional random
    actions: the frames cover the lane centre and off-centre views, slow and fast, not only a perfect
    driver's."""

    def __init__(
        self,
        rng: np.random.Generator,
        offset_amplitude_m: float,
        speed_low_kmh: float,
        speed_high_kmh: float,
        random_action_prob: float,
        steer_noise: float,
    ) -> None:
        self.rng = rng
        self.offset_amplitude_m = offset_amplitude_m
        self.speed_low_kmh, self.speed_high_kmh = speed_low_kmh, speed_high_kmh
        self.random_action_prob = random_action_prob
        self.steer_noise = steer_noise
        self.follower = LaneFollower()
        self._retarget()

    def _retarget(self) -> None:
        self.follower.target_offset_m = float(self.rng.uniform(-1, 1) * self.offset_amplitude_m)
        self.follower.target_speed_kmh = float(self.rng.uniform(self.speed_low_kmh, self.speed_high_kmh))
        self._hold = int(self.rng.integers(10, 40))

    def act(self, env: DriveEnv) -> np.ndarray:
        self._hold -= 1
        if self._hold <= 0:
            self._retarget()
        if self.rng.random() < self.random_action_prob:
            return self.rng.uniform(-1, 1, size=2).astype(np.float32)
        action = self.follower.act(env)
        action[1] += self.rng.normal(0.0, self.steer_noise)
        return np.clip(action, -1, 1).astype(np.float32)
