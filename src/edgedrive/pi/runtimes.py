"""The runtimes that run the edge node's commands (``edge.runtime``): one class each behind
:class:`Runtime`, and :func:`make_runtime`, which picks the one a config asks for.

Runtimes (``edge.runtime``):
  rootfs  a private mount namespace (``unshare --mount --propagation private``) with bind mounts, then
          ``chroot``; the mounts vanish with the process, however it ends. Needs root and binfmt_misc.
  proot   the rootless fallback: ``proot -q qemu-aarch64-static``. Chosen automatically, and logged,
          when ``rootfs`` is asked for but binfmt_misc (or root) is unavailable and proot is installed.
          proot has no read-only binds: every bind is writable there.
  host    no emulation: the host's ``sys.executable`` with the repo's ``src`` on PYTHONPATH (for
          comparisons and fast tests); binds are not remapped, pass host paths.
  container  the arm64 edge image (``docker/edge.Dockerfile``) run by podman or docker under qemu
          (:mod:`edgedrive.pi.containers`); built from this checkout when ``edge.image`` is empty. The
          image carries its own edge code: the checkout's is not mounted.
  remote  a real Pi at ``edge.host``: nothing runs here, and :func:`make_runtime` refuses it.

rootfs and proot run the cached root filesystem of :mod:`edgedrive.pi.rootfs`, with the checkout's
``src/edgedrive/edge`` bind-mounted read-only at ``/opt/edgedrive/edgedrive/edge``.

Emulated timings are not Pi timings (FP32 goes through software float): label them ``emulated``
(:func:`timing_label`; :func:`is_emulated` says which runtimes are).
"""

from __future__ import annotations

import abc
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import ClassVar

from edgedrive.core.config import EdgeConfig
from edgedrive.pi.containers import ContainerError, engine_prefix, ensure_edge_image, run_command
from edgedrive.pi.rootfs import (
    BINFMT_DIR,
    GUEST_EDGE,
    GUEST_PYTHON,
    NO_TELEMETRY,
    Bind,
    EmulatorError,
    RootfsCache,
    check_binfmt,
    env_args,
    find_proot_tools,
    guest_env,
    parse_binds,
    proot_command,
    rootfs_command,
    rootfs_or_proot,
)

REMOTE = "remote"

Binds = Mapping[Path | str, str] | None
"""``{host path: guest path}``, read-only unless the guest path ends in ``:rw`` (see
:func:`edgedrive.pi.rootfs.parse_binds`)."""


class Runtime(abc.ABC):
    """Runs a program on the edge node: ``/opt/edge-venv/bin/python`` (or another) with binds and an
    environment. ``repo_src`` is the checkout's ``src`` directory."""

    name: ClassVar[str]
    """The ``edge.runtime`` value this class implements."""
    emulated: ClassVar[bool] = True
    """Whether the node runs under qemu, so that its timings are emulated ones, not a Pi's."""

    def __init__(self, cfg: EdgeConfig, repo_src: Path) -> None:
        self.cfg = cfg
        self.repo_src = Path(repo_src).resolve()
        self.edge_src = self.repo_src / "edgedrive" / "edge"

    @property
    def label(self) -> str:
        """How this runtime's timings are labelled (:func:`timing_label`)."""
        return timing_label(self.name)

    @abc.abstractmethod
    def ensure(self) -> Path:
        """Make the runtime ready (build what is missing); the root filesystem the node sees, ``/``
        when it is not one of ours."""

    @abc.abstractmethod
    def command(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None,
                program: str | None = None) -> list[str]:
        """The host command line that runs ``program`` (default: the node's Python) with ``argv``, the
        binds and ``env`` on top of the runtime's own environment."""

    def guest_path(self, host_path: Path | str, binds: Binds = None) -> str:
        """Where ``host_path`` appears inside the node under these binds (the checkout's edge code
        included); ValueError when it is under none."""
        host_path = Path(host_path).resolve()
        for bind in [Bind(self.edge_src, GUEST_EDGE), *parse_binds(binds)]:
            if host_path == bind.host or bind.host in host_path.parents:
                rel = host_path.relative_to(bind.host)
                return bind.guest if rel == Path(".") else f"{bind.guest.rstrip('/')}/{rel.as_posix()}"
        raise ValueError(f"{host_path} is not under any bind: {binds}")


class HostRuntime(Runtime):
    """No emulation: the host's Python on the checkout's ``src``; binds are not remapped."""

    name = "host"
    emulated = False

    def ensure(self) -> Path:
        return Path("/")

    def command(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None,
                program: str | None = None) -> list[str]:
        extra = {"PYTHONPATH": str(self.repo_src), **NO_TELEMETRY, **(env or {})}
        return ["env", *env_args(extra), program or sys.executable, *argv]

    def guest_path(self, host_path: Path | str, binds: Binds = None) -> str:
        return str(Path(host_path).resolve())


