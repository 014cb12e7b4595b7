# Thresholds for experiment=smoke: narrow encoder (8-16-32-64 channels), untrained policy. The same
# rule as default.yaml: a stated margin over what was measured here, so the gate neither flaps nor
# can never fail.
#
# Measured (2026-12-13, loaded machine, 3 runs): INT8 27.0-27.7 ms/frame emulated (fp32 65-90,
# fp16 78-138); PIL loop 55-78 ms per step; communication 4.4-5.7 ms per step (emulated receive path).
int8_rmse_max: 0.005              # measured 0.00084
emulated_inference_ms_max: 60.0   # 2.2x the measured 27.1 ms; an fp32-speed model (75 ms) fails
loop_latency_ms_max: 160.0        # 2x the worst of 3 runs (78 ms)
comm_ms_max: 12.0                 # 2x the worst of 3 runs (5.7 ms)
distance_ratio_min: 0.98          # measured 0.9988 (same seeds and noise on host and edge)
runs: 3
