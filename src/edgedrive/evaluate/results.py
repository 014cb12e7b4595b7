"""The results, rendered from the files the pipeline wrote (``metrics/``, ``reports/``), so that no figure
in the README or the results report is typed by hand.

``python -m edgedrive.evaluate.results --report`` (the ``report`` stage) writes ``reports/results.md``: the
thesis-vs-ours summary and every table behind it. ``--write`` puts the README's block between its markers:
the summary, quoted from ``reports/results.md``, the reproducible outputs' hashes (``dvc.lock``) and the
seed study's status. ``--check`` exits 1 when either is not what the committed files render (a test runs
it). The thesis's own figures (its Tables 5.3 to 5.7) are the constants below.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import yaml

from edgedrive.deploy import bundle

BEGIN = "<!-- results: rendered by `python -m edgedrive.evaluate.results --write` from metrics/ and reports/; do not edit -->"
END = "<!-- /results -->"
SUMMARY_BEGIN = "<!-- summary -->"
SUMMARY_END = "<!-- /summary -->"
REPORT = "reports/results.md"

THESIS = {
    "size": {"encoder": ("52.6 MB", "26.8 MB", "13.45 MB"), "actor": ("988 KB", "456 KB", "233 KB")},
    "rmse": {"fp16": "0.00764", "int8": "0.00860"},
    "inference": {"fp32": "33.01 ms (GPU)"},  # its Pi 4 figures: the published cases thesis/fp16, thesis/int8
    "host": {"distance": "478.8 m avg, 7 of 10 reached 500 m", "reward": "1502.5", "latency": "33.01 ms",
             "speed": "17.73 km/h"},
    "pil": {"distance": "407.4 m (85.1 % of host)", "reward": "1236.97 (82.3 % of host)", "loop": "118.45 ms",
            "comm": "81.6 ms", "speed": "12.92 km/h"},
}
PRECISIONS = bundle.PRECISIONS


def _json(root: Path, rel: str) -> dict:
    path = root / rel
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run the pipeline (bash scripts/dev repro) first")
    return json.loads(path.read_text())


def _text(root: Path, rel: str) -> str:
    path = root / rel
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run the pipeline (bash scripts/dev repro) first")
    return path.read_text().strip()


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.0f} KB"


def training(root: Path) -> str:
    collect, vae, ppo = (_json(root, f"metrics/{n}.json") for n in ("collect", "train_vae", "train_ppo"))
    lines = [
        "**Training** (`metrics/collect.json`, `metrics/train_vae.json`, `metrics/train_ppo.json`)",
        "",
        "| stage | what | time |",
        "|---|---|---|",
        f"| collect | {collect['frames']:,} frames, {collect['episodes']} episodes | {collect['seconds'] / 60:.1f} min |",
        f"| train_vae | {vae['epochs']} epochs; validation squared error per pixel value {vae['val_mse_per_pixel']:.4f} | "
        f"{vae['seconds'] / 60:.1f} min |",
        f"| train_ppo | {ppo['frames']:,} frames, {ppo['episodes']:,} episodes, median {ppo['frames_per_s_median']:.0f} frames/s; "
        f"kept iteration {ppo['selected_iteration']} ({ppo['selected_frames']:,} frames), finals "
        f"{ppo['selected_final_completed']} of {ppo['final_episodes']} completed | {ppo['seconds'] / 60:.1f} min |",
    ]
    return "\n".join(lines)


REPRODUCED = ("collect", "train_vae", "train_ppo", "export", "quantize")
"""The stages whose cached outputs are byte-for-byte the same from any run of the same params and seed."""


def outputs(root: Path) -> str:
    """The content hashes ``dvc.lock`` records for the reproducible stages' cached outputs."""
    lock = yaml.safe_load((root / "dvc.lock").read_text())["stages"]
    lines = ["**Outputs** (`dvc.lock`: what a fresh clone's `dvc repro` writes again, byte for byte)", "",
             "| stage | output | md5 |", "|---|---|---|"]
    for stage in REPRODUCED:
        for out in lock[stage].get("outs", []):
            if out.get("md5") and out["path"].startswith(("data/", "models/")):
                lines.append(f"| {stage} | `{out['path']}` | `{out['md5']}` |")
    return "\n".join(lines)


