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

RUN apt-get update \
    && apt-get install -y --no-install-recommends git \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/edgedrive
COPY pyproject.toml README.md ./
COPY src ./src
RUN pip install --no-compile ".[test]"

RUN useradd --create-home --uid 1000 edgedrive
USER edgedrive
# The repository is mounted here, so DVC's cache and MLflow's store live on the host.
WORKDIR /work
CMD ["dvc", "repro"]
