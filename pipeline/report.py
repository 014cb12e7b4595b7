"""DVC stage report: the thesis-vs-ours summary and every results table, rendered into reports/results.md."""

import sys

from edgedrive.evaluate.results import report_stage
from edgedrive.core.stage import stage_main

if __name__ == "__main__":
    sys.exit(stage_main("report", report_stage))
