"""The container path: build the x86_64 pipeline image and the linux/arm64 edge image, and run the edge
node as that arm64 container (``edge.runtime: container``).

Engines: podman (Debian's, what runs on our build machines) or docker. Podman runs containers here only
with runc (crun fails on rlimits and cgroups) and with explicit ``--ulimit nofile/nproc``; both are
passed. An arm64 container on x86_64 runs through binfmt_misc's qemu-aarch64, CPU model pinned by
``QEMU_CPU`` (the Pi 4's Cortex-A72), and sees a Pi 4's ``/proc/cpuinfo`` (onnxruntime's CPU
detection segfaults under qemu-user on the host's x86 one).

No registry is reachable on our build machines, so each Dockerfile takes its base as the build
argument ``BASE_IMAGE`` (default: the public python slim image). The local bases are made from root
filesystems we build ourselves and import (``podman import --arch``):
  arm64  the emulated Pi's root filesystem (:mod:`edgedrive.pi.rootfs`) without its venv and edge code;
  amd64  a debootstrap of the same Debian suite with python3, pip, venv, git and CA certificates;
each finished by ``docker/local-base.Dockerfile`` into what the Dockerfiles expect of python slim:
``python`` and ``pip`` on PATH, pip allowed to install into the system Python.

Images built from the checkout are tagged by a hash of what goes into them, so a changed Dockerfile,
requirement or source file gives a new image and an unchanged one is not rebuilt. Build-time only,
the host's pip configuration, its local indexes and its CA bundle are mounted into the build.

CLI: ``python -m edgedrive.pi.containers [--params params.yaml] [--engine E] build edge|pipeline|all``
(prints the tags and image sizes as JSON).
"""

from __future__ import annotations

import argparse
import configparser
import hashlib
import io
import json
import logging
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edgedrive.core import atomic
from edgedrive.core.config import EdgeConfig
from edgedrive.core.source import REPO_DIR
from edgedrive.pi.rootfs import (
    GUEST_EDGE,
    NO_TELEMETRY,
    PI4_CPUINFO,
    Bind,
    EmulatorError,
    RootfsCache,
    cache_root,
    debian_mirror,
    drop_apt_caches,
    find_proot_tools,
    load_edge_config,
    read_stamp,
    rootfs_or_proot,
    run_step,
    write_stamp,
)

log = logging.getLogger(__name__)

REPO = REPO_DIR
DOCKER = REPO / "docker"
EDGE_DOCKERFILE = DOCKER / "edge.Dockerfile"
PIPELINE_DOCKERFILE = DOCKER / "pipeline.Dockerfile"
LOCAL_BASE_DOCKERFILE = DOCKER / "local-base.Dockerfile"
ENGINES = ("podman", "docker")
PLATFORMS = {"arm64": "linux/arm64", "amd64": "linux/amd64"}
EDGE_IMAGE = "localhost/edgedrive-edge"
PIPELINE_IMAGE = "localhost/edgedrive-pipeline"
BASE_IMAGE = "localhost/edgedrive-base"
ROOTFS_IMAGE = "localhost/edgedrive-rootfs"
AMD64_PACKAGES = ("python3", "python3-pip", "python3-venv", "git", "ca-certificates")
# What the arm64 base leaves out of the emulated Pi's rootfs: the edge venv and code belong to the image.
ARM64_EXCLUDE = ("./opt/edge-venv", "./opt/edgedrive", "./etc/edgedrive", "./models", "./.complete")
ULIMIT_CAPS = {"nofile": 65536, "nproc": 4096}
"""Upper bounds of the explicit ulimits. Seen here: runc refuses nproc=65536 (and the hard limit,
96362: "error setting rlimit type 6: operation not permitted") where 32768 works; the edge node and a
build step need a few processes, not thousands."""


class ContainerError(RuntimeError):
    """An image cannot be built or a container cannot run; the message says what to fix."""


# ---- the engine ----------------------------------------------------------------------------------
def engine_prefix(engine: str) -> list[str]:
    """The engine's command with its global flags (podman: ``--runtime runc`` when runc is installed)."""
    if engine not in ENGINES:
        raise ContainerError(f"unknown container engine {engine!r}: one of {', '.join(ENGINES)}")
    binary = shutil.which(engine)
    if binary is None:
        hint = "`apt-get install podman runc`" if engine == "podman" else "Docker Engine"
        raise ContainerError(f"{engine} is not installed ({hint})")
    if engine == "podman" and shutil.which("runc"):
        return [binary, "--runtime", "runc"]
    return [binary]


