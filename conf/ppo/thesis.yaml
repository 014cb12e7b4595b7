# 320k frames. At 400k, train_ppo took 28.6 min at a median 295 frames/s, then 31.7 min at 262 frames/s
# (the machine was slower: train_vae's identical work took 6 % longer): at the edge of the 30 min
# budget. Of those 31.7 min, collection took 24.3, the PPO updates 1.3 and the 17 selection rounds
# (14 s each) and the finals about 6. With σ counted in frames every selection round but one from 147k
# frames on completed 6 of 6, and the kept round was at 344k; seed 1 kept its round at 197k. At 262
# frames/s, 320k frames should take about 26 min; the first run of it took 23.1 min at 293 frames/s and
# kept its round at 246k. The collector rounds up to whole batches: 157 of 2,048, 321,536 frames.
total_frames: 320000
frames_per_batch: 2048
num_workers: 2
ppo_epochs: 4
minibatch_size: 256
lr: 0.0001
# Linear decay to a tenth over the run (as CleanRL's continuous PPO anneals): at a constant 1e-4 the
# iterates kept swinging late in training (a selection round at 377k frames drove 80 m per episode,
# one at 393k 327 m) with KL ~0.02 and a fifth of the samples clipped per update.
lr_final_fraction: 0.1
gamma: 0.99
lmbda: 0.95
clip_epsilon: 0.2
entropy_coef: 0.001
critic_coef: 0.5
max_grad_norm: 0.5
sigma_start: 0.4
sigma_decay: 0.05
# The thesis's four steps (0.4 -> 0.2), spread over the run by frames. Counted in episodes (the thesis's
# 300), σ reached 0.2 at 63k of the default run's 401k frames (iteration 31 of 196): early episodes are
# short failures, so 1,200 episodes came in the first 16 % of the frames, and the seeds' episode counts
# (2,171, 3,232 and 2,987) made the schedule seed-dependent. In the thesis σ reached 0.2 as its 1,200
# training episodes ended, and was 0.2 at evaluation. Here σ steps every fifth of the run (64k frames)
# and reaches 0.2 at 256k, so the last fifth trains at the evaluation noise (as 80k steps did at 400k).
sigma_decay_every: 64000
sigma_decay_unit: frames
sigma_min: 0.2
actor_hidden: [500, 300, 100]
critic_hidden: [500, 300, 100]
latent_clip: 5.0
# Nav features standardised: (nav - center) / scale with the spread the fp32 agent's 10 evaluation
# episodes showed (commit e4420d4's model: speed 6.25 ± 0.69 m/s, throttle ± 0.22, steer ± 0.34, lane
# offset ± 0.41 m, heading ± 0.094 rad). The earlier divisors (10 m/s, 1, 1, 3 m, 0.5 rad) left the
# speed with a spread of 0.07 beside latents of order 1, and that policy barely reacted to it: its mean
# throttle on the evaluation frames fell only from +0.08 at 13 km/h to -0.06 at 28 km/h, under a third
# of the σ 0.2 noise, so the speed random-walked and every failure of that run was a drop below 15 km/h.
# First check, seed 0, 98,304 frames each, back to back: with these scales the throttle followed the
# speed at -0.058 per km/h (+0.41 at 15 km/h) against -0.004 before, and the kept policy completed 16
# of 16 finals episodes against 13; seed 1 likewise: -0.064 per km/h against -0.003, 13 of 16 against 2.
# Two seeds at a quarter of the frames; the full default and the three-seed study decide.
nav_center: [6.25, 0.0, 0.0, 0.0, 0.0]
nav_scale: [0.7, 0.22, 0.34, 0.41, 0.094]
checkpoint_every_iterations: 5
eval_episodes: 3
# Keep the best policy, not the last: PPO's driving oscillates from one iteration to the next (the
# first 400k-frame run ended on an iterate that completed 2 of 10 evaluation routes where it had
# driven 400+ m per episode a few iterations before). Every 12 iterations (24.6k frames) the policy
# drives 6 selection episodes (fixed seeds, disjoint from the final evaluation's and generate_dataset's;
# about 12 s a round), ranked by completed routes, then mean reward. A round screens; the finals decide:
# the 3 best rounds' policies drive the same 16 fresh episodes and the best of them on those is kept.
# Why finals: kept on its round alone (8 episodes), the best of 17 rounds is biased upward (the three
# seeds' kept rounds completed 7/8 each, then 8, 8 and 6 of 10 in evaluation), and
# neighbouring rounds swing from 1 to 7 of 8. At about 2 s an episode the finals cost about 1.6 min
# and the 2 fewer episodes a round save about 1.1 min.
select_every_iterations: 12
select_episodes: 6
select_finalists: 3
select_final_episodes: 16
seed: 0
