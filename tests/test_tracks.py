"""Tracks as data: the geometry of described tracks (known answers), the checks that refuse a road
that does not close or crosses itself, the generator's determinism and ranges, and the real simulator
(highway-env lanes, route, renderer, traffic, checkpoints) driving on generated and described tracks."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from edgedrive.core.compose import compose_params
from edgedrive.core.config import Config, ConfigError, TrackSetConfig, from_dict
from edgedrive.sim import palette
from edgedrive.sim.controller import LaneFollower
from edgedrive.sim.env import OUTCOMES, DriveEnv
from edgedrive.sim.track_generator import generate
from edgedrive.sim.track_geometry import Arc, Straight, TrackDescription, TrackError, check, from_mapping, place
from edgedrive.sim.track_network import road_network
from edgedrive.sim.tracks import load_description


@pytest.fixture(scope="module")
def cfg() -> Config:
    return from_dict(compose_params(["experiment=smoke"]))


def rounded_rectangle(a: float = 60.0, b: float = 30.0, r: float = 15.0) -> TrackDescription:
    corner = Arc(r, 90.0, "left")
    return TrackDescription((Straight(a), corner, Straight(b), corner, Straight(a), corner, Straight(b), corner),
                            name="rectangle")


def pinched(theta_deg: float) -> TrackDescription:
    """A rounded rectangle whose long sides each have an inward dent (left, right twice as far, left: the
    heading and the side's line are the same after it); 180-degree symmetric, so it closes."""
    dent = (Arc(15.0, theta_deg, "left"), Arc(15.0, 2 * theta_deg, "right"), Arc(15.0, theta_deg, "left"))
    half = (Straight(20.0), *dent, Straight(20.0), Arc(15.0, 90.0, "left"), Straight(10.0), Arc(15.0, 90.0, "left"))
    return TrackDescription(half + half)


def lane_length(net, lane_id: int) -> float:
    return sum(lanes[lane_id].length for by_from in net.graph.values() for lanes in by_from.values())


# ---- geometry: known answers ------------------------------------------------------------------------
def test_a_circle_is_2_pi_r_long_in_every_lane() -> None:
    circle = TrackDescription((Arc(20.0, 360.0, "left"),), lane_width_m=5.0, lanes=2)
    assert circle.length_m == pytest.approx(2 * math.pi * 20.0)
    placed = check(circle)
    assert placed[0].end == pytest.approx((0.0, 0.0), abs=1e-9)
    net = road_network(circle)
    assert lane_length(net, 0) == pytest.approx(2 * math.pi * 20.0)
    assert lane_length(net, 1) == pytest.approx(2 * math.pi * 25.0)  # the outer lane of a left curve
    assert len(net.graph) == 4  # a full turn in four pieces of 90 degrees


def test_a_rectangle_with_rounded_corners_closes_and_has_its_perimeter() -> None:
    rect = rounded_rectangle()
    placed = check(rect)
    assert placed[-1].end == pytest.approx((0.0, 0.0), abs=1e-9)
    assert placed[-1].end_heading == pytest.approx(-2 * math.pi)  # once around, anticlockwise (y down)
    assert rect.length_m == pytest.approx(2 * 60 + 2 * 30 + 2 * math.pi * 15)
    # the corners' centres: one radius to the left of each straight's end
    assert placed[1].center == pytest.approx((60.0, -15.0))
    assert placed[3].center == pytest.approx((60.0, -45.0))
    net = road_network(rect)
    assert lane_length(net, 1) == pytest.approx(2 * 60 + 2 * 30 + 2 * math.pi * 20)
    # every edge starts where the previous ends, in every lane
    for lane_id in (0, 1):
        lanes = [lanes[lane_id] for by_from in net.graph.values() for lanes in by_from.values()]
        for prev, nxt in zip(lanes, lanes[1:] + lanes[:1]):
            assert prev.position(prev.length, 0.0) == pytest.approx(nxt.position(0.0, 0.0), abs=1e-6)
            assert math.cos(prev.heading_at(prev.length) - nxt.heading_at(0.0)) == pytest.approx(1.0)


def test_a_point_on_an_arc_is_a_radius_from_its_centre_and_lateral_moves_it_right() -> None:
    placed = place(rounded_rectangle())
    corner = placed[1]
    xy, heading = corner.point(np.array([0.0, corner.segment.length_m / 2]), lateral=5.0)
    assert np.hypot(*(xy - corner.center).T) == pytest.approx([20.0, 20.0])  # right of a left curve: outside
    assert heading[0] == pytest.approx(0.0) and heading[1] == pytest.approx(-math.pi / 4)


@pytest.mark.parametrize(
    "segments, why",
    [
        ((Straight(60), Arc(15, 90, "left"), Straight(30), Arc(15, 90, "left"), Straight(60), Arc(15, 90, "left"),
          Straight(20), Arc(15, 90, "left")), "does not close: its last segment ends"),
        ((Straight(60), Arc(15, 90, "left"), Straight(30), Arc(15, 90, "left"), Straight(60), Arc(15, 90, "left"),
          Straight(30), Arc(15, 80, "left")), "does not close"),
        ((Arc(20, 360, "left"), Arc(20, 360, "left")), "turns 720.0 degrees"),
        # a full left loop and a full right loop on the first straight: it closes, turns once, and
        # drives through itself
        ((Straight(60), Arc(15, 360, "left"), Arc(15, 360, "right"), Arc(15, 90, "left"), Straight(30),
          Arc(15, 90, "left"), Straight(60), Arc(15, 90, "left"), Straight(30), Arc(15, 90, "left")),
         "crosses itself"),
        # both long sides dented inwards until the roads' middles are 8 m apart: no crossing, but the two
        # 10 m roads overlap (at 80 degrees the dents cross)
        (pinched(67.5).segments, "comes too close to itself"),
        (pinched(80.0).segments, "crosses itself"),
        ((Straight(60), Arc(10, 180, "right"), Straight(60)), "leaves its inner lane's inner edge"),
        ((Straight(-5),), "a straight's length must be > 0"),
        ((Arc(20, 400, "left"),), "an arc's angle must lie in (0, 360]"),
        ((Arc(20, 90, "up"),), "turns left or right"),
    ],
)
def test_a_bad_description_is_refused_with_a_clear_error(segments, why: str) -> None:
    with pytest.raises(TrackError, match=re.escape(why)):
        check(TrackDescription(segments))


def test_a_shallow_dent_passes_the_checks_a_deep_one_does_not() -> None:
    check(pinched(40.0))  # middles 16.5 m apart: more than a 10 m road plus the 2 m verge


def test_the_yaml_form_round_trips_and_a_bad_file_is_named(tmp_path: Path) -> None:
    rect = rounded_rectangle()
    path = tmp_path / "rectangle.yaml"
    path.write_text(yaml.safe_dump(rect.to_mapping(), sort_keys=False))
    assert load_description(path) == rect
    with pytest.raises(TrackError, match="track description not found: .*missing.yaml"):
        load_description(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("segments:\n  - straight: 60\n  - left: {radius: 20}\n")
    with pytest.raises(TrackError, match=r"bad.yaml: segments\[1\]: expected"):
        load_description(bad)
    open_road = tmp_path / "open.yaml"
    open_road.write_text("segments:\n  - straight: 60\n  - left: {radius: 20, angle: 90}\n")
    with pytest.raises(TrackError, match="open.yaml: the track does not close"):
        load_description(open_road)
    with pytest.raises(TrackError, match="unknown key"):
        from_mapping({"segments": [{"straight": 1}], "width": 3})


# ---- the generator -------------------------------------------------------------------------------
def test_the_generator_is_a_function_of_the_seed_and_stays_in_its_ranges(cfg: Config) -> None:
    g = cfg.env.generator
    tracks = [generate(seed, g) for seed in range(30)]
    assert [generate(seed, g) for seed in (0, 7, 29)] == [tracks[0], tracks[7], tracks[29]]
    assert len({t.segments for t in tracks}) == 30
    assert any(isinstance(s, Arc) and s.turn == "right" for t in tracks for s in t.segments)
    for seed, track in enumerate(tracks):
        assert track.name == f"generated:{seed}"
        check(track)  # closes, does not cross itself
        arcs = [s for s in track.segments if isinstance(s, Arc)]
        straights = [s for s in track.segments if isinstance(s, Straight)]
        assert g.curves_min <= len(arcs) == len(straights) <= g.curves_max
        assert sum(a.turn == "right" for a in arcs) <= g.right_curves_max
        assert all(g.radius_min_m <= a.radius_m <= g.radius_max_m for a in arcs)
        assert all(g.curve_min_deg - 1e-9 <= a.angle_deg <= g.curve_max_deg + 1e-9 for a in arcs)
        assert all(g.straight_min_m - 1e-6 <= s.length_m <= g.straight_max_m + 1e-6 for s in straights)


def test_ranges_that_cannot_close_a_loop_are_refused(cfg: Config) -> None:
    tight = replace(cfg.env.generator, curves_min=3, curves_max=3, curve_max_deg=100.0, right_curves_max=0)
    with pytest.raises(TrackError, match="no valid track for seed 5"):
        generate(5, tight)
    with pytest.raises(ConfigError, match="env.generator.right_curves_max"):
        from_dict(compose_params(["experiment=smoke", "env.generator.right_curves_max=7"]))
    with pytest.raises(ConfigError, match=r"env.train_set.tracks\[0\]"):
        from_dict(compose_params(["experiment=smoke", "env.train_set.tracks=[generated:x]"]))


# ---- the simulator on generated and described tracks ---------------------------------------------------
def drive_route(env: DriveEnv, steps: int) -> dict:
    follower = LaneFollower(target_speed_kmh=22.0)
    info: dict = {}
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(follower.act(env))
        if terminated or truncated:
            break
    return info


def has_right_curve(track: TrackDescription) -> bool:
    return any(isinstance(s, Arc) and s.turn == "right" for s in track.segments)


@pytest.mark.parametrize("right", [False, True], ids=["left-curves-only", "with-a-right-curve"])
def test_the_lane_follower_completes_a_route_on_a_generated_track(cfg: Config, right: bool) -> None:
    seed = next(s for s in range(100) if has_right_curve(generate(s, cfg.env.generator)) == right)
    spec = f"generated:{seed}"
    track = generate(seed, cfg.env.generator)
    env_cfg = replace(cfg.env, track=spec, route_length_m=track.length_m + 20.0, max_steps=2000, other_vehicles=0)
    env = DriveEnv(env_cfg, training=False)
    assert env.route.length == pytest.approx(track.length_m)
    obs, info = env.reset(seed=3)
    frame = obs["pixels"]
    assert {tuple(c) for c in np.unique(frame.reshape(-1, 3), axis=0)} >= {palette.ROAD, palette.LANE_MARKING, palette.EGO}
    info = drive_route(env, 2000)
    assert OUTCOMES[int(info["outcome"])] == "route_complete"  # once round and past the start again
    assert info["mean_abs_offset"] < 0.5
    assert info["checkpoint_m"] == math.floor(env_cfg.route_length_m / env_cfg.checkpoint_every_m) * env_cfg.checkpoint_every_m


def test_traffic_is_placed_on_a_generated_track(cfg: Config) -> None:
    env = DriveEnv(replace(cfg.env, track="generated:3"), training=False)
    env.reset(seed=1, options={"other_vehicles": 6})
    others = [v for v in env.sim.road.vehicles if v is not env.sim.vehicle]
    assert len(others) == 6
    positions = np.array([v.position for v in env.sim.road.vehicles])
    gaps = np.hypot(*(positions[:, None] - positions[None]).transpose(2, 0, 1))
    assert gaps[~np.eye(len(positions), dtype=bool)].min() >= cfg.env.spawn_clearance_m
    assert all(v.on_road for v in others)


def test_a_described_track_file_is_driven(cfg: Config, tmp_path: Path) -> None:
    path = tmp_path / "rectangle.yaml"
    path.write_text(yaml.safe_dump(rounded_rectangle().to_mapping()))
    env = DriveEnv(replace(cfg.env, track=str(path), route_length_m=150.0, other_vehicles=0), training=False)
    env.reset(seed=0)
    assert env.route.length == pytest.approx(rounded_rectangle().length_m)
    assert OUTCOMES[int(drive_route(env, 1000)["outcome"])] == "route_complete"


def test_training_draws_a_road_and_traffic_per_fresh_episode_and_a_resumed_one_keeps_its_road(cfg: Config) -> None:
    train_set = TrackSetConfig(tracks=["racetrack"], generated=3, generated_seed=100, other_vehicles_min=0,
                               other_vehicles_max=4)
    env_cfg = replace(cfg.env, train_set=train_set, route_length_m=300.0)

    def roads(seed: int, episodes: int, fail: bool) -> list[tuple[str, int, float]]:
        env = DriveEnv(env_cfg, training=True)
        out = []
        _, info = env.reset(seed=seed)
        for _ in range(episodes):
            out.append((env.sim.track, len(env.sim.road.vehicles) - 1, float(info["route_distance"])))
            if fail:  # drive past the first checkpoint, then leave the road: the next episode resumes there
                drive_route(env, int(110 / (22 / 3.6 / env_cfg.policy_frequency)))
                for _ in range(60):
                    _, _, terminated, _, info = env.step(np.array([0.0, 1.0], np.float32))
                    if terminated:
                        break
            _, info = env.reset()
        return out

    fresh = roads(seed=11, episodes=30, fail=False)
    assert fresh == roads(seed=11, episodes=30, fail=False)  # the draws are a function of the seed
    assert fresh != roads(seed=12, episodes=30, fail=False)
    assert {t for t, _, _ in fresh} == set(train_set.specs())
    assert len({n for _, n, _ in fresh}) > 1 and all(0 <= n <= 4 for _, n, _ in fresh)
    resumed = roads(seed=11, episodes=2, fail=True)
    assert resumed[1][2] == 100.0 and resumed[1][0] == resumed[0][0]  # resumed at the checkpoint, same road
    # evaluation mode never draws: env.track unless the episode's options name another road
    env = DriveEnv(env_cfg, training=False)
    env.reset(seed=11)
    assert env.sim.track == "racetrack"
    env.reset(seed=11, options={"track": "generated:101", "other_vehicles": 2})
    assert (env.sim.track, len(env.sim.road.vehicles)) == ("generated:101", 3)


def test_the_tracks_command_draws_the_given_roads_and_names_a_bad_one(tmp_path: Path, capsys) -> None:
    from edgedrive.sim import track_plot

    path = tmp_path / "rectangle.yaml"
    path.write_text(yaml.safe_dump(rounded_rectangle().to_mapping()))
    out = tmp_path / "roads.png"
    assert track_plot.main([str(path), "generated:3", "racetrack", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "3 tracks" in capsys.readouterr().out
    assert track_plot.main(["generated:x", "--out", str(out)]) == 2
    assert "spec 0 must be racetrack, generated:SEED" in capsys.readouterr().err
    assert track_plot.main([str(tmp_path / "none.yaml"), "--out", str(out)]) == 2
    assert "track description not found" in capsys.readouterr().err
