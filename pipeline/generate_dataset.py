"""DVC stage generate_dataset: the fp32 agent's evaluation episodes on the host (Table 5.6)."""

import sys

from edgedrive.deploy.dataset import generate_dataset_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("generate_dataset", generate_dataset_stage))
