"""Tracks as data: a closed road described as a sequence of straights and arcs, placed in the plane
and checked (it closes, it does not cross or touch itself, its curves are drivable in every lane).

Coordinates are highway-env's: x to the right, y down (the screen's), headings in radians from +x, and
a lateral offset > 0 is to the right of the driving direction. A *left* curve therefore turns the
heading down (negative), a *right* curve up. Lane 0 is the leftmost lane; lane ``k`` lies ``k`` lane
widths to its right. A description's radii are those of lane 0's centre line, so in a left curve the
other lanes are outside it (larger radius) and in a right curve inside it (smaller).

Everything here is pure geometry (numpy only); :mod:`edgedrive.sim.track_network` turns a placed track
into highway-env lanes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

TURNS = ("left", "right")
CLOSE_TOLERANCE_M = 1e-3
"""The end of the last segment must lie this close to the start of the first."""
HEADING_TOLERANCE_RAD = 1e-6
CLEARANCE_M = 2.0
"""Two parts of the road that are not next to each other along it keep at least this much verge
between their edges."""
SAMPLE_STEP_M = 0.5


class TrackError(ValueError):
    """A track description that is malformed, does not close, or crosses or touches itself."""


@dataclass(frozen=True)
class Straight:
    length_m: float


@dataclass(frozen=True)
class Arc:
    radius_m: float
    """Radius of lane 0's centre line."""
    angle_deg: float
    """How far the heading turns, > 0."""
    turn: str
    """``left`` or ``right`` (seen from the driver)."""

    @property
    def signed_angle(self) -> float:
        """The heading change in highway-env's frame (y down): a left turn is negative."""
        sign = -1.0 if self.turn == "left" else 1.0
        return sign * math.radians(self.angle_deg)

    @property
    def length_m(self) -> float:
        return self.radius_m * math.radians(self.angle_deg)


Segment = Union[Straight, Arc]


@dataclass(frozen=True)
class TrackDescription:
    """A closed road: its segments in driving order from the start, and its lanes."""

    segments: tuple[Segment, ...]
    lane_width_m: float = 5.0
    lanes: int = 2
    name: str = ""

    @property
    def road_width_m(self) -> float:
        return self.lane_width_m * self.lanes

    @property
    def length_m(self) -> float:
        """Length of lane 0's centre line: one lap."""
        return float(sum(seg.length_m for seg in self.segments))

    def to_mapping(self) -> dict[str, Any]:
        """The description in its YAML form (what :func:`from_mapping` reads)."""
        segs: list[dict[str, Any]] = []
        for seg in self.segments:
            if isinstance(seg, Straight):
                segs.append({"straight": seg.length_m})
            else:
                segs.append({seg.turn: {"radius": seg.radius_m, "angle": seg.angle_deg}})
        return {"name": self.name, "lane_width_m": self.lane_width_m, "lanes": self.lanes, "segments": segs}