def sizes(root: Path) -> str:
    q = _json(root, "metrics/quantize.json")
    size = q["size_bytes"]
    lines = [
        "**Table 5.3: model sizes** (`metrics/quantize.json`)",
        "",
        "| model | thesis fp32 | thesis fp16 | thesis int8 | ours fp32 | ours fp16 | ours int8 |",
        "|---|---|---|---|---|---|---|",
    ]
    for model in ("encoder", "actor"):
        lines.append(f"| {model} | " + " | ".join(THESIS["size"][model]) + " | "
                     + " | ".join(_mb(size[p][model]) for p in PRECISIONS) + " |")
    return "\n".join(lines)


def int8_search(root: Path) -> str:
    q = _json(root, "metrics/quantize.json")
    s = q["int8_search"]
    kept = s["float_layers"]
    fixed = s["fixed_float"]
    layer = lambda k: f"`{k.split(':', 1)[1]}` ({k.split(':', 1)[0].removesuffix('.onnx')})"  # noqa: E731
    chosen = ", ".join(layer(k) for k in kept) if kept else "none"
    text = (f"**INT8 mixed precision** (`metrics/quantize.json`, `reports/quantize.md`): budget {q['rmse_budget']:g} on "
            f"{s['search_frames']:,} search frames; {len(s['layers'])} quantizable layers, {s['bundles_measured']} bundles "
            f"measured. Kept float: {chosen}; always float: {', '.join(layer(k) for k in fixed) or 'none'}. "
            f"Search-frame RMSE {s['rmse']:.5f} (all INT8: {s['steps'][0]['rmse']:.5f}).")
    descent, est = s.get("descent"), s.get("estimated_ms", {})
    if descent:
        by_cost = [k for k in kept if k not in s["greedy"]["float_layers"]]
        text += (f" Weighed by estimated Pi 4 time ({s['bundles_estimated']} bundles estimated): the RMSE budget alone "
                 f"kept {len(s['greedy']['float_layers'])} float, the cost {len(by_cost)} more; estimated Pi 4 ms per "
                 f"inference on the search frames: fp32 {est['fp32']:.2f}, all INT8 {est['all_int8']:.2f}, chosen "
                 f"{descent['cost']:.2f} ({descent['cost'] / est['fp32']:.2f}x fp32).")
    return text


def rmse(root: Path) -> str:
    e = _json(root, "metrics/edge_eval.json")
    label = e["label"]
    lines = [
        f"**Table 5.4: RMSE of the action means against the fp32 host means** (`metrics/edge_eval.json`, {label} edge)",
        "",
        f"| | thesis (Pi 4) | ours ({label}) | per episode | frames |",
        "|---|---|---|---|---|",
    ]
    for p in ("fp16", "int8"):
        r = e["precisions"][p]
        per = r["rmse_per_episode"]
        lines.append(f"| {p.upper()} | {THESIS['rmse'][p]} | {r['rmse_mean']:.5f} | {min(per):.5f}–{max(per):.5f} | "
                     f"{r['frames']:,} |")
    return "\n".join(lines)


def _band(ms: dict[str, float], digits: int = 1) -> str:
    """An estimate with its band: ``12.3 ms (11.9–13.3)``."""
    return f"{ms['estimate']:.{digits}f} ms ({ms['optimistic']:.{digits}f}–{ms['pessimistic']:.{digits}f})"


