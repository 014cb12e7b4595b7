# The training-seed study (issue 4), apart from the main DAG so that `dvc repro` stays the one-seed
# pipeline: `dvc repro seeds/dvc.yaml` trains the seeds.extra PPO seeds on the main pipeline's VAE (it
# runs the main stages it needs first), evaluates each like generate_dataset, and tabulates them with
# ppo.seed's generate_dataset result. Every stage runs from the repository root (wdir: ..).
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
        - src/edgedrive/seeds.py
        - src/edgedrive/ppo.py
        - src/edgedrive/agent.py
        - src/edgedrive/rl_math.py
        - src/edgedrive/state_env.py
        - src/edgedrive/export.py
        - src/edgedrive/dataset.py
        - src/edgedrive/episodes.py
        - src/edgedrive/sim
        - ${paths.vae}
        - ${paths.frames}
      params:
        - env
        - ppo
        - export
        - dataset
      outs:
        - ${paths.seeds}/${item}/model
      metrics:
        - ${paths.seeds}/${item}/metrics/eval.json:
            cache: false
        - ${paths.seeds}/${item}/metrics/train_ppo.json:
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

  seeds_table:
    wdir: ..
    cmd: python pipeline/seeds_table.py
    deps:
      - pipeline/seeds_table.py
      - src/edgedrive/seeds.py
      - ${paths.metrics}/generate_dataset.json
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
