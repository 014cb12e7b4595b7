# INT8: static QDQ, per-channel weights, activation ranges calibrated on collect frames and on frames
# of the fp32 policy's own driving (never the evaluation dataset's episodes). Which layers stay float is searched per trained model (edgedrive.deploy.mixed_precision):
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
# The search's target: action-mean RMSE against fp32 on the search frames (unitless). 0.8 x
# gates.int8_rmse_max: the search frames are not the evaluation dataset, and the evaluation's RMSE has
# its own spread from episode to episode.
rmse_budget: 0.004
# The most layers the search may keep float besides float_output_layer; past it the stage fails and
# writes no bundle. A guard on the bundle's size and float work, not on quality (each layer's
# multiply-adds: reports/quantize.md; why this value: docs/quantization-history.md).
max_float_layers: 6
# Episodes the fp32 bundle drives for the search, and how many of their frames every candidate bundle
# is measured on.
search_episodes: 4
search_frames: 1024
# calibration episodes on seeds 4000000-4000001, search episodes on 4000002-4000005
drive_seed: 4000000
# What else the search weighs: each candidate's estimated Pi 4 time per inference (the pi4_timing stage's
# model on the search frames). From the fewest float layers that meet the budget, a layer (or a whole
# model) moves to float when that lowers the estimate by more than min_saving of it and the RMSE stays
# within budget: INT8 stays only where it pays on the Pi (edgedrive.deploy.mixed_precision).
cost: pi4_estimated
min_saving: 0.01
