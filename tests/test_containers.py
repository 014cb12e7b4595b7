"""The container path for real: the arm64 edge image and the x86_64 pipeline image built with podman
from local bases (no registry here), the edge image run under qemu as the PIL edge node, and the
command lines and compose file that get them there."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from edgedrive.pi import containers
from edgedrive.core.compose import compose_params
from edgedrive.core.config import from_dict
from edgedrive.pi.rootfs import GUEST_EDGE, NO_TELEMETRY, PI4_CPUINFO, Bind
from conftest import copy_smoke_repo

ROOT = Path(__file__).resolve().parents[1]


def _edge_cfg(**changes):
    return dataclasses.replace(from_dict(compose_params(["experiment=smoke"])).edge, **changes)


# ---- command lines, mounts, hashes (no engine needed) -------------------------------------------------
def test_run_command_runs_the_arm64_image_with_the_pis_cpu_and_read_only_models(tmp_path):
    models, work = tmp_path / "models", tmp_path / "work"
    models.mkdir()
    work.mkdir()
    cfg = _edge_cfg(runtime="container", container_engine="podman")
    binds = [Bind(ROOT / "src/edgedrive/edge", GUEST_EDGE), Bind(models, "/models"), Bind(work, "/data", True)]
    cmd = containers.run_command(cfg, "localhost/edge:abc", ["-m", "edgedrive.edge.server", "--port", "0"], binds)
    if shutil.which("runc"):
        assert cmd[1:3] == ["--runtime", "runc"]  # crun fails on rlimits and cgroups here
    i = cmd.index("run")
    opts, (image, *argv) = cmd[i:cmd.index("localhost/edge:abc")], cmd[cmd.index("localhost/edge:abc"):]
    assert image == "localhost/edge:abc" and argv == ["-m", "edgedrive.edge.server", "--port", "0"]
    assert {"--rm", "-i"} <= set(opts) and opts[opts.index("--platform") + 1] == "linux/arm64"
    assert opts[opts.index("--network") + 1] == "host"  # the server prints the port it bound
    assert opts[opts.index("--entrypoint") + 1] == "python"
    assert f"QEMU_CPU={cfg.qemu_cpu}" in opts
    ulimits = [opts[k + 1].split("=")[0] for k, o in enumerate(opts) if o == "--ulimit"]
    assert ulimits == ["nofile", "nproc"]
    volumes = [opts[k + 1] for k, o in enumerate(opts) if o == "--volume"]
    assert f"{containers.pi_cpuinfo()}:/proc/cpuinfo:ro" in volumes
    assert containers.pi_cpuinfo().read_text() == PI4_CPUINFO
    assert f"{models}:/models:ro" in volumes and f"{work}:/data:rw,U" in volumes
    assert not any(GUEST_EDGE in v for v in volumes)  # the image carries its own edge code


def test_unknown_or_missing_engine_is_a_clear_error(monkeypatch):
    with pytest.raises(containers.ContainerError, match="unknown container engine 'lxc'"):
        containers.engine_prefix("lxc")
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(containers.ContainerError, match="docker is not installed"):
        containers.engine_prefix("docker")


def test_ulimit_args_are_explicit_and_bounded():
    args = containers.ulimit_args()
    assert args[0::2] == ["--ulimit", "--ulimit"]
    for spec in args[1::2]:
        name, value = spec.split("=")
        soft, hard = map(int, value.split(":"))
        assert name in ("nofile", "nproc") and 0 < soft == hard <= containers.ULIMIT_CAPS[name]


def test_pip_config_paths_finds_local_indexes_and_wheel_folders(tmp_path):
    conf = tmp_path / "pip.conf"
    conf.write_text(
        "[global]\nfind-links = /opt/wheels\nextra-index-url = file:///opt/pypi/simple https://pypi.org/simple\n"
        "constraint = /etc/xdg/pip/constraints.txt\ntimeout = 60\n"
    )
    assert containers._pip_config_paths(containers.read_pip_configs([conf])) == [
        Path("/opt/wheels"), Path("/opt/pypi/simple"), Path("/etc/xdg/pip/constraints.txt")
    ]


def test_build_mounts_are_read_only_and_existing(tmp_path):
    mounts = containers.build_mounts(tmp_path)
    assert mounts[0::2] == ["--volume"] * (len(mounts) // 2)
    specs = [m.split(":") for m in mounts[1::2]]
    assert all(mode == "ro" and Path(host).exists() for host, _, mode in specs)
    assert [host for host, guest, _ in specs if guest == "/etc/pip.conf"] == [str(tmp_path / "pip.conf")]
    assert all(host == guest for host, guest, _ in specs if guest != "/etc/pip.conf")


def test_build_pip_conf_merges_the_host_config_and_our_environment(tmp_path):
    import configparser

    conf = tmp_path / "pip.conf"
    conf.write_text("[global]\ncert = /etc/ssl/certs/ca.crt\nextra-index-url = file:///opt/pypi/simple\n")
    later = tmp_path / "later.conf"  # a later file wins, and a %-escape is kept as written (pip reads raw)
    later.write_text("[global]\ncert = /etc/ssl/certs/proxy.crt\nindex-url = https://u:p%40ss@mirror.example/simple\n")
    env = {"PIP_FIND_LINKS": "/opt/wheels", "PIP_DEFAULT_TIMEOUT": "180", "HOME": "/root", "PIP_EMPTY": ""}
    text = containers.build_pip_conf(containers.read_pip_configs([conf, later]), env)
    merged = configparser.RawConfigParser()
    merged.read_string(text)
    assert dict(merged["global"]) == {"cert": "/etc/ssl/certs/proxy.crt", "extra-index-url": "file:///opt/pypi/simple",
                                      "index-url": "https://u:p%40ss@mirror.example/simple",
                                      "find-links": "/opt/wheels", "default-timeout": "180"}


def test_content_hash_follows_the_bytes(tmp_path):
    f = tmp_path / "Dockerfile"
    f.write_text("FROM a\n")
    first = containers.content_hash("base", f)
    assert containers.content_hash("base", f) == first
    f.write_text("FROM b\n")
    assert containers.content_hash("base", f) != first
    assert containers.content_hash("other", f) != containers.content_hash("base", f)


def test_the_pipeline_images_requirements_are_pyprojects_dependencies():
    """The image's dependency layer is built from docker/pipeline-requirements.txt alone (so an optional
    extra's pin does not rebuild it); it must list exactly pyproject.toml's [project] dependencies."""
    import tomllib

    listed = [line for line in (ROOT / "docker/pipeline-requirements.txt").read_text().splitlines()
              if line and not line.startswith("#")]
    assert listed == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert "COPY docker/pipeline-requirements.txt" in (ROOT / "docker/pipeline.Dockerfile").read_text()


def test_compose_stack_wiring():
    stack = yaml.safe_load((ROOT / "docker/compose.yaml").read_text())
    services = stack["services"]
    assert set(services) == {"postgres", "minio", "minio-bucket", "mlflow", "pipeline", "edge"}
    server = " ".join(services["mlflow"]["command"])
    assert "--backend-store-uri postgresql+psycopg2://mlflow:" in server and "@postgres:5432/mlflow" in server
    assert "--serve-artifacts --artifacts-destination /mlartifacts" in server  # proxied artifact storage
    assert "mlartifacts:/mlartifacts" in services["mlflow"]["volumes"]
    assert services["mlflow"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["pipeline"]["environment"]["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert "..:/work" in services["pipeline"]["volumes"]  # DVC's cache and the outputs stay on the host
    # DVC's remote "team": MinIO, its API on the host's loopback, reached by the pipeline as minio:9000
    assert "127.0.0.1:9000:9000" in services["minio"]["ports"]
    assert services["pipeline"]["environment"]["AWS_ENDPOINT_URL_S3"] == "http://minio:9000"
    assert "stack/edgedrive" in services["minio-bucket"]["entrypoint"][-1]
    assert services["minio-bucket"]["image"] == services["minio"]["image"]
    edge = services["edge"]
    assert edge["platform"] == "linux/arm64" and edge["environment"]["QEMU_CPU"] == "cortex-a72"
    assert all(v.endswith(":ro") for v in edge["volumes"])
    assert (ROOT / "docker/pi4-cpuinfo").read_text() == PI4_CPUINFO
    # the authenticated link: published on the host's loopback only, the key mounted into the edge node
    # and the pipeline alike, and a candidate's MAC selectable without touching the DVC output
    assert edge["ports"] == ["127.0.0.1:7000:7000"]
    keys = "${EDGE_KEY_DIR:-~/.cache/edgedrive/keys}"
    assert f"{keys}:/keys:ro" in edge["volumes"]
    assert f"{keys}:/root/.cache/edgedrive/keys:ro" in services["pipeline"]["volumes"]
    assert edge["command"] == ["--bundle", "/models", "--manifest-mac", "${EDGE_MANIFEST_MAC:-/models/manifest.mac}",
                               *_dockerfile_instruction("CMD")[2:]]
    assert edge["user"] == "${EDGE_UID:-10001}"  # the key file's owner: a key others may read is refused
    header = (ROOT / "docker/compose.yaml").read_text().split("\nname:")[0]
    assert "edge.key_file=/root/.cache/edgedrive/keys/pil.key" in header
    assert "--out ~/.cache/edgedrive/keys/candidate.mac" in header and "EDGE_MANIFEST_MAC=/keys/candidate.mac" in header
    assert "deploy --key-file" in header
    for service in services.values():
        if "build" in service:
            assert (ROOT / service["build"]["dockerfile"]).is_file()


def _dockerfile_instruction(name: str) -> list[str]:
    """The JSON (exec) form of the edge Dockerfile's last ``name`` instruction."""
    lines = [line for line in (ROOT / "docker/edge.Dockerfile").read_text().splitlines() if line.startswith(f"{name} ")]
    return json.loads(lines[-1][len(name) + 1:])


