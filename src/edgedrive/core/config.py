"""Typed configuration: dataclasses that mirror the Hydra groups under ``conf/``.

``params.yaml`` (what Hydra composes) is loaded into these classes; an unknown key, a wrong type or a
value out of range raises :class:`ConfigError` naming the full key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from edgedrive.core.config_checks import PRECISIONS, ConfigError, _require_choice, _require_positive
from edgedrive.core.edge_cost_config import EdgeCostConfig

EDGE_RUNTIMES = ("rootfs", "proot", "container", "host", "remote")
"""Where the edge node runs (``edge.runtime``): see :mod:`edgedrive.pi.runtimes`."""


DEFAULT_SET = "default"
"""The name of the one evaluation set of a config without ``dataset.sets``."""
TRACK_RACETRACK = "racetrack"
TRACK_GENERATED = "generated:"


def check_track_spec(key: str, spec: str) -> None:
    """A track spec is ``racetrack``, ``generated:SEED`` (SEED a non-negative integer) or a ``.yaml``
    description's path; ConfigError naming ``key`` otherwise (whether the file exists and its geometry
    are checked when the track is built)."""
    if spec == TRACK_RACETRACK or spec.endswith((".yaml", ".yml")):
        return
    if spec.startswith(TRACK_GENERATED) and spec[len(TRACK_GENERATED):].isdigit():
        return
    raise ConfigError(f"{key} must be racetrack, generated:SEED or the path of a .yaml track description, got {spec!r}")


@dataclass
class ImageConfig:
    """The ego-centred semantic camera."""

    width: int
    """Image width in pixels (the driving direction points right)."""
    height: int
    """Image height in pixels."""
    pixels_per_m: float
    """Scale of the top-down view."""
    ego_column: int
    """Column of the ego vehicle's centre; more columns ahead of it than behind."""

    PREFIX: ClassVar[str] = "env.image"
    POSITIVE: ClassVar[tuple[str, ...]] = ("width", "height", "pixels_per_m")

    def check(self) -> None:
        """ConfigError naming the key of a size or scale that is not > 0 or an ego column off the image."""
        _require_positive(self)
        if not 0 <= self.ego_column < self.width:
            raise ConfigError(f"env.image.ego_column must lie in [0, env.image.width), got {self.ego_column}")


@dataclass
class TrackGeneratorConfig:
    """The ranges random tracks are drawn from (``edgedrive.sim.track_generator``): a loop of straights
    and curves, each curve followed by a straight."""

    curves_min: int
    """Fewest curves of a track."""
    curves_max: int
    """Most curves of a track."""
    right_curves_max: int
    """Most curves that turn right (the rest turn left: the loop runs anticlockwise)."""
    curve_min_deg: float
    """Smallest turn of one curve."""
    curve_max_deg: float
    """Largest turn of one curve."""
    radius_min_m: float
    """Smallest curve radius (of lane 0, the leftmost lane)."""
    radius_max_m: float
    """Largest curve radius."""
    straight_min_m: float
    """Shortest straight between two curves."""
    straight_max_m: float
    """Longest straight."""
    lane_width_m: float
    """Width of each lane."""
    lanes: int
    """Number of lanes."""

    PREFIX: ClassVar[str] = "env.generator"
    POSITIVE: ClassVar[tuple[str, ...]] = (
        "curves_min", "curve_min_deg", "radius_min_m", "straight_min_m", "lane_width_m", "lanes",
    )

    def check(self) -> None:
        """ConfigError naming the key of a range that is empty or out of order, or a loop that cannot
        close (fewer than 3 curves, a curve turn over 360 degrees, more right curves than leave 2 left)."""
        _require_positive(self)
        for low, high in (("curves_min", "curves_max"), ("curve_min_deg", "curve_max_deg"),
                          ("radius_min_m", "radius_max_m"), ("straight_min_m", "straight_max_m")):
            if getattr(self, low) > getattr(self, high):
                raise ConfigError(f"env.generator.{low} must be <= env.generator.{high}")
        if self.curves_min < 3:
            raise ConfigError(f"env.generator.curves_min must be >= 3 (a loop of straights needs 3 curves), got {self.curves_min}")
        if self.curve_max_deg > 360:
            raise ConfigError(f"env.generator.curve_max_deg must be <= 360, got {self.curve_max_deg}")
        if not 0 <= self.right_curves_max <= self.curves_max - 2:
            raise ConfigError(
                f"env.generator.right_curves_max must lie in [0, curves_max - 2 = {self.curves_max - 2}], got {self.right_curves_max}"
            )


