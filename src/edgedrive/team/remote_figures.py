"""The README's figures of the team's remote and CI's gate job, rendered from the job's own records.

Each record is a ``ci_gate.json`` that ``python -m edgedrive ci-gate`` wrote on the default config, kept
under ``reports/team/`` (docs/team-stack.md says how each was made):

- ``push.json``: the job with ``--push`` in the workspace that ran the default ``dvc repro``;
- ``pull.json``: the job in a fresh ``git clone`` of it (pull, then a repro that re-runs nothing);
- ``quantize_change.json``: the job in that clone after a deliberately worse quantization recipe.

``--write`` replaces the README's block, ``--check`` exits 1 when it is not what the records render.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edgedrive.evaluate import results

BEGIN = "<!-- team: rendered by `python -m edgedrive.team.remote_figures --write` from reports/team/; do not edit -->"
END = "<!-- /team -->"
RECORDS = {
    "push": "`dvc push` after the default `dvc repro` (the job with `--push`)",
    "pull": "a fresh `git clone`: `dvc pull`, then `dvc repro`",
    "quantize_change": "that clone after a worse quantization recipe",
}
FOLDER = "reports/team"


def _record(root: Path, name: str) -> dict:
    path = root / FOLDER / f"{name}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a ci-gate record ({exc})") from None


def _verdict(record: dict, gate: dict | None) -> str:
    if record.get("passed") is None:
        return f"no verdict: {record.get('error')}"
    if record["passed"]:
        return "PASS"
    failing = [v["gate"] for v in (gate or {}).get("verdicts", []) if not v.get("passed")]
    return "FAIL" + (": " + ", ".join(f"`{g}`" for g in failing) if failing else "")


def _seconds(record: dict) -> str:
    return ", ".join(f"{step} {s:.0f} s" if s >= 10 else f"{step} {s:.1f} s" for step, s in record["seconds"].items())


def table(root: Path) -> str:
    """The records as one table, and the size of what a full pull moves."""
    lines = ["| the job on the default outputs | wall time | files moved | stages re-run | verdict |",
             "|---|---|---|---|---|"]
    for name, what in RECORDS.items():
        record = _record(root, name)
        gate_path = root / FOLDER / f"{name}_gate.json"
        gate = json.loads(gate_path.read_text()) if gate_path.is_file() else None
        moved = ", ".join(f"{step} {n}" for step, n in record.get("files", {}).items()) or "–"
        ran = ", ".join(f"`{s}`" for s in record["stages_run"]) or "none"
        lines.append(f"| {what} | {_seconds(record)} | {moved} | {ran} | {_verdict(record, gate)} |")
    pulled = _record(root, "pull")
    return "\n".join(lines) + (f"\n\nThe fresh clone's DVC cache after the pull: {pulled['cache_mb']:.1f} MB. "
                               "One run each on this 2-core machine, remote on loopback: a sample, not a result.")


def render(root: Path) -> str:
    return "\n\n".join([BEGIN, table(root), END])


def readme_block(readme: str) -> str:
    return results.readme_block(readme, BEGIN, END, "team-figures")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("."))
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--write", action="store_true", help="replace the README's team block")
    action.add_argument("--check", action="store_true", help="exit 1 if the README's team block is stale")
    args = parser.parse_args(argv)
    readme_path = args.root / "README.md"
    text = readme_path.read_text()
    try:
        rendered = render(args.root)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.write:
        readme_path.write_text(text.replace(readme_block(text), rendered))
        return 0
    if readme_block(text) != rendered:
        print(f"README.md's team figures are not what {FOLDER}/ renders: "
              "run python -m edgedrive.team.remote_figures --write", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