def test_edge_image_serves_every_interface_only_with_the_key():
    assert _dockerfile_instruction("CMD") == ["--bundle", "/models", "--key-file", "/keys/pil.key", "--host", "0.0.0.0", "--port", "7000"]
    assert _dockerfile_instruction("VOLUME") == ["/models", "/keys"]
    assert _dockerfile_instruction("ENTRYPOINT") == ["python", "-m", "edgedrive.edge.server"]


# ---- real images, real containers ---------------------------------------------------------------------
def _podman(*args, timeout=300):
    return subprocess.run(
        [*containers.engine_prefix("podman"), *args], capture_output=True, text=True, timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


@pytest.fixture(scope="session")
def edge_image():
    """The arm64 edge image built from this checkout (podman reuses unchanged layers)."""
    cfg = _edge_cfg()
    base = containers.local_base(cfg, "podman", "arm64")
    tag = containers.edge_image_tag(base)
    info = containers.build_image("podman", containers.EDGE_DOCKERFILE, tag, platform="linux/arm64", base_image=base)
    print(f"\nedge image {tag}: {info['size_bytes'] / 1e6:.0f} MB, build {info['build_s']:.0f} s")
    return info


@pytest.fixture(scope="session")
def pipeline_image():
    cfg = _edge_cfg()
    base = containers.local_base(cfg, "podman", "amd64")
    info = containers.build_image(
        "podman", containers.PIPELINE_DOCKERFILE, f"{containers.PIPELINE_IMAGE}:test", platform="linux/amd64",
        base_image=base, build_args={"TORCH_INDEX_URL": ""},
    )
    print(f"\npipeline image: {info['size_bytes'] / 1e6:.0f} MB, build {info['build_s']:.0f} s")
    return info


@pytest.mark.slow
def test_edge_image_is_arm64_non_root_with_a_healthcheck_and_only_the_edge_packages(edge_image):
    proc = _podman("image", "inspect", edge_image["tag"])
    assert proc.returncode == 0, proc.stderr
    (meta,) = json.loads(proc.stdout)
    assert meta["Architecture"] == "arm64"
    assert meta["Config"]["User"] == "10001"
    assert "7000/tcp" in meta["Config"]["ExposedPorts"]
    assert meta["Config"]["Entrypoint"] == ["python", "-m", "edgedrive.edge.server"]
    # telemetry off in the image itself, so a Pi that runs it without the pipeline's -e has it off too
    assert {f"{k}={v}" for k, v in NO_TELEMETRY.items()} <= set(meta["Config"]["Env"])
    assert meta["Config"]["Cmd"] == _dockerfile_instruction("CMD") and set(meta["Config"]["Volumes"]) == {"/models", "/keys"}
    health = meta.get("Healthcheck") or meta["Config"].get("Healthcheck")  # podman: top level
    assert health and health["Test"][-3:] == ["python", "-m", "edgedrive.edge.health"]
    script = (
        "import importlib.util, json, platform, numpy, onnxruntime; "
        "print(json.dumps({'machine': platform.machine(), 'numpy': numpy.__version__, "
        "'onnxruntime': onnxruntime.__version__, "
        "'torch': importlib.util.find_spec('torch') is not None, "
        "'edgedrive_mlflow': importlib.util.find_spec('mlflow') is not None}))"
    )
    cfg = _edge_cfg(runtime="container")
    cmd = containers.run_command(cfg, edge_image["tag"], ["-c", script], [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-2000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    pins = dict(line.split("==") for line in (ROOT / "docker/edge-requirements.txt").read_text().split("\n")
                if line and not line.startswith("#"))
    assert seen == {"machine": "aarch64", "numpy": pins["numpy"], "onnxruntime": pins["onnxruntime"],
                    "torch": False, "edgedrive_mlflow": False}
    # the health check, run in the container: nothing listens yet
    cmd = containers.run_command(cfg, edge_image["tag"], ["-m", "edgedrive.edge.health"], [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert proc.returncode == 1 and "nothing listens on port 7000" in proc.stderr


def _signed_bundle(directory: Path, keys: Path) -> Path:
    """A world-readable bundle of the trivial models, its manifest signed with a new key in ``keys``."""
    from edgedrive.deploy import bundle
    from edgedrive.deploy.bundle_signing import sign_bundle
    from edgedrive.edge import auth
    from edgedrive.bench.trivial_models import actor_graph, encoder_graph, save

    directory.mkdir(parents=True)
    rng = np.random.default_rng(0)
    save(encoder_graph(rng), directory / bundle.ENCODER_FILE)
    save(actor_graph(rng), directory / bundle.ACTOR_FILE)
    bundle.write_manifest(directory, "int8", 95, [80, 160, 3], 0.2, {"vae_sha256": "0" * 64, "policy_sha256": "1" * 64})
    sign_bundle(directory, auth.create_key_file(keys / "pil.key"))
    return directory


def _serve(image: str, name: str, binds: list[str], argv: list[str], timeout: float = 300):
    """Run the edge image as compose does (its entrypoint; ``argv`` or, if empty, its default command) on
    the host's network; return (the process, its output up to the READY line, or all of it if it exited)."""
    import selectors

    cmd = [*containers.engine_prefix("podman"), "run", "--rm", "--name", name, "--network", "host",
           "--platform", "linux/arm64", *containers.ulimit_args(), "--env", "QEMU_CPU=cortex-a72",
           "--volume", f"{containers.pi_cpuinfo()}:/proc/cpuinfo:ro"]
    for bind in binds:
        cmd += ["--volume", bind]
    proc = subprocess.Popen([*cmd, image, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            stdin=subprocess.DEVNULL)
    output, deadline = [], time.monotonic() + timeout
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline and sel.select(timeout=deadline - time.monotonic()):
            line = proc.stdout.readline()
            if not line:
                break
            output.append(line)
            if line.startswith("READY "):
                break
    return proc, "".join(output)


def _stop(proc, name: str) -> None:
    if proc.poll() is None:
        _podman("stop", "--time", "10", name, timeout=120)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        _podman("rm", "--force", name, timeout=120)
        proc.wait(timeout=60)


@pytest.mark.slow
def test_edge_image_serves_a_signed_bundle_with_the_key_and_refuses_another_keys_mac(edge_image, tmp_path):
    """The champion flow (the image's default command, manifest.mac in the bundle) and the candidate flow
    (compose's command, the MAC beside the key); a MAC under another key keeps the server from starting.
    The key stays 0600: podman's U hands the copy in tmp_path to the image's user (10001)."""
    from edgedrive.edge import auth
    from edgedrive.edge.health import is_listening

    if is_listening(7000):
        pytest.skip("something on this host already listens on port 7000 (the image's port)")
    keys = tmp_path / "keys"
    bundle = _signed_bundle(tmp_path / "int8", keys)
    key = auth.load_key(keys / "pil.key")
    shutil.copy(bundle / auth.MANIFEST_MAC, keys / "candidate.mac")
    mounts = [f"{bundle}:/models:ro", f"{keys}:/keys:ro,U"]
    compose = yaml.safe_load((ROOT / "docker/compose.yaml").read_text())["services"]["edge"]["command"]
    runs = {
        "champion": [],  # the image's CMD: /models/manifest.mac
        "candidate": [a.replace("${EDGE_MANIFEST_MAC:-/models/manifest.mac}", "/keys/candidate.mac") for a in compose],
    }
    for flow, argv in runs.items():
        if flow == "candidate":
            (bundle / auth.MANIFEST_MAC).unlink()  # so only --manifest-mac can make it start
        name = f"edgedrive-edge-test-{flow}-{os.getpid()}"
        proc, output = _serve(edge_image["tag"], name, mounts, argv)
        try:
            assert output.splitlines()[-1:] and output.splitlines()[-1].startswith("READY 0.0.0.0 7000"), output[-3000:]
            health = _podman("exec", name, "python", "-m", "edgedrive.edge.health", timeout=120)
            assert health.returncode == 0, health.stderr  # the HEALTHCHECK works under the key
            assert key.hex() not in output
        finally:
            _stop(proc, name)
    # signed with another key: refused before listening
    other = auth.load_key(auth.create_key_file(tmp_path / "other" / "pil.key"))
    (keys / "candidate.mac").write_text(auth.manifest_mac(other, (bundle / "manifest.json").read_bytes()) + "\n")
    name = f"edgedrive-edge-test-refused-{os.getpid()}"
    proc, output = _serve(edge_image["tag"], name, mounts, runs["candidate"])
    try:
        assert "READY" not in output and "not authenticated" in output, output[-3000:]
        assert proc.wait(timeout=120) != 0
    finally:
        _stop(proc, name)


@pytest.mark.slow
def test_container_and_rootfs_edge_nodes_compute_the_same_actions(smoke_built, edge_image, tmp_path):
    """One requirements list, so the image and the emulated Pi cannot drift: bit-identical means."""
    from edgedrive.deploy.dataset import load_dataset
    from edgedrive.evaluate.edge_eval import run_batch

    cfg = from_dict(yaml.safe_load((smoke_built / "params.yaml").read_text()))
    _, episodes = load_dataset(smoke_built / cfg.paths.dataset)
    pixels, nav = episodes[0]["pixels"][:8], episodes[0]["nav"][:8]
    bundle = smoke_built / cfg.paths.onnx / "int8"
    with tempfile.TemporaryDirectory(prefix="edge-batch-") as tmp:
        work = Path(tmp)
        np.savez(work / "in.npz", pixels=pixels, nav=nav, episode=np.zeros(len(nav), np.int32))
        container = run_batch(dataclasses.replace(cfg.edge, runtime="container", image=edge_image["tag"]),
                              bundle, work, "int8", 1)
        rootfs = run_batch(dataclasses.replace(cfg.edge, runtime="rootfs"), bundle, work, "int8", 1)
    assert container["means"].shape == (len(nav), 2)
    np.testing.assert_array_equal(container["means"], rootfs["means"])


@pytest.mark.slow
def test_smoke_pil_episode_with_the_arm64_container_as_edge_node(smoke_built, edge_image):
    from edgedrive.evaluate.pil import run_pil

    cfg = from_dict(yaml.safe_load((smoke_built / "params.yaml").read_text()))
    paths = {f.name: str(smoke_built / getattr(cfg.paths, f.name)) for f in dataclasses.fields(cfg.paths)}
    cfg = dataclasses.replace(
        cfg,
        paths=dataclasses.replace(cfg.paths, **paths),
        edge=dataclasses.replace(cfg.edge, runtime="container", image=edge_image["tag"]),
        pil=dataclasses.replace(cfg.pil, episodes=1),
    )
    report = run_pil(cfg)
    assert report["runtime"] == "container" and report["emulated"]
    (episode,) = report["episodes"]
    host = json.loads((smoke_built / "metrics/generate_dataset.json").read_text())["episodes"][0]
    # the same seed and the same sampling noise as the host's episode 0: the container drives like it
    assert episode["distance_m"] == pytest.approx(host["distance_m"], rel=0.05)
    lat = report["latency"]
    assert lat["loop_ms_median"] >= lat["edge_compute_ms_median"] > 0 and lat["comm_ms_median"] >= 0
    rootfs = json.loads((smoke_built / "metrics/pil.json").read_text())["latency"]
    print(f"\nPIL loop latency (emulated, smoke models): container {lat['loop_ms_median']:.1f} ms "
          f"(comm {lat['comm_ms_median']:.2f}), rootfs {rootfs['loop_ms_median']:.1f} ms "
          f"(comm {rootfs['comm_ms_median']:.2f})")


@pytest.mark.slow
def test_pipeline_image_runs_a_stage_on_the_mounted_repository(smoke_built, pipeline_image, tmp_path):
    proc = _podman("image", "inspect", pipeline_image["tag"])
    (meta,) = json.loads(proc.stdout)
    assert meta["Architecture"] == "amd64" and meta["Config"]["User"] == "1000"
    assert meta["Config"]["Cmd"] == ["dvc", "repro"] and meta["Config"]["WorkingDir"] == "/work"
    repo = tmp_path / "repo"
    copy_smoke_repo(smoke_built, repo, symlinks=True)
    for out in ("data/frames", "metrics/collect.json"):
        path = repo / out
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    # U: the repository copy is handed to the image's user (uid 1000), as `-u $(id -u)` does for a user
    proc = _podman(
        "run", "--rm", "--network", "host", *containers.ulimit_args(), "--volume", f"{repo}:/work:U",
        pipeline_image["tag"], "sh", "-c",
        "python -c 'import torch; print(torch.__version__)' && dvc repro --force --single-item collect",
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "2.13.0" in proc.stdout
    collect = json.loads((repo / "metrics/collect.json").read_text())  # written on the host's side
    assert collect["frames"] == yaml.safe_load((repo / "params.yaml").read_text())["collect"]["frames"]
    assert (repo / "mlflow.db").is_file()  # MLflow's local store lives on the host too
