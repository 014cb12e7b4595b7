# The emulated Raspberry Pi 4: an arm64 Debian root filesystem under qemu-user, CPU pinned to the A72.
# For a real Pi: runtime: remote, host: <the Pi's address>, port: <the edge server's port>.
# For the arm64 edge container (docker/edge.Dockerfile under qemu): runtime: container.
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
# emulated fp32 runs in software float, so timing every frame would be slow.
latency_frames: 100
# runtime=container: the engine, and the image (empty: build docker/edge.Dockerfile from this checkout,
# tagged by a hash of what goes into it, and reuse it while that is unchanged).
container_engine: podman
image: ""
# The PIL link's shared key (src/edgedrive/edge/auth.py): empty = the pipeline's own,
# ${EDGEDRIVE_CACHE:-~/.cache/edgedrive}/keys/pil.key, created (mode 0600) when missing. For runtime=remote:
# the key file the Pi's edge server was started with (--key-file), copied here by hand (required).
key_file: ""
