# Thresholds of a model version on the default config (thesis-width encoder), emulated Pi runtime.
# Latencies are medians over >= `runs` runs. Each threshold sits far enough above what was measured
# here (2-core shared machine, qemu-user Cortex-A72) that load does not flap it, and close enough that
# a regression (an fp32-speed encoder, a stalled link, a policy that drives differently) fails it.
#
# Measured (2026-12-13, loaded machine): INT8 encoder+actor 171.6 ms/frame emulated (fp32 626.6,
# fp16 785.7); communication 4.4-5.7 ms per step emulated (the edge's Python receive path runs under
# emulation; host loopback is 0.14 ms, see the benchmark).
int8_rmse_max: 0.005              # our goal (thesis INT8: 0.00860)
emulated_inference_ms_max: 300.0  # 1.75x the measured 171.6 ms; an fp32-speed model (627 ms) fails
loop_latency_ms_max: 500.0        # edge compute (~250 ms under load) x2; the thesis's Pi loop was 118 ms
comm_ms_max: 12.0                 # 2x the worst of 3 runs (5.7 ms); the 1 ms goal is the host figure
distance_ratio_min: 0.98          # our goal: PIL keeps >= 98 % of the host's distance
runs: 3