@dataclass(frozen=True)
class PlacedSegment:
    """One segment of lane 0's centre line, placed: where it starts and ends, and an arc's circle."""

    segment: Segment
    start: tuple[float, float]
    heading: float
    end: tuple[float, float]
    end_heading: float
    center: tuple[float, float] | None = None
    start_phase: float = 0.0
    """Angle of the start point seen from the circle's centre (arcs only)."""

    def point(self, s: float, lateral: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points at distances ``s`` (array) along lane 0's centre line, ``lateral`` metres to its right,
        and the headings there."""
        s = np.asarray(s, dtype=float)
        seg = self.segment
        if isinstance(seg, Straight):
            heading = np.full_like(s, self.heading)
            x = self.start[0] + s * math.cos(self.heading) - lateral * math.sin(self.heading)
            y = self.start[1] + s * math.sin(self.heading) + lateral * math.cos(self.heading)
            return np.stack([x, y], axis=-1), heading
        assert self.center is not None
        direction = 1.0 if seg.turn == "right" else -1.0  # phase grows in a right turn (y down)
        phase = self.start_phase + direction * s / seg.radius_m
        radius = seg.radius_m - direction * lateral
        x = self.center[0] + radius * np.cos(phase)
        y = self.center[1] + radius * np.sin(phase)
        return np.stack([x, y], axis=-1), phase + direction * math.pi / 2


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _check_values(desc: TrackDescription) -> None:
    if not desc.segments:
        raise TrackError("a track needs at least one segment")
    if not (isinstance(desc.lanes, int) and desc.lanes >= 1):
        raise TrackError(f"lanes must be an integer >= 1, got {desc.lanes!r}")
    if not (math.isfinite(desc.lane_width_m) and desc.lane_width_m > 0):
        raise TrackError(f"lane_width_m must be > 0, got {desc.lane_width_m!r}")
    for i, seg in enumerate(desc.segments):
        if isinstance(seg, Straight):
            if not (math.isfinite(seg.length_m) and seg.length_m > 0):
                raise TrackError(f"segment {i}: a straight's length must be > 0, got {seg.length_m!r}")
            continue
        if seg.turn not in TURNS:
            raise TrackError(f"segment {i}: an arc turns left or right, got {seg.turn!r}")
        if not (math.isfinite(seg.angle_deg) and 0 < seg.angle_deg <= 360):
            raise TrackError(f"segment {i}: an arc's angle must lie in (0, 360] degrees, got {seg.angle_deg!r}")
        # the innermost lane of the curve: lane 0 of a left curve, the last lane of a right one
        inner = seg.radius_m - (desc.lanes - 1) * desc.lane_width_m if seg.turn == "right" else seg.radius_m
        if not (math.isfinite(seg.radius_m) and inner - desc.lane_width_m / 2 >= desc.lane_width_m):
            raise TrackError(
                f"segment {i}: a {seg.turn} curve of radius {seg.radius_m} m leaves its inner lane's inner edge "
                f"{inner - desc.lane_width_m / 2:.2f} m from the centre; it must be at least one lane width "
                f"({desc.lane_width_m} m)"
            )


def lay_out(segments: tuple[Segment, ...] | list[Segment]) -> list[PlacedSegment]:
    """Lay the segments end to end from (0, 0), heading +x (no check of any kind)."""
    x, y, heading = 0.0, 0.0, 0.0
    placed: list[PlacedSegment] = []
    for seg in segments:
        if isinstance(seg, Straight):
            end = (x + seg.length_m * math.cos(heading), y + seg.length_m * math.sin(heading))
            placed.append(PlacedSegment(seg, (x, y), heading, end, heading))
            x, y = end
            continue
        direction = 1.0 if seg.turn == "right" else -1.0
        # the centre lies to the right of the heading in a right turn, to the left in a left one
        cx = x - direction * seg.radius_m * math.sin(heading)
        cy = y + direction * seg.radius_m * math.cos(heading)
        start_phase = math.atan2(y - cy, x - cx)
        end_phase = start_phase + seg.signed_angle
        end = (cx + seg.radius_m * math.cos(end_phase), cy + seg.radius_m * math.sin(end_phase))
        placed.append(PlacedSegment(seg, (x, y), heading, end, heading + seg.signed_angle, (cx, cy), start_phase))
        x, y = end
        heading += seg.signed_angle
    return placed


def place(desc: TrackDescription) -> list[PlacedSegment]:
    """:func:`lay_out`; TrackError if a value is out of range or the road does not close into one simple
    loop (back at the start, facing the start's way, having turned once around)."""
    _check_values(desc)
    placed = lay_out(desc.segments)
    (x, y), heading = placed[-1].end, placed[-1].end_heading
    turned = heading
    gap = math.hypot(x, y)
    if gap > CLOSE_TOLERANCE_M:
        raise TrackError(
            f"the track does not close: its last segment ends at ({x:.3f}, {y:.3f}), {gap:.3f} m from its start"
        )
    if abs(_wrap(heading)) > HEADING_TOLERANCE_RAD:
        raise TrackError(
            f"the track does not close: it ends facing {math.degrees(_wrap(heading)):.3f} degrees off its start's heading"
        )
    turns = round(abs(turned) / (2 * math.pi))
    if turns != 1:
        raise TrackError(
            f"the track turns {math.degrees(abs(turned)):.1f} degrees in all; a simple loop turns 360 "
            "(a track that turns more or less must cross itself)"
        )
    return placed


def centreline(placed: list[PlacedSegment], lateral: float = 0.0, step_m: float = SAMPLE_STEP_M) -> tuple[np.ndarray, np.ndarray]:
    """Points every ~``step_m`` along lane 0's centre line (``lateral`` metres to its right) over one lap,
    and each point's distance along lane 0 from the start."""
    points, along = [], []
    start = 0.0
    for seg in placed:
        length = seg.segment.length_m
        n = max(int(math.ceil(length / step_m)), 1)
        s = np.arange(n) * (length / n)
        xy, _ = seg.point(s, lateral)
        points.append(xy)
        along.append(start + s)
        start += length
    return np.concatenate(points), np.concatenate(along)


def check(desc: TrackDescription) -> list[PlacedSegment]:
    """:func:`place`, then TrackError if two parts of the road that are not neighbours along it come
    closer than a road width plus ``CLEARANCE_M`` (it crosses, touches or overlaps itself)."""
    placed = place(desc)
    middle = (desc.lanes - 1) * desc.lane_width_m / 2  # the road's middle, between its outer edges
    points, along = centreline(placed, middle)
    lap = desc.length_m
    need = desc.road_width_m + CLEARANCE_M
    # Points nearer than this along the road are neighbours: on any curve the arc's chord is at least
    # 2/pi of its length up to a half turn, so neighbours closer than `need` in the plane are expected.
    window = math.pi / 2 * need + SAMPLE_STEP_M
    diff = points[:, None, :] - points[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    apart = np.abs(along[:, None] - along[None, :])
    apart = np.minimum(apart, lap - apart)
    too_close = (apart > window) & (dist < need)
    if too_close.any():
        i, j = np.unravel_index(np.argmin(np.where(too_close, dist, np.inf)), dist.shape)
        what = "crosses itself" if dist[i, j] < desc.road_width_m / 2 else "comes too close to itself"
        raise TrackError(
            f"track {desc.name or '(unnamed)'} {what}: the road at {along[i]:.1f} m and at {along[j]:.1f} m along "
            f"lane 0 is {dist[i, j]:.2f} m apart (middle to middle); separate parts of a {desc.road_width_m:g} m "
            f"road need {need:g} m"
        )
    return placed


def from_mapping(data: Any, name: str = "") -> TrackDescription:
    """A description from its YAML form::

        name: hairpins            # optional
        lane_width_m: 5           # optional, default 5
        lanes: 2                  # optional, default 2
        segments:
          - straight: 58          # metres
          - left: {radius: 20, angle: 90}   # radius of lane 0's centre line (m), degrees
          - right: {radius: 25, angle: 45}

    TrackError naming the entry that is malformed; the geometry is not checked here (see :func:`check`)."""
    if not isinstance(data, dict):
        raise TrackError(f"a track description is a mapping with a 'segments' list, got {type(data).__name__}")
    unknown = set(data) - {"name", "lane_width_m", "lanes", "segments"}
    if unknown:
        raise TrackError(f"unknown key(s) in a track description: {', '.join(sorted(map(str, unknown)))}")
    raw = data.get("segments")
    if not isinstance(raw, list) or not raw:
        raise TrackError("a track description needs a non-empty 'segments' list")
    segments: list[Segment] = []
    for i, entry in enumerate(raw):
        if not (isinstance(entry, dict) and len(entry) == 1):
            raise TrackError(f"segments[{i}]: expected one of straight: L, left: {{radius, angle}}, right: {{...}}; got {entry!r}")
        (kind, value), = entry.items()
        try:
            if kind == "straight":
                segments.append(Straight(float(value)))
            elif kind in TURNS and isinstance(value, dict) and set(value) == {"radius", "angle"}:
                segments.append(Arc(float(value["radius"]), float(value["angle"]), kind))
            else:
                raise TrackError(f"segments[{i}]: expected straight: L, left: {{radius, angle}} or right: {{radius, angle}}; got {entry!r}")
        except (TypeError, ValueError) as exc:
            if isinstance(exc, TrackError):
                raise
            raise TrackError(f"segments[{i}]: not a number in {entry!r}") from None
    try:
        width = float(data.get("lane_width_m", 5.0))
    except (TypeError, ValueError):
        raise TrackError(f"lane_width_m must be a number, got {data.get('lane_width_m')!r}") from None
    lanes = data.get("lanes", 2)
    return TrackDescription(tuple(segments), width, lanes, str(data.get("name", name) or name))