@dataclass
class TrackSetConfig:
    """A set of roads and a traffic range: the training distribution (``env.train_set``) or one of the
    evaluation sets (``dataset.sets``)."""

    tracks: list[str]
    """Track specs (``racetrack``, ``generated:SEED`` or a description's path), in this order."""
    generated: int
    """Then this many generated tracks: ``generated:G``, ``generated:G+1``, ... with G = generated_seed."""
    generated_seed: int
    """Seed of the first generated track of the set."""
    other_vehicles_min: int
    """Fewest other vehicles of an episode."""
    other_vehicles_max: int
    """Most other vehicles of an episode (drawn uniformly in [min, max] per episode)."""

    def specs(self) -> list[str]:
        """The set's track specs in order: the listed ones, then the generated ones."""
        return [*self.tracks, *(f"{TRACK_GENERATED}{self.generated_seed + i}" for i in range(self.generated))]

    def generated_seeds(self) -> set[int]:
        """Seeds of every generated track in the set (listed ones included)."""
        seeds = {self.generated_seed + i for i in range(self.generated)}
        seeds |= {int(t[len(TRACK_GENERATED):]) for t in self.tracks if t.startswith(TRACK_GENERATED)}
        return seeds

    def check_as(self, key: str) -> None:
        """ConfigError naming ``key``'s field: a bad spec, a negative count or seed, a traffic range out
        of order."""
        for i, spec in enumerate(self.tracks):
            check_track_spec(f"{key}.tracks[{i}]", spec)
        if self.generated < 0 or self.generated_seed < 0:
            raise ConfigError(f"{key}.generated and {key}.generated_seed must be >= 0")
        if not 0 <= self.other_vehicles_min <= self.other_vehicles_max:
            raise ConfigError(f"{key}: 0 <= other_vehicles_min <= other_vehicles_max must hold, got "
                              f"{self.other_vehicles_min}, {self.other_vehicles_max}")


@dataclass
class EnvConfig:
    """The driving task: highway-env racetrack road, the thesis's route, reward and terminations."""

    simulation_frequency: int
    """Physics steps per second."""
    policy_frequency: int
    """Actions per second; each env step runs simulation_frequency / policy_frequency physics steps."""
    route_length_m: float
    """The route: metres along the route lane from the start; reaching it ends the episode (success)."""
    checkpoint_every_m: float
    """A checkpoint every this many metres of route."""
    route_lane: int
    """Which of the track's lanes the route follows (0 = inner)."""
    start_longitudinal_m: float
    """Where the route starts on the first straight."""
    initial_speed_kmh: float
    """Ego speed at a (re)start."""
    min_speed_kmh: float
    """Lower edge of the speed band: slower terminates (after the grace period)."""
    target_speed_kmh: float
    """Speed above which the speed factor of the reward starts to fall."""
    max_speed_kmh: float
    """Upper edge of the speed band: faster terminates."""
    max_lane_offset_m: float
    """|distance from the route lane's centre| above this terminates; centring factor 0 there."""
    max_heading_error_deg: float
    """Heading error at which the heading factor of the reward reaches 0."""
    speed_grace_steps: int
    """Policy steps after a (re)start during which a speed outside the band does not terminate."""
    max_steps: int
    """Step limit of an episode (truncation)."""
    failure_penalty: float
    """Reward of a step that ends the episode by collision, leaving the lane or the speed band."""
    other_vehicles: int
    """Number of other (IDM) vehicles on the track."""
    traffic_min_speed_kmh: float
    """Other vehicles' initial and target speed is drawn uniformly between min and max."""
    traffic_max_speed_kmh: float
    """See traffic_min_speed_kmh."""
    spawn_clearance_m: float
    """Other vehicles are placed at least this far from the ego and from each other."""
    restart_from_checkpoint: bool
    """Training mode: after a failure the next episode starts at the last checkpoint reached."""
    track: str
    """The road: ``racetrack`` (highway-env's racetrack-v1 loop), ``generated:SEED`` (a random track drawn
    from ``env.generator``'s ranges with that seed) or the path of a track description (YAML: see
    ``edgedrive.sim.track_geometry.from_mapping``)."""
    train_set: TrackSetConfig
    """Training mode (collect, train_ppo): each episode that starts at the route's start draws its road and
    its traffic from this set; an empty set (no tracks, none generated) trains on ``track`` with
    ``other_vehicles``."""
    image: ImageConfig
    generator: TrackGeneratorConfig

    PREFIX: ClassVar[str] = "env"
    POSITIVE: ClassVar[tuple[str, ...]] = (
        "simulation_frequency", "policy_frequency", "route_length_m", "checkpoint_every_m", "max_lane_offset_m",
        "max_heading_error_deg", "max_steps",
    )

    def check(self) -> None:
        """ConfigError naming the key of a value out of range: a size, rate or limit that is not > 0,
        frequencies that do not divide, a speed band out of order, a start speed outside it, a negative
        traffic count or a bad traffic speed range; then the image's rules."""
        _require_positive(self)
        if self.simulation_frequency % self.policy_frequency:
            raise ConfigError(
                f"env.simulation_frequency ({self.simulation_frequency}) must be a multiple of "
                f"env.policy_frequency ({self.policy_frequency})"
            )
        if not 0 < self.min_speed_kmh < self.target_speed_kmh < self.max_speed_kmh:
            raise ConfigError(
                "env.min_speed_kmh < env.target_speed_kmh < env.max_speed_kmh must hold, got "
                f"{self.min_speed_kmh}, {self.target_speed_kmh}, {self.max_speed_kmh}"
            )
        if not self.min_speed_kmh <= self.initial_speed_kmh <= self.max_speed_kmh:
            raise ConfigError(f"env.initial_speed_kmh must lie in the speed band, got {self.initial_speed_kmh}")
        if self.other_vehicles < 0:
            raise ConfigError(f"env.other_vehicles must be >= 0, got {self.other_vehicles}")
        if not 0 < self.traffic_min_speed_kmh <= self.traffic_max_speed_kmh:
            raise ConfigError("env.traffic_min_speed_kmh must be > 0 and <= env.traffic_max_speed_kmh")
        check_track_spec("env.track", self.track)
        self.train_set.check_as("env.train_set")
        self.image.check()
        self.generator.check()


