"""A DVC remote on this machine: a WebDAV server (wsgidav under cheroot) over one folder, with a user
and a password, for DVC's ``webdav://`` remotes (the dvc-webdav plugin).

The team stack's remote is object storage (MinIO in ``docker/compose.yaml``, remote ``team``); where no
S3 server runs, as here, this is the real server the tests and ``scripts/dev remote`` push to and pull
from. It is a server, not a mock: DVC talks HTTP to it and the objects land in the folder.

  python -m edgedrive.team.webdav_remote --root DIR [--host 127.0.0.1] [--port 8720] [--user dvc]

The password is read from EDGEDRIVE_DVC_REMOTE_PASSWORD (never from the command line, where ``ps`` shows
it); without one the server refuses to start, and it listens on loopback unless told otherwise.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

PASSWORD_ENV = "EDGEDRIVE_DVC_REMOTE_PASSWORD"
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def server_config(root: Path, host: str, port: int, user: str, password: str) -> dict:
    """wsgidav's configuration: ``root`` served at ``/``, HTTP basic authentication for one user, no
    anonymous access, no directory browser."""
    if not user or not password:
        raise ValueError("a WebDAV remote needs a user and a password")
    return {
        "host": host,
        "port": port,
        "provider_mapping": {"/": str(root)},
        "simple_dc": {"user_mapping": {"*": {user: {"password": password}}}},
        "http_authenticator": {
            "domain_controller": None,  # wsgidav's SimpleDomainController over simple_dc
            "accept_basic": True,
            "accept_digest": False,
            "default_to_digest": False,
        },
        "dir_browser": {"enable": False},
        "verbose": 1,
        "logging": {"enable_loggers": []},
    }


def serve(root: Path, host: str, port: int, user: str, password: str) -> None:
    """Serve ``root`` until SIGTERM or SIGINT."""
    from cheroot import wsgi
    from wsgidav.wsgidav_app import WsgiDAVApp

    root.mkdir(parents=True, exist_ok=True)
    app = WsgiDAVApp(server_config(root, host, port, user, password))
    server = wsgi.Server((host, port), app, numthreads=8)
    signal.signal(signal.SIGTERM, _interrupt)
    print(f"WebDAV remote: {root} at http://{host}:{port}/ (user {user})", flush=True)
    try:
        server.start()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


def _interrupt(signum, frame):
    """SIGTERM as Ctrl-C: cheroot's accept loop unwinds in the main thread, then the server stops."""
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.team.webdav_remote", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, type=Path, help="the folder DVC's objects are kept in")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8720)
    parser.add_argument("--user", default="dvc")
    args = parser.parse_args(argv)
    password = os.environ.get(PASSWORD_ENV, "")
    if not password:
        print(f"error: set {PASSWORD_ENV} to the remote's password", file=sys.stderr)
        return 2
    serve(args.root.resolve(), args.host, args.port, args.user, password)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
