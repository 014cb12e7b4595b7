"""An ego-centred semantic camera: a top-down view that turns with the car, drawn once per policy step.

The driving direction points right; the ego car sits at ``ego_column`` so that more of the road ahead is
visible than behind. Each class has one fixed colour (``palette``); nothing is anti-aliased, so every
pixel is exactly one class colour. Lane geometry is sampled once; each frame transforms the samples near
the car into image coordinates and fills polygons with pygame, which avoids highway-env's per-sub-step
``env.render()``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402  (after the prompt is silenced)
from highway_env.road.lane import AbstractLane, LineType  # noqa: E402
from highway_env.road.road import RoadNetwork  # noqa: E402

from edgedrive.core.config import ImageConfig  # noqa: E402
from edgedrive.sim import palette  # noqa: E402

MARKING_PX = 2
DASH_ON_M, DASH_PERIOD_M = 3.0, 6.0


@dataclass
class _LaneSamples:
    centre: np.ndarray  # (N, 2)
    left: np.ndarray  # (N, 2)
    right: np.ndarray  # (N, 2)
    markings: list[np.ndarray]  # index arrays of marked runs (continuous sides and dashes)


def _sample_lane(lane: AbstractLane, step_m: float) -> _LaneSamples:
    n = max(int(math.ceil(lane.length / step_m)), 1)
    s = np.linspace(0.0, lane.length, n + 1)
    centre = np.array([lane.position(si, 0.0) for si in s])
    half = np.array([lane.width_at(si) / 2 for si in s])
    left = np.array([lane.position(si, -h) for si, h in zip(s, half)])
    right = np.array([lane.position(si, h) for si, h in zip(s, half)])
    markings: list[tuple[int, np.ndarray]] = []
    for side, line in enumerate(lane.line_types):
        if line in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
            markings.append((side, np.arange(len(s))))
        elif line == LineType.STRIPED:
            dash = np.floor(s / DASH_PERIOD_M).astype(int)
            on = (s % DASH_PERIOD_M) < DASH_ON_M
            for d in np.unique(dash[on]):
                markings.append((side, np.flatnonzero(on & (dash == d))))
    samples = _LaneSamples(centre, left, right, [])
    samples.markings = [np.stack([side * np.ones_like(idx), idx]) for side, idx in markings if len(idx) >= 2]
    return samples


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where mask is True."""
    if not mask.any():
        return []
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return list(zip(edges[::2], edges[1::2]))


class SemanticRenderer:
    """Draws the 5-class ego-centred image of a road network and its vehicles."""

    def __init__(self, network: RoadNetwork, image: ImageConfig, sample_step_m: float = 1.0) -> None:
        self.width, self.height = image.width, image.height
        self.scale = image.pixels_per_m
        self.ego_column = image.ego_column
        self.lanes = [
            _sample_lane(lane, sample_step_m)
            for by_from in network.graph.values()
            for lanes in by_from.values()
            for lane in lanes
        ]
        farthest_px = math.hypot(max(self.ego_column, self.width - self.ego_column), self.height / 2)
        self.radius_m = farthest_px / self.scale + 8.0  # + a car length and a sample step of margin
        self.surface = pygame.Surface((self.width, self.height), depth=24)

    def _to_image(self, points: np.ndarray, origin: np.ndarray, c: float, s: float) -> np.ndarray:
        d = points - origin
        forward = d[..., 0] * c + d[..., 1] * s
        lateral = -d[..., 0] * s + d[..., 1] * c
        return np.stack(
            [self.ego_column + forward * self.scale, self.height / 2 + lateral * self.scale], axis=-1
        )

    def _vehicle_polygon(self, vehicle, origin: np.ndarray, c: float, s: float) -> np.ndarray:
        half_l, half_w = vehicle.LENGTH / 2, vehicle.WIDTH / 2
        ch, sh = math.cos(vehicle.heading), math.sin(vehicle.heading)
        local = np.array([[half_l, -half_w], [half_l, half_w], [-half_l, half_w], [-half_l, -half_w]])
        world = vehicle.position + local @ np.array([[ch, sh], [-sh, ch]])
        return self._to_image(world, origin, c, s)

    def render(self, ego, vehicles) -> np.ndarray:
        """The (height, width, 3) uint8 image around ``ego``; ``vehicles`` may include ego."""
        origin = np.asarray(ego.position, dtype=float)
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        surf = self.surface
        surf.fill(palette.OFF_ROAD)
        marks = []
        for lane in self.lanes:
            near = np.hypot(*(lane.centre - origin).T) < self.radius_m
            if not near.any():
                continue
            left = self._to_image(lane.left, origin, c, s)
            right = self._to_image(lane.right, origin, c, s)
            for a, b in _runs(near):
                a, b = max(a - 1, 0), min(b + 1, len(near))
                if b - a < 2:
                    continue
                poly = np.concatenate([left[a:b], right[a:b][::-1]])
                pygame.draw.polygon(surf, palette.ROAD, poly.tolist())
                pygame.draw.polygon(surf, palette.ROAD, poly.tolist(), 1)  # closes hairline seams
            sides = (left, right)
            for side_idx in lane.markings:
                idx = side_idx[1]
                if near[idx].any():
                    marks.append(sides[side_idx[0, 0]][idx])
        for pts in marks:
            pygame.draw.lines(surf, palette.LANE_MARKING, False, pts.tolist(), MARKING_PX)
        for v in vehicles:
            if v is ego or np.hypot(*(v.position - origin)) > self.radius_m:
                continue
            pygame.draw.polygon(surf, palette.VEHICLE, self._vehicle_polygon(v, origin, c, s).tolist())
        pygame.draw.polygon(surf, palette.EGO, self._vehicle_polygon(ego, origin, c, s).tolist())
        return np.frombuffer(pygame.image.tobytes(surf, "RGB"), dtype=np.uint8).reshape(
            self.height, self.width, 3
        ).copy()
