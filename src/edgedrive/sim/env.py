"""The driving environment: a gymnasium env whose observation is the thesis's camera frame + navigation
features, with the thesis's route, checkpoints, reward and terminations.

Observation (``Dict``):
  * ``pixels``: (H, W, 3) uint8, the ego-centred semantic image (see ``renderer`` and ``palette``);
  * ``nav``: 5 float32: speed (m/s), throttle and steer last applied (in [-1, 1]), signed distance from
    the route lane's centre (m, positive to the right), heading error (rad).
Action: 2 float32 in [-1, 1]: throttle (longitudinal: -1 full brake .. 1 full acceleration) and steer.

In training mode, after an episode that did not finish the route the next one starts at the last
checkpoint reached (every ``checkpoint_every_m``); after a finished route, and always in evaluation
mode, an episode starts at the route's start.

The road is ``env.track`` with ``env.other_vehicles`` of traffic, unless ``reset(options=...)`` names
a ``track`` and ``other_vehicles``. In training mode with a non-empty ``env.train_set``, every episode
that starts at the route's start draws its road and traffic from that set instead (a resumed episode
keeps its road); the draws come from their own generator, seeded by ``reset(seed=...)``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from edgedrive.core.config import EnvConfig
from edgedrive.sim.renderer import SemanticRenderer
from edgedrive.sim.reward import FAILURES, RewardParams, failure_reason, step_reward
from edgedrive.sim.route import Pose, Route, last_checkpoint, wrap_delta
from edgedrive.sim.track import KMH_PER_MS, RacetrackSim

OUTCOMES = ("running", *FAILURES, "route_complete", "step_limit")
"""Numeric codes of ``info["outcome"]``: index into this tuple."""


class DriveEnv(gym.Env):
    """highway-env racetrack wrapped with the thesis's observation, route, reward and terminations."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: EnvConfig, training: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.training = training
        self.params = RewardParams.from_env(cfg)
        self.sim = RacetrackSim(cfg)
        assert self.sim.route is not None
        self.route: Route = self.sim.route
        self._renderers = {cfg.track: SemanticRenderer(self.sim.road.network, cfg.image)}
        self.renderer = self._renderers[cfg.track]
        self.train_specs = cfg.train_set.specs() if training else []
        self._set_rng = np.random.default_rng(0)
        h, w = cfg.image.height, cfg.image.width
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (h, w, 3), np.uint8),
                "nav": spaces.Box(-np.inf, np.inf, (5,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._resume_at_m = 0.0
        self._started = False

    # ---- episode bookkeeping -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._set_rng = np.random.default_rng(seed)
        options = options or {}
        start_m = float(options.get("route_start_m", self._resume_at_m if self.training else 0.0))
        if not 0.0 <= start_m < self.cfg.route_length_m:
            raise ValueError(f"route_start_m must lie in [0, {self.cfg.route_length_m}), got {start_m}")
        self._select_road(options, drawn=start_m == 0.0 and bool(self.train_specs))
        self.sim.spawn_loop_m = (self.cfg.start_longitudinal_m + start_m) % self.route.length
        if seed is not None or not self._started:
            seed = int(self.np_random.integers(2**31 - 1)) if seed is None else seed
            self.sim.reset(seed=seed)
        else:
            self.sim.reset()
        self._started = True
        self.route_distance = start_m
        self.start_distance = start_m
        self.steps = 0
        self.episode_reward = 0.0
        self.abs_offset_sum = 0.0
        self.last_action = np.zeros(2, dtype=np.float32)
        pose = self._pose()
        self._last_loop_m = pose.loop_m
        return self._observe(pose), self._info(pose, "running")

    def _select_road(self, options: dict, drawn: bool) -> None:
        """The road and traffic of the episode about to start: the options' if given, a draw from
        ``env.train_set`` at a training episode's route start, else the current ones."""
        track, traffic = self.sim.track, self.sim.other_vehicles
        if drawn:
            s = self.cfg.train_set
            track = self.train_specs[int(self._set_rng.integers(len(self.train_specs)))]
            traffic = int(self._set_rng.integers(s.other_vehicles_min, s.other_vehicles_max + 1))
        track = str(options.get("track", track))
        traffic = int(options.get("other_vehicles", traffic))
        self.route = self.sim.select(track, traffic)
        if track not in self._renderers:
            self._renderers[track] = SemanticRenderer(self.sim.road_of(track)[0], self.cfg.image)
        self.renderer = self._renderers[track]

    def _pose(self) -> Pose:
        ego = self.sim.vehicle
        return self.route.pose(ego.position, ego.heading, ego.lane_index)

    def _observe(self, pose: Pose) -> dict[str, np.ndarray]:
        ego = self.sim.vehicle
        nav = np.array(
            [ego.speed, self.last_action[0], self.last_action[1], pose.offset_m, pose.heading_error],
            dtype=np.float32,
        )
        return {"pixels": self.renderer.render(ego, self.sim.road.vehicles), "nav": nav}

    def _info(self, pose: Pose, outcome: str) -> dict[str, Any]:
        # np.float64 is a float subclass with a dtype, which TorchRL's info reader needs.
        steps = max(self.steps, 1)
        f = np.float64
        return {
            "route_distance": f(self.route_distance),
            "episode_distance": f(self.route_distance - self.start_distance),
            "mean_abs_offset": f(self.abs_offset_sum / steps),
            "speed_kmh": f(self.sim.vehicle.speed * KMH_PER_MS),
            "outcome": OUTCOMES.index(outcome),
            "route_complete": f(outcome == "route_complete"),
            "checkpoint_m": f(last_checkpoint(self.route_distance, self.cfg.checkpoint_every_m)),
        }

    # ---- dynamics ------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.shape != (2,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 2 finite floats (throttle, steer), got {action!r}")
        action = np.clip(action, -1.0, 1.0)
        self.sim.advance(action)
        self.last_action = action
        self.steps += 1
        ego = self.sim.vehicle
        pose = self._pose()
        self.route_distance += wrap_delta(pose.loop_m - self._last_loop_m, self.route.length)
        self._last_loop_m = pose.loop_m
        self.abs_offset_sum += abs(pose.offset_m)
        speed_kmh = float(ego.speed * KMH_PER_MS)
        reason = failure_reason(
            crashed=bool(ego.crashed),
            on_road=bool(ego.on_road),
            offset_m=pose.offset_m,
            speed_kmh=speed_kmh,
            steps_since_start=self.steps,
            p=self.params,
        )
        terminated = truncated = False
        if reason is not None:
            reward, terminated, outcome = self.params.failure_penalty, True, reason
        else:
            reward = step_reward(speed_kmh, pose.offset_m, pose.heading_error, self.params)
            if self.route_distance >= self.cfg.route_length_m:
                terminated, outcome = True, "route_complete"
            elif self.steps >= self.cfg.max_steps:
                truncated, outcome = True, "step_limit"
            else:
                outcome = "running"
        if terminated or truncated:
            finished = outcome == "route_complete"
            restart = self.training and self.cfg.restart_from_checkpoint and not finished
            # A failure on the very step that reaches the finish restarts at the last checkpoint before it.
            below_finish = min(self.route_distance, math.nextafter(self.cfg.route_length_m, 0.0))
            self._resume_at_m = last_checkpoint(below_finish, self.cfg.checkpoint_every_m) if restart else 0.0
        self.episode_reward += reward
        return self._observe(pose), float(reward), terminated, truncated, self._info(pose, outcome)

    def close(self) -> None:
        self.sim.close()


def make_env(cfg: EnvConfig, training: bool = True) -> DriveEnv:
    return DriveEnv(cfg, training=training)
