# The training image: runs `dvc repro` on the x86_64 host side (collect, train_vae, train_ppo).
# Built and tested in a later issue; the base is a build argument because no registry is reachable here.
#   docker build -f docker/train.Dockerfile -t edgedrive-train .
#   docker run --rm -v "$PWD":/work -w /work edgedrive-train dvc repro
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ENV PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    SDL_VIDEODRIVER=offscreen \
    PYGAME_HIDE_SUPPORT_PROMPT=1 \
    MPLBACKEND=Agg \
    # PyPI's torch wheel is a CUDA build; the CPU build comes from PyTorch's CPU index.
    PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu

# git for DVC. Not version-pinned: Debian's security updates replace a pinned version within weeks and
# the build would break; the base image's suite pins the major version.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends git \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 edgedrive

WORKDIR /opt/edgedrive
COPY pyproject.toml README.md ./
COPY src ./src
# The project itself; every dependency it pulls is pinned with == in pyproject.toml.
# hadolint ignore=DL3013
RUN pip install --no-compile ".[test]"

USER 1000
# The repository is mounted here, so DVC's cache and MLflow's store live on the host.
WORKDIR /work
CMD ["dvc", "repro"]