def ulimit_args() -> list[str]:
    """Explicit ``--ulimit``s for nofile and nproc: this process's hard limits, capped (see ULIMIT_CAPS)."""
    args = []
    for name, which in (("nofile", resource.RLIMIT_NOFILE), ("nproc", resource.RLIMIT_NPROC)):
        hard, cap = resource.getrlimit(which)[1], ULIMIT_CAPS[name]
        value = cap if hard == resource.RLIM_INFINITY else min(hard, cap)
        args += ["--ulimit", f"{name}={value}:{value}"]
    return args


def _engine(engine: str, args: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess:
    kwargs.setdefault("capture_output", True)
    kwargs.setdefault("text", True)
    return subprocess.run([*engine_prefix(engine), *args], stdin=subprocess.DEVNULL, **kwargs)


def image_exists(engine: str, tag: str) -> bool:
    return _engine(engine, ["image", "inspect", "--format", "{{.Id}}", tag]).returncode == 0


def image_size(engine: str, tag: str) -> int:
    """The image's size in bytes, as the engine reports it."""
    proc = _engine(engine, ["image", "inspect", "--format", "{{.Size}}", tag])
    if proc.returncode != 0:
        raise ContainerError(f"no image {tag}: {proc.stderr.strip()[-500:]}")
    return int(proc.stdout.strip())


def _stream(what: str, cmd: list[str]) -> float:
    """Run a build step with the root filesystem's step runner (its output on our stderr); seconds it took."""
    t0 = time.monotonic()
    try:
        run_step(what, cmd)
    except EmulatorError as exc:
        raise ContainerError(str(exc)) from None
    return time.monotonic() - t0


# ---- what a build may read from the host ---------------------------------------------------------
def read_pip_configs(files: Sequence[Path]) -> configparser.RawConfigParser:
    """The host's pip config files merged in pip's order (a later file's value wins); an unreadable
    file is skipped. Raw, as pip reads them: a URL's %-escapes are not interpolation."""
    merged = configparser.RawConfigParser()
    for path in files:
        try:
            merged.read(path)
        except configparser.Error:
            continue
    return merged


def _pip_config_paths(config: configparser.RawConfigParser) -> list[Path]:
    """Local paths a pip config points at (find-links, file:// indexes, constraints, cert)."""
    paths = []
    for section in config.sections():
        for value in config[section].values():
            for word in value.split():
                word = word.removeprefix("file://")
                if word.startswith("/"):
                    paths.append(Path(word))
    return paths


def build_pip_conf(config: configparser.RawConfigParser, env: Mapping[str, str]) -> str:
    """One pip.conf for the build: the host's merged config (:func:`read_pip_configs`) plus what our
    environment sets (PIP_FIND_LINKS, PIP_EXTRA_INDEX_URL, ...), which a build does not inherit. The
    host's local wheels matter: torch's CPU build is one, and PyPI's torch of the same version is a
    CUDA build."""
    merged = configparser.RawConfigParser()
    merged.read_dict(config)
    if not merged.has_section("global"):
        merged.add_section("global")
    for key, value in env.items():
        if key.startswith("PIP_") and value:
            merged["global"][key[4:].lower().replace("_", "-")] = value
    out = io.StringIO()
    merged.write(out)
    return out.getvalue()


def build_mounts(work: Path | None = None) -> list[str]:
    """``--volume`` flags (read-only) for the host's pip configuration and what it names: local
    indexes, wheel folders, the constraints file, and the CA bundle (it may hold a proxy's CA). With
    ``work``, the merged config (:func:`build_pip_conf`) is written there and mounted as /etc/pip.conf."""
    configs = [p for p in (Path("/etc/pip.conf"), Path("/etc/xdg/pip/pip.conf")) if p.is_file()]
    config = read_pip_configs(configs)
    wanted = [*_pip_config_paths(config)] + ([] if work else configs)
    if Path("/etc/xdg/pip").is_dir():
        wanted.append(Path("/etc/xdg/pip"))
    for var in ("PIP_FIND_LINKS", "PIP_CONSTRAINT"):
        wanted += [Path(w) for w in os.environ.get(var, "").split() if w.startswith("/")]
    ca = os.environ.get("PIP_CERT") or os.environ.get("SSL_CERT_FILE") or "/etc/ssl/certs/ca-certificates.crt"
    wanted.append(Path(ca))
    out: list[str] = []
    seen: set[Path] = set()
    for path in wanted:
        # a folder that holds another mount (/etc/xdg/pip and its pip.conf) is mounted once
        if path.exists() and path not in seen and not any(p in seen for p in path.parents):
            seen.add(path)
            out += ["--volume", f"{path}:{path}:ro"]
    if work is not None:
        conf = Path(work) / "pip.conf"
        conf.write_text(build_pip_conf(config, os.environ))
        out += ["--volume", f"{conf}:/etc/pip.conf:ro"]
    return out


def build_args_from_env() -> dict[str, str]:
    """Our environment's proxy settings, passed as build arguments (predefined ones: every build step
    sees them). pip's own settings reach the build through :func:`build_pip_conf` instead."""
    names = ("http_proxy", "https_proxy", "no_proxy", "HTTP_PROXY", "HTTPS_PROXY", "NO_PROXY")
    return {k: os.environ[k] for k in names if k in os.environ}


# ---- content hashes ------------------------------------------------------------------------------
def content_hash(*parts: str | bytes | Path) -> str:
    """sha256 over the parts (a Path contributes its relative name and bytes; a folder, every file)."""
    h = hashlib.sha256()

    def feed(data: bytes) -> None:
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)

    for part in parts:
        if isinstance(part, Path):
            files = sorted(p for p in part.rglob("*") if p.is_file() and "__pycache__" not in p.parts) \
                if part.is_dir() else [part]
            for f in files:
                feed(str(f.relative_to(REPO) if f.is_relative_to(REPO) else f).encode())
                feed(f.read_bytes())
        else:
            feed(part.encode() if isinstance(part, str) else part)
    return h.hexdigest()


