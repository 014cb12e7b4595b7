"""DVC stage seeds_table (seeds/dvc.yaml): every seed's evaluation side by side, mean ± std across seeds."""

import sys

from edgedrive.studies.seeds import seeds_table_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("seeds_table", seeds_table_stage))
