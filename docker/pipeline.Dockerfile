# The pipeline image (x86_64): runs `dvc repro` (collect, train_vae, train_ppo, ... gate) with CPU torch,
# the pinned requirements and the project installed. The repository is mounted at /work, so DVC's
# cache, MLflow's local store and every output live on the host; with the team stack
# (docker/compose.yaml) MLFLOW_TRACKING_URI points it at the MLflow server instead.
#
#   docker build -f docker/pipeline.Dockerfile -t edgedrive-pipeline .
#   docker run --rm -u "$(id -u):$(id -g)" -v "$PWD":/work edgedrive-pipeline            # dvc repro
#   docker run --rm -u "$(id -u):$(id -g)" -v "$PWD":/work edgedrive-pipeline dvc repro gate
#
# No registry is reachable on our build machine: the base is a build argument, and
# `python -m edgedrive.pi.containers build pipeline` builds it from a local base
# (docker/local-base.Dockerfile) with torch from the host's local wheels.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# PyPI's torch wheel is a CUDA build of several GB; the CPU build of the pinned version comes from
# PyTorch's CPU index. Empty: take torch from the indexes pip is configured with (our local build).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    SDL_VIDEODRIVER=offscreen \
    PYGAME_HIDE_SUPPORT_PROMPT=1 \
    MPLBACKEND=Agg \
    HOME=/home/edgedrive

# git for DVC; debootstrap, qemu-user-static and proot for the emulated Pi that edge_eval and pil start
# (src/edgedrive/pi/emulator.py: as root, in a privileged container, as docker/compose.yaml runs it);
# qemu-user (bookworm's dynamic 7.2, which loads TCG plugins; qemu-user-static does not) and gcc for
# the instruction counter that edge_count runs (src/edgedrive/pi/insn_count.py builds its plugin).
# Not version-pinned: Debian's security updates replace a pinned version within weeks and the build
# would break; the base image's suite pins the major version.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends git debootstrap qemu-user-static qemu-user gcc libc6-dev proot ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 edgedrive

WORKDIR /opt/edgedrive
# The pinned dependencies first, from pyproject.toml's [project] dependencies as
# docker/pipeline-requirements.txt lists them (tests/test_containers.py checks they agree), so that a
# change to the sources, or to an optional extra, rebuilds only the small layer below.
COPY docker/pipeline-requirements.txt /tmp/requirements.txt
# hadolint ignore=DL3013
RUN pip install --no-compile ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY pyproject.toml README.md ./
COPY src ./src
# hadolint ignore=DL3013
RUN pip install --no-compile --no-deps . \
    && python -c "import edgedrive, torch, torchrl, highway_env, onnxruntime, mlflow, dvc; print('torch', torch.__version__)"

# numeric, so a host user id passed with `-u` works the same way
USER 1000
# The repository is mounted here. Git (DVC runs it) refuses a repository another user owns unless told.
RUN git config --global --add safe.directory /work
WORKDIR /work
CMD ["dvc", "repro"]
