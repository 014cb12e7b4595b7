"""DVC stage media: the evaluation episodes as pictures (animated PNGs, trajectory plots) → reports/media (reads params.yaml)."""

import sys

from edgedrive.core.stage import stage_main
from edgedrive.evaluate.media import media_stage

if __name__ == "__main__":
    sys.exit(stage_main("media", media_stage))
