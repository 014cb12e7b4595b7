# The pipeline DAG. Paths come from params.yaml (`paths:`), the one place they are set.
# `dvc repro` uses the committed params.yaml; `dvc exp run -S key=value` composes conf/ with Hydra first.
stages:
  collect:
    cmd: python pipeline/collect.py
    deps:
      - pipeline/collect.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/train/collect.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/sim
    params:
      - env
      - collect
    outs:
      - ${paths.frames}
    metrics:
      - ${paths.metrics}/collect.json:
          cache: false

  train_vae:
    cmd: python pipeline/train_vae.py
    deps:
      - pipeline/train_vae.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/train/vae.py
      - src/edgedrive/train/class_weights.py
      - src/edgedrive/train/model_files.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/sim
      - ${paths.frames}
    params:
      - vae
      - env.image
    outs:
      - ${paths.vae}
      - ${paths.reports}/vae_reconstructions.png
    metrics:
      - ${paths.metrics}/train_vae.json:
          cache: false
    plots:
      - ${paths.plots}/train_vae/loss.csv:
          cache: false

  train_ppo:
    cmd: python pipeline/train_ppo.py
    deps:
      - pipeline/train_ppo.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/train
      - src/edgedrive/sim
      - ${paths.vae}
    params:
      - env
      - ppo
    outs:
      - ${paths.policy}
      - ${paths.reports}/ppo_learning_curves.png
    metrics:
      - ${paths.metrics}/train_ppo.json:
          cache: false
    plots:
      - ${paths.plots}/train_ppo/iterations.csv:
          cache: false
      - ${paths.plots}/train_ppo/selection.csv:
          cache: false
      - ${paths.plots}/train_ppo/finals.csv:
          cache: false

  export:
    cmd: python pipeline/export.py
    deps:
      - pipeline/export.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/train
      - src/edgedrive/sim
      - src/edgedrive/deploy/export.py
      - src/edgedrive/deploy/bundle.py
      - ${paths.vae}
      - ${paths.policy}
      - ${paths.frames}
    params:
      - export
    outs:
      - ${paths.onnx}/fp32
    metrics:
      - ${paths.metrics}/export.json:
          cache: false

  generate_dataset:
    cmd: python pipeline/generate_dataset.py
    deps:
      - pipeline/generate_dataset.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/sim
      - src/edgedrive/edge
      - ${paths.onnx}/fp32
    params:
      - env
      - dataset
    outs:
      - ${paths.dataset}
    metrics:
      - ${paths.metrics}/generate_dataset.json:
          cache: false

  media:
    cmd: python pipeline/media.py
    deps:
      - pipeline/media.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/media.py
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/train/vae.py
      - src/edgedrive/train/class_weights.py
      - src/edgedrive/train/model_files.py
      - src/edgedrive/sim
      - src/edgedrive/edge
      - ${paths.vae}
      - ${paths.onnx}/fp32
      - ${paths.dataset}
    params:
      - env
      - dataset
    outs:
      # in DVC's cache (and the stage's MLflow run), not in git: about 3.4 MB of animations a run
      - ${paths.reports}/media

  quantize:
    cmd: python pipeline/quantize.py
    deps:
      - pipeline/quantize.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/deploy
      - src/edgedrive/train
      - src/edgedrive/sim
      - src/edgedrive/edge
      - src/edgedrive/pi
      - src/edgedrive/evaluate/quantize_stage.py
      - docker/edge-requirements.txt
      - ${paths.onnx}/fp32
      - ${paths.frames}
      - ${paths.timing_model}
    params:
      - quantize
      - env
      - dataset.sigma
      - edge.qemu_cpu
      - edge.debian_suite
      - edge_cost.timing_frames
      - edge_cost.pi4
      - edge_cost.model
    outs:
      - ${paths.onnx}/fp16
      - ${paths.onnx}/int8
      - ${paths.reports}/quantize.md:
          cache: false
    metrics:
      - ${paths.metrics}/quantize.json:
          cache: false

  edge_eval:
    cmd: python pipeline/edge_eval.py
    deps:
      - pipeline/edge_eval.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/edge_eval.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/pi/emulator.py
      - src/edgedrive/pi/lifetime.py
      - src/edgedrive/pi/rootfs.py
      - src/edgedrive/pi/runtimes.py
      - src/edgedrive/pi/containers.py
      - src/edgedrive/edge
      - src/edgedrive/sim
      - docker/edge-requirements.txt
      - ${paths.onnx}/fp32
      - ${paths.onnx}/fp16
      - ${paths.onnx}/int8
      - ${paths.dataset}
    params:
      - edge.runtime
      - edge.host
      - edge.qemu_cpu
      - edge.debian_suite
      - edge.threads
      - edge.latency_repeats
      - edge.latency_frames
      - edge.container_engine
      - edge.image
    metrics:
      - ${paths.metrics}/edge_eval.json:
          cache: false

  pi4_timing:
    cmd: python pipeline/pi4_timing.py
    deps:
      - pipeline/pi4_timing.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/pi4_timing_stage.py
      - src/edgedrive/pi
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/deploy/export.py
      - src/edgedrive/deploy/quantize.py
      - src/edgedrive/deploy/mixed_precision.py
      - src/edgedrive/deploy/pixel_input.py
      - src/edgedrive/edge
      - src/edgedrive/train
      - src/edgedrive/sim
      - docker/edge-requirements.txt
      - data/pi4_published.yaml
      # the thesis-width reference bundles: the default config's groups with vae=thesis (thesis_reference.py)
      - conf/config.yaml
      - conf/experiment/default.yaml
      - conf/vae/thesis.yaml
      - conf/ppo
      - conf/env
      - conf/export
      - conf/quantize
      - conf/dataset
      - ${paths.frames}
    params:
      - edge.qemu_cpu
      - edge.debian_suite
      - edge_cost.pi4
      - edge_cost.model
      - edge_cost.validation
    outs:
      - ${paths.reports}/pi4_timing.md:
          cache: false
      - ${paths.plots}/pi4_timing/validation.png:
          cache: false
    metrics:
      - ${paths.timing_model}:
          cache: false
    plots:
      - ${paths.plots}/pi4_timing/validation.csv:
          cache: false
          x: measured_ms
          y: estimated_ms

  edge_count:
    cmd: python pipeline/edge_count.py
    deps:
      - pipeline/edge_count.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/edge_count.py
      - src/edgedrive/pi
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/edge
      - src/edgedrive/sim
      - docker/edge-requirements.txt
      - ${paths.onnx}/fp32
      - ${paths.onnx}/fp16
      - ${paths.onnx}/int8
      - ${paths.dataset}
      - ${paths.timing_model}
    params:
      - edge.qemu_cpu
      - edge.debian_suite
      - edge_cost.processes
      - edge_cost.frames
      - edge_cost.max_spread
      - edge_cost.timing_frames
      - edge_cost.pi4
      - edge_cost.model
      - edge_cost.link
    metrics:
      - ${paths.metrics}/edge_count.json:
          cache: false

  pil:
    cmd: python pipeline/pil.py
    deps:
      - pipeline/pil.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/pil.py
      - src/edgedrive/evaluate/pil_client.py
      - src/edgedrive/evaluate/edge_node.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/pi/emulator.py
      - src/edgedrive/pi/lifetime.py
      - src/edgedrive/pi/rootfs.py
      - src/edgedrive/pi/runtimes.py
      - src/edgedrive/pi/containers.py
      - docker/edge-requirements.txt
      - src/edgedrive/edge
      - src/edgedrive/sim
      - ${paths.onnx}/fp32
      - ${paths.onnx}/fp16
      - ${paths.onnx}/int8
      - ${paths.dataset}
    params:
      - env
      - edge.runtime
      - edge.host
      - edge.port
      - edge.qemu_cpu
      - edge.debian_suite
      - edge.connect_timeout_s
      - edge.reply_timeout_s
      - edge.threads
      - edge.container_engine
      - edge.image
      - edge.key_file
      - pil.precision
      - pil.mode
      - pil.episodes
      - pil.deterministic
      - pil.sigma
      - pil.seed
      - pil.realtime_hz
      - pil.safe_after_ms
      - pil.abort_after_s
      - dataset.seed
    metrics:
      - ${paths.metrics}/pil.json:
          cache: false

  pil_realtime:
    cmd: python pipeline/pil_realtime.py
    deps:
      - pipeline/pil_realtime.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/pil_realtime.py
      - src/edgedrive/evaluate/pil.py
      - src/edgedrive/evaluate/pil_client.py
      - src/edgedrive/evaluate/edge_node.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/deploy/dataset.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/pi/emulator.py
      - src/edgedrive/pi/lifetime.py
      - src/edgedrive/pi/rootfs.py
      - src/edgedrive/pi/runtimes.py
      - src/edgedrive/pi/containers.py
      - docker/edge-requirements.txt
      - src/edgedrive/edge
      - src/edgedrive/sim
      - ${paths.onnx}/fp32
      - ${paths.onnx}/fp16
      - ${paths.onnx}/int8
      - ${paths.dataset}
      - ${paths.metrics}/pil.json
    params:
      - env
      - edge.runtime
      - edge.host
      - edge.port
      - edge.qemu_cpu
      - edge.debian_suite
      - edge.connect_timeout_s
      - edge.reply_timeout_s
      - edge.threads
      - edge.container_engine
      - edge.image
      - edge.key_file
      - pil
      - dataset.seed
    outs:
      - ${paths.reports}/pil_realtime.md:
          cache: false
    metrics:
      - ${paths.metrics}/pil_realtime.json:
          cache: false

  gate:
    cmd: python pipeline/gate.py
    deps:
      - pipeline/gate.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/gates.py
      - src/edgedrive/evaluate/gate_stage.py
      - src/edgedrive/evaluate/figures.py
      - src/edgedrive/evaluate/registry.py
      - src/edgedrive/evaluate/policy_pyfunc.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/deploy/bundle_signing.py
      - src/edgedrive/train/shards.py
      - src/edgedrive/edge
      - ${paths.metrics}/edge_eval.json
      - ${paths.metrics}/edge_count.json
      - ${paths.metrics}/pil.json
      - ${paths.metrics}/generate_dataset.json
      - ${paths.onnx}/fp32
      - ${paths.onnx}/fp16
      - ${paths.onnx}/int8
    params:
      - gates
    outs:
      - ${paths.reports}/gate.md:
          cache: false
    metrics:
      - ${paths.metrics}/gate.json:
          cache: false

  report:
    cmd: python pipeline/report.py
    deps:
      - pipeline/report.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/evaluate/results.py
      - src/edgedrive/deploy/bundle.py
      - src/edgedrive/pi/pi4_estimate.py
      - src/edgedrive/pi/pi4_timing.py
      - src/edgedrive/pi/timing_validation.py
      - data/pi4_published.yaml
      - ${paths.timing_model}
      - ${paths.metrics}/train_vae.json
      - ${paths.metrics}/train_ppo.json
      - ${paths.metrics}/collect.json
      - ${paths.metrics}/quantize.json
      - ${paths.metrics}/generate_dataset.json
      - ${paths.metrics}/edge_eval.json
      - ${paths.metrics}/edge_count.json
      - ${paths.metrics}/pil.json
      - ${paths.metrics}/gate.json
      - ${paths.reports}/gate.md
      - ${paths.reports}/pil_realtime.md
    outs:
      - ${paths.reports}/results.md:
          cache: false

plots:
  - VAE loss per epoch:
      x: epoch
      y:
        ${paths.plots}/train_vae/loss.csv: [train_loss, val_loss]
  - PPO episode reward:
      x: episodes
      y:
        ${paths.plots}/train_ppo/iterations.csv: episode_reward
  - PPO distance:
      x: episodes
      y:
        ${paths.plots}/train_ppo/iterations.csv: episode_distance
  - PPO exploration sigma:
      x: episodes
      y:
        ${paths.plots}/train_ppo/iterations.csv: sigma
  - PPO selection rounds (mean reward of the fixed selection episodes):
      x: frames
      y:
        ${paths.plots}/train_ppo/selection.csv: reward
