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
# The actor's nav layer (the 5 x 500 Gemm on the standardised nav features) in float. Since the nav
# features are standardised (ppo.nav_scale), the policy answers them finely, and quantizing that Gemm's
# output (a per-tensor scale added to the latent half's) took the first such model's INT8 RMSE to
# 0.00551 on its 4,123 evaluation frames on the emulated Pi, over the 0.005 gate. Measured on that
# model, host, full INT8 pipeline with the bias correction: nav layer float 0.00461 on the evaluation
# frames, and on 1,971 collect frames outside the calibration sample 0.00405 -> 0.00353 (the choice is
# not fitted to the evaluation set). The whole first layer float reached 0.00437: the rest is the
# encoder's (0.0039 alone). 2,500 float multiply-adds a frame, against the encoder's millions.
float_nav_layer: true
