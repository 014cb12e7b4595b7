"""The media stage: the evaluation episodes as pictures (issue 37, "See it drive").

It may read the evaluation dataset (``paths.dataset``), the VAE (``paths.vae``) and the fp32 bundle
(``paths.onnx``/fp32), and it writes ``paths.reports``/media only (one folder, replaced whole) and the
stage's MLflow run. It changes no model, dataset or metric.

Per evaluation set (``episodes.json``'s ``set``):

* **one representative episode**: among the set's episodes that completed the route, the one with the
  median reward (the lower median for an even count; a tie goes to the lower episode index). A set
  with no completed episode has none. ``<set>-representative.png``;
* **every failed episode** (outcome not ``route_complete``): ``<set>-episode-NNN-<outcome>.png``;
* **a trajectory plot** of every episode of the set on its road, coloured by lane offset, with where
  the episodes that failed ended: ``<set>-trajectories.png``.

Each animation is a lossless animated PNG of the episode's last ``REPRESENTATIVE_S`` (representative)
or ``FAILURE_S`` seconds (failed), every ``FRAME_STRIDE``-th policy step up to the last one, played in
real time. A frame (:func:`compose_frame`, laid out by :func:`frame_layout`) holds the camera frame
exactly as the policy saw it (the dataset's ``pixels`` at that step), the VAE's reconstruction of it
below, a wider ego-centred top-down view of the road and traffic to their right (a
:class:`~edgedrive.sim.renderer.SemanticRenderer` of ``WIDE_VIEW``'s extent), and a strip with the step's
action (throttle, steer), speed (km/h) and lane offset (m).

What the dataset does not hold (where the ego and the traffic were) comes from driving the evaluation
episodes again (:func:`~edgedrive.deploy.dataset.evaluation_episodes`, as ``evaluate/replay.py`` does).
Each re-driven episode must reproduce its record: the same steps and distance, the same nav at every
step and the same camera frame at every step an animation shows; otherwise the stage fails
(:class:`StageError`) rather than pair a recorded frame with a view of another drive.

``index.json`` lists every file (:class:`MediaFile`) with its episodes, outcome, frames, the dataset
steps the frames show and its bytes, and the panels' boxes in a frame.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from edgedrive.core import atomic, tracking
from edgedrive.core.config import Config, ImageConfig
from edgedrive.core.stage import StageError
from edgedrive.sim.track import KMH_PER_MS

log = logging.getLogger(__name__)

INDEX_FORMAT = "edgedrive.media/1"
FRAME_STRIDE = 2
"""Policy steps between two frames of an animation."""
REPRESENTATIVE_S = 12.0
"""Seconds of driving a representative episode's animation shows (its last ones). With ``FRAME_STRIDE`` 2
at 5 Hz, 30 frames: about 25 kB a frame (the reconstruction panel is most of it), 0.75 MB a file."""
FAILURE_S = 10.0
"""Seconds before the end a failed episode's animation shows."""
WIDE_VIEW = ImageConfig(width=240, height=160, pixels_per_m=1.0, ego_column=80)
"""The top-down panel: 240 m x 160 m around the ego (the camera's 80 m x 40 m at 2 px/m), turning with it."""
STRIP_PX = 28
"""Height of the text strip under the panels (two lines of PIL's default font)."""
OFFSET_SCALE_M = 1.0
"""The trajectory plots' colour scale: lane offsets from -1 to +1 m (beyond: the end colours)."""
OFFSET_CMAP = "berlin"
"""Blue (left) through black (centred) to red (right): dark at zero, so a well-kept lane shows on the grey road."""
BACKGROUND = (24, 24, 24)
TEXT = (235, 235, 235)
COMPLETE = "route_complete"


# ---- one frame --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """A panel's place in a frame, in pixels."""

    top: int
    left: int
    height: int
    width: int

    def of(self, frame: np.ndarray) -> np.ndarray:
        """The panel's pixels in ``frame``."""
        return frame[self.top : self.top + self.height, self.left : self.left + self.width]


@dataclass(frozen=True)
class FrameLayout:
    """Where each panel sits: camera above its reconstruction on the left, the top-down view on the
    right, the text strip under all three."""

    camera: Box
    reconstruction: Box
    wide: Box
    strip: Box
    height: int
    width: int


def frame_layout(camera_hw: tuple[int, int], wide_hw: tuple[int, int], strip_px: int = STRIP_PX) -> FrameLayout:
    """The layout of a frame for a camera of ``camera_hw`` and a top-down view of ``wide_hw`` pixels."""
    (ch, cw), (wh, ww) = camera_hw, wide_hw
    body = max(2 * ch, wh)
    width = cw + ww
    return FrameLayout(Box(0, 0, ch, cw), Box(ch, 0, ch, cw), Box(0, cw, wh, ww), Box(body, 0, strip_px, width),
                       body + strip_px, width)


