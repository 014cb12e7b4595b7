"""The edge image's HEALTHCHECK: healthy while a socket listens on the edge server's port.

It reads ``/proc/net/tcp`` and ``/proc/net/tcp6`` instead of connecting, so a health probe never
takes the place of (or interrupts) the PIL client's connection. Standard library only.

CLI: ``python -m edgedrive.edge.health [--port N]`` (default ``$EDGE_PORT``, else 7000); exit 0 when
something listens there, 1 when not.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable

LISTEN = "0A"
"""The kernel's TCP_LISTEN state, as /proc/net/tcp writes it."""
TABLES = ("/proc/net/tcp", "/proc/net/tcp6")


def listening_ports(lines: Iterable[str]) -> set[int]:
    """Ports in the LISTEN state in the rows of a /proc/net/tcp[6] table (its header line is skipped)."""
    ports = set()
    for line in lines:
        fields = line.split()
        if len(fields) < 4 or ":" not in fields[1] or fields[0] == "sl":
            continue
        if fields[3].upper() == LISTEN:
            ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def is_listening(port: int, tables: Iterable[str] = TABLES) -> bool:
    for table in tables:
        try:
            with open(table) as fh:
                if port in listening_ports(fh):
                    return True
        except OSError:
            continue
    return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.edge.health", description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, default=int(os.environ.get("EDGE_PORT", "7000")))
    args = parser.parse_args(argv)
    if is_listening(args.port):
        return 0
    print(f"edge server: nothing listens on port {args.port}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