@dataclass
class CollectConfig:
    """Frames for the VAE, from an exploration controller."""

    frames: int
    """Frames to write."""
    shard_size: int
    """Frames per shard file."""
    seed: int
    """Seed of the environment and the controller."""
    offset_amplitude_m: float
    """The controller's target lateral offset wanders within ±this (off-centre views)."""
    speed_low_kmh: float
    """The controller's target speed wanders between speed_low_kmh and speed_high_kmh."""
    speed_high_kmh: float
    """See speed_low_kmh; the band edges are crossed on purpose (slow and fast views)."""
    random_action_prob: float
    """Probability per step of a uniformly random action instead of the controller's."""
    steer_noise: float
    """Std of Gaussian noise added to the controller's steering."""

    PREFIX: ClassVar[str] = "collect"
    POSITIVE: ClassVar[tuple[str, ...]] = ("frames", "shard_size")

    def check(self) -> None:
        """ConfigError naming the key of a count that is not > 0 or a probability outside [0, 1]."""
        _require_positive(self)
        if not 0 <= self.random_action_prob <= 1:
            raise ConfigError(f"collect.random_action_prob must lie in [0, 1], got {self.random_action_prob}")


@dataclass
class VaeConfig:
    """The thesis's VAE on 80x160x3 frames."""

    latent_dim: int
    """Size of the latent (the mean is what the agent sees)."""
    epochs: int
    """Passes over the training split."""
    batch_size: int
    """Minibatch size."""
    lr: float
    """Adam learning rate."""
    kl_weight: float
    """Weight of the KL term against the summed per-pixel MSE."""
    val_fraction: float
    """Share of frames held out for validation."""
    seed: int
    """Seed of the split, initialisation and sampling."""
    num_threads: int
    """torch intra-op threads."""
    grid_images: int
    """Frames shown in the input-vs-reconstruction PNG."""
    channels: list[int]
    """Encoder conv widths (4 stride-2 layers; the thesis: 32, 64, 128, 256); the decoder mirrors them."""
    hidden: int
    """Width of the encoder's fully connected layer before the latent heads (the thesis: 1024)."""
    class_weight_power: float
    """Pixel weight ∝ class frequency ** -power in the reconstruction loss (0: the thesis's plain MSE)."""

    PREFIX: ClassVar[str] = "vae"
    POSITIVE: ClassVar[tuple[str, ...]] = ("latent_dim", "epochs", "batch_size", "lr", "num_threads", "hidden")

    def check(self) -> None:
        """ConfigError naming the key of a size or rate that is not > 0, a validation share outside (0, 1),
        conv widths that are not 4 positive numbers or a negative loss weight."""
        _require_positive(self)
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"vae.val_fraction must lie in (0, 1), got {self.val_fraction}")
        if len(self.channels) != 4 or min(self.channels) <= 0:
            raise ConfigError(f"vae.channels must be 4 positive widths, got {self.channels}")
        if self.class_weight_power < 0:
            raise ConfigError(f"vae.class_weight_power must be >= 0, got {self.class_weight_power}")
        if self.kl_weight < 0:
            raise ConfigError(f"vae.kl_weight must be >= 0, got {self.kl_weight}")


SIGMA_DECAY_UNITS = ("episodes", "frames")
COLLECTORS = ("multiprocess", "ray")
"""What the exploration schedule counts between its decay steps."""


