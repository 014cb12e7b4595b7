# INT8: static QDQ, per-channel weights, activation ranges calibrated on collect frames and on frames
# of the fp32 policy's own driving (never the evaluation dataset's episodes). Which layers stay float is searched per trained model (edgedrive.mixed_precision):
# the fewest that bring the action-mean RMSE against fp32 within rmse_budget on the search frames.
# What was tried before the search, and on which models: docs/quantization-history.md.
calibration_frames: 512
# and 512 frames of 2 episodes the fp32 policy drives: collect's controller explores off-centre and
# off-speed, the policy's own states (its failures included) are what INT8 must not clip
calibration_episodes: 2
calibration_episode_frames: 512
per_channel: true
calibrate_method: Percentile
seed: 0
# The actor's output layer (100 x 2 weights, before the tanh) is always float: the bias correction
# below needs a float layer to correct, and it costs 200 multiply-adds a frame.
float_output_layer: [actor]
# Empirical bias correction of that layer on the calibration frames (quantize.correct_output_bias): the
# mean error the INT8 layers before it leave on throttle and steer is taken out.
bias_correction: true
# 0.8 x gates.int8_rmse_max (0.005): the search frames are not the evaluation dataset, and the
# evaluation's RMSE has its own spread (per episode up to ±4 % of the mean on the default runs).
rmse_budget: 0.004
# A guard on size, not on quality: the actor's four inner layers and two of the encoder's. The actor is
# 1.6 % of the bundle's multiply-adds (0.23 M of 14.1 M), so keeping all of it float costs little; the
# default policy trained on this machine needed five float layers (docs/quantization-history.md).
max_float_layers: 6
# The fp32 bundle drives 4 more episodes (about 5,000 frames on the default config); the search
# measures every candidate on 1,024 of their frames.
search_episodes: 4
search_frames: 1024
# calibration episodes on seeds 4000000-4000001, search episodes on 4000002-4000005
drive_seed: 4000000