# ---- local bases (no registry) -------------------------------------------------------------------
def amd64_rootfs(cfg: EdgeConfig, cache_dir: Path | None = None) -> Path:
    """A cached debootstrap of Debian ``cfg.debian_suite`` for amd64 with :data:`AMD64_PACKAGES`."""
    if os.geteuid() != 0:
        raise ContainerError("building the amd64 base (debootstrap) needs root")
    debootstrap = shutil.which("debootstrap")
    if debootstrap is None:
        raise ContainerError("debootstrap is missing: as root run `apt-get install debootstrap`")
    digest = content_hash("amd64 base rootfs 1", cfg.debian_suite, ",".join(AMD64_PACKAGES))
    root = (cache_dir or cache_root()) / f"amd64-rootfs-{digest[:16]}"
    if read_stamp(root, digest) is not None:
        return root
    mirror, keyring = debian_mirror(cfg.debian_suite)
    t0 = time.monotonic()
    with atomic.directory(root) as tmp:
        cmd = [debootstrap, "--arch=amd64", "--variant=minbase", f"--include={','.join(AMD64_PACKAGES)}"]
        if keyring and Path(keyring).is_file():
            cmd.append(f"--keyring={keyring}")
        cmd += [cfg.debian_suite, str(tmp)] + ([mirror] if mirror else [])
        _stream(f"debootstrap amd64 {cfg.debian_suite} from {mirror or 'the default mirror'}", cmd)
        drop_apt_caches(tmp)
        write_stamp(tmp, {"recipe_hash": digest, "build_s": round(time.monotonic() - t0, 1), "mirror": mirror})
    return root


def import_rootfs(engine: str, rootfs: Path, arch: str, tag: str, exclude: Sequence[str] = ()) -> float:
    """``tar`` the root filesystem into ``<engine> import --arch``; seconds it took."""
    tar = ["tar", "-C", str(rootfs), "--numeric-owner", *(f"--exclude={e}" for e in exclude), "-c", "."]
    log.info("importing %s (%s) as %s", rootfs, arch, tag)
    t0 = time.monotonic()
    with subprocess.Popen(tar, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL) as producer:
        args = ["import", *(["--arch", arch] if engine == "podman" else ["--platform", PLATFORMS[arch]]),
                "-", tag]
        proc = subprocess.run([*engine_prefix(engine), *args], stdin=producer.stdout, capture_output=True, text=True)
        producer.stdout.close()  # type: ignore[union-attr]
        tar_rc = producer.wait()
    if tar_rc != 0 or proc.returncode != 0:
        raise ContainerError(f"importing {rootfs} as {tag} failed (tar exit {tar_rc}): {proc.stderr.strip()[-800:]}")
    return time.monotonic() - t0


