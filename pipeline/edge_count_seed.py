"""DVC stage edge_count_seed@<seed> (seeds/dvc.yaml): the edge_count stage on an extra seed's bundles and dataset."""

import sys

from edgedrive.evaluate.edge_count import edge_count_stage
from edgedrive.studies.seeds import seed_config
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].isdigit():
        print("usage: python pipeline/edge_count_seed.py SEED  (SEED one of seeds.extra)", file=sys.stderr)
        sys.exit(2)
    seed = int(sys.argv[1])
    sys.exit(stage_main(f"edge_count_seed@{seed}", lambda cfg: edge_count_stage(seed_config(cfg, seed))))