def thesis_inference(root: Path) -> dict[str, str]:
    """The thesis's inference figures per precision as the tables show them: fp32 on its GPU, FP16 and
    INT8 on its Pi 4 (their one home is the published measurements file the timing model is checked on)."""
    from edgedrive.pi.timing_validation import parse_published

    path = root / "data/pi4_published.yaml"
    cases = {c.name: c for c in parse_published(yaml.safe_load(path.read_text()) or {})}
    return {**THESIS["inference"], **{p: f"{cases[f'thesis/{p}'].ms:g} ms (Pi)" for p in ("fp16", "int8")}}


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _ms(shown: str) -> float:
    """The milliseconds of a figure as :func:`thesis_inference` shows it (``75.45 ms (Pi)``)."""
    return float(shown.split()[0])


def timing_model(root: Path) -> str:
    """The timing model's validation in a paragraph (its table: reports/pi4_timing.md)."""
    t = _json(root, "metrics/pi4_timing.json")
    held, band = t["errors"]["held_out"], t["band"]
    other = t["errors"].get("other_runtime")
    thesis = {r["name"]: r for r in t["cases"] if r["role"] == "other_runtime"}
    lines = [
        "**The Pi 4 timing model** (`metrics/pi4_timing.json`, table and method in `reports/pi4_timing.md`, "
        "predicted against measured in `plots/pi4_timing/validation.png`): fitted on "
        f"{_count(t['errors']['fit']['n'], 'published Raspberry Pi 4 measurement')}, checked on {held['n']} others "
        f"it was not fitted on: mean absolute error **{100 * held['mape']:.1f} %**, worst `{held['worst_case']}` "
        f"{100 * held['worst_error']:+.1f} %. An estimate's band: x {band['low_ratio']:.3f} to x {band['high_ratio']:.3f} "
        f"(the held-out ratios' {100 * band['quantiles'][0]:g}th and {100 * band['quantiles'][1]:g}th percentiles).",
    ]
    if other and thesis:
        cells = "; ".join(f"`{n}` {r['predicted_ms']:.1f} ms estimated against {r['measured_ms']:g} ms measured "
                          f"({100 * r['error']:+.0f} %)" for n, r in sorted(thesis.items()))
        lines.append(f"The thesis's own Pi 4 figures, its models rebuilt at its widths and run with onnxruntime "
                     f"where it ran TFLite: {cells}.")
    return " ".join(lines)


