"""The package's layout reads as the pipeline: subpackages with no import circles between modules or
between packages, and every DVC stage's deps covering the code it runs (so `dvc repro` cannot serve
a result computed by code it did not hash)."""

from __future__ import annotations

import ast
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import yaml

import stage_deps

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = SRC / "edgedrive"
NARROWED = {"pil": ("pil", "edge"), "pil_seed": ("pil", "edge"), "edge_eval": ("edge",), "edge_eval_seed": ("edge",)}
"""Stages whose params list only the keys they read of these groups, checked by name: pil drives the
lockstep loop (not pil_realtime's rates and stall trial, not edge_eval's latency passes); edge_eval runs
batches on the edge (not the PIL link's port, timeouts and key). Older partial lists (quantize's
dataset.sigma, edge_count's edge.qemu_cpu) were narrowed by reading the code: their other keys have
names (seed, runtime) that every module uses, which a check by name cannot tell apart."""
PARTS = ("core", "sim", "edge", "train", "deploy", "pi", "evaluate", "bench", "studies", "team")


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """{module: edgedrive modules it imports anywhere in its body, lazy imports included}."""
    graph = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        graph[_module_name(path)] = {_module_name(f) for f in stage_deps.imported_by(path, SRC)} - {_module_name(path)}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Each strongly connected component of more than one node (Tarjan), sorted."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The module graph folded onto the top-level parts (edgedrive.X.*), edges within a part dropped.
    The package's own __init__ and __main__ (the CLI, which reaches every part) are left out."""
    def part(m: str) -> str | None:
        bits = m.split(".")
        return bits[1] if len(bits) > 2 or (len(bits) == 2 and bits[1] in PARTS) else None

    folded: dict[str, set[str]] = {}
    for m, deps in graph.items():
        if (p := part(m)) is None:
            continue
        folded.setdefault(p, set()).update(q for d in deps if (q := part(d)) is not None and q != p)
    return folded


def test_cycle_finder_finds_a_circle_and_ignores_a_chain() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_no_module_imports_itself_round_a_circle() -> None:
    assert cycles(import_graph()) == []


def test_the_parts_form_a_dag() -> None:
    folded = package_graph(import_graph())
    assert set(folded) == set(PARTS), sorted(folded)
    assert cycles(folded) == [], {p: sorted(d) for p, d in folded.items()}


def test_the_parts_depend_downwards_only() -> None:
    """core and edge stand alone; sim needs only core; the edge package never reaches into the pipeline."""
    folded = package_graph(import_graph())
    assert folded["edge"] == set()
    assert folded["core"] == set()
    assert folded["sim"] <= {"core"}
    assert folded["train"] <= {"core", "sim"}
    assert "evaluate" not in folded["deploy"] and "bench" not in folded["evaluate"]
    assert all("team" not in deps for deps in folded.values())  # the team's tooling sits on top


def test_no_stage_lists_or_reaches_the_team_tooling() -> None:
    """edgedrive.team (the CI job, the WebDAV remote) is no stage's dependency: changing it re-runs
    nothing, so the gate job's own code never invalidates the outputs it pulls."""
    for stage in stage_deps.stages(ROOT):
        assert not [d for d in stage.deps if d.startswith("src/edgedrive/team") or d == "src/edgedrive"], stage.name


