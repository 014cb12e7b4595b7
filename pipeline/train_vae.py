"""DVC stage train_vae: frames → models/vae.pt, loss plot, metrics and reconstruction grid (reads params.yaml)."""

import sys

from edgedrive.core.stage import stage_main
from edgedrive.train.vae import train_vae_stage

if __name__ == "__main__":
    sys.exit(stage_main("train_vae", train_vae_stage))
