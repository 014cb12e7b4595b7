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