def test_the_package_root_holds_only_the_package_and_its_cli() -> None:
    """Modules live in their part: the flat layout does not grow back."""
    assert sorted(p.name for p in PACKAGE.glob("*.py")) == ["__init__.py", "__main__.py"]
    assert {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"} == set(PARTS)


def test_every_stage_is_checked() -> None:
    names = {s.name for s in stage_deps.stages(ROOT)}
    assert {"collect", "train_vae", "train_ppo", "export", "generate_dataset", "quantize", "edge_eval",
            "edge_count", "pil", "pil_realtime", "gate", "report", "media", "train_seed", "seeds_table"} <= names


def test_every_code_dep_exists() -> None:
    for stage in stage_deps.stages(ROOT):
        for dep in stage.deps:
            assert (ROOT / dep).exists(), f"{stage.name}: dep {dep} does not exist"


def test_every_stage_deps_cover_the_code_it_runs() -> None:
    """Each stage's entry point imported in a fresh interpreter: every edgedrive module it loaded, and
    every one they import inside functions, lies under one of the stage's deps in dvc.yaml. And for the
    groups whose params a stage lists only in part so that another stage's setting does not re-run it
    (NARROWED), no other key of that group is named anywhere in its code."""
    all_stages = stage_deps.stages(ROOT)
    with ThreadPoolExecutor(2) as pool:
        loaded = list(pool.map(lambda s: stage_deps.loaded_modules(s, SRC), all_stages))
    closures = [stage_deps.closure(l, SRC) for l in loaded]
    missing = {s.name: m for s, c in zip(all_stages, closures) if (m := stage_deps.uncovered(s, ROOT, c))}
    assert missing == {}, "\n".join(f"{name} does not list: {', '.join(m)}" for name, m in missing.items())
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    narrowed = {s.name: (s, c) for s, c in zip(all_stages, closures) if s.name in NARROWED}
    assert set(narrowed) == set(NARROWED)
    unlisted = {name: u for name, (s, c) in narrowed.items()
                if (u := stage_deps.unlisted_params_read(s, c, {g: params[g] for g in NARROWED[name]}))}
    assert unlisted == {}, "\n".join(f"{name} may read params it does not list: {', '.join(u)}" for name, u in unlisted.items())


def test_an_import_added_outside_a_stages_deps_is_caught(tmp_path) -> None:
    """The check is not vacuous: in a copy of the repository, train_vae's module gains an import of
    a module its deps do not list, and the check names that module for that stage."""
    for name in ("dvc.yaml", "pipeline", "src"):
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy)(ROOT / name, tmp_path / name,
                                                                     **({"ignore": shutil.ignore_patterns("__pycache__")} if (ROOT / name).is_dir() else {}))
    vae = tmp_path / "src" / "edgedrive" / "train" / "vae.py"
    vae.write_text(vae.read_text() + "\n\ndef _late():\n    from edgedrive.evaluate import figures  # noqa: F401\n")
    (stage,) = [s for s in stage_deps.stages(tmp_path) if s.name == "train_vae"]
    src = tmp_path / "src"
    found = stage_deps.uncovered(stage, tmp_path, stage_deps.closure(stage_deps.loaded_modules(stage, src), src))
    assert found == ["src/edgedrive/evaluate/figures.py"]
    ast.parse(vae.read_text())


def test_a_dep_folder_covers_the_modules_under_it(tmp_path) -> None:
    stage = stage_deps.Stage("x", tmp_path / "dvc.yaml", tmp_path, tmp_path / "e.py", (), ("src/edgedrive/train",))
    inside, outside = tmp_path / "src/edgedrive/train/vae.py", tmp_path / "src/edgedrive/core/config.py"
    for f in (inside, outside):
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text("X = 1\n")
    assert stage_deps.uncovered(stage, tmp_path, {inside.resolve(), outside.resolve()}) == ["src/edgedrive/core/config.py"]


def test_folder_deps_hash_sources_not_bytecode(tmp_path) -> None:
    """A folder dep's hash must not depend on the .pyc files an interpreter wrote into it."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "dvc", "check-ignore", "src/edgedrive/sim/__pycache__/env.cpython-311.pyc",
                           "src/edgedrive/sim/env.py"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.stdout.split() == ["src/edgedrive/sim/__pycache__/env.cpython-311.pyc"], proc.stdout + proc.stderr


def test_a_read_param_the_stage_does_not_list_is_caught(tmp_path) -> None:
    code = tmp_path / "m.py"
    code.write_text("def f(cfg):\n    return cfg.edge.qemu_cpu, cfg.edge.threads\n")
    stage = stage_deps.Stage("x", tmp_path / "dvc.yaml", tmp_path, code, (), (), ("edge.qemu_cpu",))
    params = {"edge": {"qemu_cpu": "cortex-a72", "threads": 1, "port": 0}}
    assert stage_deps.unlisted_params_read(stage, {code}, params) == ["edge.threads"]
