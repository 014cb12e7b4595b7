"""A checked track description as a highway-env road network: one edge per straight and per arc piece,
one lane per lane of the road, the last edge ending at the first node so that the route, the renderer,
the checkpoints and the traffic placement see the same kind of loop as ``racetrack-v1``'s.

Arcs are cut into pieces of at most ``MAX_ARC_PIECE_DEG``: highway-env's ``CircularLane`` locates a
point by wrapping its angle into half a turn around the lane's start, so one lane longer than a half
turn would put the second half's points before its start.
"""

from __future__ import annotations

import math

from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from edgedrive.sim.track_geometry import Arc, PlacedSegment, Straight, TrackDescription, check

MAX_ARC_PIECE_DEG = 90.0
SPEED_LIMIT_MS = 10.0
"""racetrack-v1's speed limit on every section."""
START_NODE = "a"


def _line_types(lane: int, lanes: int) -> tuple[LineType, LineType]:
    """Continuous road edges, dashed lines between lanes; each dashed line is drawn by the lane to its left."""
    left = LineType.CONTINUOUS if lane == 0 else LineType.NONE
    right = LineType.CONTINUOUS if lane == lanes - 1 else LineType.STRIPED
    return left, right


def _pieces(placed: list[PlacedSegment]) -> list[tuple[PlacedSegment, float, float]]:
    """(segment, from s, to s) along lane 0: straights whole, arcs cut into equal pieces <= the maximum."""
    out = []
    for seg in placed:
        if isinstance(seg.segment, Straight):
            out.append((seg, 0.0, seg.segment.length_m))
            continue
        n = max(int(math.ceil(seg.segment.angle_deg / MAX_ARC_PIECE_DEG - 1e-9)), 1)
        step = seg.segment.length_m / n
        out.extend((seg, k * step, (k + 1) * step) for k in range(n))
    return out


def _lane(seg: PlacedSegment, s0: float, s1: float, lateral: float, width: float,
          line_types: tuple[LineType, LineType]) -> AbstractLane:
    if isinstance(seg.segment, Straight):
        (start, end), _ = seg.point([s0, s1], lateral)
        return StraightLane(start, end, width=width, line_types=line_types, speed_limit=SPEED_LIMIT_MS)
    arc: Arc = seg.segment
    assert seg.center is not None
    direction = 1.0 if arc.turn == "right" else -1.0
    start_phase = seg.start_phase + direction * s0 / arc.radius_m
    end_phase = seg.start_phase + direction * s1 / arc.radius_m
    return CircularLane(
        seg.center, arc.radius_m - direction * lateral, start_phase, end_phase, clockwise=arc.turn == "right",
        width=width, line_types=line_types, speed_limit=SPEED_LIMIT_MS,
    )


def road_network(desc: TrackDescription) -> RoadNetwork:
    """The network of a description that passes :func:`~edgedrive.sim.track_geometry.check`; nodes
    ``a``, ``n1``, ``n2``, ... in driving order, the last edge back to ``a``."""
    placed = check(desc)
    pieces = _pieces(placed)
    nodes = [START_NODE] + [f"n{i}" for i in range(1, len(pieces))]
    net = RoadNetwork()
    for i, (seg, s0, s1) in enumerate(pieces):
        a, b = nodes[i], nodes[(i + 1) % len(nodes)]
        for lane in range(desc.lanes):
            net.add_lane(a, b, _lane(seg, s0, s1, lane * desc.lane_width_m, desc.lane_width_m,
                                     _line_types(lane, desc.lanes)))
    return net
