# The pipeline DAG. Paths come from params.yaml (`paths:`), the one place they are set.
# `dvc repro` uses the committed params.yaml; `dvc exp run -S key=value` composes conf/ with Hydra first.
stages:
  collect:
    cmd: python pipeline/collect.py
    deps:
      - pipeline/collect.py
      - src/edgedrive/collect.py
      - src/edgedrive/shards.py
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
      - src/edgedrive/vae.py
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
      - src/edgedrive/ppo.py
      - src/edgedrive/agent.py
      - src/edgedrive/rl_math.py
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
