"""highway-env's racetrack (``racetrack-v1``: the two-lane circuit with connected-lane neighbours), with
the ego car and the traffic placed where the route says, and a physics-only step.

``racetrack-v1`` is kept over highway and lane-keeping scenarios because it is the one with what the
thesis's town route has: straights and curves of several radii (15 m to 25 m), other vehicles on the
same lanes, lane markings, and a closed loop (348 m along the inner lane) that a 500 m route covers every
curve at least once.
"""

from __future__ import annotations

import numpy as np
from highway_env.envs.racetrack_env import ConnectedLaneRacetrackEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from edgedrive.core.config import TRACK_RACETRACK, EnvConfig
from edgedrive.sim import tracks
from edgedrive.sim.lane_locator import LocatedRoadNetwork
from edgedrive.sim.route import Route

KMH_PER_MS = 3.6
SPAWN_TRIES = 100


def highway_config(cfg: EnvConfig) -> dict:
    """The highway-env config: throttle + steer in [-1, 1], no traffic of its own (we place it)."""
    return {
        # config= is a shallow update: the action sub-dict must be complete.
        "action": {
            "type": "ContinuousAction",
            "longitudinal": True,
            "lateral": True,
            "clip": True,
        },
        # Computed only at reset (our step skips highway-env's observation, which costs 70 % of a step).
        "observation": {"type": "Kinematics"},
        "simulation_frequency": cfg.simulation_frequency,
        "policy_frequency": cfg.policy_frequency,
        "other_vehicles": 0,
        "controlled_vehicles": 1,
        "duration": 10**9,  # episode limits are ours
        "offscreen_rendering": True,
    }


class TrafficVehicle(IDMVehicle):
    """highway-env's IDM car that stops instead of reversing. Upstream ``Vehicle.MIN_SPEED`` is −40 m/s,
    and IDM's braking term stays negative at standstill when the gap is short, so a car that brakes
    hard keeps going backwards: in one evaluation a traffic car braked to 2 km/h, reversed at −21 km/h
    and ran into the ego car. Traffic on a one-way racetrack does not reverse."""

    MIN_SPEED = 0.0

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:  # clip_actions acts only once the speed is already below MIN_SPEED
            self.speed = 0.0


class RacetrackSim(ConnectedLaneRacetrackEnv):
    """The road and its vehicles; ``DriveEnv`` owns observation, reward and terminations.

    The road is ``env.track`` until :meth:`select` picks another one (it takes effect at the next
    reset): highway-env's racetrack-v1 loop, or a generated or described track (:mod:`edgedrive.sim.tracks`).
    Each road's network and route are built once and kept."""

    def __init__(self, cfg: EnvConfig) -> None:
        self.env_cfg = cfg
        self.track = cfg.track
        self.other_vehicles = cfg.other_vehicles
        self.route: Route | None = None
        self.spawn_loop_m = cfg.start_longitudinal_m
        self._roads: dict[str, tuple[RoadNetwork, Route]] = {}
        super().__init__(config=highway_config(cfg))

    def select(self, track: str, other_vehicles: int) -> Route:
        """Drive on ``track`` with ``other_vehicles`` from the next reset on; that road's route."""
        if other_vehicles < 0:
            raise ValueError(f"other_vehicles must be >= 0, got {other_vehicles}")
        self.track, self.other_vehicles = track, other_vehicles
        return self.road_of(track)[1]

    def road_of(self, track: str) -> tuple[RoadNetwork, Route]:
        """The network and route of ``track``, built on first use."""
        if track not in self._roads:
            if track == TRACK_RACETRACK:
                super()._make_road()
                net = self.road.network = LocatedRoadNetwork.of(self.road.network)
            else:
                net = LocatedRoadNetwork.of(tracks.network(track, self.env_cfg.generator))
            lanes = len(next(iter(next(iter(net.graph.values())).values())))
            if not 0 <= self.env_cfg.route_lane < lanes:
                raise ValueError(f"env.route_lane is {self.env_cfg.route_lane} but track {track} has {lanes} lane(s)")
            self._roads[track] = (net, Route(net, lane_id=self.env_cfg.route_lane))
        return self._roads[track]

    def _make_road(self) -> None:
        fresh = self.track not in self._roads and self.track == TRACK_RACETRACK
        network, self.route = self.road_of(self.track)
        if not fresh:  # racetrack-v1's first build made self.road itself; otherwise wrap the kept network
            self.road = Road(
                network=network,
                np_random=self.np_random,
                record_history=False,
                neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
            )

    def _make_vehicles(self) -> None:
        cfg = self.env_cfg
        assert self.route is not None
        rng = self.np_random
        lane_index, s = self.route.locate(self.spawn_loop_m)
        lane = self.road.network.get_lane(lane_index)
        ego = self.action_type.vehicle_class(
            self.road, lane.position(s, 0.0), heading=lane.heading_at(s), speed=cfg.initial_speed_kmh / KMH_PER_MS
        )
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)
        for _ in range(self.other_vehicles):
            for _try in range(SPAWN_TRIES):
                loop_m = rng.uniform(0.0, self.route.length)
                (a, b, _), s_route = self.route.locate(loop_m)
                index = (a, b, int(rng.integers(len(self.road.network.graph[a][b]))))
                other_lane = self.road.network.get_lane(index)
                s_other = min(s_route, other_lane.length - 0.1)
                position = other_lane.position(s_other, 0.0)
                if all(np.linalg.norm(position - v.position) >= cfg.spawn_clearance_m for v in self.road.vehicles):
                    break
            else:
                raise RuntimeError(
                    f"could not place {self.other_vehicles} vehicles {cfg.spawn_clearance_m} m apart on track "
                    f"{self.track}: lower the traffic or env.spawn_clearance_m"
                )
            speed = rng.uniform(cfg.traffic_min_speed_kmh, cfg.traffic_max_speed_kmh) / KMH_PER_MS
            vehicle = TrafficVehicle.make_on_lane(self.road, index, longitudinal=s_other, speed=speed)
            vehicle.target_speed = speed
            self.road.vehicles.append(vehicle)

    def advance(self, action: np.ndarray) -> None:
        """One policy step of physics (simulation_frequency / policy_frequency sub-steps), nothing else."""
        self.time += 1 / self.config["policy_frequency"]
        self._simulate(action)
