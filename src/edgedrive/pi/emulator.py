"""The emulated Raspberry Pi 4 as the pipeline uses it: build (cached) and run the edge node's Python
on the configured runtime, and the CLI for that.

:class:`EmulatedPi` is the one entry point; the root filesystem and its cache are
:mod:`edgedrive.pi.rootfs`, the runtimes (rootfs, proot, host, container) :mod:`edgedrive.pi.runtimes`.
Emulated timings are not Pi timings: label them with :attr:`EmulatedPi.label`.

CLI: ``python -m edgedrive.pi.emulator [--params params.yaml] [--runtime R] build|check|shell|cpuinfo``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edgedrive.core.config import EdgeConfig
from edgedrive.pi.lifetime import bound_to_caller
from edgedrive.pi.rootfs import (
    BINFMT_DIR,
    CHECK_SCRIPT,
    EDGE_REQUIREMENTS,
    PI4_CPUINFO,
    REPO,
    EmulatorError,
    RootfsCache,
    load_edge_config,
)
from edgedrive.pi.runtimes import RUNTIMES, Binds, ContainerRuntime, Runtime, make_runtime


class EmulatedPi:
    """The edge node's runtime: build (cached) and run ``/opt/edge-venv/bin/python`` on the emulated Pi.

    ``repo_src`` is the checkout's ``src`` directory: its ``edgedrive/edge`` is bind-mounted read-only
    at /opt/edgedrive/edgedrive/edge, so the edge code is always the checkout's, never baked in.
    """

    def __init__(self, cfg: EdgeConfig, repo_src: Path, *, cache_dir: Path | None = None,
                 binfmt_dir: Path = BINFMT_DIR, proot_bin: str = "proot",
                 requirements: Path | None = None) -> None:
        self.cfg = cfg
        self.repo_src = Path(repo_src).resolve()
        self.edge_src = self.repo_src / "edgedrive" / "edge"
        self.binfmt_dir = Path(binfmt_dir)
        self.proot_bin = proot_bin
        default = self.repo_src.parent / "docker" / "edge-requirements.txt"
        if not requirements:
            requirements = default if default.is_file() else EDGE_REQUIREMENTS
        self.cache = RootfsCache(cfg, cache_dir, Path(requirements))
        """This recipe's root filesystem in the cache (rootfs and proot run it)."""
        self._backend: Runtime | None = None

    # -- the root filesystem -------------------------------------------------------------------
    @property
    def rootfs(self) -> Path:
        """Where this recipe's root filesystem is cached (built or not)."""
        return self.cache.path

    @property
    def cache_dir(self) -> Path:
        return self.cache.cache_dir

    @property
    def requirements(self) -> Path:
        """The edge requirements the root filesystem installs."""
        return self.cache.requirements

    @property
    def recipe_hash(self) -> str:
        return self.cache.recipe_hash

    def stamp(self) -> dict[str, Any] | None:
        """The ``.complete`` stamp of the cached rootfs, or None when it is missing or half-built."""
        return self.cache.stamp()

    def discard_incomplete(self) -> list[Path]:
        """Remove half-built leftovers of this recipe's rootfs (call with the build lock held)."""
        return self.cache.discard_incomplete()

    # -- which runtime -------------------------------------------------------------------------
    @property
    def backend(self) -> Runtime:
        """The runtime object in use (:func:`edgedrive.pi.runtimes.make_runtime`), chosen on first use."""
        if self._backend is None:
            self._backend = make_runtime(self.cfg, self.repo_src, self.cache, binfmt_dir=self.binfmt_dir,
                                         proot_bin=self.proot_bin)
        return self._backend

    @property
    def runtime(self) -> str:
        """The runtime in use: cfg.runtime, or proot when rootfs is asked for but unusable here."""
        return self.backend.name

    @property
    def emulated(self) -> bool:
        """Whether the runtime in use runs under qemu (its timings are emulated, not a Pi's)."""
        return self.backend.emulated

    @property
    def label(self) -> str:
        """How timings on the runtime in use are labelled: ``emulated`` or ``host``."""
        return self.backend.label

    def ensure(self) -> Path:
        """The root filesystem, built first when missing or half-built (``/`` for runtimes host and
        container; the latter builds its image instead)."""
        return self.backend.ensure()

    def image(self) -> str:
        """runtime=container: the edge image's tag (the checkout's, built when missing, or edge.image)."""
        if isinstance(self._backend, ContainerRuntime):
            return self._backend.image()
        return ContainerRuntime(self.cfg, self.repo_src).image()

    # -- running -------------------------------------------------------------------------------
    def command(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None, *,
                program: str | None = None) -> list[str]:
        """The host command line that runs ``/opt/edge-venv/bin/python <argv...>`` (or ``program``)
        on the emulated Pi, with each ``{host path: guest path}`` bind (read-only unless the guest
        path ends in ``:rw``) and ``env`` on top of QEMU_CPU, PYTHONPATH and a clean environment."""
        return self.backend.command(argv, binds, env, program)

    def guest_path(self, host_path: Path | str, binds: Binds = None) -> str:
        """Where ``host_path`` appears inside the node under these binds (itself for runtime host)."""
        return self.backend.guest_path(host_path, binds)

    def popen(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None,
              **kwargs: Any) -> subprocess.Popen:
        """Start it; stdout and stderr are text pipes unless given. ``terminate()`` reaches the guest
        process itself (every wrapper execs), and the mounts go with it; it is killed when the thread
        that started it ends (:func:`~edgedrive.pi.lifetime.bound_to_caller`)."""
        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.PIPE)
        kwargs.setdefault("text", True)
        return subprocess.Popen(bound_to_caller(self.command(argv, binds, env, program=kwargs.pop("program", None))),
                                **kwargs)

    def run(self, argv: Sequence[str], binds: Binds = None, env: Mapping[str, str] | None = None,
            **kwargs: Any) -> subprocess.CompletedProcess:
        """Run it to completion (``subprocess.run``); output captured as text unless told otherwise."""
        if "stdout" not in kwargs and "stderr" not in kwargs:
            kwargs.setdefault("capture_output", True)
        kwargs.setdefault("text", True)
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        return subprocess.run(bound_to_caller(self.command(argv, binds, env, program=kwargs.pop("program", None))),
                              **kwargs)

    def check(self) -> dict[str, Any]:
        """Machine, CPU part, package versions and import times seen inside (times are emulated)."""
        t0 = time.perf_counter()
        proc = self.run(["-c", CHECK_SCRIPT])
        if proc.returncode != 0:
            raise EmulatorError(f"import check inside the emulated Pi failed (exit {proc.returncode}):\n"
                                f"{proc.stderr[-2000:]}")
        info = json.loads(proc.stdout.strip().splitlines()[-1])
        info["process_s"] = time.perf_counter() - t0
        info["runtime"] = self.runtime
        return info


