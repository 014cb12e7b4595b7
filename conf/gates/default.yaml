# Thresholds of a model version on the default config (lean encoder, conf/vae/lean.yaml), emulated Pi
# runtime. Latencies are medians over >= `runs` runs. Each threshold sits far enough above what was
# measured here (2-core shared machine, qemu-user Cortex-A72) that load does not flap it, and close
# enough that a regression (an fp32-speed encoder, a stalled link, a policy that drives differently)
# fails it.
#
# Measured (2026-12-13, default dvc repro): INT8 encoder+actor 21.2 ms/frame emulated, 3 timed passes
# 21.0-23.0 (fp32 87.1, fp16 85.9); PIL loop 25.9 ms median per step, per-episode medians 23.5-35.0 ms;
# communication 1.14 ms median (earlier runs under other jobs' load: 4.4-5.7 ms; the edge's receive path
# runs under emulation; host loopback is 0.19 ms, see the benchmark).
int8_rmse_max: 0.005              # our goal (thesis INT8: 0.00860)
emulated_inference_ms_max: 45.0   # 2.1x the measured 21.2 ms; an fp32- or fp16-speed model (86-87 ms) fails
loop_latency_ms_max: 70.0         # 2x the worst episode (35.0 ms); an fp32-speed edge (~90 ms) fails
comm_ms_max: 12.0                 # 2x the worst seen under load (5.7 ms); the 1 ms goal is the host figure
distance_ratio_min: 0.98          # our goal: PIL keeps >= 98 % of the host's distance
runs: 3
