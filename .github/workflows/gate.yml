name: gate
# Gates the real model version, not the smoke one: the trained outputs come from the team's DVC remote,
# `dvc repro` re-runs only what the change touched (a quantization change re-runs quantize -> gate, not
# training), and a failed gate fails the job. The steps are one project script, scripts/dev ci-gate
# (edgedrive.team.ci_gate), which tests/test_dvc_remote.py runs against a real remote server.
#
# Repository secrets: DVC_REMOTE_URL (optional: replaces remote "team"'s URL), and the remote's
# credentials: AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY and AWS_ENDPOINT_URL_S3 for S3 or MinIO, or
# DVC_REMOTE_USER and DVC_REMOTE_PASSWORD for WebDAV. MLFLOW_TRACKING_URI (optional): the team's
# tracking server, so the gate compares with the registry's champion. A pull request from a fork gets
# no secrets: its job fails at the pull and says so.
on:
  pull_request:
  push:
    branches: [main]

concurrency:
  group: gate-${{ github.ref }}
  cancel-in-progress: true

jobs:
  gate:
    runs-on: ubuntu-latest
    # a change to the edge code or the recipe re-runs the deployment stages on the emulated Pi (about
    # 40 min on a 2-core machine); a change to training code retrains (hours)
    timeout-minutes: 360
    env:
      PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
      EDGEDRIVE_CACHE: ${{ github.workspace }}/../edgedrive-cache
      EDGEDRIVE_DVC_REMOTE_URL: ${{ secrets.DVC_REMOTE_URL }}
      EDGEDRIVE_DVC_REMOTE_USER: ${{ secrets.DVC_REMOTE_USER }}
      EDGEDRIVE_DVC_REMOTE_PASSWORD: ${{ secrets.DVC_REMOTE_PASSWORD }}
      AWS_ACCESS_KEY_ID: ${{ secrets.AWS_ACCESS_KEY_ID }}
      AWS_SECRET_ACCESS_KEY: ${{ secrets.AWS_SECRET_ACCESS_KEY }}
      AWS_ENDPOINT_URL_S3: ${{ secrets.AWS_ENDPOINT_URL_S3 }}
      MLFLOW_TRACKING_URI: ${{ secrets.MLFLOW_TRACKING_URI }}
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - uses: docker/setup-qemu-action@v3
        with:
          platforms: arm64
      - uses: actions/cache@v4
        with:
          path: ${{ env.EDGEDRIVE_CACHE }}
          key: edgedrive-gate-${{ runner.os }}-${{ hashFiles('pyproject.toml', 'scripts/dev', 'docker/edge-requirements.txt', 'src/edgedrive/pi/rootfs.py') }}
      - name: Pull, reproduce what changed, gate (pushes the outputs on main)
        # as root for the emulated Pi's chroot; sudo's secure_path would drop setup-python's interpreter
        run: |
          push=()
          if [ "$GITHUB_EVENT_NAME" = push ]; then push=(--push); fi
          sudo --preserve-env env "PATH=$PATH" bash scripts/dev ci-gate --out gate-artifacts \
            --summary "$GITHUB_STEP_SUMMARY" "${push[@]}"
      - name: Gate table and the job's record
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: gate
          path: gate-artifacts/
          if-no-files-found: warn
