env:
  simulation_frequency: 15
  policy_frequency: 5
  route_length_m: 500.0
  checkpoint_every_m: 100.0
  route_lane: 0
  start_longitudinal_m: 5.0
  initial_speed_kmh: 22.0
  min_speed_kmh: 15.0
  target_speed_kmh: 25.0
  max_speed_kmh: 35.0
  max_lane_offset_m: 3.0
  max_heading_error_deg: 20.0
  speed_grace_steps: 10
  max_steps: 1500
  failure_penalty: -10.0
  other_vehicles: 3
  traffic_min_speed_kmh: 18.0
  traffic_max_speed_kmh: 30.0
  spawn_clearance_m: 25.0
  restart_from_checkpoint: true
  track: racetrack
  train_set:
    tracks:
    - racetrack
    generated: 16
    generated_seed: 1000
    other_vehicles_min: 1
    other_vehicles_max: 6
  image:
    width: 160
    height: 80
    pixels_per_m: 2.0
    ego_column: 48
  generator:
    curves_min: 4
    curves_max: 8
    right_curves_max: 2
    curve_min_deg: 30.0
    curve_max_deg: 180.0
    radius_min_m: 15.0
    radius_max_m: 40.0
    straight_min_m: 10.0
    straight_max_m: 60.0
    lane_width_m: 5.0
    lanes: 2
collect:
  frames: 12000
  shard_size: 1000
  seed: 0
  offset_amplitude_m: 2.0
  speed_low_kmh: 12.0
  speed_high_kmh: 38.0
  random_action_prob: 0.05
  steer_noise: 0.15
vae:
  latent_dim: 95
  epochs: 20
  batch_size: 64
  lr: 0.0001
  kl_weight: 1.0
  val_fraction: 0.1
  seed: 0
  num_threads: 2
  grid_images: 8
  channels:
  - 16
  - 32
  - 64
  - 128
  hidden: 512
  class_weight_power: 0.5
ppo:
  total_frames: 320000
  frames_per_batch: 2048
  num_workers: 2
  collector: multiprocess
  ray_address: ''
  ppo_epochs: 4
  minibatch_size: 256
  lr: 0.0001
  lr_final_fraction: 0.1
  gamma: 0.99
  lmbda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.001
  critic_coef: 0.5
  max_grad_norm: 0.5
  sigma_start: 0.4
  sigma_decay: 0.05
  sigma_decay_every: 64000
  sigma_decay_unit: frames
  sigma_min: 0.2
  actor_hidden:
  - 500
  - 300
  - 100
  critic_hidden:
  - 500
  - 300
  - 100
  latent_clip: 5.0
  nav_center:
  - 6.25
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  nav_scale:
  - 0.7
  - 0.22
  - 0.34
  - 0.41
  - 0.094
  checkpoint_every_iterations: 5
  eval_episodes: 3
  eval_workers: 2
  select_every_iterations: 12
  select_episodes: 6
  select_finalists: 3
  select_final_episodes: 16
  seed: 0
export:
  opset: 17
  parity_frames: 64
  parity_atol: 1.0e-05
dataset:
  episodes: 10
  sigma: 0.2
  seed: 1234
  sets:
    loop:
      tracks:
      - racetrack
      generated: 0
      generated_seed: 0
      other_vehicles_min: 3
      other_vehicles_max: 3
    heldout:
      tracks: []
      generated: 10
      generated_seed: 900000
      other_vehicles_min: 3
      other_vehicles_max: 3
    dense:
      tracks:
      - racetrack
      generated: 0
      generated_seed: 0
      other_vehicles_min: 6
      other_vehicles_max: 6
quantize:
  calibration_frames: 512
  calibration_episodes: 2
  calibration_episode_frames: 512
  per_channel: true
  calibrate_method: Percentile
  seed: 0
  float_output_layer:
  - actor
  bias_correction: true
  rmse_budget: 0.004
  max_float_layers: 6
  search_episodes: 4
  search_frames: 1024
  drive_seed: 4000000
  cost: pi4_estimated
  min_saving: 0.01
edge:
  runtime: rootfs
  host: 127.0.0.1
  port: 0
  qemu_cpu: cortex-a72
  debian_suite: bookworm
  connect_timeout_s: 120.0
  reply_timeout_s: 30.0
  threads: 1
  latency_repeats: 3
  latency_frames: 100
  container_engine: podman
  image: ''
  key_file: ''
edge_cost:
  processes: 3
  frames: 20
  max_spread: 0.005
  timing_frames: 8
  pi4:
    clock_ghz: 1.5
    mcpu: cortex-a72
    mattr: +v8a,+neon,+crc,+crypto
    line_bytes: 64
    l1d:
      size_bytes: 32768
      ways: 2
    l1i:
      size_bytes: 49152
      ways: 3
    l2:
      size_bytes: 1048576
      ways: 16
    predictor_bits: 12
    mispredict_cycles: 15
  model:
    free:
    - core_scale
    - issue_cycles_per_insn
    - l2_hit_cycles
    - dram_ns_per_line
    bounds:
      core_scale:
      - 0.5
      - 4.0
      issue_cycles_per_insn:
      - 0.334
      - 1.0
      l2_hit_cycles:
      - 0.0
      - 40.0
      dram_ns_per_line:
      - 0.0
      - 200.0
    fixed:
      core_scale: 1.0
      issue_cycles_per_insn: 0.334
      l2_hit_cycles: 10.0
      dram_ns_per_line: 20.0
    coverage: 0.99
    iterations: 200
    fit_every: 4
    band_quantiles:
    - 0.1
    - 0.9
    sensitivity_splits: 40
  validation:
    published: data/pi4_published.yaml
    cases: []
    warmup: 1
    runs: 2
    workers: 2
    calibration_frames: 256
    seed: 0
  link:
    network: gigabit_ethernet
    networks:
      gigabit_ethernet:
        rtt_ms:
        - 0.1
        - 0.5
        mbps:
        - 940.0
        - 600.0
      wifi_5ghz:
        rtt_ms:
        - 1.5
        - 10.0
        mbps:
        - 200.0
        - 40.0
    frames: 8
pil:
  precision: int8
  mode: lockstep
  episodes: 10
  deterministic: false
  sigma: 0.2
  seed: 1234
  realtime_hz: 5.0
  realtime_episodes: 3
  realtime_rates_hz:
  - 5.0
  - 20.0
  - 50.0
  safe_after_ms: 400.0
  abort_after_s: 10.0
  stall_rate_hz: 5.0
  stall_after_s: 20.0
  stall_s: 2.0
gates:
  int8_rmse_max: 0.005
  rmse_vs_champion_max_increase: 0.001
  cycles_vs_champion_margin: 0.03
  policy_period_ms: 200.0
  realtime_margin: 0.5
  distance_ratio_min: 0.98
  distance_ratio_vs_champion_max_drop: 0.01
  runs: 3
seeds:
  extra:
  - 1
  - 2
tracking:
  tracking_uri: sqlite:///mlflow.db
  experiment: edgedrive
paths:
  frames: data/frames
  vae: models/vae.pt
  policy: models/policy.pt
  ppo_checkpoint: checkpoints/ppo
  metrics: metrics
  plots: plots
  reports: reports
  onnx: models/onnx
  dataset: data/eval
  seeds: seeds/runs
  timing_model: metrics/pi4_timing.json
experiment_name: default
