# The edge node (a Raspberry Pi 4 running the edge server) as an arm64 image: the same contents as the
# emulated Pi's root filesystem that src/edgedrive/emulator.py builds (Debian bookworm, Python 3.11,
# docker/edge-requirements.txt, only src/edgedrive/edge of our code). No registry serves images on our
# build machine, so the local runtime is that rootfs; this file is for people with Docker.
#
# Build from the repository root (on x86_64 buildx runs the arm64 steps under qemu via binfmt_misc):
#   docker buildx build --platform linux/arm64 -f docker/edge.Dockerfile -t edgedrive-edge --load .
# Run (the models directory is mounted read-only; pin the CPU model to the Pi 4's when emulated):
#   docker run --rm --platform linux/arm64 -e QEMU_CPU=cortex-a72 -p 7000:7000 \
#     -v "$PWD/models/bundle:/models:ro" edgedrive-edge \
#     --encoder /models/encoder.onnx --actor /models/actor.onnx --host 0.0.0.0 --port 7000 ...
# On a real Pi 4 (64-bit OS) the same image runs natively: `docker build` there needs no --platform.
# Under qemu-user (qemu 7.2) the container sees the host's x86 /proc/cpuinfo and onnxruntime segfaults
# on import; mount a Pi 4's over it:
#   python -m edgedrive.emulator cpuinfo > /tmp/pi4-cpuinfo
#   docker run ... -v /tmp/pi4-cpuinfo:/proc/cpuinfo:ro ...
ARG BASE_IMAGE=python:3.11-slim-bookworm
# The platform comes from the build (`--platform linux/arm64`), not from FROM, so one file serves both a
# cross build here and a native build on a Pi.
FROM ${BASE_IMAGE}

ARG EDGE_PORT=7000

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    PYTHONPATH=/opt/edgedrive

COPY docker/edge-requirements.txt /etc/edgedrive/edge-requirements.txt
# Wheels only: both pins have aarch64 cp311 wheels, and compiling under emulation would take hours.
RUN pip install --only-binary=:all: -r /etc/edgedrive/edge-requirements.txt

# Only the edge package of our code (numpy, onnxruntime and the standard library), under an empty
# top-level package, exactly as the emulator lays it out.
RUN mkdir -p /opt/edgedrive/edgedrive /models && touch /opt/edgedrive/edgedrive/__init__.py
COPY src/edgedrive/edge /opt/edgedrive/edgedrive/edge

RUN useradd --system --no-create-home --uid 10001 edge
# numeric, so a host without this user in /etc/passwd still resolves it
USER 10001
WORKDIR /opt/edgedrive

EXPOSE ${EDGE_PORT}
VOLUME ["/models"]
ENTRYPOINT ["python", "-m", "edgedrive.edge.server"]