@dataclass(frozen=True)
class Readout:
    """What the strip says about one step."""

    step: int
    """The dataset step the frame shows (0-based)."""
    steps: int
    """The episode's steps."""
    time_s: float
    throttle: float
    """The action applied at this step."""
    steer: float
    speed_kmh: float
    offset_m: float
    """Signed distance from the route lane's centre (positive: right)."""
    note: str = ""
    """The second line (episode, set, outcome)."""

    def lines(self) -> tuple[str, str]:
        first = (f"t {self.time_s:5.1f} s  throttle {self.throttle:+.2f}  steer {self.steer:+.2f}  "
                 f"{self.speed_kmh:4.1f} km/h  lane {self.offset_m:+.2f} m")
        return first, f"step {self.step + 1}/{self.steps}  {self.note}".rstrip()


def _rgb(name: str, image: np.ndarray, shape: tuple[int, int]) -> None:
    if image.dtype != np.uint8 or image.shape != (*shape, 3):
        raise ValueError(f"{name} must be uint8 {(*shape, 3)}, got {image.dtype} {image.shape}")


def compose_frame(camera: np.ndarray, reconstruction: np.ndarray, wide: np.ndarray, readout: Readout,
                  layout: FrameLayout | None = None) -> np.ndarray:
    """One animation frame (uint8 (height, width, 3)): the three panels copied unchanged into their boxes,
    the readout drawn in the strip (and nowhere else), the rest ``BACKGROUND``."""
    from PIL import Image, ImageDraw, ImageFont

    layout = layout or frame_layout(camera.shape[:2], wide.shape[:2])
    for name, image, box in (("camera", camera, layout.camera), ("reconstruction", reconstruction, layout.reconstruction),
                             ("wide", wide, layout.wide)):
        _rgb(name, image, (box.height, box.width))
    frame = np.empty((layout.height, layout.width, 3), np.uint8)
    frame[:] = BACKGROUND
    for image, box in ((camera, layout.camera), (reconstruction, layout.reconstruction), (wide, layout.wide)):
        box.of(frame)[:] = image
    s = layout.strip
    strip = Image.new("RGB", (s.width, s.height), BACKGROUND)
    draw = ImageDraw.Draw(strip)
    draw.fontmode = "1"  # no anti-aliasing: the text is TEXT on BACKGROUND, two colours
    font = ImageFont.load_default()
    for i, line in enumerate(readout.lines()):
        draw.text((4, 1 + 13 * i), line, fill=TEXT, font=font)
    s.of(frame)[:] = np.asarray(strip, np.uint8)
    return frame


def frame_steps(steps: int, seconds: float, policy_hz: float, stride: int = FRAME_STRIDE) -> list[int]:
    """The dataset steps an animation shows: every ``stride``-th step of the last ``seconds`` of an
    episode of ``steps`` steps, ending on its last step, in order."""
    if steps <= 0:
        return []
    span = max(int(round(seconds * policy_hz)), 1)
    first = max(steps - span, 0)
    return list(range(steps - 1, first - 1, -stride))[::-1]


def save_animation(path: Path, frames: list[np.ndarray], duration_ms: int) -> None:
    """A lossless animated PNG (APNG) of ``frames``, looping, written atomically."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    with atomic.target(path, suffix=".png") as tmp:
        images[0].save(tmp, format="PNG", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)


# ---- which episodes ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pick:
    """An episode that gets an animation."""

    set: str
    episode: int
    role: str
    """``representative`` or ``failure``."""
    outcome: str
    steps: int

    @property
    def file(self) -> str:
        if self.role == "representative":
            return f"{self.set}-representative.png"
        return f"{self.set}-episode-{self.episode:03d}-{self.outcome}.png"


def choose_episodes(entries: list[dict]) -> list[Pick]:
    """Per set (in the index's order): the representative (the completed episode with the median reward,
    lower median, ties to the lower index), then every failed episode in order."""
    picks: list[Pick] = []
    for name in dict.fromkeys(str(e["set"]) for e in entries):
        mine = [e for e in entries if str(e["set"]) == name]
        done = sorted((e for e in mine if e["outcome"] == COMPLETE), key=lambda e: (float(e["reward"]), int(e["episode"])))
        if done:
            e = done[(len(done) - 1) // 2]
            picks.append(Pick(name, int(e["episode"]), "representative", COMPLETE, int(e["steps"])))
        picks += [Pick(name, int(e["episode"]), "failure", str(e["outcome"]), int(e["steps"]))
                  for e in mine if e["outcome"] != COMPLETE]
    return picks


# ---- the re-drive -----------------------------------------------------------------------------------


@dataclass
class DrivenEpisode:
    """What the re-drive saw of one episode: the ego's states 0..T (the start and after every step:
    state t is the one camera frame t shows, state T the end), the road's lanes, the top-down views of
    the steps asked for."""

    track: str
    xy: np.ndarray
    """(T + 1, 2) world positions (m)."""
    offset_m: np.ndarray
    """(T + 1,) signed lane offsets (m)."""
    lanes: list
    """The road's lane samples (``SemanticRenderer.lanes``: left and right edges in world metres)."""
    wide: dict[int, np.ndarray]
    nav: list[np.ndarray]
    pixels: dict[int, np.ndarray]
    """The camera frames the re-driven policy saw at the steps asked for."""
    summary: dict


