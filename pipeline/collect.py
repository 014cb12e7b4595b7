"""DVC stage collect: frames for the VAE from the exploration controller."""

import sys

from edgedrive.train.collect import collect_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("collect", collect_stage))
