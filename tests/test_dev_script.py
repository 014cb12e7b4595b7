"""scripts/dev: two checkouts that share the cached venv (same pins) each run their own code."""

from __future__ import annotations

import shutil
import subprocess
import sys

from conftest import ROOT

PROBE = "import edgedrive, pathlib; print(pathlib.Path(edgedrive.__file__).resolve())"


def _imported_from(checkout) -> str:
    proc = subprocess.run(["bash", str(checkout / "scripts" / "dev"), "shell", "-c", f"python -c '{PROBE}'"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip().splitlines()[-1]


def test_each_checkout_imports_its_own_sources(tmp_path):
    other = tmp_path / "other-clone"
    (other / "src" / "edgedrive").mkdir(parents=True)
    (other / "src" / "edgedrive" / "__init__.py").write_text("")
    shutil.copytree(ROOT / "scripts", other / "scripts")
    shutil.copy(ROOT / "pyproject.toml", other / "pyproject.toml")  # the same pins: the same cached venv
    assert _imported_from(other) == str(other / "src" / "edgedrive" / "__init__.py")
    # ... and that did not redirect this checkout's processes, started before it (this test's), to the
    # other one's code: a stage that spawns a worker after another clone ran scripts/dev
    mine = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60)
    assert mine.stdout.strip() == str(ROOT / "src" / "edgedrive" / "__init__.py"), mine.stdout + mine.stderr
