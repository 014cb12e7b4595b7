"""DVC stage train_ppo: PPO on TorchRL with the frozen VAE encoder → models/policy.pt (reads params.yaml)."""

import sys

from edgedrive.train.ppo import train_ppo_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("train_ppo", train_ppo_stage))
