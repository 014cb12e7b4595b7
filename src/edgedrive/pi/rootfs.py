"""The emulated Raspberry Pi 4's root filesystem: an arm64 Debian built by debootstrap, run by qemu-user,
and its cache.

What ``docker run --platform linux/arm64`` does, without a registry: binfmt_misc hands every aarch64
binary to ``qemu-aarch64`` (CPU model pinned by ``QEMU_CPU``, the Pi 4's Cortex-A72), and the process
sees an arm64 Debian ``bookworm`` with Python 3.11, a venv holding ``docker/edge-requirements.txt``
and only ``src/edgedrive/edge`` of our code. ``docker/edge.Dockerfile`` describes the same image.

The root filesystem is cached outside the repo in ``${EDGEDRIVE_CACHE:-~/.cache/edgedrive}/
pi-rootfs-<hash16>``, keyed by :func:`recipe_hash`; it is built in a temporary directory beside that
and renamed into place with a ``.complete`` stamp (JSON: what was built and how long it took)
written last, so an interrupted build is never used (:class:`RootfsCache`).

Also here, as both the runtimes (:mod:`edgedrive.pi.runtimes`) and the container path
(:mod:`edgedrive.pi.containers`) use them: the guest's paths, the binds, the command lines that run a
program inside the root filesystem (chroot in a private mount namespace, or proot), the host checks,
the build step runner and :class:`EmulatorError`.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shlex
import shutil
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple

from edgedrive.core import atomic
from edgedrive.core.config import EdgeConfig
from edgedrive.core.source import REPO_DIR

log = logging.getLogger(__name__)

REPO = REPO_DIR
EDGE_REQUIREMENTS = REPO / "docker" / "edge-requirements.txt"
BINFMT_DIR = Path("/proc/sys/fs/binfmt_misc")

# Bump RECIPE_VERSION whenever the build steps below change what ends up in the root filesystem:
# it is hashed into the cache key, so every machine rebuilds.
RECIPE_VERSION = 1
ARCH = "arm64"
VARIANT = "minbase"
PACKAGES = ("python3", "python3-venv", "python3-pip")
# Wheels only: both pins have aarch64 cp311 wheels; compiling anything under emulation takes hours.
PIP_FLAGS = ("--no-cache-dir", "--only-binary=:all:", "--progress-bar", "off")

GUEST_VENV = "/opt/edge-venv"
GUEST_PYTHON = f"{GUEST_VENV}/bin/python"
GUEST_SRC = "/opt/edgedrive"  # PYTHONPATH: holds edgedrive/__init__.py (empty) and the edge/ mount
GUEST_EDGE = f"{GUEST_SRC}/edgedrive/edge"
GUEST_ETC = "/etc/edgedrive"
GUEST_CPUINFO = f"{GUEST_ETC}/cpuinfo"
GUEST_REQUIREMENTS = f"{GUEST_ETC}/edge-requirements.txt"
GUEST_FREEZE = f"{GUEST_ETC}/edge-freeze.txt"
GUEST_PATH = f"{GUEST_VENV}/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
NO_TELEMETRY = {"ORT_DISABLE_TELEMETRY": "1"}
"""Every edge node and counted guest runs with onnxruntime's telemetry off. onnxruntime 1.32 on Linux
records 1DS telemetry events by default (a device id in ~/.cache/Microsoft/DeveloperTools, a
background uploader): about 480 guest instructions of bookkeeping in every ``run`` and, now and then
on a wall-clock schedule, several thousand more. That work moved the emulated latencies and made the
instruction count depend on the host's timing (docs/reproducibility.md, "Telemetry"); an edge device
has no business phoning home either."""

RECIPE = f"""edgedrive emulated Pi root filesystem, recipe {RECIPE_VERSION}
debootstrap --arch={ARCH} --foreign --variant={VARIANT} --include={",".join(PACKAGES)} <suite> <dir> <mirror>
chroot <dir> /debootstrap/debootstrap --second-stage
python3 -m venv {GUEST_VENV}
{GUEST_VENV}/bin/pip install {" ".join(PIP_FLAGS)} -r {GUEST_REQUIREMENTS}
{GUEST_SRC}/edgedrive/__init__.py (empty), mount point {GUEST_EDGE}, {GUEST_CPUINFO}
"""


def _pi4_cpuinfo() -> str:
    # What a Pi 4 Model B (8 GB, BCM2711, 4x Cortex-A72 r0p3) shows under a 64-bit kernel. The arm64
    # kernel prints no "model name" line (the 32-bit one prints "ARMv7 Processor rev 3 (v7l)");
    # the board is named by the Hardware/Revision/Model lines at the end.
    cpu = ("processor\t: {n}\nBogoMIPS\t: 108.00\nFeatures\t: fp asimd evtstrm crc32 cpuid\n"
           "CPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x0\nCPU part\t: 0xd08\n"
           "CPU revision\t: 3\n\n")
    board = ("Hardware\t: BCM2835\nRevision\t: d03114\nSerial\t\t: 10000000edd0e000\n"
             "Model\t\t: Raspberry Pi 4 Model B Rev 1.4\n")
    return "".join(cpu.format(n=n) for n in range(4)) + board


PI4_CPUINFO = _pi4_cpuinfo()
"""Bind-mounted over /proc/cpuinfo: qemu 7.2 shows the host's x86 cpuinfo, and onnxruntime's CPU
detection segfaults on import unless it reads an ARM one."""


class EmulatorError(RuntimeError):
    """The emulated Pi cannot be built or run; the message says what to fix."""


class Bind(NamedTuple):
    """A host path seen inside the emulated Pi."""

    host: Path
    guest: str
    writable: bool = False
    secret: bool = False
    """Read-only, and readable by the node's own user only (a key file): the container runtime hands it
    to the image's user (podman ``U``; docker runs as the file's owner)."""


def parse_binds(binds: Mapping[Path | str, str] | None) -> list[Bind]:
    """``{host: guest}``, read-only unless the guest path ends in ``:rw`` (``:ro`` is also accepted;
    ``:secret`` is read-only and for the node's user alone, see :class:`Bind`)."""
    out = []
    for host, guest in (binds or {}).items():
        writable = secret = False
        if guest.endswith(":secret"):
            guest, secret = guest[: -len(":secret")], True
        elif guest.endswith((":rw", ":ro")):
            guest, mode = guest[:-3], guest[-2:]
            writable = mode == "rw"
        if not guest.startswith("/"):
            raise ValueError(f"guest path {guest!r} of bind {host} must be absolute")
        host = Path(host).resolve()
        if not host.exists():
            raise FileNotFoundError(f"bind source {host} does not exist")
        out.append(Bind(host, guest.rstrip("/") or "/", writable, secret))
    return out


# ---------------------------------------------------------------------------------------------
# The recipe and the cache


def recipe_hash(cfg: EdgeConfig, requirements: Path = EDGE_REQUIREMENTS) -> str:
    """sha256 over everything that defines the root filesystem: the recipe, the Debian suite, the
    edge requirements' text and the Pi cpuinfo."""
    h = hashlib.sha256()
    for part in (RECIPE, cfg.debian_suite, Path(requirements).read_text(), PI4_CPUINFO):
        data = part.encode()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def cache_root() -> Path:
    """``${EDGEDRIVE_CACHE:-~/.cache/edgedrive}``."""
    return Path(os.environ.get("EDGEDRIVE_CACHE") or Path.home() / ".cache" / "edgedrive").expanduser()


def build_time_hint(cache: Path) -> str:
    """How long a build takes, from the stamps of the builds in ``cache`` (the last one measured), for
    the log line that starts a build."""
    stamps = [s for d in sorted(Path(cache).glob("pi-rootfs-*")) if (s := read_stamp(d)) and "build_s" in s]
    if not stamps:
        return "expect tens of minutes"
    last = max(stamps, key=lambda s: s.get("built_at", ""))
    return f"the last build in this cache took {last['build_s'] / 60:.0f} min"


def read_stamp(rootfs: Path, recipe: str | None = None) -> dict[str, Any] | None:
    """The ``.complete`` stamp of a finished build, or None: missing, half-built, or (given
    ``recipe``) built from another recipe."""
    try:
        stamp = json.loads((Path(rootfs) / ".complete").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(stamp, dict) or (recipe is not None and stamp.get("recipe_hash") != recipe):
        return None
    return stamp


def write_stamp(rootfs: Path, stamp: dict[str, Any]) -> None:
    """The ``.complete`` stamp that :func:`read_stamp` reads. Write it last: a directory without it is
    a half-built one and is never used."""
    (Path(rootfs) / ".complete").write_text(json.dumps(stamp, indent=2, sort_keys=True) + "\n")


APT_CACHES = ("var/cache/apt/archives", "var/lib/apt/lists")


def drop_apt_caches(rootfs: Path) -> None:
    """Delete the downloaded packages and package lists under ``rootfs`` (apt's lock files stay)."""
    for junk in APT_CACHES:
        for path in (Path(rootfs) / junk).glob("*"):
            if path.is_file() and path.name != "lock":
                path.unlink()


def _incomplete_dirs(rootfs: Path, recipe: str | None = None) -> list[Path]:
    """The half-built leftovers of ``rootfs``: the dir itself without a valid stamp and stray temp dirs."""
    leftovers = sorted(rootfs.parent.glob(f".{rootfs.name}.*.tmp"))
    if rootfs.exists() and read_stamp(rootfs, recipe) is None:
        leftovers.append(rootfs)
    return leftovers


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _disk_usage(root: Path) -> int:
    """Bytes on disk under ``root`` (each hard-linked inode once, symlinks not followed)."""
    seen, total = set(), 0
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            st = os.lstat(os.path.join(dirpath, name))
            if (st.st_dev, st.st_ino) not in seen:
                seen.add((st.st_dev, st.st_ino))
                total += st.st_blocks * 512
    return total


# ---------------------------------------------------------------------------------------------
# Host checks


def check_binfmt(binfmt_dir: Path = BINFMT_DIR) -> None:
    """Raise EmulatorError unless binfmt_misc is mounted and qemu-aarch64 is registered, enabled and
    usable inside a chroot (the F flag: the interpreter is opened at registration)."""
    binfmt_dir = Path(binfmt_dir)
    status = binfmt_dir / "status"
    if not status.is_file():
        raise EmulatorError(
            f"binfmt_misc is not mounted at {binfmt_dir}: as root run "
            f"`mount -t binfmt_misc binfmt_misc {binfmt_dir}` then `update-binfmts --enable qemu-aarch64` "
            "(Debian packages qemu-user-static binfmt-support)")
    if status.read_text().strip() != "enabled":
        raise EmulatorError(f"binfmt_misc is disabled: as root run `echo 1 > {status}`")
    entry = binfmt_dir / "qemu-aarch64"
    if not entry.is_file():
        raise EmulatorError(
            f"qemu-aarch64 is not registered with binfmt_misc ({entry} missing): as root run "
            "`update-binfmts --enable qemu-aarch64` (after `apt-get install qemu-user-static binfmt-support`)")
    lines = entry.read_text().splitlines()
    if not lines or lines[0].strip() != "enabled":
        raise EmulatorError(f"qemu-aarch64 is registered but disabled ({entry}): as root run "
                            "`update-binfmts --enable qemu-aarch64`")
    fields = dict(line.split(None, 1) for line in lines[1:] if " " in line)
    if "F" not in fields.get("flags:", ""):
        raise EmulatorError(
            f"qemu-aarch64 is registered without the F (fix-binary) flag ({entry}: flags "
            f"{fields.get('flags:', '').strip() or 'none'}), so its interpreter "
            f"{fields.get('interpreter', '?').strip()} cannot be found inside a chroot: reinstall "
            "Debian's qemu-user-static (it registers with F) and run `update-binfmts --enable qemu-aarch64`")


def check_root(what: str) -> None:
    """Raise EmulatorError unless this process is root; ``what`` names what needs it."""
    if os.geteuid() != 0:
        raise EmulatorError(f"{what} needs root (mount namespace, chroot); run as root, or use edge.runtime=proot")


def _which(name: str) -> str | None:
    # debootstrap lives in /usr/sbin, which a non-root PATH often lacks.
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin")


def find_proot_tools(proot_bin: str = "proot") -> tuple[str, str] | None:
    """(proot, qemu-aarch64-static) as found on PATH (or /usr/sbin, /sbin), or None when either is missing."""
    proot, qemu = _which(proot_bin), _which("qemu-aarch64-static")
    return (proot, qemu) if proot and qemu else None


def debian_mirror(suite: str, apt_dir: Path = Path("/etc/apt")) -> tuple[str | None, str | None]:
    """(mirror URI, keyring path or None) of the first apt source that serves ``suite``, from the
    deb822 ``*.sources`` files, then the one-line ``sources.list`` format; (None, None) when apt
    names none (debootstrap then uses its default mirror)."""
    for path in sorted((apt_dir / "sources.list.d").glob("*.sources")):
        for stanza in path.read_text().split("\n\n"):
            fields: dict[str, str] = {}
            key = None
            for line in stanza.splitlines():
                if line.startswith("#") or not line.strip():
                    continue
                if line[0].isspace() and key:  # a continuation line
                    fields[key] += "\n" + line.strip()
                    continue
                key, _, value = line.partition(":")
                key = key.strip().lower()
                fields[key] = value.strip()
            if (fields.get("enabled", "yes").lower() != "no" and "deb" in fields.get("types", "").split()
                    and suite in fields.get("suites", "").split() and fields.get("uris")):
                keyring = fields.get("signed-by", "")
                return fields["uris"].split()[0], keyring if keyring.startswith("/") else None
    lists = [apt_dir / "sources.list", *sorted((apt_dir / "sources.list.d").glob("*.list"))]
    for path in lists:
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            words = line.split("#", 1)[0].split()
            if words[:1] != ["deb"]:
                continue
            words = words[1:]
            if words and words[0].startswith("["):  # [arch=... signed-by=...]
                while words and not words[0].endswith("]"):
                    words.pop(0)
                words = words[1:]
            if len(words) >= 2 and words[1] == suite:
                return words[0], None
    return None, None


def _check_mirror(mirror: str, suite: str) -> None:
    url = f"{mirror.rstrip('/')}/dists/{suite}/Release"
    try:
        with urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=30):
            pass
    except (urllib.error.URLError, OSError) as exc:
        raise EmulatorError(f"no network, or the Debian mirror is unreachable: {url}: {exc}") from None


# ---------------------------------------------------------------------------------------------
# Command lines


def env_args(env: Mapping[str, str]) -> list[str]:
    """``env`` as ``KEY=value`` words for env(1)."""
    return [f"{k}={v}" for k, v in env.items()]


def rootfs_command(rootfs: Path, program: str, argv: Sequence[str], binds: Sequence[Bind],
                   env: Mapping[str, str], cpuinfo: bool = True) -> list[str]:
    """unshare + mount --bind + chroot. The mounts live in a private mount namespace owned by the
    process itself (every step execs), so they vanish with it, however it ends."""
    r = str(rootfs)
    lines = ["set -e", f"mount -t proc proc {shlex.quote(r + '/proc')}"]
    if cpuinfo:
        lines.append(f"mount --bind {shlex.quote(r + GUEST_CPUINFO)} {shlex.quote(r + '/proc/cpuinfo')}")
    lines.append(f"mount --rbind /dev {shlex.quote(r + '/dev')}")
    lines.append(f"mount --bind /sys {shlex.quote(r + '/sys')}")
    lines.append(f"mount -o remount,bind,ro {shlex.quote(r + '/sys')}")
    for bind in binds:
        target = shlex.quote(r + bind.guest)
        if bind.host.is_dir():
            lines.append(f"mkdir -p {target}")
        else:
            lines.append(f"[ -e {target} ] || {{ mkdir -p {shlex.quote(str(Path(r + bind.guest).parent))}; "
                         f": > {target}; }}")
        lines.append(f"mount --bind {shlex.quote(str(bind.host))} {target}")
        if not bind.writable:
            lines.append(f"mount -o remount,bind,ro {target}")
    lines.append(f"exec env -i {' '.join(map(shlex.quote, env_args(env)))} "
                 f"chroot {shlex.quote(r)} {shlex.quote(program)} \"$@\"")
    return ["unshare", "--mount", "--propagation", "private", "--",
            "/bin/sh", "-c", "\n".join(lines), "edgedrive-pi", *argv]


def proot_command(rootfs: Path, program: str, argv: Sequence[str], binds: Sequence[Bind],
                  env: Mapping[str, str], tools: tuple[str, str], cpuinfo: bool = True) -> list[str]:
    """``proot -q qemu-aarch64-static`` with a clean environment (the host's PROOT_* settings kept);
    every bind is writable (proot has no read-only binds)."""
    proot, qemu = tools
    host_env = {k: v for k, v in os.environ.items() if k.startswith("PROOT_")}
    cmd = ["env", "-i", *env_args({**host_env, **env}), proot, "-q", qemu, "-r", str(rootfs), "-w", "/",
           "-b", "/dev", "-b", "/proc", "-b", "/sys"]
    if cpuinfo:
        cmd += ["-b", f"{rootfs}{GUEST_CPUINFO}:/proc/cpuinfo"]
    for bind in binds:
        cmd += ["-b", f"{bind.host}:{bind.guest}"]
    return [*cmd, program, *argv]


# ---------------------------------------------------------------------------------------------
# Building


def guest_env(cfg: EdgeConfig, extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The whole environment of a guest process: PATH (the venv first), HOME, LANG, QEMU_CPU,
    PYTHONPATH and onnxruntime's telemetry off (:data:`NO_TELEMETRY`), then ``extra``."""
    return {"PATH": GUEST_PATH, "HOME": "/root", "LANG": "C.UTF-8", "QEMU_CPU": cfg.qemu_cpu,
            "PYTHONPATH": GUEST_SRC, **NO_TELEMETRY, **(extra or {})}


def run_step(what: str, cmd: list[str], **kwargs: Any) -> subprocess.CompletedProcess:
    """Run one build step, its output on our stderr, logging its start and duration; EmulatorError
    naming ``what`` when it fails."""
    log.info("%s ...", what)
    t0 = time.monotonic()
    # The steps' own output is the progress log: it goes to our stderr (the fd, whatever sys.stderr is).
    proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=2, stderr=2, **kwargs)
    if proc.returncode != 0:
        raise EmulatorError(f"{what} failed (exit {proc.returncode}): {shlex.join(cmd)[:500]}")
    log.info("%s done in %.0f s", what, time.monotonic() - t0)
    return proc


def _copy_host_config(dest: Path) -> str | None:
    """Copy what the chroot's network tools need from the host: resolv.conf, pip's config (it may
    point at local indexes) and the host's CA bundle (it may hold a proxy's CA). Returns the guest
    path of that bundle, used as PIP_CERT during the build only."""
    def put(src: Path, guest: str) -> None:
        target = Path(str(dest) + guest)
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.is_symlink() or target.is_file():
            target.unlink()
        shutil.copyfile(src, target)

    if Path("/etc/resolv.conf").exists():
        put(Path("/etc/resolv.conf"), "/etc/resolv.conf")
    if Path("/etc/pip.conf").is_file():
        put(Path("/etc/pip.conf"), "/etc/pip.conf")
    if Path("/etc/xdg/pip").is_dir():
        shutil.copytree("/etc/xdg/pip", Path(str(dest) + "/etc/xdg/pip"), dirs_exist_ok=True)
    bundle = os.environ.get("PIP_CERT") or os.environ.get("SSL_CERT_FILE") or "/etc/ssl/certs/ca-certificates.crt"
    if Path(bundle).is_file():
        put(Path(bundle), f"{GUEST_ETC}/build-ca.crt")
        return f"{GUEST_ETC}/build-ca.crt"
    return None


def _passthrough_env() -> dict[str, str]:
    """Proxy and index settings of the host's environment that pip inside should also see."""
    names = ("http_proxy", "https_proxy", "no_proxy", "HTTP_PROXY", "HTTPS_PROXY", "NO_PROXY",
             "PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_TRUSTED_HOST", "PIP_DEFAULT_TIMEOUT")
    return {k: os.environ[k] for k in names if k in os.environ}


# What the inside sees: machine, CPU part, package versions and import times, as one JSON line.
CHECK_SCRIPT = r"""
import importlib.util, json, platform, sys, time
t0 = time.perf_counter(); import numpy; t1 = time.perf_counter()
import onnxruntime; t2 = time.perf_counter()
parts = sorted({l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("CPU part")})
print(json.dumps({"machine": platform.machine(), "python": platform.python_version(), "cpu_part": parts,
                  "numpy": numpy.__version__, "onnxruntime": onnxruntime.__version__,
                  "providers": onnxruntime.get_available_providers(),
                  "numpy_import_s": t1 - t0, "onnxruntime_import_s": t2 - t1,
                  "torch_importable": importlib.util.find_spec("torch") is not None}))
"""


def _pins(requirements: Path) -> dict[str, str]:
    pins = {}
    for line in Path(requirements).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            if not sep:
                raise EmulatorError(f"{requirements}: {line!r} is not an exact pin (name==version)")
            pins[name.strip().lower()] = version.strip()
    return pins


def build_rootfs(cfg: EdgeConfig, rootfs: Path, requirements: Path = EDGE_REQUIREMENTS, *,
                 runtime: str = "rootfs", proot_tools: tuple[str, str] | None = None) -> dict[str, Any]:
    """Build the root filesystem at ``rootfs`` (in a temporary dir beside it, renamed into place with
    its ``.complete`` stamp written last); returns the stamp. ``runtime`` runs the second stage and
    the venv under chroot+binfmt (``rootfs``) or under proot (``proot``, still root for debootstrap)."""
    check_root("building the emulated Pi (debootstrap)")
    debootstrap = _which("debootstrap")
    if debootstrap is None:
        raise EmulatorError("debootstrap is missing: as root run `apt-get install debootstrap`")
    if _which("unshare") is None:
        raise EmulatorError("unshare is missing (util-linux)")
    mirror, keyring = debian_mirror(cfg.debian_suite)
    _check_mirror(mirror or "http://deb.debian.org/debian", cfg.debian_suite)
    digest = recipe_hash(cfg, requirements)
    pins = _pins(requirements)
    t_start = time.monotonic()
    log.info("building the emulated Pi (%s %s, %s) into %s; debootstrap's second stage and pip run under "
             "qemu: %s", cfg.debian_suite, ARCH, runtime, rootfs, build_time_hint(Path(rootfs).parent))
    with atomic.directory(rootfs) as tmp:
        first = [debootstrap, f"--arch={ARCH}", "--foreign", f"--variant={VARIANT}",
                 f"--include={','.join(PACKAGES)}"]
        if keyring and Path(keyring).is_file():
            first.append(f"--keyring={keyring}")
        first += [cfg.debian_suite, str(tmp)] + ([mirror] if mirror else [])
        run_step(f"debootstrap first stage from {mirror or 'the default mirror'}", first)

        env = guest_env(cfg)
        del env["PYTHONPATH"]

        def inside(program: str, argv: list[str], step_env: Mapping[str, str], cpuinfo: bool) -> list[str]:
            if runtime == "proot":
                assert proot_tools is not None
                # We are root (debootstrap needs it), so a guest's mount is real: keep any private.
                return ["unshare", "--mount", "--propagation", "private", "--",
                        *proot_command(tmp, program, argv, [], step_env, proot_tools, cpuinfo)]
            return rootfs_command(tmp, program, argv, [], step_env, cpuinfo)

        if runtime == "proot":
            # proot 5.3 does not translate faccessat2, so the script's `[ -x /debootstrap/debootstrap ]`
            # probes the host's path and it then looks for its functions in the wrong place.
            second = inside("/debootstrap/debootstrap", ["--second-stage"],
                            {**env, "DEBOOTSTRAP_DIR": "/debootstrap"}, cpuinfo=False)
        else:
            # debootstrap mounts /proc and /sys itself; the namespace keeps them off the host.
            second = ["unshare", "--mount", "--propagation", "private", "--", "env", "-i",
                      *env_args(env), "chroot", str(tmp), "/debootstrap/debootstrap", "--second-stage"]
        run_step("debootstrap second stage (emulated)", second)

        etc = Path(str(tmp) + GUEST_ETC)
        etc.mkdir(parents=True, exist_ok=True)
        (etc / "cpuinfo").write_text(PI4_CPUINFO)
        shutil.copyfile(requirements, Path(str(tmp) + GUEST_REQUIREMENTS))
        Path(str(tmp) + GUEST_EDGE).mkdir(parents=True, exist_ok=True)
        Path(str(tmp) + GUEST_SRC + "/edgedrive/__init__.py").write_text("")
        Path(str(tmp) + "/models").mkdir(exist_ok=True)
        ca = _copy_host_config(tmp)
        pip_env = {**env, **_passthrough_env(), **({"PIP_CERT": ca} if ca else {})}
        script = (f"set -e; python3 -m venv {GUEST_VENV}; "
                  f"{GUEST_VENV}/bin/pip install {' '.join(PIP_FLAGS)} -r {GUEST_REQUIREMENTS}; "
                  f"{GUEST_VENV}/bin/pip freeze --all > {GUEST_FREEZE}")
        try:
            run_step(f"venv {GUEST_VENV} and pip install -r edge-requirements.txt (emulated)",
                      inside("/bin/sh", ["-c", script], pip_env, cpuinfo=True))
        except EmulatorError as exc:
            raise EmulatorError(f"{exc}\npip inside the emulated Pi failed: no network, an unreachable index, "
                                f"or a pin without an aarch64 cp311 wheel (see pip's output above)") from None
        if ca:
            Path(str(tmp) + ca).unlink()
        drop_apt_caches(tmp)

        check = subprocess.run(inside(GUEST_PYTHON, ["-c", CHECK_SCRIPT], env, cpuinfo=True),
                               capture_output=True, text=True, stdin=subprocess.DEVNULL)
        if check.returncode != 0:
            raise EmulatorError(f"the built rootfs fails its import check (exit {check.returncode}):\n"
                                f"{check.stderr[-2000:]}")
        info = json.loads(check.stdout.strip().splitlines()[-1])
        got = {"numpy": info["numpy"], "onnxruntime": info["onnxruntime"]}
        if any(got[name] != pins.get(name, got[name]) for name in got):
            raise EmulatorError(f"the rootfs has {got}, edge-requirements.txt pins {pins}")
        stamp = {
            "recipe_hash": digest,
            "recipe_version": RECIPE_VERSION,
            "debian_suite": cfg.debian_suite,
            "mirror": mirror,
            "built_with": runtime,
            "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "build_s": round(time.monotonic() - t_start, 1),
            "size_bytes": _disk_usage(tmp),
            "requirements": Path(requirements).read_text(),
            "freeze": Path(str(tmp) + GUEST_FREEZE).read_text().split(),
            "check_emulated": info,
        }
        write_stamp(tmp, stamp)
    log.info("emulated Pi built in %.0f s, %.0f MB, onnxruntime imports in %.1f s (emulated): %s",
             stamp["build_s"], stamp["size_bytes"] / 1e6, info["onnxruntime_import_s"], rootfs)
    return stamp




# ---------------------------------------------------------------------------------------------
# The cached root filesystem


class RootfsCache:
    """One recipe's root filesystem in the cache: where it is, whether it is complete, and its build
    (under a lock, so concurrent processes build it once)."""

    def __init__(self, cfg: EdgeConfig, cache_dir: Path | None = None,
                 requirements: Path = EDGE_REQUIREMENTS) -> None:
        self.cfg = cfg
        self.cache_dir = Path(cache_dir) if cache_dir is not None else cache_root()
        self.requirements = Path(requirements)
        self.recipe_hash = recipe_hash(cfg, self.requirements)
        self.path = self.cache_dir / f"pi-rootfs-{self.recipe_hash[:16]}"

    def stamp(self) -> dict[str, Any] | None:
        """The ``.complete`` stamp of the cached rootfs, or None when it is missing or half-built."""
        return read_stamp(self.path, self.recipe_hash)

    def discard_incomplete(self) -> list[Path]:
        """Remove half-built leftovers of this recipe's rootfs (call with the build lock held)."""
        leftovers = _incomplete_dirs(self.path, self.recipe_hash)
        for path in leftovers:
            log.warning("discarding half-built %s", path)
            shutil.rmtree(path)
        return leftovers

    def ensure(self, runtime: Literal["rootfs", "proot"] = "rootfs",
               proot_tools: tuple[str, str] | None = None) -> Path:
        """The root filesystem, built first when missing or half-built; ``runtime`` and ``proot_tools``
        say how the build runs its emulated steps (see :func:`build_rootfs`)."""
        if self.stamp() is not None:
            return self.path
        with _locked(self.cache_dir / f".{self.path.name}.lock"):
            if self.stamp() is None:  # another process may have built it while we waited
                self.discard_incomplete()
                others = sorted(p.name for p in self.cache_dir.glob("pi-rootfs-*") if p != self.path)
                if others:
                    log.info("older emulated Pi builds in %s (remove when unused): %s", self.cache_dir, others)
                build_rootfs(self.cfg, self.path, self.requirements, runtime=runtime, proot_tools=proot_tools)
        return self.path


def rootfs_or_proot(binfmt_dir: Path = BINFMT_DIR, proot_bin: str = "proot") -> Literal["rootfs", "proot"]:
    """How this host runs the root filesystem's arm64 programs: ``rootfs`` (chroot, binfmt_misc's
    qemu-aarch64; needs root) when it can, else ``proot`` (rootless, logged as a fallback) when
    installed; EmulatorError, saying what is missing, when neither is usable."""
    try:
        check_binfmt(binfmt_dir)
        check_root("edge.runtime=rootfs")
    except EmulatorError as exc:
        if find_proot_tools(proot_bin) is None:
            raise EmulatorError(f"{exc}; the rootless fallback proot is not installed either "
                                "(`apt-get install proot qemu-user-static`)") from None
        log.warning("%s; falling back to proot (rootless, slower)", exc)
        return "proot"
    return "rootfs"


# ---------------------------------------------------------------------------------------------
# Configuration for the command lines


def load_edge_config(params: Path) -> EdgeConfig:
    """The ``edge`` group of a composed config (``params.yaml``); ``conf/edge/emulated_pi.yaml`` when
    ``params`` is missing."""
    if params.is_file():
        from edgedrive.core.config import load

        return load(params).edge
    import yaml

    return EdgeConfig(**yaml.safe_load((REPO / "conf" / "edge" / "emulated_pi.yaml").read_text()))