def inference(root: Path) -> str:
    e = _json(root, "metrics/edge_eval.json")
    c = _json(root, "metrics/edge_count.json")
    thesis = thesis_inference(root)
    label = e["label"]
    fp32 = c["precisions"]["fp32"]["pi4"]["inference"]["ms"]["estimate"]
    lines = [
        "**Table 5.5: encoder + actor inference per frame** (`metrics/edge_count.json`, `metrics/edge_eval.json`). "
        f"Estimated Pi 4 = the timing model at {c['clock_ghz']} GHz (`reports/pi4_timing.md`): the estimate and its "
        f"band from the model's error on {c['held_out']['n']} published Pi 4 measurements it was not fitted on; "
        f"{label} = wall time of qemu-user arm64 Cortex-A72 on this x86 host, informational (it moves with the "
        "host's load and inflates float work).",
        "",
        f"| | thesis | ours, estimated Pi 4 | ÷ fp32 (estimated) | ours, guest instructions (encoder + actor) | "
        f"ours, {label} (informational) | ours, host |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in PRECISIONS:
        r, k = e["precisions"][p], c["precisions"][p]
        est = k["pi4"]["inference"]["ms"]
        lines.append(f"| {p.upper()} | {thesis[p]} | {_band(est, 2)} | {est['estimate'] / fp32:.2f} | "
                     f"{k['encoder']['median'] / 1e6:.3f} M + {k['actor']['median'] / 1e6:.3f} M "
                     f"(spread {100 * k['spread']:.2f} %) | {r['edge_ms_per_frame']['median']:.1f} ms | "
                     f"{r['host_ms_per_frame']['median']:.2f} ms |")
    return "\n".join(lines)


def set_order(generate_dataset: dict) -> list[str]:
    """The evaluation sets in the config's order, as generate_dataset drove them (its JSON's keys are
    sorted, its episodes are not)."""
    return list(dict.fromkeys(str(r.get("set")) for r in generate_dataset["episodes"]))


def host_table(root: Path) -> str:
    """Table 5.6 against the thesis, one column per evaluation set (the training loop, tracks never
    trained on, dense traffic: ``dataset.sets``)."""
    g = _json(root, "metrics/generate_dataset.json")
    n = len(g["episodes"])
    sets = g.get("sets") or {"all": {"episodes": n, "mean": g["mean"], "completed": g["completed"],
                                     "collisions": g["collisions"], "tracks": []}}
    sets = {name: sets[name] for name in set_order(g) if name in sets} or sets

    def row(label: str, thesis: str, cell) -> str:
        return f"| {label} | {thesis} | " + " | ".join(cell(v) for v in sets.values()) + " |"

    def tracks(v: dict) -> str:
        t = v.get("tracks") or []
        return "–" if not t else t[0] if len(t) == 1 else f"{len(t)} tracks"

    lines = [
        f"**Table 5.6: fp32 agent, {n} evaluation episodes, σ = 0.2 (host)** (`metrics/generate_dataset.json`)",
        "",
        "| | thesis (GPU) | " + " | ".join(f"ours: {name} (host CPU)" for name in sets) + " |",
        "|---|---|" + "---|" * len(sets),
        row("roads", "its town route", lambda v: f"{tracks(v)}, {v['episodes']} episodes"),
        row("distance", THESIS["host"]["distance"],
            lambda v: f"{v['mean']['distance_m']:.1f} m avg, {v['completed']} of {v['episodes']} reached the end"),
        row("collisions", "–", lambda v: str(v["collisions"])),
        row("reward", THESIS["host"]["reward"], lambda v: f"{v['mean']['reward']:.1f}"),
        row("latency per action", THESIS["host"]["latency"], lambda v: f"{v['mean']['inference_ms']:.2f} ms"),
        row("speed", THESIS["host"]["speed"], lambda v: f"{v['mean']['speed_kmh']:.1f} km/h"),
        row("mean lane offset", "–", lambda v: f"{v['mean']['mean_abs_offset_m']:.3f} m"),
        "",
        "Reward: per 0.2 s step in [0, 1], not the thesis's scale. Latency: encoder + actor, onnxruntime fp32.",
    ]
    return "\n".join(lines)


def _pil_loop(root: Path) -> tuple[dict, dict, dict, dict[str, float], int]:
    """The PIL metrics, the driven precision's edge_count figures, the link's estimate, the estimated Pi 4
    step (inference + link) and the episodes that reached the end."""
    from edgedrive.pi.pi4_estimate import step_ms

    p = _json(root, "metrics/pil.json")
    count = _json(root, "metrics/edge_count.json")
    c, link = count["precisions"][p["precision"]], count["link"]
    step = step_ms(c["pi4"]["inference"]["ms"], link["ms"])
    return p, c, link, step, sum(int(e["completed"]) for e in p["episodes"])


def pil_table(root: Path) -> str:
    p, c, link, step, completed = _pil_loop(root)
    m, lat = p["mean"], p["latency"]
    n = len(p["episodes"])
    label = "emulated" if p["emulated"] else p["runtime"]
    lines = [
        f"**Table 5.7: {p['precision'].upper()} agent in the PIL loop, {p['mode']}, {n} episodes** (`metrics/pil.json`, "
        f"`metrics/edge_count.json`; edge = {label})",
        "",
        f"| | thesis (Pi 4) | ours ({label} edge) |",
        "|---|---|---|",
        f"| distance | {THESIS['pil']['distance']} | {m['distance_m']:.1f} m ({100 * p['distance_ratio']:.2f} % of host); "
        f"{completed} of {n} reached the end |",
        f"| reward | {THESIS['pil']['reward']} | {m['reward']:.1f} ({100 * p['reward_ratio']:.2f} % of host) |",
        f"| loop latency per step, estimated Pi 4 | {THESIS['pil']['loop']} | {_band(step)}: inference "
        f"{_band(c['pi4']['inference']['ms'])} + link {_band(link['ms'], 2)} (the edge's receive, seal and reply "
        f"{_band(link['compute']['ms'], 3)}, {link['network']} {_band(link['network_ms'], 2)}) |",
        f"| loop latency per step, {label} (informational) | – | {lat['loop_ms_median']:.1f} ms median (edge compute "
        f"{lat['edge_compute_ms_median']:.1f} ms {label}) |",
        f"| communication per step, this host's loopback (informational) | {THESIS['pil']['comm']} | "
        f"{lat['comm_ms_median']:.2f} ms median (round trip − edge compute) |",
        f"| speed | {THESIS['pil']['speed']} | {m['speed_kmh']:.1f} km/h |",
    ]
    return "\n".join(lines)


def gate(root: Path) -> str:
    g = _json(root, "metrics/gate.json")
    verdict = "**every gate passes**" if g["passed"] else "**a gate FAILS**"
    return "\n".join([f"**Gates** (`metrics/gate.json`, `reports/gate.md`): {verdict}.", "", _text(root, "reports/gate.md")])


def realtime(root: Path) -> str:
    return "\n".join(["**Real-time PIL** (`reports/pil_realtime.md`)", "", _text(root, "reports/pil_realtime.md")])


def stale_inputs(root: Path, lock: str, stage: str) -> list[str]:
    """The file dependencies of ``stage`` in the DVC lock file ``lock`` whose md5 is not that of the file
    under ``root`` now (or that are missing): what DVC would call changed. Directories are skipped."""
    entry = (yaml.safe_load((root / lock).read_text()) or {}).get("stages", {}).get(stage)
    if entry is None:
        return [f"{lock} has no stage {stage}"]
    stale = []
    for dep in entry.get("deps", []):
        if str(dep.get("md5", "")).endswith(".dir"):
            continue
        path = root / dep["path"]
        if not path.is_file() or hashlib.md5(path.read_bytes()).hexdigest() != dep.get("md5"):
            stale.append(dep["path"])
    return stale


def seeds(root: Path) -> str:
    head = "**Three training seeds** (`dvc repro seeds/dvc.yaml`; `metrics/seeds.json`)"
    stale = stale_inputs(root, "seeds/dvc.lock", "seeds_table")
    if stale:
        return "\n".join([head, "", "Not run on the models above: the committed seed table was made from other "
                           f"results of the main pipeline ({', '.join(f'`{p}`' for p in stale)} changed since), "
                           "so it is not shown here; `dvc repro seeds/dvc.yaml` makes it. Earlier tables are in "
                           "`docs/`."])
    order = set_order(_json(root, "metrics/generate_dataset.json"))
    return "\n".join([head + ": per evaluation set, routes completed of its episodes (fp32 on the host, σ 0.2), "
                      "collisions, mean lane offset; every figure, with mean ± std across seeds, in "
                      "[`reports/seeds.md`](reports/seeds.md).", "", seed_sets_table(_json(root, "metrics/seeds.json"), order)])


def seed_sets_table(study: dict, order: list[str] = ()) -> str:
    """The README's seed table from ``metrics/seeds.json``: a row per evaluation set (in ``order``, then any
    other) with each seed's routes completed, collisions and mean lane offset, then a row of each seed's
    deployment figures (INT8 RMSE on the edge, PIL distance ratio, gates passed)."""
    names = sorted(study["seeds"], key=int)
    sets = [s for s in order if s in study["sets"]] + sorted(set(study["sets"]) - set(order))
    lines = ["| | " + " | ".join(f"seed {n}" for n in names) + " |", "|---" * (len(names) + 1) + "|"]
    for name in sets:
        rows = study["sets"][name]["seeds"]
        cells = [f"{rows[n]['completed']:.0f}/{rows[n]['episodes']:.0f}, {rows[n]['collisions']:.0f}, "
                 f"{rows[n]['mean_abs_offset_m']:.2f} m" for n in names]
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    seeds_ = [study["seeds"][n] for n in names]
    lines.append("| INT8 on the edge: RMSE, PIL distance / host, gates | " + " | ".join(
        f"{r['int8_rmse']:.5f}, {r['distance_ratio']:.4f}, {r['gates_passed']:.0f} of {r['gates']:.0f}" for r in seeds_) + " |")
    return "\n".join(lines)


def summary(root: Path) -> str:
    """One table: the thesis's headline figures beside ours, each row naming the file it comes from."""
    q, e, c = (_json(root, f"metrics/{n}.json") for n in ("quantize", "edge_eval", "edge_count"))
    g, gate_ = (_json(root, f"metrics/{n}.json") for n in ("generate_dataset", "gate"))
    p, _, _, step, completed = _pil_loop(root)
    thesis = thesis_inference(root)
    held = _json(root, "metrics/pi4_timing.json")["errors"]["held_out"]
    size, n_host, n_pil = q["size_bytes"], len(g["episodes"]), len(p["episodes"])
    pil_precision = p["precision"]
    rows = [
        ("encoder size, fp32 → INT8", f"{THESIS['size']['encoder'][0]} → {THESIS['size']['encoder'][2]}",
         f"{_mb(size['fp32']['encoder'])} → {_mb(size['int8']['encoder'])}", "metrics/quantize.json"),
        *((f"{x.upper()} action RMSE vs fp32", THESIS["rmse"][x], f"{e['precisions'][x]['rmse_mean']:.5f} ({e['label']} edge)",
           "metrics/edge_eval.json") for x in ("fp16", "int8")),
        *((f"{x.upper()} inference per frame", thesis[x],
           f"{_band(c['precisions'][x]['pi4']['inference']['ms'], 2)} estimated Pi 4",
           "metrics/edge_count.json") for x in ("fp16", "int8")),
        ("INT8 ÷ fp32 inference time", f"{_ms(thesis['int8']) / _ms(thesis['fp16']):.2f} (INT8 ÷ FP16 on its Pi)",
         f"{c['ratios']['int8_over_fp32_pi4_ms']:.2f} estimated Pi 4 ({c['ratios']['int8_over_fp32_insns']:.2f} in "
         "guest instructions)", "metrics/edge_count.json"),
        ("Pi 4 timing model's error", "–", f"{100 * held['mape']:.1f} % mean on {held['n']} published Pi 4 "
         f"measurements it was not fitted on (worst {100 * held['worst_error']:+.0f} %)", "metrics/pi4_timing.json"),
        (f"fp32 agent on the host, {n_host} episodes", THESIS["host"]["distance"],
         f"{g['mean']['distance_m']:.1f} m avg, {g['completed']} of {n_host} reached the end", "metrics/generate_dataset.json"),
        (f"{pil_precision.upper()} agent in the PIL loop, {n_pil} episodes", THESIS["pil"]["distance"],
         f"{p['mean']['distance_m']:.1f} m ({100 * p['distance_ratio']:.1f} % of host), {completed} of {n_pil} reached the end",
         "metrics/pil.json"),
        ("PIL loop latency per step", THESIS["pil"]["loop"],
         f"{_band(step)} estimated Pi 4 (inference + the edge's link work + the network model)",
         "metrics/edge_count.json"),
        ("gates", "–", "every gate passes" if gate_["passed"] else "a gate FAILS", "metrics/gate.json"),
    ]
    lines = ["| | thesis | ours | from |", "|---|---|---|---|"]
    lines += [f"| {what} | {thesis} | {ours} | `{src}` |" for what, thesis, ours, src in rows]
    return "\n".join(lines)


LABELS = ("Host = x86_64 onnxruntime, 1 thread. **Emulated** = qemu-user arm64 Cortex-A72 on an x86 host: not a "
          "Raspberry Pi, and fp32 runs through software float there, so emulated fp32 looks far slower against INT8 "
          "than it is on a Pi; no gate reads it. **Estimated Pi 4** = the timing model of `docs/pi4-timing-model.md` "
          "(the guest's blocks priced with llvm-mca's Cortex-A72 model, its caches and branches simulated), fitted and "
          "checked on published Raspberry Pi 4 measurements; the band is its held-out error: an estimate, not a Pi "
          "measurement.")

REPORT_SECTIONS = (training, sizes, int8_search, host_table, pil_table, rmse, inference, timing_model, realtime, gate)


def report(root: Path) -> str:
    """``reports/results.md``: the summary, then every table behind it, from ``metrics/`` and ``reports/``."""
    return "\n\n".join([
        "# Results of the default pipeline",
        f"Rendered by the `report` stage (`python -m edgedrive.evaluate.results --report`) from `metrics/` and `reports/`; "
        f"do not edit. {LABELS}",
        "## Against the thesis", SUMMARY_BEGIN, summary(root), SUMMARY_END,
        "## Every table", *(section(root) for section in REPORT_SECTIONS),
    ]) + "\n"


def quoted_summary(report_text: str) -> str:
    """The summary table a results report holds; ValueError when its markers are missing."""
    start, end = report_text.find(SUMMARY_BEGIN), report_text.find(SUMMARY_END)
    if start < 0 or end < start:
        raise ValueError(f"{REPORT} has no summary markers: run python -m edgedrive.evaluate.results --report")
    return report_text[start + len(SUMMARY_BEGIN) : end].strip()


def render(root: Path) -> str:
    """The README's block (markers included): the summary quoted from ``reports/results.md``, the
    reproducible outputs' hashes and the seed study's status."""
    quote = quoted_summary(_text(root, REPORT))
    head = (f"**Against the thesis** (quoted from [`{REPORT}`]({REPORT}), where every table behind it is; "
            f"{LABELS})")
    return "\n\n".join([BEGIN, head, quote, outputs(root), seeds(root), END])


def readme_block(readme: str, begin: str = BEGIN, end: str = END, what: str = "results") -> str:
    """The README's block between ``begin`` and ``end`` (the results block by default), markers
    included; ValueError naming ``what`` when the markers are missing."""
    start, stop = readme.find(begin), readme.find(end)
    if start < 0 or stop < start:
        raise ValueError(f"README.md has no {what} markers")
    return readme[start : stop + len(end)]


def write_report(root: Path) -> Path:
    """Render ``reports/results.md`` under ``root`` and write it atomically; its path."""
    from edgedrive.core import atomic

    path = root / REPORT
    atomic.write_text(path, report(root))
    return path


def report_stage(cfg) -> None:
    """DVC stage ``report``: ``reports/results.md`` from the stages' metrics, logged to its MLflow run."""
    from edgedrive.core import tracking
    from edgedrive.core.stage import StageError

    if Path(cfg.paths.reports) / "results.md" != Path(REPORT):
        raise StageError(f"the results report reads the default layout (metrics/, reports/); paths.reports is {cfg.paths.reports}")
    with tracking.stage_run("report", cfg):
        import mlflow

        mlflow.log_artifact(str(write_report(Path("."))))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("."))
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--report", action="store_true", help=f"write {REPORT} (the report stage)")
    action.add_argument("--write", action="store_true", help="replace the README's results block")
    action.add_argument("--check", action="store_true", help=f"exit 1 if {REPORT} or the README's block is stale")
    args = parser.parse_args(argv)
    root = args.root
    if args.report:
        write_report(root)
        return 0
    readme_path = root / "README.md"
    if args.write:
        text = readme_path.read_text()
        readme_path.write_text(text.replace(readme_block(text), render(root)))
    elif args.check:
        if not (root / REPORT).is_file() or (root / REPORT).read_text() != report(root):
            print(f"{REPORT} is not what metrics/ and reports/ render: run dvc repro (the report stage)", file=sys.stderr)
            return 1
        if readme_block(readme_path.read_text()) != render(root):
            print(f"README.md's results are not what {REPORT} and dvc.lock render: run python -m edgedrive.evaluate.results --write",
                  file=sys.stderr)
            return 1
    else:
        print(report(root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
