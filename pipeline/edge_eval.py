"""DVC stage edge_eval: every precision on the emulated Pi and the host: RMSE vs fp32 and inference time (Tables 5.4, 5.5)."""

import sys

from edgedrive.evaluate.edge_eval import edge_eval_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("edge_eval", edge_eval_stage))
