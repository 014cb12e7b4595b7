"""Random valid tracks from a seed: a loop of straights and curves within ``env.generator``'s ranges.

A track is straight 0, curve 0, straight 1, curve 1, ... , curve n-1. How many curves and which turn right
are drawn first; then, draw after draw, the curves' turns (the left ones share 360 degrees plus the
right ones' turns, so the loop turns once around), and with them every straight's heading. The end point
is linear in the straights' lengths, so after drawing all lengths the nearest lengths within the straight
range that close the loop exactly are solved for (least squares under two linear constraints and the
range's bounds). A draw that cannot be closed within the range, or whose road crosses or comes too close
to itself, is thrown away and the next one drawn from the same generator (after ``DRAWS_PER_STRUCTURE``
failures, a new structure too): the result is a function of the seed and the ranges alone.
"""

from __future__ import annotations

import math

import numpy as np

from edgedrive.core.config import TrackGeneratorConfig
from edgedrive.sim.track_geometry import Arc, Segment, Straight, TrackDescription, TrackError, check, lay_out

MAX_STRUCTURES = 20
DRAWS_PER_STRUCTURE = 200
"""A structure (curve count, which turn right) that no geometry closes in this many draws is drawn anew."""


def _close(lengths: np.ndarray, directions: np.ndarray, gap: np.ndarray, low: float, high: float) -> np.ndarray | None:
    """The lengths nearest ``lengths`` (least squares) within [low, high] whose straights, along the unit
    ``directions`` (n, 2), move the loop's end by ``-gap``; None if there are none. An active-set loop:
    solve on the free straights, pin the ones that left the range at the bound they crossed, repeat."""
    out = lengths.astype(float).copy()
    free = np.ones(len(out), dtype=bool)
    for _ in range(len(out)):
        if free.sum() < 2:
            return None
        a = directions[free].T  # (2, k)
        need = -gap - directions[~free].T @ (out[~free] - lengths[~free])
        gram = a @ a.T
        if abs(np.linalg.det(gram)) < 1e-6:
            return None
        trial = lengths[free] + a.T @ np.linalg.solve(gram, need)
        below, above = trial < low - 1e-9, trial > high + 1e-9
        idx = np.flatnonzero(free)
        if not (below.any() or above.any()):
            out[idx] = trial
            return out
        out[idx[below]], out[idx[above]] = low, high
        free[idx[below | above]] = False
    return None


def _structure(rng: np.random.Generator, g: TrackGeneratorConfig) -> tuple[int, set[int]]:
    """How many curves, and which of them turn right: drawn once per track, so that the share of tracks
    with right curves is what the ranges say, not what survives the geometry's rejections (a loop with
    right curves is rejected more often). At most as many right curves as leave the left ones able to
    turn 360 degrees plus the right ones' smallest turns within ``curve_max_deg``."""
    n = int(rng.integers(g.curves_min, g.curves_max + 1))
    feasible = [r for r in range(min(g.right_curves_max, n - 2) + 1)
                if (n - r) * g.curve_max_deg >= 360.0 + r * g.curve_min_deg]
    n_right = int(rng.choice(feasible)) if feasible else 0
    return n, set(rng.choice(n, size=n_right, replace=False).tolist()) if n_right else set()


def _draw(rng: np.random.Generator, g: TrackGeneratorConfig, n: int, right: set[int]) -> TrackDescription | None:
    n_right = len(right)
    right_angles = rng.uniform(g.curve_min_deg, g.curve_max_deg, size=n_right)
    # the left curves turn 360 degrees plus what the right ones took back, each at least curve_min_deg
    n_left = n - n_right
    spare = 360.0 + float(right_angles.sum()) - n_left * g.curve_min_deg
    left_angles = g.curve_min_deg + rng.dirichlet(np.ones(n_left)) * spare
    radii = rng.uniform(g.radius_min_m, g.radius_max_m, size=n)
    lengths = rng.uniform(g.straight_min_m, g.straight_max_m, size=n)
    if spare < 0 or left_angles.max() > g.curve_max_deg:
        return None
    rights, lefts = iter(right_angles.tolist()), iter(left_angles.tolist())
    arcs = [Arc(float(radii[i]), next(rights), "right") if i in right else Arc(float(radii[i]), next(lefts), "left")
            for i in range(n)]
    # where the loop ends with the drawn lengths; the straights' headings do not depend on their lengths
    placed = lay_out(_alternate(lengths, arcs))
    directions = np.array([[math.cos(seg.heading), math.sin(seg.heading)] for seg in placed[::2]])
    closed = _close(lengths, directions, np.array(placed[-1].end), g.straight_min_m, g.straight_max_m)
    if closed is None:
        return None
    return TrackDescription(tuple(_alternate(closed, arcs)), g.lane_width_m, g.lanes)


def _alternate(lengths: np.ndarray, arcs: list[Arc]) -> list[Segment]:
    """Straight 0, arc 0, straight 1, arc 1, ...: the track's segments in driving order."""
    segments: list[Segment] = []
    for length, arc in zip(lengths.tolist(), arcs):
        segments.extend([Straight(float(length)), arc])
    return segments


def generate(seed: int, g: TrackGeneratorConfig) -> TrackDescription:
    """The track of ``seed`` (named ``generated:SEED``): checked to close and not to cross itself.
    TrackError if no valid track turned up (ranges too tight to close a loop)."""
    rng = np.random.default_rng(seed)
    for _ in range(MAX_STRUCTURES):
        n, right = _structure(rng, g)
        for _ in range(DRAWS_PER_STRUCTURE):
            desc = _draw(rng, g, n, right)
            if desc is None:
                continue
            desc = TrackDescription(desc.segments, desc.lane_width_m, desc.lanes, f"generated:{seed}")
            try:
                check(desc)
            except TrackError:
                continue
            return desc
    raise TrackError(
        f"no valid track for seed {seed} in {MAX_STRUCTURES} x {DRAWS_PER_STRUCTURE} draws: widen env.generator's "
        "straight or curve ranges"
    )
