name: promote
# Alias "champion" on a registered model version, by hand: `python -m edgedrive promote VERSION`
# recomputes the version's verdict from its own logged figures and refuses a failing one, whoever asks.
# Repository secret MLFLOW_TRACKING_URI: the team's tracking server (its registry).
on:
  workflow_dispatch:
    inputs:
      version:
        description: "model version to promote (python -m edgedrive versions lists them)"
        required: true
        type: string
      precision:
        description: "which registered model"
        required: true
        default: int8
        type: choice
        options: [int8, fp16, fp32]

jobs:
  promote:
    runs-on: ubuntu-latest
    timeout-minutes: 30
    env:
      PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
      EDGEDRIVE_CACHE: ${{ github.workspace }}/../edgedrive-cache
      MLFLOW_TRACKING_URI: ${{ secrets.MLFLOW_TRACKING_URI }}
      # inputs through the environment, never spliced into the script
      VERSION: ${{ inputs.version }}
      PRECISION: ${{ inputs.precision }}
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - uses: actions/cache@v4
        with:
          path: ${{ env.EDGEDRIVE_CACHE }}
          key: edgedrive-promote-${{ runner.os }}-${{ hashFiles('pyproject.toml', 'scripts/dev') }}
      - name: Promote
        shell: bash  # -eo pipefail: a refused promotion fails the job through tee
        run: |
          test -n "$MLFLOW_TRACKING_URI" || { echo "::error::set the MLFLOW_TRACKING_URI secret (the team's tracking server)"; exit 1; }
          bash scripts/dev shell -c 'python -m edgedrive promote "$VERSION" --precision "$PRECISION"' | tee -a "$GITHUB_STEP_SUMMARY"