@dataclass
class PpoConfig:
    """The thesis's PPO on TorchRL."""

    total_frames: int
    """Environment steps to train for."""
    frames_per_batch: int
    """Frames collected between updates (one iteration)."""
    num_workers: int
    """Collector worker processes (MultiSyncCollector; 1 runs a single in-process Collector), or with
    ``collector: ray`` the number of remote collectors."""
    collector: str
    """``multiprocess``: worker processes on this machine; ``ray``: TorchRL's RayCollector on a Ray cluster
    (the ``ray`` extra), the same batches for the same seed (edgedrive.train.ray_collection)."""
    ray_address: str
    """With ``collector: ray``, the cluster's address (``auto``, ``HOST:6379``, ``ray://HOST:10001``); empty
    starts a local Ray instance for the run."""
    ppo_epochs: int
    """Passes of the loss over each batch."""
    minibatch_size: int
    """Minibatch size within an epoch."""
    lr: float
    """Adam learning rate at the start."""
    lr_final_fraction: float
    """The learning rate falls linearly over total_frames to lr x this (1 keeps it constant)."""
    gamma: float
    """Discount."""
    lmbda: float
    """GAE lambda."""
    clip_epsilon: float
    """PPO clip range."""
    entropy_coef: float
    """Entropy bonus weight."""
    critic_coef: float
    """Value loss weight."""
    max_grad_norm: float
    """Gradient clipping."""
    sigma_start: float
    """Exploration std at the start."""
    sigma_decay: float
    """Std reduction per decay step."""
    sigma_decay_every: int
    """Episodes or frames (``sigma_decay_unit``) between decay steps."""
    sigma_decay_unit: str
    """What ``sigma_decay_every`` counts: ``episodes`` (the thesis's unit) or ``frames``."""
    sigma_min: float
    """Floor of the std."""
    actor_hidden: list[int]
    """Actor MLP widths (Tanh)."""
    critic_hidden: list[int]
    """Critic MLP widths (Tanh)."""
    latent_clip: float
    """The VAE latent is clipped to ±this before it reaches the MLPs (the thesis saw NaN otherwise)."""
    nav_center: list[float]
    """Subtracted from speed (m/s), throttle, steer, lane offset (m), heading error (rad) before scaling."""
    nav_scale: list[float]
    """Divisors of the centred speed (m/s), throttle, steer, lane offset (m), heading error (rad)."""
    checkpoint_every_iterations: int
    """Iterations between resumable checkpoints."""
    eval_episodes: int
    """Evaluation episodes (from the route's start, σ = sigma_min) after training."""
    eval_workers: int
    """Processes that drive train_ppo's evaluation, selection and finals episodes, each episode with its
    own noise stream (so the results do not depend on this); 1 drives them in the trainer's process."""
    select_every_iterations: int
    """Every this many iterations the policy drives ``select_episodes`` selection episodes (fixed seeds of
    their own, σ = sigma_min) and the best (most routes completed, then mean reward) is the one kept; 0
    keeps the last policy."""
    select_episodes: int
    """Episodes per selection round."""
    select_finalists: int
    """After training, the this many best selection rounds (by the rule above) drive the finals."""
    select_final_episodes: int
    """Episodes of the finals (the same seeds for every finalist, disjoint from the rounds', the final
    evaluation's and generate_dataset's); the best finalist by the same rule is the policy kept. 0: no
    finals, the best round is kept."""
    seed: int
    """Seed of the networks and the environments."""

    PREFIX: ClassVar[str] = "ppo"
    POSITIVE: ClassVar[tuple[str, ...]] = (
        "total_frames", "frames_per_batch", "num_workers", "ppo_epochs", "minibatch_size", "lr", "clip_epsilon",
        "sigma_start", "sigma_min", "sigma_decay_every", "latent_clip", "checkpoint_every_iterations",
        "eval_workers", "select_episodes", "select_finalists", "select_final_episodes",
    )

    def check(self) -> None:
        """ConfigError naming the key of a value out of range: a size, count or rate that is not > 0,
        selection counts, the learning-rate schedule, gamma and lambda, the exploration schedule, batch
        sizes that do not divide, the navigation scaling and the MLP widths."""
        _require_positive(self)
        if self.select_finalists < 1:
            raise ConfigError(f"ppo.select_finalists must be >= 1, got {self.select_finalists}")
        if self.select_final_episodes < 0:
            raise ConfigError(f"ppo.select_final_episodes must be >= 0 (0: no finals), got {self.select_final_episodes}")
        if self.select_every_iterations < 0:
            raise ConfigError(
                f"ppo.select_every_iterations must be >= 0 (0: keep the last policy), got {self.select_every_iterations}"
            )
        if not 0 <= self.lr_final_fraction <= 1:
            raise ConfigError(f"ppo.lr_final_fraction must lie in [0, 1], got {self.lr_final_fraction}")
        if not 0 < self.gamma <= 1:
            raise ConfigError(f"ppo.gamma must lie in (0, 1], got {self.gamma}")
        if not 0 <= self.lmbda <= 1:
            raise ConfigError(f"ppo.lmbda must lie in [0, 1], got {self.lmbda}")
        if self.sigma_min > self.sigma_start:
            raise ConfigError(f"ppo.sigma_min ({self.sigma_min}) must be <= ppo.sigma_start ({self.sigma_start})")
        if self.sigma_decay < 0:
            raise ConfigError(f"ppo.sigma_decay must be >= 0, got {self.sigma_decay}")
        _require_choice("ppo.collector", self.collector, COLLECTORS)
        if self.ray_address and self.collector != "ray":
            raise ConfigError(f"ppo.ray_address is set ({self.ray_address!r}) but ppo.collector is {self.collector!r}, not ray")
        if self.sigma_decay_unit not in SIGMA_DECAY_UNITS:
            raise ConfigError(
                f"ppo.sigma_decay_unit must be one of {list(SIGMA_DECAY_UNITS)}, got {self.sigma_decay_unit!r}"
            )
        if self.frames_per_batch % self.num_workers:
            raise ConfigError(
                f"ppo.frames_per_batch ({self.frames_per_batch}) must be a multiple of ppo.num_workers ({self.num_workers})"
            )
        if self.frames_per_batch % self.minibatch_size:
            raise ConfigError(
                f"ppo.frames_per_batch ({self.frames_per_batch}) must be a multiple of ppo.minibatch_size "
                f"({self.minibatch_size})"
            )
        if len(self.nav_scale) != 5 or any(s <= 0 for s in self.nav_scale):
            raise ConfigError(f"ppo.nav_scale must be 5 positive numbers, got {self.nav_scale}")
        if len(self.nav_center) != 5 or not all(math.isfinite(c) for c in self.nav_center):
            raise ConfigError(f"ppo.nav_center must be 5 finite numbers, got {self.nav_center}")
        if not self.actor_hidden or not self.critic_hidden or min(self.actor_hidden + self.critic_hidden) <= 0:
            raise ConfigError("ppo.actor_hidden and ppo.critic_hidden must be non-empty lists of positive widths")