def local_base(cfg: EdgeConfig, engine: str, arch: str) -> str:
    """The tag of a python-slim-like local base for ``arch`` (built when missing)."""
    if arch == "arm64":
        cache = RootfsCache(cfg)
        runtime = rootfs_or_proot()  # as edge.runtime=rootfs would: proot when binfmt_misc is unusable
        rootfs, exclude, recipe = cache.ensure(runtime, find_proot_tools()), ARM64_EXCLUDE, cache.recipe_hash
    elif arch == "amd64":
        rootfs = amd64_rootfs(cfg)
        exclude, recipe = ("./.complete",), rootfs.name
    else:
        raise ContainerError(f"no local base for arch {arch!r}: arm64 or amd64")
    raw = f"{ROOTFS_IMAGE}:{arch}-{content_hash(recipe, arch, *exclude)[:12]}"
    tag = f"{BASE_IMAGE}:{arch}-{content_hash(raw, LOCAL_BASE_DOCKERFILE)[:12]}"
    if image_exists(engine, tag):
        return tag
    if not image_exists(engine, raw):
        import_rootfs(engine, rootfs, arch, raw, exclude)
    build_image(engine, LOCAL_BASE_DOCKERFILE, tag, platform=PLATFORMS[arch], base_image=raw, host_config=False)
    return tag


# ---- building ------------------------------------------------------------------------------------
def build_image(engine: str, dockerfile: Path, tag: str, *, platform: str, base_image: str | None,
                build_args: Mapping[str, str] | None = None, host_config: bool = True,
                extra_tags: Sequence[str] = ()) -> dict[str, Any]:
    """``<engine> build`` of ``dockerfile`` with the repository as context; tag, seconds, size."""
    args = ["build", "--platform", platform, "--network", "host", "-f", str(dockerfile), "-t", tag]
    for extra in extra_tags:
        args += ["-t", extra]
    if engine == "podman":
        # docker's image format: OCI has no HEALTHCHECK (podman drops it with a warning)
        args += ["--format", "docker", *ulimit_args()]
    all_args = {**(build_args_from_env() if host_config else {}), **(build_args or {})}
    if base_image:
        all_args["BASE_IMAGE"] = base_image
    for key, value in all_args.items():
        args += ["--build-arg", f"{key}={value}"]
    with tempfile.TemporaryDirectory(prefix="edgedrive-build-") as work:
        if host_config and engine == "podman":  # docker build has no --volume
            args += build_mounts(Path(work))
        seconds = _stream(f"{engine} build {dockerfile.name} → {tag} ({platform})",
                          [*engine_prefix(engine), *args, str(REPO)])
    return {"tag": tag, "platform": platform, "build_s": round(seconds, 1), "size_bytes": image_size(engine, tag)}


def edge_image_tag(base: str) -> str:
    """The checkout's edge image tag: a hash of its base, Dockerfile, requirements and edge code."""
    digest = content_hash(base, EDGE_DOCKERFILE, DOCKER / "edge-requirements.txt", REPO / "src/edgedrive/edge")
    return f"{EDGE_IMAGE}:{digest[:12]}"


def ensure_edge_image(cfg: EdgeConfig, engine: str | None = None) -> str:
    """``cfg.image`` when set (used as it is), else the checkout's edge image, built when missing."""
    engine = engine or cfg.container_engine
    if cfg.image:
        if not image_exists(engine, cfg.image):
            raise ContainerError(f"edge.image {cfg.image} is not in {engine}'s image store (build or pull it)")
        return cfg.image
    base = local_base(cfg, engine, "arm64")
    tag = edge_image_tag(base)
    if not image_exists(engine, tag):
        build_image(engine, EDGE_DOCKERFILE, tag, platform=PLATFORMS["arm64"], base_image=base,
                    extra_tags=[f"{EDGE_IMAGE}:latest"])
    return tag