# ---------------------------------------------------------------------------------------------
# CLI


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.pi.emulator", description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("build", "check", "shell", "cpuinfo"),
                        help="build: ensure the rootfs; check: what the inside sees; shell: bash inside; "
                             "cpuinfo: print the Pi 4 cpuinfo (for docker run -v ...:/proc/cpuinfo:ro)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="composed config (edge group); conf/edge/emulated_pi.yaml when missing")
    parser.add_argument("--runtime", choices=RUNTIMES, help="override edge.runtime")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[emulator] %(levelname)s %(message)s")
    if args.command == "cpuinfo":
        sys.stdout.write(PI4_CPUINFO)
        return 0
    try:
        cfg = load_edge_config(args.params)
        if args.runtime:
            cfg.runtime = args.runtime
        pi = EmulatedPi(cfg, REPO / "src")
        if args.command == "build":
            rootfs = pi.ensure()
            stamp = pi.stamp() or {}
            print(json.dumps({"rootfs": str(rootfs), "runtime": pi.runtime,
                              **{k: stamp.get(k) for k in ("recipe_hash", "build_s", "size_bytes", "built_at")}},
                             indent=2))
        elif args.command == "check":
            info = pi.check()
            info["label"] = pi.label
            print(json.dumps(info, indent=2))
        else:
            shell = "/bin/bash" if pi.emulated else os.environ.get("SHELL", "/bin/sh")
            env = {"TERM": os.environ.get("TERM", "dumb"), "PS1": "edge-pi:\\w# "}
            return pi.run([], env=env, program=shell, stdin=None, stdout=None, stderr=None).returncode
    except EmulatorError as exc:
        print(f"[emulator] error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("[emulator] interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
