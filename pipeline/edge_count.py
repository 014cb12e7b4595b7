"""DVC stage edge_count: guest instructions per frame of every precision on the emulated Pi, and the estimated Pi 4 latency band."""

import sys

from edgedrive.evaluate.edge_count import edge_count_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("edge_count", edge_count_stage))
