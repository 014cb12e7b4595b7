"""The smoke pipeline's fixture: a refused instruction count is reproduced once, with a warning; any
other failure is not retried (conftest.repro_recounting_once, on a real DVC repository)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REFUSED_COUNT, _dvc, repro_recounting_once

STAGE = """\
import pathlib, sys
tries = pathlib.Path("tries")
n = int(tries.read_text()) + 1 if tries.exists() else 1
tries.write_text(str(n))
if n <= int(sys.argv[1]):
    print("[edge_count] error: fp16 actor: guest instruction counts of the 3 processes differ by 1.330 % "
          "(> edge_cost.max_spread 0.500 %): " + sys.argv[2], file=sys.stderr)
    sys.exit(1)
pathlib.Path("out.txt").write_text("ok")
"""


def _repo(tmp_path, fail_times: int, message: str):
    tmp_path.mkdir(exist_ok=True)
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    assert _dvc("init", "-q", cwd=tmp_path).returncode == 0
    (tmp_path / "stage.py").write_text(STAGE)
    (tmp_path / "dvc.yaml").write_text(
        f"stages:\n  edge_count:\n    cmd: {sys.executable} stage.py {fail_times} '{message}'\n"
        "    deps: [stage.py]\n    outs: [out.txt]\n")
    return tmp_path


def test_a_refused_count_is_reproduced_once_with_a_warning(tmp_path):
    repo = _repo(tmp_path, 1, REFUSED_COUNT)
    with pytest.warns(UserWarning, match="edge_count refused a count"):
        proc = repro_recounting_once(cwd=repo, timeout=300)
    assert proc.returncode == 0 and (repo / "out.txt").read_text() == "ok" and (repo / "tries").read_text() == "2"


def test_after_the_retry_the_earlier_stages_outputs_are_still_ignored_by_git(tmp_path):
    """DVC takes back the .gitignore entries of a repro that fails; the retry starts at edge_count, so the
    earlier stage's output would be left for git to commit."""
    repo = _repo(tmp_path, 1, REFUSED_COUNT)
    (repo / "dvc.yaml").write_text((repo / "dvc.yaml").read_text().replace(
        "stages:\n", "stages:\n  early:\n    cmd: echo early > early.txt\n    outs: [early.txt]\n"))
    with pytest.warns(UserWarning):
        assert repro_recounting_once(cwd=repo, timeout=300).returncode == 0
    for out in ("early.txt", "out.txt"):
        assert subprocess.run(["git", "check-ignore", "-q", out], cwd=repo).returncode == 0, out


def test_a_second_refusal_and_other_failures_are_not_retried(tmp_path):
    repo = _repo(tmp_path / "twice", 2, REFUSED_COUNT)
    with pytest.warns(UserWarning):
        assert repro_recounting_once(cwd=repo, timeout=300).returncode != 0
    assert (repo / "tries").read_text() == "2"
    other = _repo(tmp_path / "other", 1, "no plugin")
    assert repro_recounting_once(cwd=other, timeout=300).returncode != 0
    assert (other / "tries").read_text() == "1"
