# The edge_count stage: guest (arm64) instructions per frame of every precision's encoder and actor,
# counted under qemu with the project's TCG plugin (src/edgedrive/pi/insn_plugin.c), one onnxruntime
# thread, in a fixed environment; and the Raspberry Pi 4 latency they imply:
#   estimated Pi 4 ms = instructions x CPI / clock.
# The CPI band per precision and how it was obtained: reports/pi4_calibration.md (written by
# `python -m edgedrive.pi.pi4_calibration`) and docs/pi4-cost-model.md.
processes: 3        # guest processes per precision
frames: 20          # counted frames per process, after 10 warm-up calls
max_spread: 0.005   # per-process medians must agree within 0.5 %, else the count fails
clock_ghz: 1.5      # Pi 4 Model B: 4 x Cortex-A72 at 1.5 GHz
cpi:                # reports/pi4_calibration.md's band for the default bundles, rounded outward
  fp32: {optimistic: 0.77, pessimistic: 5.17}
  fp16: {optimistic: 0.77, pessimistic: 5.17}
  int8: {optimistic: 0.73, pessimistic: 2.87}
calibration: reports/pi4_calibration.md