class Watcher:
    """A DriveEnv that notes the ego's state at the start and after every step, and renders the wide
    top-down view at the steps asked for (``wanted``: episode index → steps)."""

    def __init__(self, env, wanted: dict[int, set[int]]) -> None:
        self.env = env
        self.wanted = wanted
        self.episode = -1
        self.renderers: dict[str, object] = {}
        self.xy: list[np.ndarray] = []
        self.offsets: list[float] = []
        self.wide: dict[int, np.ndarray] = {}

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _note(self) -> None:
        ego = self.env.sim.vehicle
        self.xy.append(np.array(ego.position, dtype=float))
        self.offsets.append(float(self.env.route.pose(ego.position, ego.heading, ego.lane_index).offset_m))

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.episode += 1
        self.xy, self.offsets, self.wide = [], [], {}
        self._note()
        return out

    def step(self, action):
        t = len(self.xy) - 1
        if t in self.wanted.get(self.episode, ()):
            from edgedrive.sim.renderer import SemanticRenderer

            track = self.env.sim.track
            if track not in self.renderers:
                self.renderers[track] = SemanticRenderer(self.env.sim.road.network, WIDE_VIEW)
            self.wide[t] = self.renderers[track].render(self.env.sim.vehicle, self.env.sim.road.vehicles)
        out = self.env.step(action)
        self._note()
        return out


def redrive(cfg: Config, wanted: dict[int, set[int]]):
    """Drive the evaluation episodes again in order (the noise is one stream: each episode needs the ones
    before it); yield (episode index, :class:`DrivenEpisode`)."""
    from edgedrive.deploy.dataset import evaluation_episodes

    watcher: Watcher | None = None
    navs: list[np.ndarray] = []
    seen: dict[int, np.ndarray] = {}

    def watch(env) -> Watcher:
        nonlocal watcher
        watcher = Watcher(env, wanted)
        return watcher

    def recording(policy):
        def act(pixels, nav):
            t = len(navs)
            if t in wanted.get(watcher.episode, ()):
                seen[t] = np.array(pixels, copy=True)
            navs.append(np.array(nav, copy=True))
            return policy(pixels, nav)
        return act

    driven = evaluation_episodes(cfg, Path(cfg.paths.onnx) / "fp32", False, wrap_env=watch, wrap_policy=recording)
    for ep, episode in driven:
        w = watcher
        yield ep, DrivenEpisode(w.env.sim.track, np.array(w.xy), np.array(w.offsets), w.env.renderer.lanes,
                                dict(w.wide), list(navs), dict(seen), dict(episode.summary))
        navs.clear()
        seen.clear()


def check_reproduced(ep: int, entry: dict, driven: DrivenEpisode, recorded: dict[str, np.ndarray], dataset: str) -> None:
    """StageError unless the re-driven episode is the recorded one: steps, distance, every nav, the
    camera frames at the steps shown."""
    s = driven.summary
    why = None
    if int(s["steps"]) != int(entry["steps"]) or not np.isclose(float(s["distance_m"]), float(entry["distance_m"])):
        why = (f"recorded {entry['outcome']} after {entry['steps']} steps at {float(entry['distance_m']):.2f} m, "
               f"driven {s['outcome']} after {s['steps']} steps at {float(s['distance_m']):.2f} m")
    elif not np.array_equal(np.asarray(driven.nav, np.float32), recorded["nav"]):
        why = "the same steps and distance, but another nav along the way"
    else:
        bad = [t for t, px in sorted(driven.pixels.items()) if not np.array_equal(px, recorded["pixels"][t])]
        if bad:
            why = f"another camera frame at steps {bad[:5]}"
    if why:
        raise StageError(f"episode {ep} driven again does not reproduce {dataset}: {why}. Is the dataset the one "
                         "this bundle and params.yaml generate (dvc status generate_dataset; dvc repro generate_dataset)?")


