"""The README's figures of the team remote and CI's gate job are what the committed job records render."""

from __future__ import annotations

import json

from conftest import ROOT
from edgedrive.team import remote_figures


def _records(root):
    folder = root / remote_figures.FOLDER
    folder.mkdir(parents=True)
    records = {
        "push": {"stages_run": [], "passed": True, "seconds": {"pull": 0.4, "repro": 3.2, "push": 41.7},
                 "files": {"pull": 0, "push": 60}, "cache_mb": 512.0, "error": None},
        "pull": {"stages_run": [], "passed": True, "seconds": {"pull": 35.2, "repro": 3.0},
                 "files": {"pull": 60}, "cache_mb": 250.04, "error": None},
        "quantize_change": {"stages_run": ["quantize", "gate"], "passed": False,
                            "seconds": {"pull": 0.5, "repro": 612.3}, "files": {"pull": 0}, "cache_mb": 260.0,
                            "error": None},
    }
    for name, record in records.items():
        (folder / f"{name}.json").write_text(json.dumps(record))
    (folder / "quantize_change_gate.json").write_text(json.dumps(
        {"verdicts": [{"gate": "int8_rmse", "passed": False}, {"gate": "latency", "passed": True}]}))
    return root


def test_the_table_is_rendered_from_the_records(tmp_path):
    table = remote_figures.table(_records(tmp_path))
    rows = table.splitlines()
    assert rows[2] == ("| `dvc push` after the default `dvc repro` (the job with `--push`) | pull 0.4 s, repro 3.2 s, "
                       "push 42 s | pull 0, push 60 | none | PASS |")
    assert rows[3].endswith("| pull 35 s, repro 3.0 s | pull 60 | none | PASS |")
    assert rows[4].endswith("| pull 0.5 s, repro 612 s | pull 0 | `quantize`, `gate` | FAIL: `int8_rmse` |")
    assert "after the pull: 250.0 MB" in table


def test_check_catches_an_edited_readme_or_record_and_write_mends_the_readme(tmp_path, capsys):
    root = _records(tmp_path)
    (root / "README.md").write_text(f"# x\n\n{remote_figures.BEGIN}\nold\n{remote_figures.END}\n\nrest\n")
    assert remote_figures.main(["--root", str(root), "--check"]) == 1
    assert remote_figures.main(["--root", str(root), "--write"]) == 0
    assert remote_figures.main(["--root", str(root), "--check"]) == 0
    assert (root / "README.md").read_text().endswith("\n\nrest\n")
    (root / remote_figures.FOLDER / "pull.json").write_text("{")
    assert remote_figures.main(["--root", str(root), "--check"]) == 1
    assert "pull.json: not a ci-gate record" in capsys.readouterr().err
