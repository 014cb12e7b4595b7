{frames: data/frames, vae: models/vae.pt, policy: models/policy.pt, ppo_checkpoint: checkpoints/ppo,
  metrics: metrics, plots: plots, reports: reports}
