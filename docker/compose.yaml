# The team stack: an MLflow tracking server on PostgreSQL with proxied artifact storage, the pipeline
# container logging to it, and the arm64 edge container under qemu as the PIL edge node.
#
#   docker run --privileged --rm tonistiigi/binfmt --install arm64     # once per host: qemu in binfmt_misc
#   docker compose -f docker/compose.yaml up -d mlflow                 # PostgreSQL + MLflow on :5000
#   docker compose -f docker/compose.yaml run --rm pipeline            # dvc repro, logged to the server
#
# The PIL link is authenticated: the edge node and the pipeline hold the same key, the host's
# ${EDGE_KEY_DIR:-~/.cache/edgedrive/keys}/pil.key (mounted read-only into both). Create it once on the
# host, before the stack mounts the folder (mode 0600; an existing key is kept); the host commands below
# run in `bash scripts/dev shell`:
#   python -c 'import os; from edgedrive.edge.auth import create_key_file as c; c(os.path.expanduser("~/.cache/edgedrive/keys/pil.key"))'
# A key file readable by anyone else is refused, so the edge container runs as the key's owner:
#   export EDGE_UID=$(stat -c %u ~/.cache/edgedrive/keys/pil.key)
# The edge node serves only a bundle whose manifest carries its MAC under the key (--manifest-mac,
# ${EDGE_MANIFEST_MAC:-/models/manifest.mac}), and publishes its port on the host's loopback only.
#
# PIL on the candidate (models/onnx/int8, a DVC output: its MAC is kept beside the key, so the output
# stays as the stage wrote it):
#   python -m edgedrive sign-bundle models/onnx/int8 --key-file ~/.cache/edgedrive/keys/pil.key \
#     --out ~/.cache/edgedrive/keys/candidate.mac
#   EDGE_MANIFEST_MAC=/keys/candidate.mac docker compose -f docker/compose.yaml --profile pil up -d edge
#   docker compose -f docker/compose.yaml run --rm pipeline sh -c \
#     'python -m edgedrive compose edge.runtime=remote edge.host=edge edge.port=7000 edge.key_file=/root/.cache/edgedrive/keys/pil.key && dvc repro pil'
#
# Serving the champion (what a Pi runs): deploy resolves models:/edgedrive-int8@champion and refuses a
# version whose recomputed verdict fails, whoever set the alias; with --key-file it writes the bundle's
# manifest.mac too (without it, the edge node refuses the bundle); the edge node then serves that bundle.
#   docker compose -f docker/compose.yaml run --rm pipeline \
#     python -m edgedrive deploy --key-file /root/.cache/edgedrive/keys/pil.key   # -> models/deployed/int8
#   EDGE_BUNDLE=../models/deployed/int8 docker compose -f docker/compose.yaml --profile pil up -d edge
#
# The DVC remote (remote "team" in .dvc/config): MinIO, bucket edgedrive, on the host's loopback :9000.
# The trained outputs are pushed once and pulled by every clone, CI's gate job included (README):
#   docker compose -f docker/compose.yaml up -d minio minio-bucket
#   export AWS_ENDPOINT_URL_S3=http://127.0.0.1:9000 AWS_ACCESS_KEY_ID=edgedrive AWS_SECRET_ACCESS_KEY=...
#   dvc push            # after dvc repro;   dvc pull   in a fresh clone
# The pipeline container reaches it as minio:9000 with the same credentials (its environment below).
#
# One person needs none of this: `bash scripts/dev repro` uses a local SQLite store (README).
# Set POSTGRES_PASSWORD and MINIO_ROOT_PASSWORD in the environment (or an .env file beside this one) for
# anything shared.
name: edgedrive

