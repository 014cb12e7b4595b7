name: ci
on:
  push:
    branches: [main]
  pull_request:

jobs:
  test:
    runs-on: ubuntu-24.04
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
          key: edgedrive-${{ runner.os }}-${{ hashFiles('pyproject.toml', 'scripts/dev', 'docker/edge-requirements.txt', 'src/edgedrive/emulator.py') }}
      - name: Tests (the README's test command, the same as .ci/run)
        run: bash scripts/dev test
      - name: Smoke pipeline, every stage through gate (a failed gate fails the build)
        run: |
          bash scripts/dev shell -c 'python -m edgedrive compose experiment=smoke && dvc repro'
