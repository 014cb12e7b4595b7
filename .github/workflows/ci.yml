name: ci
on:
  push:
    branches: [main]
  pull_request:

jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 90
    env:
      # GitHub's runners have no CPU build of torch on disk: take it from PyTorch's CPU index.
      PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
      EDGEDRIVE_CACHE: ${{ github.workspace }}/../edgedrive-cache
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      # qemu-user under binfmt_misc for the emulated Pi (scripts/dev also installs Debian's
      # qemu-user-static and enables qemu-aarch64 when this has not).
      - uses: docker/setup-qemu-action@v3
        with:
          platforms: arm64
      - uses: actions/cache@v4
        with:
          # the virtual environment and the emulated Pi's root filesystem, keyed by their recipes
          path: ${{ env.EDGEDRIVE_CACHE }}
          key: edgedrive-${{ runner.os }}-${{ hashFiles('pyproject.toml', 'scripts/dev', 'docker/edge-requirements.txt', 'src/edgedrive/pi/rootfs.py') }}
      - name: Tests (the README's test command, the same as .ci/run)
        # as root: podman (rootful), PostgreSQL under its own user and the emulated Pi's chroot. sudo's
        # secure_path would drop setup-python's interpreter, so PATH is passed explicitly.
        run: sudo env "PATH=$PATH" "PIP_EXTRA_INDEX_URL=$PIP_EXTRA_INDEX_URL" "EDGEDRIVE_CACHE=$EDGEDRIVE_CACHE" bash scripts/dev test
      - name: Smoke pipeline, every stage through gate (a failed gate fails the build)
        run: |
          bash scripts/dev shell -c 'python -m edgedrive compose experiment=smoke && dvc repro'

  images:
    # The two images with buildx from the public python slim base, and the smoke pipeline with the
    # arm64 edge image as the edge node of edge_eval, pil and pil_realtime.
    runs-on: ubuntu-latest
    timeout-minutes: 90
    env:
      PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
    steps:
      - uses: actions/checkout@v4
      - uses: docker/setup-qemu-action@v3
        with:
          platforms: arm64
      - uses: docker/setup-buildx-action@v3
      - name: Pipeline image (linux/amd64)
        uses: docker/build-push-action@v6
        with:
          context: .
          file: docker/pipeline.Dockerfile
          platforms: linux/amd64
          load: true
          tags: edgedrive-pipeline:ci
      - name: Edge image (linux/arm64, built under qemu)
        uses: docker/build-push-action@v6
        with:
          context: .
          file: docker/edge.Dockerfile
          platforms: linux/arm64
          load: true
          tags: edgedrive-edge:ci
      - name: Image sizes
        run: docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' 'edgedrive-*'
      - name: The pipeline image imports its stack
        run: docker run --rm edgedrive-pipeline:ci python -c "import edgedrive, torch, torchrl, onnxruntime, mlflow, dvc"
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Smoke pipeline with the arm64 edge container as the edge node
        run: |
          bash scripts/dev shell -c 'python -m edgedrive compose experiment=smoke edge.runtime=container edge.container_engine=docker edge.image=edgedrive-edge:ci && dvc repro'