@dataclass
class ExportConfig:
    """torch → ONNX fp32 of the encoder (mean path) and the actor (state building + action mean)."""

    opset: int
    """ONNX opset."""
    parity_frames: int
    """Real frames from collect used for the torch-vs-ONNX parity check."""
    parity_atol: float
    """Largest allowed |torch − onnxruntime| on any output."""

    PREFIX: ClassVar[str] = "export"
    POSITIVE: ClassVar[tuple[str, ...]] = ("opset", "parity_frames", "parity_atol")

    def check(self) -> None:
        """ConfigError naming the key of a value that is not > 0."""
        _require_positive(self)


@dataclass
class DatasetConfig:
    """The fp32 agent's evaluation episodes on the host (thesis Table 5.6) and their frames."""

    episodes: int
    """Episodes, each from the route's start."""
    sigma: float
    """Exploration std of the sampled action (the thesis's evaluation σ)."""
    seed: int
    """Seed of the environment and of the sampling noise (recorded in the dataset)."""
    sets: dict[str, TrackSetConfig]
    """The evaluation sets, by name, in report order: ``episodes`` episodes each, episode k on seed
    ``seed + k``, on the set's k-th track (cycling), with traffic drawn in its range from that seed. No
    sets: one set, ``default``, on ``env.track`` with ``env.other_vehicles``."""

    PREFIX: ClassVar[str] = "dataset"
    POSITIVE: ClassVar[tuple[str, ...]] = ("episodes", "sigma")

    def check(self) -> None:
        """ConfigError naming the key of a value that is not > 0 or of a bad or empty set."""
        _require_positive(self)
        for name, track_set in self.sets.items():
            if not name.isidentifier():
                raise ConfigError(f"dataset.sets: a set's name is an identifier (letters, digits, _), got {name!r}")
            track_set.check_as(f"dataset.sets.{name}")
            if not track_set.specs():
                raise ConfigError(f"dataset.sets.{name} has no track: list some or generate some")


QUANTIZE_COSTS = ("pi4_estimated", "none")


@dataclass
class QuantizeConfig:
    """Post-training quantization with onnxruntime's tooling."""

    calibration_frames: int
    """Frames from collect (never the evaluation dataset) that calibrate INT8 activations."""
    calibration_episodes: int
    """Episodes the fp32 bundle drives whose frames calibrate INT8 activations too (0: collect's only)."""
    calibration_episode_frames: int
    """Frames, evenly spaced over those episodes, added to the calibration set."""
    per_channel: bool
    """Per-channel weight scales (QDQ)."""
    calibrate_method: str
    """MinMax, Entropy or Percentile."""
    seed: int
    """Seed of the calibration frame choice."""
    float_output_layer: list[str]
    """Models (encoder, actor) whose last Gemm/MatMul layer always stays float in the INT8 graph."""
    bias_correction: bool
    """Empirical bias correction of the actor's float output layer on the calibration frames (needs
    actor in float_output_layer)."""
    rmse_budget: float
    """The INT8 bundle's action-mean RMSE against fp32 that the mixed-precision search must meet on the
    search frames; at most gates.int8_rmse_max, with room for the evaluation dataset's own spread."""
    max_float_layers: int
    """The most layers the search may keep float beyond float_output_layer; past it the stage fails."""
    search_episodes: int
    """Episodes the fp32 bundle drives to give the search frames."""
    search_frames: int
    """Frames, evenly spaced over those episodes, that every candidate bundle is measured on."""
    drive_seed: int
    """The calibration episodes drive seeds drive_seed, drive_seed + 1, ..., the search episodes the next
    ones: never one of the evaluation dataset's."""
    cost: str
    """What the search weighs besides the RMSE: ``pi4_estimated`` (each candidate bundle's estimated
    Raspberry Pi 4 time per inference under the pi4_timing stage's model; INT8 stays only where it pays)
    or ``none`` (the fewest float layers that meet the budget, whatever they cost)."""
    min_saving: float
    """With cost pi4_estimated: a move to float is kept when it lowers the bundle's estimate by more than
    this share of it (a margin over the estimate's last digits, and over changes too small to matter)."""

    PREFIX: ClassVar[str] = "quantize"
    POSITIVE: ClassVar[tuple[str, ...]] = (
        "calibration_frames", "rmse_budget", "search_episodes", "search_frames", "calibration_episode_frames",
    )

    def check(self) -> None:
        """ConfigError naming the key of a value out of range: a count or budget that is not > 0, float
        output layers other than encoder and actor, bias correction without the actor's float output
        layer, negative counts or an unknown calibration method."""
        _require_positive(self)
        if not set(self.float_output_layer) <= {"encoder", "actor"}:
            raise ConfigError(f"quantize.float_output_layer may name encoder and actor only, got {self.float_output_layer}")
        if self.bias_correction and "actor" not in self.float_output_layer:
            raise ConfigError(
                "quantize.bias_correction corrects the actor's float output layer: add actor to quantize.float_output_layer"
            )
        if self.max_float_layers < 0:
            raise ConfigError(f"quantize.max_float_layers must be >= 0, got {self.max_float_layers}")
        if self.calibration_episodes < 0:
            raise ConfigError(f"quantize.calibration_episodes must be >= 0, got {self.calibration_episodes}")
        _require_choice("quantize.calibrate_method", self.calibrate_method, ("MinMax", "Entropy", "Percentile"))
        _require_choice("quantize.cost", self.cost, QUANTIZE_COSTS)
        if not 0 <= self.min_saving < 1:
            raise ConfigError(f"quantize.min_saving must be in [0, 1), got {self.min_saving}")


