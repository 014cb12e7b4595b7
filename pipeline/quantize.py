"""DVC stage quantize: the fp32 bundle + collect frames → FP16 and INT8 bundles and their sizes (reads params.yaml)."""

import sys

from edgedrive.deploy.quantize import quantize_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("quantize", quantize_stage))
