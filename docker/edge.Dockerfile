# The edge node (a Raspberry Pi 4 running the edge server) as a linux/arm64 image: only numpy,
# onnxruntime and the `edge` package of our code, a non-root user, the models mounted read-only at
# /models, the PIL link's key at /keys/pil.key, port 7000, a HEALTHCHECK. The emulated Pi's root
# filesystem (src/edgedrive/pi/emulator.py) installs the same docker/edge-requirements.txt, so the two
# cannot drift.
#
# Build from the repository root (on x86_64 buildx runs the arm64 steps under qemu via binfmt_misc):
#   docker buildx build --platform linux/arm64 -f docker/edge.Dockerfile -t edgedrive-edge --load .
# Run (pin the CPU model to the Pi 4's when emulated). The default command serves /models on 0.0.0.0:7000
# with the key: only clients holding it are served, and the bundle's manifest must carry its MAC
# (/models/manifest.mac: `python -m edgedrive sign-bundle DIR --key-file KEY`, or `deploy --key-file`).
# The key file is 0600 and the server refuses a looser one, so the container runs as the key's owner:
#   python -m edgedrive.pi.emulator cpuinfo > /tmp/pi4-cpuinfo
#   docker run --rm --platform linux/arm64 -e QEMU_CPU=cortex-a72 -p 127.0.0.1:7000:7000 \
#     --user "$(stat -c %u ~/.cache/edgedrive/keys/pil.key)" -v /tmp/pi4-cpuinfo:/proc/cpuinfo:ro \
#     -v "$PWD/models/deployed/int8:/models:ro" -v ~/.cache/edgedrive/keys:/keys:ro edgedrive-edge
# Under qemu-user the container sees the host's x86 /proc/cpuinfo and onnxruntime segfaults on
# import: hence the Pi 4's mounted over it. On a real Pi 4 (64-bit OS) the image runs natively and
# needs neither. The pipeline runs it itself with `edge.runtime=container` (src/edgedrive/pi/containers.py:
# podman here, with a local base because no registry is reachable; BASE_IMAGE is that base).
ARG BASE_IMAGE=python:3.11-slim-bookworm
# The platform comes from the build (`--platform linux/arm64`), not from FROM, so one file serves both a
# cross build here and a native build on a Pi.
FROM ${BASE_IMAGE}

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONPATH=/opt/edgedrive \
    EDGE_PORT=7000

COPY docker/edge-requirements.txt /etc/edgedrive/edge-requirements.txt
# Wheels only: both pins have aarch64 cp311 wheels, and compiling under emulation would take hours.
RUN pip install --only-binary=:all: -r /etc/edgedrive/edge-requirements.txt

# Only the edge package of our code (numpy, onnxruntime and the standard library), under an empty
# top-level package, exactly as the emulator lays it out.
RUN mkdir -p /opt/edgedrive/edgedrive /models /keys && touch /opt/edgedrive/edgedrive/__init__.py
COPY src/edgedrive/edge /opt/edgedrive/edgedrive/edge

RUN useradd --system --no-create-home --uid 10001 edge
# numeric, so a host without this user in /etc/passwd still resolves it
USER 10001
WORKDIR /opt/edgedrive

# onnxruntime's telemetry off, as on every edge node the pipeline starts (edgedrive.pi.rootfs.NO_TELEMETRY):
# its events add work inside the timed and counted inferences, and a Pi has no reason to send them.
ENV ORT_DISABLE_TELEMETRY=1

EXPOSE 7000
VOLUME ["/models", "/keys"]
# Healthy while the server listens (read from /proc/net/tcp: a probe never takes the PIL client's place).
# Under emulation onnxruntime takes ~20 s to import, hence the start period.
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "-m", "edgedrive.edge.health"]
ENTRYPOINT ["python", "-m", "edgedrive.edge.server"]
# Serves the bundle mounted at /models, checked against the sha256 its manifest.json lists (trusted once
# its manifest.mac matches under the key), to authenticated clients only. Every interface only because
# of the key: without one the server refuses a non-loopback address.
CMD ["--bundle", "/models", "--key-file", "/keys/pil.key", "--host", "0.0.0.0", "--port", "7000"]