@dataclass
class EdgeConfig:
    """The edge node: the emulated Pi (arm64 root filesystem under qemu-user) or a real Pi."""

    runtime: str
    """rootfs (chroot via binfmt_misc), proot (rootless fallback), container (the arm64 edge image under
    qemu), host (no emulation) or remote (a real Pi)."""
    host: str
    """Edge host for runtime=remote (the emulator and host runtimes listen on 127.0.0.1)."""
    port: int
    """TCP port; 0 picks a free one."""
    qemu_cpu: str
    """CPU model qemu emulates (the Pi 4's Cortex-A72)."""
    debian_suite: str
    """Debian release of the emulated Pi's root filesystem."""
    connect_timeout_s: float
    """How long the client waits for the edge node to accept (and to start, when we start it)."""
    reply_timeout_s: float
    """How long the client waits for one reply before declaring the edge node dead."""
    threads: int
    """onnxruntime intra-op threads on the edge."""
    latency_repeats: int
    """Timed passes per precision in edge_eval; latencies are reported as medians over them."""
    latency_frames: int
    """Frames (evenly spaced) the timed passes cover; 0 = the whole dataset. RMSE always covers it all."""
    container_engine: str
    """runtime=container: podman or docker."""
    image: str
    """runtime=container: the edge image to run; empty = build docker/edge.Dockerfile from this checkout."""
    key_file: str
    """The PIL link's shared key (``edge.auth``): empty = the pipeline's own,
    ``${EDGEDRIVE_CACHE:-~/.cache/edgedrive}/keys/pil.key``, created (mode 0600) when missing; for
    runtime=remote the key file the Pi's edge server was started with (required). The path may be
    logged, the key never."""

    PREFIX: ClassVar[str] = "edge"
    POSITIVE: ClassVar[tuple[str, ...]] = ("connect_timeout_s", "reply_timeout_s", "threads", "latency_repeats")

    def check(self) -> None:
        """ConfigError naming the key of a value out of range: a timeout or count that is not > 0, a
        negative frame count, an unknown runtime or container engine or a TCP port outside [0, 65535]."""
        _require_positive(self)
        if self.latency_frames < 0:
            raise ConfigError(f"edge.latency_frames must be >= 0, got {self.latency_frames}")
        _require_choice("edge.runtime", self.runtime, EDGE_RUNTIMES)
        _require_choice("edge.container_engine", self.container_engine, ("podman", "docker"))
        if not 0 <= self.port < 65536:
            raise ConfigError(f"edge.port must lie in [0, 65535], got {self.port}")


