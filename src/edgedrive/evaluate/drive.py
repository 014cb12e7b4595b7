"""``python -m edgedrive drive``: try a trained bundle on roads and traffic of your choosing, outside the
pipeline (nothing is written unless ``--out`` is given, nothing goes to MLflow).

  python -m edgedrive drive --track my_track.yaml --other-vehicles 6 --episodes 10
  python -m edgedrive drive --track racetrack --track generated:424242 --episodes 4

Each ``--track`` is a track spec (``racetrack``, ``generated:SEED`` or a YAML description: see
``edgedrive.sim.track_geometry.from_mapping``); episode k drives track k (cycling) from the route's start
on seed ``--seed`` + k, sampling with ``dataset.sigma``, exactly as generate_dataset drives an
evaluation set. Prints one row per episode and the set's Table 5.6 summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edgedrive.core.config import ConfigError, TrackSetConfig, check_track_spec, load
from edgedrive.sim.track_geometry import TrackError

SET = "tried"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive drive", description=__doc__.split("\n\n")[0])
    parser.add_argument("--track", action="append", required=True, help="a track spec; repeat for several")
    parser.add_argument("--other-vehicles", type=int, default=None,
                        help="traffic of every episode (default: env.other_vehicles of --params)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=None, help="first episode seed (default: dataset.seed)")
    parser.add_argument("--bundle", type=Path, default=None, help="default: <paths.onnx>/fp32")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--out", type=Path, default=None, help="also write the rows and the summary as JSON")
    args = parser.parse_args(argv)
    try:
        cfg = load(args.params)
        for i, spec in enumerate(args.track):
            check_track_spec(f"--track[{i}]", spec)
        if args.episodes < 1 or (args.other_vehicles is not None and args.other_vehicles < 0):
            raise ConfigError("--episodes must be >= 1 and --other-vehicles >= 0")
        return _drive(cfg, args)
    except (ConfigError, TrackError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _drive(cfg, args) -> int:
    from dataclasses import replace

    from edgedrive.deploy.dataset import bundle_episodes, set_summaries
    from edgedrive.sim import tracks
    from edgedrive.sim.episodes import evaluation_specs

    for spec in args.track:  # a described or generated road is checked before anything is driven
        if spec != "racetrack":
            tracks.description(spec, cfg.env.generator)

    traffic = cfg.env.other_vehicles if args.other_vehicles is None else args.other_vehicles
    seed = cfg.dataset.seed if args.seed is None else args.seed
    tried = TrackSetConfig(tracks=list(args.track), generated=0, generated_seed=0,
                           other_vehicles_min=traffic, other_vehicles_max=traffic)
    dataset = replace(cfg.dataset, episodes=args.episodes, seed=seed, sets={SET: tried})
    specs = evaluation_specs(dataset, cfg.env)
    bundle_dir = args.bundle or Path(cfg.paths.onnx) / "fp32"
    if not (bundle_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"no bundle at {bundle_dir} (run dvc repro, or pass --bundle)")
    rows = []
    for ep, episode in bundle_episodes(cfg.env, bundle_dir, cfg.dataset.sigma, seed, specs, keep_frames=False):
        row = {"episode": ep, **specs[ep].record(), **episode.summary, **episode.timing_summary()}
        rows.append(row)
        print(f"episode {ep}: {row['track']}, {row['other_vehicles']} other vehicles, seed {row['seed']}: "
              f"{row['outcome']} at {row['distance_m']:.1f} m, lane offset {row['mean_abs_offset_m']:.3f} m, "
              f"{row['speed_kmh']:.1f} km/h", flush=True)
    summary = set_summaries(rows)[SET]
    m = summary["mean"]
    print(f"{summary['completed']} of {summary['episodes']} routes completed, {summary['collisions']} collision(s); "
          f"means: distance {m['distance_m']:.1f} m, lane offset {m['mean_abs_offset_m']:.3f} m, "
          f"speed {m['speed_kmh']:.1f} km/h, reward {m['reward']:.1f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"bundle": str(bundle_dir), "episodes": rows, "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
