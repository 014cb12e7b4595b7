"""The route: one lane of the closed racetrack followed edge after edge, distances measured along it.

A position on the loop is metres from the start of the first edge, along the route lane. Route distance
accumulates the wrapped change of loop position step by step, so it grows past one lap, and driving
backwards makes it shrink.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import RoadNetwork


def wrap_angle(angle: float) -> float:
    """Angle in (-pi, pi]."""
    wrapped = (angle + math.pi) % (2 * math.pi) - math.pi
    return math.pi if wrapped == -math.pi else wrapped


def wrap_delta(delta: float, loop_length: float) -> float:
    """A change of loop position folded into (-L/2, L/2]: the short way round."""
    folded = (delta + loop_length / 2) % loop_length - loop_length / 2
    return loop_length / 2 if folded == -loop_length / 2 else folded


def last_checkpoint(route_distance_m: float, every_m: float) -> float:
    """Route distance of the last checkpoint passed (checkpoints at 0, every_m, 2*every_m, ...)."""
    return max(math.floor(route_distance_m / every_m) * every_m, 0.0)


@dataclass(frozen=True)
class Pose:
    """Where the car is relative to the route lane."""

    edge: int
    """Index of the route edge the car is on."""
    s: float
    """Metres along that edge's route lane."""
    offset_m: float
    """Signed distance from the route lane's centre (positive: right of the driving direction)."""
    heading_error: float
    """Car heading minus lane heading, wrapped to (-pi, pi]."""
    loop_m: float
    """Position on the loop, metres from the start of edge 0."""


class Route:
    """The loop of a highway-env road network along lane ``lane_id`` of every edge."""

    def __init__(self, network: RoadNetwork, lane_id: int = 0, start_node: str = "a") -> None:
        edges: list[tuple[str, str]] = []
        node = start_node
        while True:
            successors = list(network.graph[node].keys())
            if len(successors) != 1:
                raise ValueError(f"route node {node!r} has {len(successors)} successors; a loop needs 1")
            edges.append((node, successors[0]))
            node = successors[0]
            if node == start_node:
                break
            if len(edges) > len(network.graph):
                raise ValueError("road network is not a simple loop")
        self.edges = edges
        self.lane_id = lane_id
        self.lanes: list[AbstractLane] = [network.get_lane((a, b, lane_id)) for a, b in edges]
        lengths = np.array([lane.length for lane in self.lanes], dtype=float)
        self.starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        self.length = float(lengths.sum())
        self._edge_of = {edge: i for i, edge in enumerate(edges)}

    def edge_index(self, lane_index: tuple[str, str, int] | None, position: np.ndarray) -> int:
        """The route edge for a car on ``lane_index``; searches all edges when it is not on the loop."""
        if lane_index is not None:
            idx = self._edge_of.get((lane_index[0], lane_index[1]))
            if idx is not None:
                return idx
        dists = [abs(lane.distance(position)) for lane in self.lanes]
        return int(np.argmin(dists))

    def pose(self, position: np.ndarray, heading: float, lane_index: tuple[str, str, int] | None) -> Pose:
        """The car's pose relative to the route lane of the edge it is on."""
        edge = self.edge_index(lane_index, position)
        lane = self.lanes[edge]
        s, lateral = lane.local_coordinates(position)
        s_clamped = min(max(float(s), 0.0), lane.length)
        return Pose(
            edge=edge,
            s=s_clamped,
            offset_m=float(lateral),
            heading_error=wrap_angle(float(heading) - float(lane.heading_at(s_clamped))),
            loop_m=float(self.starts[edge] + s_clamped),
        )

    def locate(self, loop_m: float) -> tuple[tuple[str, str, int], float]:
        """Lane index and longitudinal coordinate of a loop position (wrapped into one lap)."""
        loop_m = loop_m % self.length
        edge = int(np.searchsorted(self.starts, loop_m, side="right") - 1)
        a, b = self.edges[edge]
        return (a, b, self.lane_id), float(loop_m - self.starts[edge])

    def point(self, loop_m: float, lateral_m: float = 0.0) -> tuple[np.ndarray, float]:
        """World position and lane heading at a loop position."""
        (a, b, i), s = self.locate(loop_m)
        lane = self.lanes[self._edge_of[(a, b)]]
        return lane.position(s, lateral_m), float(lane.heading_at(s))