x-pipeline-image: &pipeline-image
  image: edgedrive-pipeline:latest
  build:
    context: ..
    dockerfile: docker/pipeline.Dockerfile

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mlflow}
      POSTGRES_DB: mlflow
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  minio:
    # a community release on Docker Hub (MinIO publishes source only since October 2025). Never started
    # here (no Docker engine): tests/test_dvc_remote.py runs a WebDAV server as the remote instead
    image: minio/minio:RELEASE.2025-06-13T11-33-47Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-edgedrive}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-edgedrive-minio}
    volumes:
      - miniodata:/data
    # the API for dvc push/pull on the host, the console for people; loopback only
    ports:
      - "127.0.0.1:9000:9000"
      - "127.0.0.1:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  minio-bucket:
    # once: the bucket DVC's remote lives in (mc ships in MinIO's image)
    image: minio/minio:RELEASE.2025-06-13T11-33-47Z
    entrypoint:
      - sh
      - -c
      - mc alias set stack http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" && mc mb --ignore-existing stack/edgedrive
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-edgedrive}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-edgedrive-minio}
    depends_on:
      minio:
        condition: service_healthy
    restart: "no"

  mlflow:
    <<: *pipeline-image
    # Runs and the model registry in PostgreSQL; artifacts uploaded through the server (proxied) into
    # the mlartifacts volume, so clients need no access to the storage itself.
    command:
      - mlflow
      - server
      - --backend-store-uri
      - postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD:-mlflow}@postgres:5432/mlflow
      - --serve-artifacts
      - --artifacts-destination
      - /mlartifacts
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      # MLflow 3 refuses Host headers it does not know (DNS-rebinding guard): name the service too.
      - --allowed-hosts
      - mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
    user: "1000"
    volumes:
      - mlartifacts:/mlartifacts
    ports:
      - "5000:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 30
    restart: unless-stopped

  pipeline:
    <<: *pipeline-image
    environment:
      MLFLOW_TRACKING_URI: http://mlflow:5000
      # DVC's remote "team" (dvc push / dvc pull in this container)
      AWS_ENDPOINT_URL_S3: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-edgedrive}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-edgedrive-minio}
    # The repository, so DVC's cache and every output stay on the host; the emulated Pi's root
    # filesystem is cached in a volume. Root and privileged: edge_eval and pil start the emulated Pi
    # (a chroot with bind mounts, through the host's binfmt_misc).
    volumes:
      - ..:/work
      - edgedrive-cache:/root/.cache/edgedrive
      # the PIL link's key (edge.key_file), the same the edge node holds
      - ${EDGE_KEY_DIR:-~/.cache/edgedrive/keys}:/root/.cache/edgedrive/keys:ro
    working_dir: /work
    user: "0"
    privileged: true
    command:
      - sh
      - -c
      - mountpoint -q /proc/sys/fs/binfmt_misc || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc; exec dvc repro
    depends_on:
      mlflow:
        condition: service_healthy

  edge:
    image: edgedrive-edge:latest
    build:
      context: ..
      dockerfile: docker/edge.Dockerfile
    # The Pi 4: arm64 under qemu on an x86_64 host (natively on a Pi), CPU model pinned to its A72.
    platform: linux/arm64
    environment:
      QEMU_CPU: cortex-a72
    # the key file's owner (its mode is 0600); the image's own user otherwise
    user: "${EDGE_UID:-10001}"
    volumes:
      # the PIL stage gates the candidate (models/onnx/int8); a deployment serves models/deployed/int8
      - ${EDGE_BUNDLE:-../models/onnx/int8}:/models:ro
      - ${EDGE_KEY_DIR:-~/.cache/edgedrive/keys}:/keys:ro
      # onnxruntime segfaults on the host's x86 cpuinfo under qemu-user: show it a Pi 4's
      - ./pi4-cpuinfo:/proc/cpuinfo:ro
    # the image's command, plus where the manifest's MAC is: a candidate's lies beside the key
    command:
      - --bundle
      - /models
      - --manifest-mac
      - ${EDGE_MANIFEST_MAC:-/models/manifest.mac}
      - --key-file
      - /keys/pil.key
      - --host
      - 0.0.0.0
      - --port
      - "7000"
    # the pipeline reaches it on the stack's network (edge:7000); the host, on its loopback only
    ports:
      - "127.0.0.1:7000:7000"
    profiles: ["pil"]
    restart: on-failure

volumes:
  pgdata:
  miniodata:
  mlartifacts:
  edgedrive-cache:
