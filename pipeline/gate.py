"""DVC stage gate: thresholds → verdicts, model versions registered in MLflow, exit 1 on a failed gate."""

import sys

from edgedrive.evaluate.gate_stage import gate_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("gate", gate_stage))