# ---- the trajectory plot ----------------------------------------------------------------------------


def trajectory_plot(path: Path, set_name: str, runs: list[tuple[dict, DrivenEpisode]], max_offset_m: float) -> None:
    """Every episode of a set on its road (one panel per track), its path coloured by lane offset; where a
    failed episode ended is marked (x collision, o any other termination) and numbered."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    tracks = list(dict.fromkeys(d.track for _, d in runs))
    cols = min(len(tracks), 5)
    rows = -(-len(tracks) // cols)
    first = {d.track: d for _, d in reversed(runs)}
    spans = [np.ptp(np.concatenate([np.concatenate([l.left, l.right]) for l in first[t].lanes]), axis=0) for t in tracks]
    aspect = float(np.clip(max(h / max(w, 1e-6) for w, h in spans), 0.4, 1.5))
    panel = 4.8 if cols == 1 else 3.4
    fig = Figure(figsize=(panel * cols + 1.2, panel * aspect * rows + 0.9), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    norm = Normalize(-max_offset_m, max_offset_m)
    lc = None
    for ax, track in zip(axes.flat, tracks):
        mine = [(e, d) for e, d in runs if d.track == track]
        polys = [np.concatenate([lane.left, lane.right[::-1]]) for lane in mine[0][1].lanes]
        ax.add_collection(PolyCollection(polys, facecolors="0.8", edgecolors="0.8", linewidths=0.3))
        for entry, d in mine:
            seg = np.stack([d.xy[:-1], d.xy[1:]], axis=1)
            lc = LineCollection(seg, cmap=OFFSET_CMAP, norm=norm, linewidths=1.2)
            lc.set_array(d.offset_m[:-1])
            ax.add_collection(lc)
            if entry["outcome"] != COMPLETE:
                x, y = d.xy[-1]
                marker, colour = ("x", "black") if entry["outcome"] == "collision" else ("o", "darkorange")
                ax.plot([x], [y], marker=marker, color=colour, markersize=8, mew=2, fillstyle="none")
                ax.annotate(f"{entry['episode']} {entry['outcome']}", (x, y), xytext=(4, 4), textcoords="offset points",
                            fontsize=7)
        ax.plot(*mine[0][1].xy[0], marker=">", color="green", markersize=6)
        ax.autoscale_view()
        ax.set_aspect("equal")
        ax.invert_yaxis()  # highway-env's y points down: the same handedness as the camera frames
        done = sum(e["outcome"] == COMPLETE for e, _ in mine)
        ax.set_title(f"{track}: {len(mine)} episodes, {done} completed", fontsize=8)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(tracks):]:
        ax.set_axis_off()
    if lc is not None:
        fig.colorbar(lc, ax=axes.ravel().tolist(), shrink=0.8, extend="both", label="lane offset (m, + right)")
    fig.suptitle(f"set {set_name}: every evaluation episode (start >, failure x collision / o other)", fontsize=9)
    with atomic.target(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=80)


# ---- the stage --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MediaFile:
    """One row of ``index.json``."""

    file: str
    kind: str
    """``animation`` or ``trajectories``."""
    set: str
    episodes: tuple[int, ...]
    role: str
    """``representative``, ``failure`` or ``all`` (a set's trajectories)."""
    outcome: str | None
    """The animated episode's outcome (None for trajectories)."""
    frames: int
    steps: tuple[int, ...]
    """The dataset step each frame shows (animations)."""
    frame_ms: int
    bytes: int


def reconstruct(vae, frames: np.ndarray) -> np.ndarray:
    """The VAE's reconstructions (uint8, the frames' shape) of uint8 frames (N, H, W, 3)."""
    import torch

    with torch.no_grad():
        recon = vae(torch.from_numpy(np.ascontiguousarray(frames)))[0]
    return (recon.permute(0, 2, 3, 1).clamp(0, 1) * 255).round().to(torch.uint8).numpy()


def _recorded(directory: Path, entry: dict, index_path: Path) -> dict[str, np.ndarray]:
    from edgedrive.train.shards import checked_file

    path = checked_file(directory, entry, index_path, "dataset episode", StageError)
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def media_stage(cfg: Config) -> None:
    """DVC stage ``media``: ``paths.reports``/media (animations, trajectory plots, index.json)."""
    from edgedrive.deploy.dataset import INDEX, read_index
    from edgedrive.sim.episodes import EpisodeSpec, evaluation_specs
    from edgedrive.train.vae import load_vae

    directory = Path(cfg.paths.dataset)
    index_path, index = read_index(directory)
    entries = index["episodes"]
    specs = evaluation_specs(cfg.dataset, cfg.env)
    if [EpisodeSpec.from_record(e) for e in entries] != specs:
        raise StageError(f"{index_path} lists other episodes than params.yaml's evaluation sets: "
                         "run generate_dataset again (dvc repro generate_dataset)")
    hz = float(cfg.env.policy_frequency)
    picks = choose_episodes(entries)
    shown = {p.episode: frame_steps(p.steps, REPRESENTATIVE_S if p.role == "representative" else FAILURE_S, hz)
             for p in picks}
    vae_path = Path(cfg.paths.vae)
    if not vae_path.is_file():
        raise StageError(f"{vae_path} is missing: the train_vae stage trains it (dvc repro train_vae)")
    import torch

    torch.set_num_threads(1)
    vae = load_vae(vae_path)
    out_dir = Path(cfg.paths.reports) / "media"
    started = time.perf_counter()
    with tracking.stage_run("media", cfg):
        import mlflow

        rows: list[MediaFile] = []
        by_set: dict[str, list[tuple[dict, DrivenEpisode]]] = {}
        layout = None
        with atomic.directory(out_dir) as tmp:
            for ep, driven in redrive(cfg, {e: set(s) for e, s in shown.items()}):
                entry = entries[ep]
                recorded = _recorded(directory, entry, index_path)
                check_reproduced(ep, entry, driven, recorded, str(index_path))
                # the path's polygons are all the plot keeps of an episode (not its wide views)
                by_set.setdefault(str(entry["set"]), []).append((entry, driven))
                for pick in (p for p in picks if p.episode == ep):
                    steps = shown[ep]
                    camera = recorded["pixels"][steps]
                    recon = reconstruct(vae, camera)
                    layout = frame_layout(camera.shape[1:3], (WIDE_VIEW.height, WIDE_VIEW.width))
                    frames = []
                    for k, t in enumerate(steps):
                        nav, action = recorded["nav"][t], recorded["action"][t]
                        end = f" (then {pick.outcome})" if t == pick.steps - 1 and pick.role == "failure" else ""
                        note = f"set {pick.set}  episode {ep}  {pick.role}{end}"
                        readout = Readout(t, pick.steps, t / hz, float(action[0]), float(action[1]),
                                          float(nav[0]) * KMH_PER_MS, float(nav[3]), note)
                        frames.append(compose_frame(camera[k], recon[k], driven.wide[t], readout, layout))
                    frame_ms = int(round(1000 * FRAME_STRIDE / hz))
                    save_animation(tmp / pick.file, frames, frame_ms)
                    rows.append(MediaFile(pick.file, "animation", pick.set, (ep,), pick.role, pick.outcome, len(frames),
                                          tuple(steps), frame_ms, (tmp / pick.file).stat().st_size))
                    log.info("%s: %d frames, %d bytes", pick.file, len(frames), rows[-1].bytes)
                driven.wide.clear()
            for name, runs in by_set.items():
                file = f"{name}-trajectories.png"
                trajectory_plot(tmp / file, name, runs, OFFSET_SCALE_M)
                rows.append(MediaFile(file, "trajectories", name, tuple(int(e["episode"]) for e, _ in runs), "all", None,
                                      1, (), 0, (tmp / file).stat().st_size))
                log.info("%s: %d episodes, %d bytes", file, len(runs), rows[-1].bytes)
            atomic.write_json(tmp / "index.json", {
                "format": INDEX_FORMAT,
                "dataset": str(Path(cfg.paths.dataset) / INDEX),
                "frame_stride": FRAME_STRIDE,
                "layout": asdict(layout) if layout else None,
                "files": [asdict(r) for r in rows],
            })
        for r in rows:
            mlflow.log_artifact(str(out_dir / r.file), artifact_path="media")
        mlflow.log_artifact(str(out_dir / "index.json"), artifact_path="media")
        mlflow.log_metrics({"media/files": len(rows), "media/bytes": sum(r.bytes for r in rows)})
        log.info("%d files, %d bytes, from %d episodes driven again, in %.1f s", len(rows), sum(r.bytes for r in rows),
                 len(entries), time.perf_counter() - started)


def read_media_index(directory: str | Path) -> list[MediaFile]:
    """The rows of a media folder's ``index.json``."""
    data = json.loads((Path(directory) / "index.json").read_text())
    return [MediaFile(**{**r, "episodes": tuple(r["episodes"]), "steps": tuple(r["steps"])}) for r in data["files"]]
