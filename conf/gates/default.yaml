# Thresholds of a model version (values and margins: see the README's gates section).
int8_rmse_max: 0.005
emulated_inference_ms_max: 200.0
loop_latency_ms_max: 400.0
comm_ms_max: 1.0
distance_ratio_min: 0.98
runs: 3
