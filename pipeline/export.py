"""DVC stage export: models/vae.pt + models/policy.pt → the fp32 ONNX bundle, parity-checked (reads params.yaml)."""

import sys

from edgedrive.deploy.export import export_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("export", export_stage))
