"""DVC stage quantize: the fp32 bundle + collect frames → FP16 and INT8 bundles, the INT8 layers chosen by RMSE and estimated Pi 4 time (reads params.yaml)."""

import sys

from edgedrive.evaluate.quantize_stage import quantize_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("quantize", quantize_stage))
