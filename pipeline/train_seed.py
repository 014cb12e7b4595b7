"""DVC stage train_seed@<seed> (seeds/dvc.yaml): one extra PPO seed trained and exported like the main agent."""

import sys

from edgedrive.studies.seeds import train_seed_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].isdigit():
        print("usage: python pipeline/train_seed.py SEED  (one of seeds.extra in params.yaml)", file=sys.stderr)
        sys.exit(2)
    seed = int(sys.argv[1])
    sys.exit(stage_main(f"train_seed@{seed}", lambda cfg: train_seed_stage(cfg, seed)))
