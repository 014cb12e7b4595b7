# The training-seed study, apart from the main DAG so that `dvc repro` stays the one-seed pipeline:
# `dvc repro seeds/dvc.yaml` trains the seeds.extra PPO seeds on the main pipeline's VAE (it runs the
# main stages it needs first), then runs the main pipeline's generate_dataset, quantize, edge_eval, pil
# and gates on each seed's files (nothing registered), and tabulates every seed with ppo.seed's main
# pipeline results. Every stage runs from the repository root (wdir: ..); each stage's deps are those of
# the main stage it repeats.
vars:
  - ../params.yaml

stages:
  train_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/train_seed.py ${item}
      deps:
        - pipeline/train_seed.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - ${paths.vae}
        - ${paths.frames}
      params:
        - env
        - ppo
        - export
      outs:
        - ${paths.seeds}/${item}/model/policy.pt
        - ${paths.seeds}/${item}/model/onnx/fp32
      metrics:
        - ${paths.seeds}/${item}/metrics/train_ppo.json:
            cache: false
        - ${paths.seeds}/${item}/metrics/export.json:
            cache: false
      plots:
        - ${paths.seeds}/${item}/plots/train_ppo/iterations.csv:
            cache: false
        - ${paths.seeds}/${item}/plots/train_ppo/selection.csv:
            cache: false
        - ${paths.seeds}/${item}/plots/train_ppo/finals.csv:
            cache: false
        - ${paths.seeds}/${item}/reports/ppo_learning_curves.png:
            cache: false

  generate_dataset_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/seed_stage.py generate_dataset ${item}
      deps:
        - pipeline/seed_stage.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - src/edgedrive/deploy/dataset.py
        - src/edgedrive/edge
        - ${paths.seeds}/${item}/model/onnx/fp32
      params:
        - env
        - dataset
      outs:
        - ${paths.seeds}/${item}/data/eval
      metrics:
        - ${paths.seeds}/${item}/metrics/generate_dataset.json:
            cache: false

  quantize_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/seed_stage.py quantize ${item}
      deps:
        - pipeline/seed_stage.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - src/edgedrive/deploy
        - src/edgedrive/edge
        - src/edgedrive/pi
        - src/edgedrive/evaluate/quantize_stage.py
        - docker/edge-requirements.txt
        - ${paths.seeds}/${item}/model/onnx/fp32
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
        - ${paths.seeds}/${item}/model/onnx/fp16
        - ${paths.seeds}/${item}/model/onnx/int8
        - ${paths.seeds}/${item}/reports/quantize.md:
            cache: false
      metrics:
        - ${paths.seeds}/${item}/metrics/quantize.json:
            cache: false

  edge_eval_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/seed_stage.py edge_eval ${item}
      deps:
        - pipeline/seed_stage.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - src/edgedrive/evaluate/edge_eval.py
        - src/edgedrive/deploy/dataset.py
        - src/edgedrive/pi/emulator.py
        - src/edgedrive/pi/lifetime.py
        - src/edgedrive/pi/rootfs.py
        - src/edgedrive/pi/runtimes.py
        - src/edgedrive/pi/containers.py
        - src/edgedrive/edge
        - docker/edge-requirements.txt
        - ${paths.seeds}/${item}/model/onnx/fp32
        - ${paths.seeds}/${item}/model/onnx/fp16
        - ${paths.seeds}/${item}/model/onnx/int8
        - ${paths.seeds}/${item}/data/eval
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
        - ${paths.seeds}/${item}/metrics/edge_eval.json:
            cache: false

  edge_count_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/edge_count_seed.py ${item}
      deps:
        - pipeline/edge_count_seed.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - src/edgedrive/evaluate/edge_count.py
        - src/edgedrive/pi
        - src/edgedrive/deploy/dataset.py
        - src/edgedrive/edge
        - docker/edge-requirements.txt
        - ${paths.seeds}/${item}/model/onnx/fp32
        - ${paths.seeds}/${item}/model/onnx/fp16
        - ${paths.seeds}/${item}/model/onnx/int8
        - ${paths.seeds}/${item}/data/eval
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
        - ${paths.seeds}/${item}/metrics/edge_count.json:
            cache: false

  pil_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/seed_stage.py pil ${item}
      deps:
        - pipeline/seed_stage.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - src/edgedrive/deploy/dataset.py
        - src/edgedrive/evaluate/pil.py
        - src/edgedrive/evaluate/pil_client.py
        - src/edgedrive/evaluate/edge_node.py
        - src/edgedrive/pi/emulator.py
        - src/edgedrive/pi/lifetime.py
        - src/edgedrive/pi/rootfs.py
        - src/edgedrive/pi/runtimes.py
        - src/edgedrive/pi/containers.py
        - docker/edge-requirements.txt
        - src/edgedrive/edge
        - ${paths.seeds}/${item}/model/onnx/fp32
        - ${paths.seeds}/${item}/model/onnx/fp16
        - ${paths.seeds}/${item}/model/onnx/int8
        - ${paths.seeds}/${item}/data/eval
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
        - ${paths.seeds}/${item}/metrics/pil.json:
            cache: false

  gate_seed:
    foreach: ${seeds.extra}
    do:
      wdir: ..
      cmd: python pipeline/seed_stage.py gate ${item}
      deps:
        - pipeline/seed_stage.py
        - src/edgedrive/__init__.py
        - src/edgedrive/core
        - src/edgedrive/studies/seeds.py
        - src/edgedrive/train
        - src/edgedrive/sim
        - src/edgedrive/deploy/export.py
        - src/edgedrive/deploy/bundle.py
        - src/edgedrive/evaluate/gates.py
        - src/edgedrive/evaluate/gate_stage.py
        - src/edgedrive/evaluate/figures.py
        - src/edgedrive/evaluate/registry.py
        - src/edgedrive/evaluate/policy_pyfunc.py
        - src/edgedrive/deploy/bundle_signing.py
        - src/edgedrive/edge
        - ${paths.seeds}/${item}/metrics/edge_eval.json
        - ${paths.seeds}/${item}/metrics/edge_count.json
        - ${paths.seeds}/${item}/metrics/pil.json
        - ${paths.seeds}/${item}/metrics/generate_dataset.json
      params:
        - gates
      outs:
        - ${paths.seeds}/${item}/reports/gate.md:
            cache: false
      metrics:
        - ${paths.seeds}/${item}/metrics/gate.json:
            cache: false

  seeds_table:
    wdir: ..
    cmd: python pipeline/seeds_table.py
    deps:
      - pipeline/seeds_table.py
      - src/edgedrive/__init__.py
      - src/edgedrive/core
      - src/edgedrive/studies/seeds.py
      - src/edgedrive/train
      - src/edgedrive/sim
      - src/edgedrive/deploy/export.py
      - src/edgedrive/deploy/bundle.py
      - ${paths.metrics}/generate_dataset.json
      - ${paths.metrics}/quantize.json
      - ${paths.metrics}/edge_eval.json
      - ${paths.metrics}/edge_count.json
      - ${paths.metrics}/pil.json
      - ${paths.metrics}/gate.json
      - ${paths.plots}/train_ppo/iterations.csv
      - ${paths.seeds}
    params:
      - ppo.seed
      - seeds
    outs:
      - ${paths.reports}/seeds.md:
          cache: false
    metrics:
      - ${paths.metrics}/seeds.json:
          cache: false
    plots:
      - ${paths.reports}/seeds_learning_curves.png:
          cache: false
