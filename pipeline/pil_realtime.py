"""DVC stage pil_realtime: the PIL closed loop in real-time mode at each configured rate (deadline misses and what they cost)."""

import sys

from edgedrive.evaluate.pil_realtime import pil_realtime_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("pil_realtime", pil_realtime_stage))
