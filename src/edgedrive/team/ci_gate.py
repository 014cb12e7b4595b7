"""The CI job that gates the real candidate (``scripts/dev ci-gate``; the ``gate`` workflow runs it).

1. the main pipeline's (``dvc.yaml``'s) outputs are pulled from the DVC remote (``dvc pull dvc.yaml``:
   the seed study's are not the candidate's), so nothing retrains that the
   change did not touch;
2. ``dvc repro`` re-runs what the change touched: a quantization change re-runs quantize -> gate, not
   training; an unchanged checkout re-runs nothing and its committed verdict stands;
3. the gate table (``reports/gate.md``) goes into the job summary and, with the job's own record
   (``ci_gate.json``: stages re-run, wall times) and the DVC log, into the artifact folder;
4. with ``--push`` (the job on main), the outputs it produced are pushed back to the remote.

Exit status: 0 the candidate passes every gate; 1 a gate fails; 2 the job could not reach a verdict
(the remote, a stage before the gate, a missing file): its summary says which.

The remote is the repository's DVC remote (``--remote``, else DVC's default). A CI runner gives it from
its secrets through the environment: EDGEDRIVE_DVC_REMOTE_URL (replaces the remote's URL),
EDGEDRIVE_DVC_REMOTE_USER and EDGEDRIVE_DVC_REMOTE_PASSWORD (a WebDAV remote's credentials; an S3
remote reads AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY itself). They are written to the checkout's
``.dvc/config.local`` (which git ignores) through DVC's own config API, never on a command line.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path


URL_ENV = "EDGEDRIVE_DVC_REMOTE_URL"
USER_ENV = "EDGEDRIVE_DVC_REMOTE_USER"
PASSWORD_ENV = "EDGEDRIVE_DVC_REMOTE_PASSWORD"
PASS, GATE_FAILED, NO_VERDICT = 0, 1, 2
PIPELINE = "dvc.yaml"
"""What the job pulls and pushes (and reproduces: ``dvc repro``'s default target): the main pipeline's
stages. The seed study (``seeds/dvc.yaml``) is a separate pipeline that is not re-run for every
candidate, so its committed lock may name outputs no remote holds; a pull of everything failed on them."""


@dataclass
class JobRecord:
    """What one run of the job did: written as ``ci_gate.json`` beside the gate table."""

    remote: str
    stages_run: list[str] = field(default_factory=list)
    stages_restored: list[str] = field(default_factory=list)  # out of date, outputs from DVC's run cache
    failed_stage: str | None = None
    passed: bool | None = None  # None: no verdict was reached
    seconds: dict[str, float] = field(default_factory=dict)  # pull, repro, push: wall time, this runner
    files: dict[str, int] = field(default_factory=dict)  # pull: files fetched, push: files pushed
    cache_mb: float | None = None  # the checkout's DVC cache after the job: what a full pull moves
    error: str | None = None

    @property
    def exit_code(self) -> int:
        if self.passed is None:
            return NO_VERDICT
        return PASS if self.passed else GATE_FAILED


# --- pure: reading DVC's output and the gate's ---------------------------------------------------------

_RUNNING = re.compile(r"^Running stage '([^']+)'", re.MULTILINE)
_FAILED = re.compile(r"failed to reproduce '([^']+)'")
_RESTORED = re.compile(r"^Stage '([^']+)' is cached - skipping run", re.MULTILINE)


def stages_run(dvc_output: str) -> list[str]:
    """The stages ``dvc repro`` ran, in order, from its output (``Running stage 'X':``)."""
    return _RUNNING.findall(dvc_output)


def stages_restored(dvc_output: str) -> list[str]:
    """The out-of-date stages whose outputs ``dvc repro`` took from its run cache instead of running them
    (``Stage 'X' is cached - skipping run, checking out outputs``)."""
    return _RESTORED.findall(dvc_output)


_TRANSFERRED = re.compile(r"^(\d+) files? (fetched|pushed)", re.MULTILINE)


def files_transferred(dvc_output: str) -> int:
    """How many files ``dvc pull`` fetched or ``dvc push`` pushed, from its summary line (``52 files
    pushed``, ``1 file fetched and 2 files added``); 0 for ``Everything is up to date.``"""
    return sum(int(n) for n, _ in _TRANSFERRED.findall(dvc_output))


def failed_stage(dvc_output: str) -> str | None:
    """The stage ``dvc repro`` stopped at (``ERROR: failed to reproduce 'X'``), if any."""
    found = _FAILED.findall(dvc_output)
    return found[-1] if found else None


def verdict(repro_ok: bool, failed: str | None, gate_record: dict | None) -> bool | None:
    """The candidate's verdict: the gate's own (``passed`` in its metrics) when the gate decided, None
    when the job never got a verdict (a stage before the gate failed, or the gate crashed)."""
    if gate_record is None or not isinstance(gate_record.get("passed"), bool):
        return None
    if repro_ok:
        return gate_record["passed"]
    if failed == "gate" and gate_record["passed"] is False:
        return False
    return None


def summary_markdown(record: JobRecord, gate_table: str | None) -> str:
    """The job summary: the verdict, the gate table, what was re-run and how long each step took."""
    head = {PASS: "PASS", GATE_FAILED: "FAIL: a gate fails", NO_VERDICT: "no verdict"}[record.exit_code]
    lines = [f"## edgedrive gate: {head}", ""]
    if record.error:
        lines += [f"**The job could not gate:** {record.error}", ""]
    if gate_table and record.passed is not None:
        lines += [gate_table.strip(), ""]
    ran = ", ".join(f"`{s}`" for s in record.stages_run) or "none"
    lines.append(f"Stages re-run by `dvc repro`: {ran}.")
    if record.stages_restored:
        lines.append("Restored from DVC's run cache (out of date, the same inputs seen before): "
                     + ", ".join(f"`{s}`" for s in record.stages_restored) + ".")
    if record.failed_stage:
        lines.append(f"`dvc repro` stopped at `{record.failed_stage}`.")
    times = ", ".join(f"{step} {seconds:.1f} s" + (f" ({record.files[step]} files)" if step in record.files else "")
                      for step, seconds in record.seconds.items())
    lines += [f"Wall time on this runner: {times}. DVC remote: `{record.remote}`.", ""]
    return "\n".join(lines)


# --- side effects: DVC, files --------------------------------------------------------------------------


def _dvc(args: list[str], repo: Path, log) -> subprocess.CompletedProcess:
    """DVC in ``repo``, its output (stdout and stderr interleaved) echoed and kept."""
    proc = subprocess.Popen([sys.executable, "-m", "dvc", *args], cwd=repo, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        log.write(line)
        log.flush()
        sys.stdout.write(line)
    proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, "".join(lines), "")


def configure_remote(repo: Path, name: str | None, environ: dict[str, str]) -> str:
    """The remote the job uses (``name``, else DVC's default), with URL and credentials from the
    environment written to ``.dvc/config.local``. Returns its name; a missing remote is an error."""
    from dvc.config import Config

    config = Config(dvc_dir=str(repo / ".dvc"))
    name = name or config["core"].get("remote")
    url, user, password = (environ.get(k) for k in (URL_ENV, USER_ENV, PASSWORD_ENV))
    if not name:
        raise JobError("no DVC remote: pass --remote NAME, or set a default one (dvc remote default NAME)")
    if name not in config["remote"] and not url:
        raise JobError(f"no DVC remote named {name!r} (dvc remote list), and {URL_ENV} is not set")
    if url or user or password:
        with config.edit("local") as local:
            section = local["remote"].setdefault(name, {})
            if url:
                section["url"] = url
            if user:
                section["user"] = user
            if password:
                section["password"] = password
    return name


def remote_url(repo: Path, name: str) -> str:
    """The remote's URL as DVC resolves it (credentials are never part of it)."""
    from dvc.config import Config

    return Config(dvc_dir=str(repo / ".dvc"))["remote"][name]["url"]


def probe_remote(repo: Path, name: str, url: str) -> None:
    """List the remote's top folder, so refused credentials or an unreachable server are named as such
    (DVC's pull reports a 401 on a read as files the remote lacks); ``url`` is only for the message."""
    from dvc.repo import Repo

    with Repo(str(repo)) as dvc_repo:
        remote = dvc_repo.cloud.get_remote(name)
        try:
            remote.fs.ls(remote.path, detail=False)
        except FileNotFoundError:
            raise JobError(f"the DVC remote {name} holds nothing at {url}: push to it first") from None
        except Exception as exc:  # the filesystems' own errors: HTTP, botocore, SSH
            raise JobError(f"the DVC remote {name} ({url}) refused the job or cannot be "
                           f"reached: {type(exc).__name__}: {exc}") from None


class JobError(Exception):
    """The job cannot reach a verdict; the message says why."""


def gate_paths(repo: Path) -> tuple[Path, Path]:
    """The gate's metrics and table, where params.yaml's ``paths`` put them (validated as the stages read it)."""
    from edgedrive.core.config import ConfigError, load

    try:
        paths = load(repo / "params.yaml").paths
    except ConfigError as exc:
        raise JobError(f"{exc}: run the job in the repository's root") from None
    return repo / paths.metrics / "gate.json", repo / paths.reports / "gate.md"


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_job(repo: Path, remote: str | None, out: Path, push: bool = False, allow_missing: bool = False,
            repro_args: tuple[str, ...] = (), environ: dict[str, str] | None = None) -> JobRecord:
    """Pull, reproduce, record (and with ``push``, push); the record says what happened."""
    environ = dict(os.environ if environ is None else environ)
    out.mkdir(parents=True, exist_ok=True)
    record = JobRecord(remote=remote or "")
    gate_json = gate_md = None
    with open(out / "dvc.log", "w") as log:
        try:
            name = configure_remote(repo, remote, environ)
            url = remote_url(repo, name)
            record.remote = f"{name} ({url})"
            probe_remote(repo, name, url)
            gate_json, gate_md = gate_paths(repo)
            pull = _timed(record, "pull", ["pull", "-r", name, *(["--allow-missing"] if allow_missing else []), PIPELINE],
                          repo, log)
            if pull.returncode != 0:
                raise JobError(f"dvc pull from {name} failed (exit {pull.returncode}): the remote lacks the "
                               "trained outputs, or cannot be reached (see dvc.log)")
            record.files["pull"] = files_transferred(pull.stdout)
            repro = _timed(record, "repro", ["repro", *repro_args], repo, log)  # no target: dvc.yaml
            record.stages_run = stages_run(repro.stdout)
            record.stages_restored = stages_restored(repro.stdout)
            record.failed_stage = failed_stage(repro.stdout) if repro.returncode else None
            # the verdict of this checkout: written by this repro's gate, or, when nothing re-ran, the
            # committed one of the very outputs that were pulled
            decided = "gate" in record.stages_run or (repro.returncode == 0 and gate_json.exists())
            record.passed = verdict(repro.returncode == 0, record.failed_stage, _read_json(gate_json) if decided else None)
            if record.passed is None:
                raise JobError(f"dvc repro stopped at {record.failed_stage or 'an unknown stage'} "
                               f"(exit {repro.returncode}) before the gate decided (see dvc.log)")
            if push and repro.returncode == 0:
                pushed = _timed(record, "push", ["push", "-r", name, PIPELINE], repo, log)
                record.files["push"] = files_transferred(pushed.stdout)
                if pushed.returncode != 0:
                    record.passed = None  # the main branch's job has not done its job
                    raise JobError(f"dvc push to {name} failed (exit {pushed.returncode}; see dvc.log)")
        except JobError as exc:
            record.error = str(exc)
    record.cache_mb = _tree_mb(repo / ".dvc" / "cache")
    for path in (gate_json, gate_md) if record.passed is not None else ():
        if path.exists():
            shutil.copy(path, out / path.name)
    (out / "ci_gate.json").write_text(json.dumps(asdict(record), indent=2) + "\n")
    return record


def _tree_mb(folder: Path) -> float | None:
    if not folder.is_dir():
        return None
    return round(sum(f.stat().st_size for f in folder.rglob("*") if f.is_file() and not f.is_symlink()) / 1e6, 1)


def _timed(record: JobRecord, step: str, args: list[str], repo: Path, log) -> subprocess.CompletedProcess:
    start = time.monotonic()
    proc = _dvc(args, repo, log)
    record.seconds[step] = round(time.monotonic() - start, 1)
    return proc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive ci-gate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--remote", default=None, help="the DVC remote to pull from (default: DVC's default remote)")
    parser.add_argument("--out", type=Path, default=Path("gate-artifacts"),
                        help="the artifact folder: gate.md, gate.json, ci_gate.json, dvc.log")
    parser.add_argument("--summary", type=Path, default=None,
                        help="a Markdown file the summary is appended to (GitHub's $GITHUB_STEP_SUMMARY)")
    parser.add_argument("--push", action="store_true", help="push the outputs to the remote after a passing repro")
    parser.add_argument("--allow-missing", action="store_true",
                        help="pull what the remote has and reproduce the rest (by default a missing output fails the job)")
    args, repro_args = parser.parse_known_args(argv)
    repo = Path.cwd()
    record = run_job(repo, args.remote, args.out, push=args.push, allow_missing=args.allow_missing,
                     repro_args=tuple(repro_args))
    table = (args.out / "gate.md").read_text() if (args.out / "gate.md").exists() else None
    summary = summary_markdown(record, table)
    (args.out / "summary.md").write_text(summary)
    if args.summary is not None:
        with open(args.summary, "a") as fh:
            fh.write(summary)
    print(summary, file=sys.stderr)
    return record.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