@dataclass
class PilConfig:
    """The processor-in-the-loop closed loop."""

    precision: str
    """fp32, fp16 or int8: which models the edge node runs."""
    mode: str
    """lockstep (wait for every action) or realtime (tick at realtime_hz; only an answer within its own
    tick is applied, the last one is held when late, the safe action after safe_after_ms)."""
    episodes: int
    """Closed-loop episodes, each from the route's start."""
    deterministic: bool
    """Edge returns the action mean instead of sampling with sigma."""
    sigma: float
    """Exploration std the edge samples with."""
    seed: int
    """Seed of the environment and of the edge's sampling."""
    realtime_hz: float
    """Policy rate of realtime mode (the deadline per step is 1/realtime_hz)."""
    realtime_episodes: int
    """Episodes per rate of the pil_realtime stage (the first ones of the dataset's seeds)."""
    realtime_rates_hz: list[float]
    """Wall-clock tick rates of the pil_realtime stage. The env's policy_frequency is the simulated rate:
    ticking faster than it runs the simulated world faster than the wall clock (a tighter deadline)."""
    safe_after_ms: float
    """Real-time mode: after this long (wall clock) without a fresh answer the car applies the safe action
    (full brake, steering straight) until one arrives."""
    abort_after_s: float
    """Real-time mode: after this long without any answer the edge is lost: the episode fails (edge_lost)."""
    stall_rate_hz: float
    """pil_realtime's stall trial: the tick rate of its one episode."""
    stall_after_s: float
    """Stall trial: the edge process is frozen (SIGSTOP) this long into the episode..."""
    stall_s: float
    """...for this long (then SIGCONT); 0 disables the trial. Must be shorter than abort_after_s."""

    PREFIX: ClassVar[str] = "pil"
    POSITIVE: ClassVar[tuple[str, ...]] = ("episodes", "sigma", "realtime_hz")

    def check(self) -> None:
        """ConfigError naming the key of a value out of range: a count, std or rate that is not > 0, an
        unknown precision or mode, the fail-safe and stall-trial timings and the pil_realtime rates."""
        _require_positive(self)
        _require_choice("pil.precision", self.precision, PRECISIONS)
        _require_choice("pil.mode", self.mode, ("lockstep", "realtime"))
        if not (math.isfinite(self.safe_after_ms) and self.safe_after_ms > 0):
            raise ConfigError(f"pil.safe_after_ms must be a finite number > 0, got {self.safe_after_ms!r}")
        if not (math.isfinite(self.abort_after_s) and self.abort_after_s * 1e3 > self.safe_after_ms):
            raise ConfigError(f"pil.abort_after_s ({self.abort_after_s!r}) must be finite and longer than "
                              f"pil.safe_after_ms ({self.safe_after_ms} ms)")
        if not (math.isfinite(self.stall_rate_hz) and self.stall_rate_hz > 0):
            raise ConfigError(f"pil.stall_rate_hz must be a finite number > 0, got {self.stall_rate_hz!r}")
        if not (math.isfinite(self.stall_after_s) and self.stall_after_s >= 0):
            raise ConfigError(f"pil.stall_after_s must be a finite number >= 0, got {self.stall_after_s!r}")
        if not (math.isfinite(self.stall_s) and 0 <= self.stall_s < self.abort_after_s):
            raise ConfigError(f"pil.stall_s must lie in [0, pil.abort_after_s = {self.abort_after_s}) (the trial "
                              f"tests the safe action, not the abort), got {self.stall_s!r}")
        rates = self.realtime_rates_hz
        if not rates or not all(math.isfinite(r) and r > 0 for r in rates) or len(set(rates)) != len(rates):
            raise ConfigError(f"pil.realtime_rates_hz must be distinct rates > 0, got {rates}")


@dataclass
class GatesConfig:
    """Thresholds a model version must meet; each value's margin is explained in conf/gates/*.yaml.
    Every gate reads a figure the host's load cannot move (RMSE, distance, the timing model's estimates);
    no gate reads a wall time: emulated and loopback milliseconds are recorded beside them."""

    int8_rmse_max: float
    """INT8 action-mean RMSE against fp32 over the evaluation dataset."""
    rmse_vs_champion_max_increase: float
    """The candidate's INT8 RMSE may exceed the champion's by at most this much."""
    cycles_vs_champion_margin: float
    """The candidate's INT8 estimated Cortex-A72 cycles per frame (encoder + actor, the timing model's) may
    exceed the champion's by at most this fraction."""
    policy_period_ms: float
    """The policy's period (200 ms at 5 Hz): the real-time budget of one PIL step."""
    realtime_margin: float
    """The pessimistic estimated Pi 4 step (inference + the Pi's side of the link + the network model)
    must fit policy_period_ms x (1 - realtime_margin)."""
    distance_ratio_min: float
    """PIL distance / host distance."""
    distance_ratio_vs_champion_max_drop: float
    """The candidate's distance ratio may fall below the champion's by at most this much."""
    runs: int
    """Repeated measurements behind every gated figure (>= 3): episodes behind a median, frames behind an
    estimate."""

    PREFIX: ClassVar[str] = "gates"
    POSITIVE: ClassVar[tuple[str, ...]] = ("int8_rmse_max", "policy_period_ms", "distance_ratio_min")

    def check(self) -> None:
        """ConfigError naming the key of a threshold that is not > 0, a negative champion margin, a
        real-time margin outside [0, 1) or fewer than 3 runs."""
        _require_positive(self)
        for key in ("rmse_vs_champion_max_increase", "cycles_vs_champion_margin", "distance_ratio_vs_champion_max_drop"):
            if not getattr(self, key) >= 0:
                raise ConfigError(f"gates.{key} must be >= 0, got {getattr(self, key)}")
        if not 0 <= self.realtime_margin < 1:
            raise ConfigError(f"gates.realtime_margin must lie in [0, 1), got {self.realtime_margin}")
        if self.runs < 3:
            raise ConfigError(f"gates.runs must be >= 3 (a median needs a spread), got {self.runs}")


@dataclass
class SeedsConfig:
    """The training-seed study (``seeds/dvc.yaml``, not part of the main ``dvc repro``)."""

    extra: list[int]
    """PPO seeds trained and evaluated besides ``ppo.seed`` (the main pipeline's, evaluated by
    generate_dataset); the table covers ``ppo.seed`` + these."""

    def check(self) -> None:
        """No rule of its own: the seeds must differ from ``ppo.seed``, so Config.check checks them."""


