"""``python -m edgedrive drive``: the trained smoke bundle on roads of the user's choosing (a described
track, a generated one, the loop), driven as generate_dataset drives an evaluation set; bad input is a
clear error, not a traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from edgedrive.evaluate import drive

RECTANGLE = {"name": "rectangle", "segments": [
    {"straight": 60}, {"left": {"radius": 15, "angle": 90}}, {"straight": 30}, {"left": {"radius": 15, "angle": 90}},
    {"straight": 60}, {"left": {"radius": 15, "angle": 90}}, {"straight": 30}, {"left": {"radius": 15, "angle": 90}},
]}


@pytest.mark.slow
def test_the_smoke_bundle_drives_a_described_and_a_generated_track(smoke_built: Path, tmp_path: Path) -> None:
    track = tmp_path / "rectangle.yaml"
    track.write_text(yaml.safe_dump(RECTANGLE))
    out = tmp_path / "tried.json"
    args = ["--params", str(smoke_built / "params.yaml"), "--bundle", str(smoke_built / "models/onnx/fp32"),
            "--track", str(track), "--track", "generated:424242", "--other-vehicles", "5", "--episodes", "3",
            "--out", str(out)]
    proc = subprocess.run([sys.executable, "-m", "edgedrive", "drive", *args], capture_output=True, text=True,
                          timeout=600, cwd=smoke_built)
    assert proc.returncode == 0, proc.stderr[-3000:]
    tried = json.loads(out.read_text())
    rows = tried["episodes"]
    assert [r["track"] for r in rows] == [str(track), "generated:424242", str(track)]
    assert all(r["other_vehicles"] == 5 for r in rows) and [r["seed"] for r in rows] == [1234, 1235, 1236]
    assert tried["summary"]["episodes"] == 3
    assert tried["summary"]["completed"] == sum(r["completed"] for r in rows)
    assert f"{tried['summary']['completed']} of 3 routes completed" in proc.stdout
    # the same episodes again: the same rows (the run is a function of the seeds)
    again = tmp_path / "again.json"
    assert drive.main([*args[:-1], str(again)]) == 0
    strip = [{k: v for k, v in r.items() if not k.endswith(("_ms", "wall_time_s"))} for r in rows]
    assert strip == [{k: v for k, v in r.items() if not k.endswith(("_ms", "wall_time_s"))}
                     for r in json.loads(again.read_text())["episodes"]]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--track", "generated:x"], "--track[0] must be racetrack, generated:SEED or the path"),
        (["--track", "nowhere.yaml"], "track description not found: nowhere.yaml"),
        (["--track", "racetrack", "--episodes", "0"], "--episodes must be >= 1"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path: Path, capsys, extra: list[str], message: str) -> None:
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "manifest.json").write_text("{}")
    assert drive.main(["--bundle", str(bundle), *extra]) == 2
    assert message in capsys.readouterr().err


def test_a_missing_bundle_is_named(tmp_path: Path, capsys) -> None:
    assert drive.main(["--track", "racetrack", "--bundle", str(tmp_path / "none")]) == 2
    assert f"no bundle at {tmp_path / 'none'}" in capsys.readouterr().err
