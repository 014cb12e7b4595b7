"""Where the checkout is: the ``src/`` directory that holds the ``edgedrive`` package (copied onto the
emulated Pi, put on a guest's path) and the repository around it (conf/, docker/)."""
from pathlib import Path

SRC_DIR = Path(__file__).resolve().parents[2]
REPO_DIR = SRC_DIR.parent
