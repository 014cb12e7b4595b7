"""The closest lane to a pose, as highway-env finds it, without measuring every lane.

highway-env's ``RoadNetwork.get_closest_lane_index`` computes ``distance_with_heading`` for every lane of
the network, for every vehicle at every simulation step. On a generated track (every arc cut into pieces
of at most 90 degrees, two lanes) that is 30 to 50 lanes, and it was the largest single cost of a training
frame (31 % of a worker's time in a profile of the default env).

:class:`LaneLocator` returns the same lane index. A lane's ``distance_with_heading`` is at least the
Euclidean distance from the point to the lane's centre line: for a straight lane ``|r| + overshoot >=
hypot(r, overshoot)``; for an arc, ``|r|`` is the distance to the point's projection on the circle and
the overshoot is an arc length from that projection to an end of the arc, at least the chord. That
distance is in turn at least the distance to the lane's bounding box. So lanes are measured in order of
their box distance, and the search stops at the first box farther than the best distance found; a lane
it skips cannot be closer. Among equal distances the lane first in the network's order wins, as with
``np.argmin``. Lane types other than straight and circular get an unbounded box (always measured), and a
NaN anywhere falls back to highway-env's own search, so the answer is highway-env's in every case.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

ARC_STEP_RAD = math.radians(1.0)
BOX_MARGIN_M = 1e-6
"""Added to every box side: covers the rounding of the box's own arithmetic."""


def lane_box(lane: AbstractLane) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box (low, high) that holds the lane's centre line."""
    if type(lane) is StraightLane:
        ends = np.array([lane.start, lane.end], dtype=float)
        return ends.min(axis=0) - BOX_MARGIN_M, ends.max(axis=0) + BOX_MARGIN_M
    if type(lane) is CircularLane:
        span = abs(lane.end_phase - lane.start_phase)
        pieces = max(int(math.ceil(span / ARC_STEP_RAD)), 1)
        phases = np.linspace(lane.start_phase, lane.end_phase, pieces + 1)
        points = lane.center + lane.radius * np.stack([np.cos(phases), np.sin(phases)], axis=1)
        # between two samples the arc leaves their chord by at most the sagitta
        sagitta = lane.radius * (1.0 - math.cos(span / pieces / 2.0))
        pad = sagitta + BOX_MARGIN_M
        return points.min(axis=0) - pad, points.max(axis=0) + pad
    return np.full(2, -np.inf), np.full(2, np.inf)


class LaneLocator:
    """``get_closest_lane_index`` of one network, with the lanes' boxes computed once."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        self.indexes: list[LaneIndex] = []
        self.lanes: list[AbstractLane] = []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
        boxes = [lane_box(lane) for lane in self.lanes]
        self.low = np.array([b[0] for b in boxes])
        self.high = np.array([b[1] for b in boxes])

    def box_distances(self, position: np.ndarray) -> np.ndarray:
        """Each lane's box distance from ``position``: a lower bound of its ``distance_with_heading``."""
        outside = np.maximum(np.maximum(self.low - position, position - self.high), 0.0)
        return np.hypot(outside[:, 0], outside[:, 1])

    def closest(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        p = np.asarray(position, dtype=float)
        bounds = self.box_distances(p)
        if np.isnan(bounds).any():
            return RoadNetwork.get_closest_lane_index(self.network, position, heading)
        best, measured = math.inf, {}
        for k in np.argsort(bounds, kind="stable").tolist():
            if bounds[k] > best:
                break
            d = self.lanes[k].distance_with_heading(position, heading)
            if d != d:  # NaN: np.argmin over every lane decides, as highway-env does
                return RoadNetwork.get_closest_lane_index(self.network, position, heading)
            measured[k] = d
            best = min(best, d)
        return self.indexes[min(k for k, d in measured.items() if d == best)]


class LocatedRoadNetwork(RoadNetwork):
    """A road network whose closest-lane search is :class:`LaneLocator`'s; the locator is rebuilt when
    the lanes change (highway-env's API lets a caller add lanes at any time)."""

    def __init__(self) -> None:
        super().__init__()
        self._locator: LaneLocator | None = None
        self._lane_count = -1

    @classmethod
    def of(cls, network: RoadNetwork) -> LocatedRoadNetwork:
        """The same graph (the lanes themselves are shared, not copied), searched by a locator."""
        located = cls()
        located.graph = network.graph
        return located

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        count = sum(len(lanes) for to_dict in self.graph.values() for lanes in to_dict.values())
        if self._locator is None or count != self._lane_count:
            self._locator, self._lane_count = LaneLocator(self), count
        return self._locator.closest(position, heading)
