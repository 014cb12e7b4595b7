# INT8: static QDQ, per-channel weights, calibrated on collect frames (never the evaluation dataset).
# Measured on the default models (2026-12-13, 3,647 evaluation frames, host onnxruntime; action-mean RMSE
# vs fp32): MinMax calibration, everything INT8: 0.0054 (encoder alone 0.0042 with a steer bias of
# +0.0035, actor alone 0.0040). Percentile calibration (onnxruntime's 99.999 %) takes the encoder to
# 0.0031 with no bias; keeping the actor's output layer (100 x 2 weights, before the tanh) in float takes
# the actor to 0.0029; together 0.0038. Excluding the encoder's mu head or first conv gained little.
calibration_frames: 512
per_channel: true
calibrate_method: Percentile
seed: 0
float_output_layer: [actor]
# Empirical bias correction of that float layer (quantize.correct_output_bias), on the calibration frames.
# On the second default model (2026-12-13, 3,231 evaluation frames, host): INT8 action-mean RMSE 0.00548
# with a mean offset of +0.003 on both throttle and steer; corrected, 0.00461 and offsets under 0.0007.
# Keeping the encoder's mu head float as well gave 0.00447: not worth a float layer on the Pi.
bias_correction: true
