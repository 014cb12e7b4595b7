"""The README's results are what the committed metrics and reports render: no figure typed by hand."""

from __future__ import annotations

from conftest import ROOT
from edgedrive.results import main


def test_readme_results_are_rendered_from_the_committed_files():
    assert main(["--root", str(ROOT), "--check"]) == 0
