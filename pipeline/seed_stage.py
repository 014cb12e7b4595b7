"""DVC stages <stage>_seed@<seed> (seeds/dvc.yaml): one of the main pipeline's stages (generate_dataset,
quantize, edge_eval, pil, gate) run on an extra seed's files."""

import sys

from edgedrive.core.stage import stage_main
from edgedrive.studies.seeds import SEED_STAGES, seed_config, seed_stage_function


def resolve(argv: list[str]):
    """(run name, stage function of a Config) for ``STAGE SEED``; imports only that stage's code."""
    if len(argv) != 2 or argv[0] not in SEED_STAGES or not argv[1].isdigit():
        print(f"usage: python pipeline/seed_stage.py {{{','.join(SEED_STAGES)}}} SEED  (SEED one of seeds.extra)", file=sys.stderr)
        sys.exit(2)
    stage, seed = argv[0], int(argv[1])
    function = seed_stage_function(stage)
    return f"{stage}_seed@{seed}", lambda cfg: function(seed_config(cfg, seed))


if __name__ == "__main__":
    sys.exit(stage_main(*resolve(sys.argv[1:])))
