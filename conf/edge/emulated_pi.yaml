# The emulated Raspberry Pi 4: an arm64 Debian root filesystem under qemu-user, CPU pinned to the A72.
# For a real Pi: runtime: remote, host: <the Pi's address>, port: <the edge server's port>.
runtime: rootfs
host: 127.0.0.1
port: 0
qemu_cpu: cortex-a72
debian_suite: bookworm
connect_timeout_s: 120.0
reply_timeout_s: 30.0
threads: 1
latency_repeats: 3
# The timed repeats cover this many evenly spaced frames (RMSE always covers the whole dataset):
# emulated fp32 costs hundreds of ms a frame.
latency_frames: 100
