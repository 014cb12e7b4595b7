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
      - uses: actions/cache@v4
        with:
          path: ${{ env.EDGEDRIVE_CACHE }}
          key: venv-${{ runner.os }}-${{ hashFiles('pyproject.toml', 'scripts/dev') }}
      - name: Tests (the README's test command, the same as .ci/run)
        run: bash scripts/dev test
      - name: Smoke pipeline (dvc repro on experiment=smoke)
        run: |
          bash scripts/dev shell -c 'python -m edgedrive compose experiment=smoke && dvc repro'
