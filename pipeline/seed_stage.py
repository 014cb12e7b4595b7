"""DVC stages <stage>_seed@<seed> (seeds/dvc.yaml): one of the main pipeline's stages (generate_dataset,
quantize, edge_eval, pil, gate) run on an extra seed's files."""

import sys

from edgedrive.studies.seeds import SEED_STAGES, seed_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in SEED_STAGES or not sys.argv[2].isdigit():
        print(f"usage: python pipeline/seed_stage.py {{{','.join(SEED_STAGES)}}} SEED  (SEED one of seeds.extra)", file=sys.stderr)
        sys.exit(2)
    stage, seed = sys.argv[1], int(sys.argv[2])
    sys.exit(stage_main(f"{stage}_seed@{seed}", lambda cfg: seed_stage(stage, cfg, seed)))
