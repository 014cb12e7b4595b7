"""``python -m edgedrive tracks``: draw roads to a PNG, to see what a spec, a description file or a set
of the config is before driving on it.

  python -m edgedrive tracks --out tracks.png                  # env.train_set and every dataset set
  python -m edgedrive tracks my_track.yaml generated:7 --out mine.png

Each panel: the road's edges (every lane), lane 0's start (the route's start, a dot) and its length.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from edgedrive.core.config import ConfigError, check_track_spec, load


def _specs_of_config(cfg) -> list[tuple[str, str]]:
    out = [("train", spec) for spec in cfg.env.train_set.specs()] or [("train", cfg.env.track)]
    for name, track_set in cfg.dataset.sets.items():
        out += [(name, spec) for spec in track_set.specs() if ("train", spec) not in out]
    return out


def draw(labelled: list[tuple[str, str]], cfg, out: Path) -> None:
    """One panel per (label, spec), in a grid, written to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edgedrive.sim.track import RacetrackSim

    sim = RacetrackSim(cfg.env)
    cols = min(6, len(labelled))
    rows = math.ceil(len(labelled) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, (label, spec) in zip(axes.flat, labelled):
        network, route = sim.road_of(spec)
        for by_from in network.graph.values():
            for lanes in by_from.values():
                for lane in lanes:
                    s = np.linspace(0.0, lane.length, max(int(lane.length), 2))
                    for side in (-0.5, 0.5):
                        xy = np.array([lane.position(si, side * lane.width_at(si)) for si in s])
                        ax.plot(xy[:, 0], xy[:, 1], color="0.2", lw=0.6)
        start, _ = route.point(cfg.env.start_longitudinal_m)
        ax.plot(*start, "o", color="tab:red", ms=3)
        ax.set_aspect("equal")
        ax.invert_yaxis()  # highway-env's y points down, as on its screen
        ax.set_title(f"{label + ': ' if label else ''}{spec}\n{route.length:.0f} m", fontsize=7)
    sim.close()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive tracks", description=__doc__.split("\n\n")[0])
    parser.add_argument("specs", nargs="*", help="track specs (default: the config's training and evaluation sets)")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    from edgedrive.sim.track_geometry import TrackError

    try:
        cfg = load(args.params)
        for i, spec in enumerate(args.specs):
            check_track_spec(f"spec {i}", spec)
        labelled = [("", spec) for spec in args.specs] or _specs_of_config(cfg)
        draw(labelled, cfg, args.out)
    except (ConfigError, TrackError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({len(labelled)} tracks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