class _InRootfs(Runtime):
    """A runtime that runs the cached root filesystem (:class:`~edgedrive.pi.rootfs.RootfsCache`)."""

    def __init__(self, cfg: EdgeConfig, repo_src: Path, cache: RootfsCache) -> None:
        super().__init__(cfg, repo_src)
        self.cache = cache

    def command(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None,
                program: str | None = None) -> list[str]:
        rootfs = self.ensure()
        all_binds = [Bind(self.edge_src, GUEST_EDGE), *parse_binds(binds)]
        return self._wrap(rootfs, program or GUEST_PYTHON, argv, all_binds, guest_env(self.cfg, env))

    @abc.abstractmethod
    def _wrap(self, rootfs: Path, program: str, argv: Sequence[str], binds: Sequence[Bind],
              env: Mapping[str, str]) -> list[str]:
        """The command line that runs ``program`` inside ``rootfs``."""


class RootfsRuntime(_InRootfs):
    """chroot in a private mount namespace, binfmt_misc's qemu-aarch64 running the binaries; root only."""

    name = "rootfs"

    def ensure(self) -> Path:
        return self.cache.ensure("rootfs")

    def _wrap(self, rootfs: Path, program: str, argv: Sequence[str], binds: Sequence[Bind],
              env: Mapping[str, str]) -> list[str]:
        return rootfs_command(rootfs, program, argv, binds, env)


class ProotRuntime(_InRootfs):
    """proot with qemu-aarch64-static: rootless, every bind writable."""

    name = "proot"

    def __init__(self, cfg: EdgeConfig, repo_src: Path, cache: RootfsCache, tools: tuple[str, str]) -> None:
        super().__init__(cfg, repo_src, cache)
        self.tools = tools
        """(proot, qemu-aarch64-static)."""

    def ensure(self) -> Path:
        return self.cache.ensure("proot", self.tools)

    def _wrap(self, rootfs: Path, program: str, argv: Sequence[str], binds: Sequence[Bind],
              env: Mapping[str, str]) -> list[str]:
        return proot_command(rootfs, program, argv, binds, env, self.tools)


class ContainerRuntime(Runtime):
    """The arm64 edge image under podman or docker; it carries its own edge code."""

    name = "container"

    def __init__(self, cfg: EdgeConfig, repo_src: Path) -> None:
        super().__init__(cfg, repo_src)
        self._image: str | None = None

    def image(self) -> str:
        """The edge image's tag (the checkout's, built when missing, or edge.image)."""
        if self._image is None:
            try:
                self._image = ensure_edge_image(self.cfg)
            except ContainerError as exc:
                raise EmulatorError(str(exc)) from None
        return self._image

    def ensure(self) -> Path:
        self.image()
        return Path("/")

    def command(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None,
                program: str | None = None) -> list[str]:
        return run_command(self.cfg, self.image(), argv, parse_binds(binds), env, program or "python")


_CLASSES: dict[str, type[Runtime]] = {cls.name: cls for cls in (RootfsRuntime, ProotRuntime, HostRuntime,
                                                               ContainerRuntime)}
RUNTIMES = tuple(_CLASSES)
"""The runtimes that run here (``remote`` is a real Pi)."""


def _unknown(runtime: str) -> EmulatorError:
    return EmulatorError(f"unknown edge.runtime {runtime!r}: one of {', '.join(RUNTIMES)} or remote")


def is_emulated(runtime: str) -> bool:
    """Whether ``edge.runtime`` runs the node under qemu (rootfs, proot, container), so that its
    timings are emulated; host and remote (a real Pi) are not. EmulatorError for an unknown name."""
    if runtime == REMOTE:
        return False
    if runtime not in _CLASSES:
        raise _unknown(runtime)
    return _CLASSES[runtime].emulated


def timing_label(runtime: str) -> str:
    """How timings on ``edge.runtime`` are labelled: ``emulated`` (every qemu runtime), ``host`` or
    ``pi`` (remote, a real Pi)."""
    if runtime == REMOTE:
        return "pi"
    return "emulated" if is_emulated(runtime) else "host"


def make_runtime(cfg: EdgeConfig, repo_src: Path, cache: RootfsCache, *, binfmt_dir: Path = BINFMT_DIR,
                 proot_bin: str = "proot") -> Runtime:
    """The runtime ``cfg.runtime`` names, checked usable here: rootfs falls back to proot (logged)
    when binfmt_misc or root is missing; remote and unknown names are refused (EmulatorError, saying
    what to fix)."""
    want = cfg.runtime
    if want == "host":
        return HostRuntime(cfg, repo_src)
    if want == REMOTE:
        raise EmulatorError("edge.runtime is remote (a real Pi at edge.host): there is nothing to emulate")
    if want == "container":
        try:
            engine_prefix(cfg.container_engine)
        except ContainerError as exc:
            raise EmulatorError(f"edge.runtime=container: {exc}") from None
        check_binfmt(binfmt_dir)
        return ContainerRuntime(cfg, repo_src)
    if want == "proot":
        tools = find_proot_tools(proot_bin)
        if tools is None:
            raise EmulatorError("edge.runtime=proot needs proot and qemu-aarch64-static: as root run "
                                "`apt-get install proot qemu-user-static`")
        return ProotRuntime(cfg, repo_src, cache, tools)
    if want != "rootfs":
        raise _unknown(want)
    if rootfs_or_proot(binfmt_dir, proot_bin) == "proot":
        tools = find_proot_tools(proot_bin)
        assert tools is not None  # rootfs_or_proot found them
        return ProotRuntime(cfg, repo_src, cache, tools)
    return RootfsRuntime(cfg, repo_src, cache)
