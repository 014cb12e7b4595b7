"""``python -m edgedrive``: project commands beside the DVC stages.

  compose [OVERRIDES...] [--out params.yaml]   compose conf/ with Hydra into params.yaml
  bench [ARGS...]                              simulator and training throughput (see edgedrive.bench)
  promote VERSION [--precision int8]           alias "champion" on a registered version whose gates passed
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m edgedrive")
    sub = parser.add_subparsers(dest="command", required=True)
    comp = sub.add_parser("compose", help="compose conf/ into params.yaml")
    comp.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. experiment=smoke ppo.lr=3e-4")
    comp.add_argument("--out", default="params.yaml")
    sub.add_parser("bench", help="throughput benchmark", add_help=False)
    prom = sub.add_parser("promote", help="set alias champion on a model version whose gates passed")
    prom.add_argument("version")
    prom.add_argument("--precision", default="int8", choices=["fp32", "fp16", "int8"])
    prom.add_argument("--tracking-uri", default=None, help="default: MLFLOW_TRACKING_URI, else tracking.tracking_uri of params.yaml")
    if argv[:1] == ["bench"]:
        from edgedrive.bench import main as bench_main

        return bench_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "compose":
        from edgedrive.compose import write_params
        from edgedrive.config import ConfigError

        try:
            write_params(Path(args.out), args.overrides)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {args.out}")
    if args.command == "promote":
        from edgedrive.config import load
        from edgedrive.gates import promote
        from edgedrive.stage import StageError
        from edgedrive.tracking import tracking_uri

        uri = args.tracking_uri or tracking_uri(load("params.yaml"))
        try:
            print(promote(args.version, args.precision, uri))
        except StageError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