@dataclass
class TrackingConfig:
    """MLflow. MLFLOW_TRACKING_URI in the environment overrides tracking_uri."""

    tracking_uri: str
    """Embedded default: a local SQLite store."""
    experiment: str
    """MLflow experiment name."""

    def check(self) -> None:
        """No rule beyond the types."""


@dataclass
class PathsConfig:
    """Where the stages read and write (dvc.yaml uses the same keys)."""

    frames: str
    vae: str
    policy: str
    ppo_checkpoint: str
    metrics: str
    plots: str
    reports: str
    onnx: str
    dataset: str
    seeds: str
    """The seed study's runs: per seed, <seeds>/<seed>/{model,checkpoints,metrics,plots,reports} (seeds/dvc.yaml is its pipeline)."""
    timing_model: str
    """The Pi 4 timing model the pi4_timing stage fitted: a property of the Pi, read by every edge_count
    (the seed study's too, whose metrics live elsewhere)."""

    def check(self) -> None:
        """No rule beyond the types."""


@dataclass
class Config:
    """The whole composed configuration (params.yaml)."""

    env: EnvConfig
    collect: CollectConfig
    vae: VaeConfig
    ppo: PpoConfig
    export: ExportConfig
    dataset: DatasetConfig
    quantize: QuantizeConfig
    edge: EdgeConfig
    pil: PilConfig
    edge_cost: EdgeCostConfig
    gates: GatesConfig
    seeds: SeedsConfig
    tracking: TrackingConfig
    paths: PathsConfig
    experiment_name: str
    """Which preset composed this config."""

    def check(self) -> None:
        """ConfigError naming the key of a value out of range: every group's own rules, then the rules
        that relate several groups (the quantization budget and the INT8 gate, the seeds quantize drives
        and the evaluation's, the PIL episodes and the dataset's, the seed study and ppo.seed)."""
        for group in (self.env, self.collect, self.vae, self.ppo, self.export, self.dataset, self.quantize,
                      self.edge, self.pil, self.edge_cost, self.gates, self.seeds, self.tracking, self.paths):
            group.check()
        q = self.quantize
        if q.rmse_budget > self.gates.int8_rmse_max:
            raise ConfigError(f"quantize.rmse_budget ({q.rmse_budget}) must not exceed gates.int8_rmse_max ({self.gates.int8_rmse_max})")
        evaluation = range(self.dataset.seed, self.dataset.seed + self.dataset.episodes)
        driven = range(q.drive_seed, q.drive_seed + q.calibration_episodes + q.search_episodes)
        if set(evaluation) & set(driven) or self.pil.seed in driven:
            raise ConfigError(
                f"quantize.drive_seed: the calibration and search episodes' seeds {driven.start}..{driven.stop - 1} overlap "
                f"the evaluation dataset's {evaluation.start}..{evaluation.stop - 1} (or pil.seed): quantize must not see them"
            )
        trained = self.env.train_set.generated_seeds()
        for name, track_set in self.dataset.sets.items():
            seen = sorted(trained & track_set.generated_seeds())
            if seen:
                raise ConfigError(
                    f"dataset.sets.{name}: generated track(s) {', '.join(map(str, seen[:5]))} are in env.train_set too; "
                    "an evaluation set's generated tracks must be ones the agent never trained on"
                )
        evaluation_episodes = self.dataset.episodes * max(len(self.dataset.sets), 1)
        if self.pil.episodes > evaluation_episodes:
            raise ConfigError(
                f"pil.episodes ({self.pil.episodes}) must be <= the evaluation episodes ({evaluation_episodes}: "
                "dataset.episodes per set): each PIL episode is compared with the host episode it repeats"
            )
        if not 1 <= self.pil.realtime_episodes <= self.dataset.episodes:
            raise ConfigError(
                f"pil.realtime_episodes must lie in [1, dataset.episodes = {self.dataset.episodes}], got {self.pil.realtime_episodes}"
            )
        seeds = self.seeds.extra
        if not seeds or len(set(seeds)) != len(seeds) or self.ppo.seed in seeds or min(seeds) < 0:
            raise ConfigError(
                f"seeds.extra must be distinct non-negative seeds other than ppo.seed ({self.ppo.seed}), got {seeds}"
            )


def validate(cfg: Config) -> Config:
    """Check ranges and relations the types cannot express (``cfg.check()``); raise ConfigError naming
    the key; return ``cfg``."""
    cfg.check()
    return cfg


def from_dict(data: dict[str, Any]) -> Config:
    """Build a validated Config from a plain mapping (unknown keys and wrong types are errors)."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.create(data))
        cfg = OmegaConf.to_object(merged)
    except OmegaConfBaseException as exc:  # names the full key, e.g. "full_key: ppo.lr"
        raise ConfigError(f"invalid configuration: {exc}") from None
    assert isinstance(cfg, Config)
    return validate(cfg)


def load(path: str | Path = "params.yaml") -> Config:
    """Read and validate params.yaml (or any composed config file)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    with path.open() as fh:
        data = yaml.safe_load(fh) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return from_dict(data)


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Flat ``a.b.c -> value`` view of a config, for MLflow params."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    out: dict[str, Any] = {}
    for key, value in obj.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out