def ensure_pipeline_image(cfg: EdgeConfig, engine: str | None = None) -> str:
    engine = engine or cfg.container_engine
    base = local_base(cfg, engine, "amd64")
    digest = content_hash(base, PIPELINE_DOCKERFILE, REPO / "pyproject.toml", REPO / "README.md", REPO / "src")
    tag = f"{PIPELINE_IMAGE}:{digest[:12]}"
    if not image_exists(engine, tag):
        # no PyTorch CPU index here: torch comes from the host's local wheels, mounted for the build
        build_image(engine, PIPELINE_DOCKERFILE, tag, platform=PLATFORMS["amd64"], base_image=base,
                    build_args={"TORCH_INDEX_URL": ""}, extra_tags=[f"{PIPELINE_IMAGE}:latest"])
    return tag


# ---- running the edge node -----------------------------------------------------------------------
def pi_cpuinfo(cache_dir: Path | None = None) -> Path:
    """A Pi 4's /proc/cpuinfo in the cache, to mount over the container's."""
    path = (cache_dir or cache_root()) / "pi4-cpuinfo"
    if not path.is_file() or path.read_text() != PI4_CPUINFO:
        atomic.write_text(path, PI4_CPUINFO)
        path.chmod(0o644)
    return path


def run_command(cfg: EdgeConfig, image: str, argv: Sequence[str], binds: Sequence[Bind],
                env: Mapping[str, str] | None = None, program: str = "python") -> list[str]:
    """The host command line that runs ``program argv...`` in the arm64 edge container: host network
    (the server prints the port it bound), the binds, QEMU_CPU, onnxruntime's telemetry off and the
    Pi's cpuinfo; removed on exit."""
    engine = cfg.container_engine
    cmd = [*engine_prefix(engine), "run", "--rm", "-i", "--network", "host", "--platform", PLATFORMS["arm64"]]
    if engine == "podman":
        cmd += ulimit_args()
    elif any(b.writable or b.secret for b in binds):
        # docker has no U: run as the host user who owns the writable or secret bind (the image's user
        # is 10001, and a key file is readable by its owner only)
        cmd += ["--user", f"{os.getuid()}:{os.getgid()}"]
    for key, value in {"QEMU_CPU": cfg.qemu_cpu, **NO_TELEMETRY, **(env or {})}.items():
        cmd += ["--env", f"{key}={value}"]
    cmd += ["--volume", f"{pi_cpuinfo()}:/proc/cpuinfo:ro"]
    for bind in binds:
        if bind.guest == GUEST_EDGE:  # the image carries its own edge code
            continue
        # The image runs as a non-root user: podman's U hands a writable bind (a stage's temporary
        # work folder) or a secret one (a private copy of the key file, mode 0600) to that user; with
        # docker the container runs as the file's owner instead.
        if bind.writable or bind.secret:
            mode = ("rw" if bind.writable else "ro") + (",U" if engine == "podman" else "")
        else:
            mode = "ro"
        cmd += ["--volume", f"{bind.host}:{bind.guest}:{mode}"]
    return [*cmd, "--entrypoint", program, image, *argv]


# ---- CLI -----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.pi.containers", description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("build",))
    parser.add_argument("what", nargs="?", choices=("edge", "pipeline", "all"), default="all")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--engine", choices=ENGINES, help="override edge.container_engine")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[containers] %(levelname)s %(message)s")
    cfg = load_edge_config(args.params)
    engine = args.engine or cfg.container_engine
    try:
        out: dict[str, Any] = {"engine": engine}
        t0 = time.monotonic()
        if args.what in ("edge", "all"):
            tag = ensure_edge_image(cfg, engine)
            out["edge"] = {"tag": tag, "size_bytes": image_size(engine, tag)}
        if args.what in ("pipeline", "all"):
            tag = ensure_pipeline_image(cfg, engine)
            out["pipeline"] = {"tag": tag, "size_bytes": image_size(engine, tag)}
        out["seconds"] = round(time.monotonic() - t0, 1)
        print(json.dumps(out, indent=2))
    except (ContainerError, EmulatorError) as exc:
        print(f"[containers] error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
