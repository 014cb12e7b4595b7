"""The media stage: a frame's composition (known answers: the panels copied exactly, the text only in its
strip), the choice of episodes and steps, the lossless APNG; and the stage for real on a copy of the
smoke pipeline: every file written, decodable, listed with its bytes, each animation frame's camera panel
the dataset's recorded frame at the step the index names, and a dataset the re-drive cannot reproduce
refused with nothing written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import copy_smoke_repo
from edgedrive.evaluate.media import (
    BACKGROUND,
    COMPLETE,
    TEXT,
    Box,
    Pick,
    Readout,
    choose_episodes,
    compose_frame,
    frame_layout,
    frame_steps,
    read_media_index,
    save_animation,
)

CAMERA, WIDE = (80, 160), (160, 240)


def _images(seed: int, *shapes: tuple[int, int]) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (*s, 3), dtype=np.uint8) for s in shapes]


def _readout(**changes) -> Readout:
    values = dict(step=41, steps=120, time_s=8.2, throttle=0.5, steer=-0.25, speed_kmh=21.5, offset_m=0.3,
                  note="set loop  episode 3  failure")
    return Readout(**(values | changes))


def test_layout_known_answer():
    layout = frame_layout(CAMERA, WIDE, strip_px=28)
    assert layout.camera == Box(0, 0, 80, 160)
    assert layout.reconstruction == Box(80, 0, 80, 160)
    assert layout.wide == Box(0, 160, 160, 240)
    assert layout.strip == Box(160, 0, 28, 400)
    assert (layout.height, layout.width) == (188, 400)
    # a taller top-down view: the body is its height, the strip under it
    tall = frame_layout(CAMERA, (200, 100), strip_px=10)
    assert tall.strip == Box(200, 0, 10, 260) and (tall.height, tall.width) == (210, 260)


def test_each_panel_is_copied_exactly():
    camera, recon, wide = _images(0, CAMERA, CAMERA, WIDE)
    frame = compose_frame(camera, recon, wide, _readout())
    layout = frame_layout(CAMERA, WIDE)
    assert frame.dtype == np.uint8 and frame.shape == (layout.height, layout.width, 3)
    assert np.array_equal(layout.camera.of(frame), camera)
    assert np.array_equal(layout.reconstruction.of(frame), recon)
    assert np.array_equal(layout.wide.of(frame), wide)


def test_the_text_is_drawn_in_the_strip_and_nowhere_else():
    camera, recon, wide = _images(1, CAMERA, CAMERA, WIDE)
    layout = frame_layout(CAMERA, WIDE)
    a = compose_frame(camera, recon, wide, _readout())
    b = compose_frame(camera, recon, wide, _readout(throttle=-0.75, speed_kmh=33.3, note="other"))
    changed = np.any(a != b, axis=-1)
    assert changed.any()
    rows, cols = np.nonzero(changed)
    s = layout.strip
    assert rows.min() >= s.top and rows.max() < s.top + s.height and cols.max() < s.width
    strip = s.of(a)
    colours = {tuple(c) for c in strip.reshape(-1, 3)}
    assert colours == {BACKGROUND, TEXT}  # the text is not anti-aliased
    # both lines are written: text in the upper and in the lower half of the strip, starting at the left
    ys, xs = np.nonzero(np.any(strip != BACKGROUND, axis=-1))
    assert ys.min() < s.height // 2 <= ys.max() and xs.min() < 10


def test_what_no_panel_covers_is_background():
    camera, recon, wide = _images(2, CAMERA, CAMERA, (120, 240))
    layout = frame_layout(CAMERA, (120, 240))
    frame = compose_frame(camera, recon, wide, _readout(), layout)
    gap = frame[120:160, 160:]
    assert np.all(gap == BACKGROUND)


def test_a_panel_of_the_wrong_shape_or_type_is_refused():
    camera, recon, wide = _images(3, CAMERA, CAMERA, WIDE)
    with pytest.raises(ValueError, match="reconstruction"):
        compose_frame(camera, recon[:, :100], wide, _readout(), frame_layout(CAMERA, WIDE))
    with pytest.raises(ValueError, match="camera"):
        compose_frame(camera.astype(np.float32), recon, wide, _readout(), frame_layout(CAMERA, WIDE))


def test_frame_steps_end_on_the_last_step():
    # 12 s at 5 Hz is 60 steps: the last 60 of 429 are 369..428, every 2nd from the end
    steps = frame_steps(429, 12.0, 5.0, stride=2)
    assert steps == list(range(370, 429, 2)) and len(steps) == 30
    assert frame_steps(10, 10.0, 5.0, stride=2) == [1, 3, 5, 7, 9]  # shorter than the span: all of it
    assert frame_steps(1, 10.0, 5.0) == [0]
    assert frame_steps(0, 10.0, 5.0) == []


def test_choose_the_median_completed_episode_and_every_failure():
    def e(ep, name, outcome, reward):
        return {"episode": ep, "set": name, "outcome": outcome, "reward": reward, "steps": 10 + ep}

    entries = [e(0, "loop", COMPLETE, 3.0), e(1, "dense", "collision", 9.0), e(2, "loop", COMPLETE, 1.0),
               e(3, "dense", "off_road", 2.0), e(4, "loop", "speed_low", 0.5), e(5, "loop", COMPLETE, 2.0),
               e(6, "loop", COMPLETE, 4.0)]
    picks = choose_episodes(entries)
    # loop's completed rewards 1, 2, 3, 4: the lower median, 2 (episode 5); dense completed none
    assert picks == [Pick("loop", 5, "representative", COMPLETE, 15), Pick("loop", 4, "failure", "speed_low", 14),
                     Pick("dense", 1, "failure", "collision", 11), Pick("dense", 3, "failure", "off_road", 13)]
    assert [p.file for p in picks] == ["loop-representative.png", "loop-episode-004-speed_low.png",
                                      "dense-episode-001-collision.png", "dense-episode-003-off_road.png"]


def test_an_animation_is_lossless_and_timed(tmp_path):
    frames = _images(4, (30, 40), (30, 40), (30, 40))
    path = tmp_path / "a.png"
    save_animation(path, frames, 400)
    with Image.open(path) as im:
        assert im.format == "PNG" and im.n_frames == 3 and im.size == (40, 30)
        for k, f in enumerate(frames):
            im.seek(k)
            assert np.array_equal(np.asarray(im.convert("RGB")), f)
            assert im.info["duration"] == 400
    assert not list(tmp_path.glob(".*tmp*"))


# ---- the stage for real -----------------------------------------------------------------------------


def _run_stage(repo: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{repo / 'mlflow.db'}"}
    return subprocess.run([sys.executable, "pipeline/media.py"], cwd=repo, env=env, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow
def test_the_stage_writes_the_media_of_the_recorded_episodes(smoke_built, tmp_path):
    from edgedrive.deploy.dataset import load_dataset

    repo = copy_smoke_repo(smoke_built, tmp_path / "media")
    media = repo / "reports" / "media"
    if media.exists():  # the smoke pipeline ran the stage; show that this run writes them
        for p in media.iterdir():
            p.unlink()
        media.rmdir()
    proc = _run_stage(repo)
    assert proc.returncode == 0, proc.stderr[-3000:]
    index, episodes = load_dataset(repo / "data" / "eval")
    entries = index["episodes"]
    data = json.loads((media / "index.json").read_text())
    rows = read_media_index(media)
    assert sorted(p.name for p in media.iterdir()) == sorted([r.file for r in rows] + ["index.json"])
    for r in rows:
        assert r.bytes == (media / r.file).stat().st_size > 0
    # what is animated: per set the representative if it completed any, and every failure
    animations = [r for r in rows if r.kind == "animation"]
    expected = {(p.file, p.episode, p.outcome) for p in choose_episodes(entries)}
    assert {(r.file, r.episodes[0], r.outcome) for r in animations} == expected
    for name in dict.fromkeys(e["set"] for e in entries):
        failed = [e["episode"] for e in entries if e["set"] == name and e["outcome"] != COMPLETE]
        assert sorted(r.episodes[0] for r in animations if r.set == name and r.role == "failure") == failed
        (traj,) = [r for r in rows if r.kind == "trajectories" and r.set == name]
        assert traj.file == f"{name}-trajectories.png"
        assert list(traj.episodes) == [e["episode"] for e in entries if e["set"] == name]
        with Image.open(media / traj.file) as im:
            im.load()
            assert im.format == "PNG"
    camera = Box(**data["layout"]["camera"])
    for r in animations:
        ep = r.episodes[0]
        assert r.frames == len(r.steps) > 0 and r.steps[-1] == entries[ep]["steps"] - 1
        with Image.open(media / r.file) as im:
            assert im.n_frames == r.frames
            assert im.size == (data["layout"]["width"], data["layout"]["height"])
            for k, step in enumerate(r.steps):
                im.seek(k)
                assert np.array_equal(camera.of(np.asarray(im.convert("RGB"))), episodes[ep]["pixels"][step]), (r.file, k)
    # the files are the stage run's artifacts
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{repo / 'mlflow.db'}")
    (run,) = [r for r in client.search_runs([client.get_experiment_by_name("edgedrive").experiment_id],
                                            "tags.stage = 'media'", order_by=["attributes.start_time DESC"], max_results=1)]
    logged = {Path(a.path).name for a in client.list_artifacts(run.info.run_id, "media")}
    assert logged == {r.file for r in rows} | {"index.json"}


@pytest.mark.slow
def test_a_dataset_the_redrive_does_not_reproduce_is_refused(smoke_built, tmp_path):
    repo = copy_smoke_repo(smoke_built, tmp_path / "changed")
    media = repo / "reports" / "media"
    before = sorted(p.name for p in media.iterdir()) if media.exists() else None
    index_path = repo / "data" / "eval" / "episodes.json"
    index = json.loads(index_path.read_text())
    index["episodes"][0]["distance_m"] += 5.0  # the files' hashes still hold; the record no longer does
    index_path.write_text(json.dumps(index))
    proc = _run_stage(repo)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "episode 0 driven again does not reproduce" in proc.stderr
    assert (sorted(p.name for p in media.iterdir()) if media.exists() else None) == before  # nothing replaced
    assert not list((repo / "reports").glob(".media*"))
