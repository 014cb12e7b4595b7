"""Track specs (``env.track``, the entries of a track set) turned into what the simulator drives on.

A spec is ``racetrack`` (highway-env's racetrack-v1 loop, built by highway-env itself), ``generated:SEED``
(:mod:`edgedrive.sim.track_generator` with ``env.generator``'s ranges) or the path of a YAML track
description (:func:`edgedrive.sim.track_geometry.from_mapping`), relative to the working directory.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from highway_env.road.road import RoadNetwork

from edgedrive.core.config import TRACK_GENERATED, TRACK_RACETRACK, TrackGeneratorConfig
from edgedrive.sim.track_generator import generate
from edgedrive.sim.track_geometry import TrackDescription, TrackError, check, from_mapping
from edgedrive.sim.track_network import road_network


def load_description(path: str | Path) -> TrackDescription:
    """A description file, parsed and checked; TrackError naming the file if it is missing, not YAML,
    malformed, or its road does not close or crosses itself."""
    path = Path(path)
    if not path.is_file():
        raise TrackError(f"track description not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise TrackError(f"{path}: not a YAML file: {exc}") from None
    try:
        desc = from_mapping(data, name=path.stem)
        check(desc)
    except TrackError as exc:
        raise TrackError(f"{path}: {exc}") from None
    return desc


def description(spec: str, generator: TrackGeneratorConfig) -> TrackDescription:
    """The checked description of a generated or described track (not of ``racetrack``)."""
    if spec.startswith(TRACK_GENERATED):
        return generate(int(spec[len(TRACK_GENERATED):]), generator)
    if spec == TRACK_RACETRACK:
        raise TrackError("racetrack is highway-env's own road: it has no description here")
    return load_description(spec)


def network(spec: str, generator: TrackGeneratorConfig) -> RoadNetwork:
    """The road network of a generated or described track."""
    return road_network(description(spec, generator))
