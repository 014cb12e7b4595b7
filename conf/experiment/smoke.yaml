# @package _global_
# Every stage for real, on tiny sizes: finishes in seconds to a minute. Tests compose this.
defaults:
  - override /gates: smoke

experiment_name: smoke
env:
  max_steps: 200
  # training on two generated tracks (not the loop): the distribution path, small
  train_set: {tracks: [], generated: 2, generated_seed: 1000, other_vehicles_min: 0, other_vehicles_max: 3}
collect:
  frames: 300
  shard_size: 100
vae:
  epochs: 2
  # narrow widths keep the emulated-Pi stages (fp32 runs in software float there) to seconds
  channels: [8, 16, 32, 64]
  hidden: 128
  batch_size: 32
  grid_images: 4
ppo:
  total_frames: 512
  frames_per_batch: 256
  minibatch_size: 64
  ppo_epochs: 2
  actor_hidden: [64, 64]
  critic_hidden: [64, 64]
  checkpoint_every_iterations: 1
  eval_episodes: 1
  select_every_iterations: 1
  select_episodes: 1
  select_finalists: 2
  select_final_episodes: 1
export:
  parity_frames: 16
dataset:
  episodes: 3
quantize:
  calibration_frames: 64
  calibration_episodes: 1
  calibration_episode_frames: 64
  search_episodes: 2
  search_frames: 64
  # no cost descent here: its timed guests would add about a minute to every smoke pipeline run (the
  # tests' build, the seed study, the CI job's worse candidate); tests/test_mixed_precision.py runs the
  # stage with it (quantize.cost pi4_estimated, the default) on a small bundle of its own
  cost: none
pil:
  episodes: 3  # gates.runs medians need 3 runs
  realtime_episodes: 1
  realtime_rates_hz: [50.0, 200.0]  # seconds, not minutes, of wall clock per episode
  # the stall trial in seconds: at 5 Hz (answers arrive in time) the smoke agent's episodes last a few
  # seconds; the edge freezes for 0.5 s after 1 s
  stall_after_s: 1.0
  stall_s: 0.5
edge:
  latency_frames: 8
seeds:
  extra: [1]  # one extra tiny training: the seed study's DAG in seconds
edge_cost:
  timing_frames: 4
  model:
    free: [core_scale]  # one fit case in the smoke set: one free parameter, the rest at their priors
    sensitivity_splits: 0
  validation:
    cases: [ncnn/shufflenet_v2, ncnn/shufflenet, ncnn/squeezenet_int8, ncnn/mobilenet_v3]
    runs: 1
  link:
    frames: 4
