# PPO on the frozen VAE's latents. Why each value is what it is (the runs behind them):
# docs/training-history.md, under this file's name.
# Environment frames to train on; the collector rounds up to whole batches of frames_per_batch.
total_frames: 320000
frames_per_batch: 2048
num_workers: 2
# multiprocess: worker processes on this machine; ray: TorchRL's RayCollector, num_workers remote
# collectors on the Ray cluster at ray_address (empty: a local Ray instance started for the run).
collector: multiprocess
ray_address: ""
ppo_epochs: 4
minibatch_size: 256
lr: 0.0001
# The learning rate decays linearly from lr to lr x this fraction over the run (as CleanRL's continuous
# PPO anneals).
lr_final_fraction: 0.1
gamma: 0.99
lmbda: 0.95
clip_epsilon: 0.2
entropy_coef: 0.001
critic_coef: 0.5
max_grad_norm: 0.5
sigma_start: 0.4
sigma_decay: 0.05
# The exploration σ (the Gaussian's std, not learned) starts at sigma_start and falls by sigma_decay every
# sigma_decay_every units of sigma_decay_unit (frames or episodes; the thesis stepped every 300
# episodes), down to sigma_min: the thesis's four steps, 0.4 -> 0.2.
sigma_decay_every: 64000
sigma_decay_unit: frames
sigma_min: 0.2
actor_hidden: [500, 300, 100]
critic_hidden: [500, 300, 100]
latent_clip: 5.0
# The nav features enter the state standardised, (nav - nav_center) / nav_scale, in their order: speed
# (m/s), throttle and steer last applied, lane offset (m), heading error (rad); the values are the
# spread an fp32 agent drove with on its evaluation episodes.
nav_center: [6.25, 0.0, 0.0, 0.0, 0.0]
nav_scale: [0.7, 0.22, 0.34, 0.41, 0.094]
checkpoint_every_iterations: 5
eval_episodes: 3
# Processes that drive the evaluation, selection and finals episodes (the collector's workers wait meanwhile).
eval_workers: 2
# Keep the best policy, not the last: every select_every_iterations iterations (0: keep the last policy)
# the policy drives select_episodes selection episodes (fixed seeds, disjoint from the final
# evaluation's and generate_dataset's), ranked by completed routes, then mean reward. A round screens;
# the finals decide: the select_finalists best rounds' policies drive the same select_final_episodes
# fresh episodes and the best of them on those is kept (0 finals episodes: the best round is kept).
select_every_iterations: 12
select_episodes: 6
select_finalists: 3
select_final_episodes: 16
seed: 0
