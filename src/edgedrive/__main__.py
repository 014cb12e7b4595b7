"""``python -m edgedrive``: project commands beside the DVC stages.

  compose [OVERRIDES...] [--out params.yaml]   compose conf/ with Hydra into params.yaml
  bench [ARGS...]                              simulator and training throughput (see edgedrive.bench.training)
  promote VERSION [--precision int8]           alias "champion" on a version whose recomputed verdict passes
  deploy [--model URI] [--out DIR] [--key-file K]
                                               the bundle of a registered version (default @champion), checked;
                                               with a key, signed (manifest.mac)
  sign-bundle DIR --key-file K [--out FILE]    the manifest.mac an edge node holding the key requires
  versions                                     every registered version side by side
  drive --track SPEC [--track SPEC...] [--other-vehicles N] [--episodes K] [--bundle DIR]
                                               a trained bundle on roads and traffic of your choosing
                                               (see edgedrive.evaluate.drive)
  tracks [SPEC...] --out PNG                    draw roads (default: the config's training and evaluation sets)
  ci-gate [--remote R] [--out DIR] [--summary F] [--push] [DVC REPRO ARGS...]
                                               CI's gate of the real candidate: dvc pull, dvc repro, the
                                               gate table (see edgedrive.team.ci_gate)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from edgedrive.deploy import bundle


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m edgedrive")
    sub = parser.add_subparsers(dest="command", required=True)
    comp = sub.add_parser("compose", help="compose conf/ into params.yaml")
    comp.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. experiment=smoke ppo.lr=3e-4")
    comp.add_argument("--out", default="params.yaml")
    sub.add_parser("bench", help="throughput benchmark", add_help=False)
    sub.add_parser("drive", help="a trained bundle on tracks and traffic of your choosing", add_help=False)
    sub.add_parser("tracks", help="draw roads to a PNG", add_help=False)
    sub.add_parser("ci-gate", help="CI's gate of the real candidate: dvc pull, dvc repro, the gate table", add_help=False)
    uri_help = "default: MLFLOW_TRACKING_URI, else tracking.tracking_uri of params.yaml"
    prom = sub.add_parser("promote", help="set alias champion on a model version whose recomputed verdict passes")
    prom.add_argument("version")
    prom.add_argument("--precision", default="int8", choices=bundle.PRECISIONS)
    prom.add_argument("--tracking-uri", default=None, help=uri_help)
    dep = sub.add_parser("deploy", help="write a registered version's bundle for the edge node, after the same check")
    dep.add_argument("--model", default="models:/edgedrive-int8@champion", help="models:/NAME@ALIAS or models:/NAME/VERSION")
    dep.add_argument("--out", default="models/deployed/int8", help="bundle directory the edge node serves (--bundle)")
    dep.add_argument("--tracking-uri", default=None, help=uri_help)
    dep.add_argument("--key-file", default=None,
                     help="the PIL link's key: also write manifest.mac, the manifest's MAC under it (without it, "
                          "no manifest.mac, and an edge node started with --key-file refuses the bundle)")
    sign = sub.add_parser("sign-bundle", help="write a bundle's manifest.mac for an edge node holding the key, "
                                              "after checking the bundle's files against its manifest")
    sign.add_argument("bundle", metavar="DIR", help="bundle directory (manifest.json, encoder.onnx, actor.onnx)")
    sign.add_argument("--key-file", required=True, help="the PIL link's key file (mode 0600); never printed")
    sign.add_argument("--out", default=None,
                      help="where to write the MAC (default: DIR/manifest.mac; the edge server's --manifest-mac)")
    ver = sub.add_parser("versions", help="the registry side by side: verdicts, RMSE, counts, Pi 4 band, vs champion")
    ver.add_argument("--tracking-uri", default=None, help=uri_help)
    if argv[:1] == ["bench"]:
        from edgedrive.bench.training import main as bench_main

        return bench_main(argv[1:])
    if argv[:1] == ["drive"]:
        from edgedrive.evaluate.drive import main as drive_main

        return drive_main(argv[1:])
    if argv[:1] == ["tracks"]:
        from edgedrive.sim.track_plot import main as tracks_main

        return tracks_main(argv[1:])
    if argv[:1] == ["ci-gate"]:
        from edgedrive.team.ci_gate import main as ci_gate_main

        return ci_gate_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "compose":
        from edgedrive.core.compose import write_params
        from edgedrive.core.config import ConfigError

        try:
            write_params(Path(args.out), args.overrides)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {args.out}")
    if args.command == "sign-bundle":
        return _sign_bundle_command(args)
    if args.command in ("promote", "deploy", "versions"):
        return _registry_command(args)
    return 0


def _sign_bundle_command(args) -> int:
    from edgedrive.deploy.bundle_signing import sign_bundle
    from edgedrive.core.stage import StageError

    try:
        print(sign_bundle(args.bundle, args.key_file, args.out))
    except StageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _registry_command(args) -> int:
    from edgedrive.evaluate import registry
    from edgedrive.core.config import load
    from edgedrive.core.stage import StageError
    from edgedrive.core.tracking import tracking_uri

    uri = args.tracking_uri or tracking_uri(load("params.yaml"))
    try:
        if args.command == "promote":
            print(registry.promote(args.version, args.precision, uri))
        elif args.command == "deploy":
            print(registry.deploy(args.model, args.out, uri, key_file=args.key_file))
        else:
            import mlflow

            print(registry.versions_markdown(registry.version_rows(mlflow.MlflowClient(tracking_uri=uri))), end="")
    except StageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
