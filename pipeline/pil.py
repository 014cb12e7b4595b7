"""DVC stage pil: the processor-in-the-loop closed loop with the edge node (Table 5.7)."""

import sys

from edgedrive.evaluate.pil import pil_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("pil", pil_stage))
