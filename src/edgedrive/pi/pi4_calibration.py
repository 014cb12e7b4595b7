"""A Raspberry Pi 4 latency band from guest instruction counts: the cycles per instruction (CPI) that
turn :mod:`edgedrive.pi.insn_count`'s exact counts into estimated milliseconds on a 1.5 GHz Cortex-A72.

    estimated ms = instructions x CPI / 1.5e6,  CPI in [optimistic, pessimistic]

Optimistic, from llvm-mca: :file:`insn_profile_plugin.c` records which translation blocks an encoder or
actor call executes, how often, and their bytes; the hottest blocks (covering ``coverage`` of the
executed instructions) are disassembled with llvm-mc and priced with llvm-mca's Cortex-A72 model, each
as a loop in steady state; their cycles per instruction, weighted by the instructions each executed,
give CPI_mca. Every operand in L1, every branch predicted: a lower bound on what the Pi spends.

Pessimistic, from the thesis's measurements on a real Pi 4B (75.45 ms FP16, 36.85 ms INT8, encoder +
actor per inference; the thesis's Table 5.5, ../shared/DESIGN.md section 2): its models are rebuilt here at the thesis's
widths with the project's own export and quantization, counted like ours, and CPI_ref = published ms x
1.5e6 / instructions. TFLite runs an FP16 model with fp32 kernels on a CPU, so the FP16 figure is
matched with our fp32 count of that model. Cache misses, the thesis's runtime (not onnxruntime) and its
threads are all inside that figure.

The CLI writes every number and a markdown report; docs/pi4-cost-model.md explains the method and its
error bounds. Pure functions (parsing, weighting, the formulas) come first; the subprocess and file
work after them.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edgedrive.pi import insn_count
from edgedrive.pi.pi4_estimate import estimate_ms
from edgedrive.core.source import SRC_DIR

PROFILE_PLUGIN_SOURCE = Path(__file__).with_name("insn_profile_plugin.c")
CLOCK_HZ = 1.5e9
"""The Raspberry Pi 4B's Cortex-A72 clock (BCM2711, firmware default 1.5 GHz)."""
PUBLISHED_MS = {"fp16": 75.45, "int8": 36.85}
"""The thesis's Table 5.5: encoder + actor per inference on a Raspberry Pi 4B."""
REFERENCE_PRECISION = {"fp32": "fp16", "fp16": "fp16", "int8": "int8"}
"""Which published figure bounds a bundle of each precision: our fp32 and fp16 bundles compute in fp32
on the Cortex-A72 (no fp16 arithmetic in ARMv8.0), as the thesis's FP16 model did under TFLite."""
REFERENCE_BUNDLE = {"fp16": "fp32", "int8": "int8"}
"""Which thesis-width bundle is counted for each published figure (FP16's runs with fp32 kernels)."""
THESIS_SIZES_BYTES = {"encoder": 52.6e6, "actor": 988e3}
"""The thesis's fp32 model sizes (Table 5.3), to compare with the rebuilt ones."""
MCA_CPU = "cortex-a72"
TRIPLE = "aarch64-linux-gnu"
MATTR = "+v8a,+neon,+crc,+crypto"
"""The Pi 4's ISA: ARMv8.0-A with NEON, CRC and crypto (no dot product, no fp16 arithmetic)."""
DEFAULT_COVERAGE = 0.95
DEFAULT_ITERATIONS = 200


class CalibrationError(RuntimeError):
    """A tool is missing, a profile is malformed or a calibration input is inconsistent."""


# ---------------------------------------------------------------------------------------------
# The profile plugin's output


@dataclass(frozen=True)
class Block:
    """One translation block executed inside the profiled region."""

    vaddr: int
    n_insns: int
    count: int
    code: bytes

    @property
    def executed(self) -> int:
        """Guest instructions this block executed inside the region."""
        return self.n_insns * self.count


@dataclass(frozen=True)
class Profile:
    """The profiled region: its tag, how often it closed, its instructions, its blocks (hottest first)."""

    tag: int
    closings: int
    insns: int
    blocks: tuple[Block, ...]


def parse_block(fields: Sequence[str], number: int) -> Block:
    """``block VADDR N COUNT HEX`` (VADDR and HEX in hexadecimal) → Block; malformed → CalibrationError."""
    if len(fields) != 5:
        raise CalibrationError(f"line {number} of the profile is not 'block VADDR N COUNT HEX': "
                               f"{' '.join(fields)!r}")
    try:
        block = Block(int(fields[1], 16), int(fields[2]), int(fields[3]), bytes.fromhex(fields[4]))
    except ValueError:
        raise CalibrationError(f"line {number} of the profile has a malformed number: {' '.join(fields)!r}") from None
    if len(block.code) != 4 * block.n_insns:  # arm64: every instruction is 4 bytes
        raise CalibrationError(f"line {number} of the profile: {block.n_insns} instructions in "
                               f"{len(block.code)} bytes")
    return block


def merge_translations(blocks: Iterable[Block]) -> tuple[Block, ...]:
    """One block per (address, code), executions summed (qemu may translate a block more than once),
    hottest (most instructions executed) first; ties by address, so the order is deterministic."""
    merged: dict[tuple[int, bytes], Block] = {}
    for b in blocks:
        key = (b.vaddr, b.code)
        seen = merged.get(key)
        merged[key] = b if seen is None else Block(b.vaddr, b.n_insns, seen.count + b.count, b.code)
    return tuple(sorted(merged.values(), key=lambda b: (-b.executed, b.vaddr, b.code)))


def parse_profile(text: str) -> Profile:
    """The profile plugin's output file → Profile; an ``error`` line, a missing ``region`` line or
    blocks that do not add up to the region's instructions raise CalibrationError."""
    region: tuple[int, int, int] | None = None
    blocks = []
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if fields[0] == "error":
            raise CalibrationError(f"the profile plugin reported: {' '.join(fields[1:])}")
        if fields[0] == "region":
            if len(fields) != 4 or not all(f.isdigit() for f in fields[1:]):
                raise CalibrationError(f"line {number} of the profile is not 'region TAG CLOSINGS INSNS': {line!r}")
            region = (int(fields[1]), int(fields[2]), int(fields[3]))
        elif fields[0] == "block":
            blocks.append(parse_block(fields, number))
        else:
            raise CalibrationError(f"line {number} of the profile is neither region nor block: {line!r}")
    if region is None:
        raise CalibrationError("the profile has no region line: the guest did not exit normally")
    tag, closings, insns = region
    if sum(b.executed for b in blocks) != insns:
        raise CalibrationError(f"the profile's blocks execute {sum(b.executed for b in blocks)} instructions, "
                               f"its region line says {insns}")
    return Profile(tag, closings, insns, merge_translations(blocks))


def hottest(blocks: Sequence[Block], coverage: float) -> tuple[Block, ...]:
    """The fewest of ``blocks`` (hottest first, as :func:`merge_translations` orders them) whose executed
    instructions reach ``coverage`` of all the blocks' instructions."""
    if not 0 < coverage <= 1:
        raise ValueError(f"coverage must be in (0, 1], got {coverage}")
    total = sum(b.executed for b in blocks)
    picked, covered = [], 0
    for b in blocks:
        if total and covered >= coverage * total:
            break
        picked.append(b)
        covered += b.executed
    return tuple(picked)


# ---------------------------------------------------------------------------------------------
# llvm-mc and llvm-mca: text in, text out


def mc_input(code: bytes) -> str:
    """A block's bytes as llvm-mc --disassemble reads them: ``0x1f 0x20 0x03 0xd5 ...``."""
    return " ".join(f"0x{byte:02x}" for byte in code) + "\n"


def parse_disassembly(text: str) -> list[str]:
    """llvm-mc's disassembly → one instruction per item (directives such as ``.text`` and comments dropped)."""
    lines = []
    for line in text.splitlines():
        line = line.split("//", 1)[0].strip()
        if line and not line.startswith("."):
            lines.append(line)
    return lines


def mca_source(blocks: Mapping[str, Sequence[str]]) -> str:
    """One llvm-mca input with a code region per block (name → instructions): each region is simulated
    alone, as a loop of itself."""
    parts = []
    for name, insns in blocks.items():
        parts += [f"# LLVM-MCA-BEGIN {name}", *(f"\t{i}" for i in insns), f"# LLVM-MCA-END {name}"]
    return "\n".join(parts) + "\n"


@dataclass(frozen=True)
class McaSummary:
    """llvm-mca's summary of one code region."""

    iterations: int
    instructions: int
    total_cycles: int

    @property
    def cycles_per_iteration(self) -> float:
        return self.total_cycles / self.iterations

    @property
    def instructions_per_iteration(self) -> float:
        return self.instructions / self.iterations


_REGION = re.compile(r"^\[(\d+)\] Code Region(?: - (\S+))?\s*$")
_FIELD = re.compile(r"^(Iterations|Instructions|Total Cycles):\s+(\d+)\s*$")


def parse_mca(text: str) -> dict[str, McaSummary]:
    """llvm-mca's report → its summary per code region name (``""`` for a report without regions); a
    region without all three of Iterations, Instructions and Total Cycles raises CalibrationError."""
    found: dict[str, dict[str, int]] = {}
    current = ""
    for line in text.splitlines():
        region = _REGION.match(line.strip())
        if region:
            current = region.group(2) or region.group(1)
            continue
        field = _FIELD.match(line.strip())
        if field:
            found.setdefault(current, {})[field.group(1)] = int(field.group(2))
    out = {}
    for name, fields in found.items():
        if set(fields) != {"Iterations", "Instructions", "Total Cycles"}:
            raise CalibrationError(f"llvm-mca's summary of region {name!r} lacks a field: {fields}")
        out[name] = McaSummary(fields["Iterations"], fields["Instructions"], fields["Total Cycles"])
    return out


# ---------------------------------------------------------------------------------------------
# The maths


def weighted_cpi(items: Iterable[tuple[float, float]]) -> float:
    """Σ weight·CPI / Σ weight over (weight, CPI) pairs, the weight being instructions executed: total
    cycles over total instructions."""
    pairs = list(items)
    weight = sum(w for w, _ in pairs)
    if weight <= 0:
        raise CalibrationError("no instructions to weight the CPI by")
    return sum(w * cpi for w, cpi in pairs) / weight


def reference_cpi(published_ms: float, instructions: float, clock_hz: float = CLOCK_HZ) -> float:
    """The CPI at which ``instructions`` take ``published_ms`` at ``clock_hz``: ms x 1e-3 x Hz / insns."""
    if instructions <= 0 or published_ms <= 0:
        raise ValueError(f"need positive milliseconds and instructions, got {published_ms}, {instructions}")
    return published_ms * 1e-3 * clock_hz / instructions


def estimated_ms(instructions: float, cpi: float, clock_hz: float = CLOCK_HZ) -> float:
    """instructions x CPI / clock, in milliseconds (:func:`edgedrive.pi.pi4_estimate.estimate_ms`)."""
    return estimate_ms(instructions, cpi, clock_hz / 1e9)


def cpi_band(optimistic: float, reference: float) -> dict[str, Any]:
    """[optimistic, pessimistic]: optimistic is llvm-mca's CPI, pessimistic the reference CPI, or the
    optimistic one where the reference came out lower (then ``reference_below_mca`` says so)."""
    below = reference < optimistic
    return {"optimistic": optimistic, "pessimistic": max(optimistic, reference), "reference_below_mca": below}


def combined_cpi(per_model: Mapping[str, tuple[float, float]]) -> float:
    """The CPI of one inference from each model's (instructions per frame, CPI)."""
    return weighted_cpi(per_model.values())


@dataclass(frozen=True)
class PricedBlock:
    """A hot block and what llvm-mca made of it: ``status`` ok, undecodable (llvm-mc) or rejected
    (llvm-mca); cycles per iteration when ok."""

    block: Block
    status: str
    cycles_per_iteration: float | None = None
    detail: str = ""

    @property
    def cpi(self) -> float | None:
        return None if self.cycles_per_iteration is None else self.cycles_per_iteration / self.block.n_insns


def region_cpi(profile: Profile, priced: Sequence[PricedBlock]) -> dict[str, Any]:
    """CPI_mca of a region from its priced hot blocks and the instruction shares behind it: priced,
    undecodable, rejected and the cold tail (blocks outside the hot set), each as a share of the
    region's instructions. The CPI is over the priced blocks only; the rest is assumed to run alike."""
    total = profile.insns
    share = {s: sum(p.block.executed for p in priced if p.status == s) / total
             for s in ("ok", "undecodable", "rejected")}
    hot = sum(p.block.executed for p in priced) / total
    ok = [(p.block.executed, p.cpi) for p in priced if p.status == "ok" and p.cpi is not None]
    return {
        "cpi_mca": weighted_cpi(ok) if ok else None,
        "hot_blocks": len(priced),
        "blocks_executed": len(profile.blocks),
        "share_priced": share["ok"],
        "share_undecodable": share["undecodable"],
        "share_rejected": share["rejected"],
        "share_cold_tail": 1 - hot,
        "insns_per_call": total / profile.closings if profile.closings else None,
        "calls": profile.closings,
    }


def block_record(p: PricedBlock, region_insns: int) -> dict[str, Any]:
    """A priced block as the JSON report lists it."""
    return {"vaddr": hex(p.block.vaddr), "n_insns": p.block.n_insns, "count": p.block.count,
            "share": p.block.executed / region_insns, "status": p.status,
            "cycles_per_iteration": p.cycles_per_iteration, "cpi": p.cpi, "detail": p.detail}


# ---------------------------------------------------------------------------------------------
# Tools and the guest (side effects from here on)


def require_tool(name: str) -> str:
    """The path of ``name`` on PATH, or a CalibrationError saying what it is for."""
    path = shutil.which(name)
    if path is None:
        raise CalibrationError(f"{name} not found on PATH: the Pi 4 calibration prices blocks with LLVM's "
                               "llvm-mc and llvm-mca (Debian: llvm-14)")
    return path


def build_profile_plugin(cache: Path) -> Path:
    """The profile plugin's shared object, built and cached as insn_count builds its counter."""
    try:
        return insn_count.build_plugin(cache, PROFILE_PLUGIN_SOURCE)
    except insn_count.CountError as exc:
        raise CalibrationError(str(exc)) from None


def run_profile(counter: insn_count.Counter, plugin: Path, argv: Sequence[str], env: Mapping[str, str],
                tag: int, timeout: float = 3600.0) -> Profile:
    """Run the guest program ``argv`` under the dynamic qemu with the profile plugin on region ``tag``."""
    qemu = insn_count.check_qemu()
    if not Path(plugin).is_file():
        raise CalibrationError(f"the profile plugin {plugin} does not exist (build_profile_plugin builds it)")
    program = insn_count.guest_file(counter.rootfs, argv[0])
    with tempfile.TemporaryDirectory(prefix="edgedrive-profile-") as tmp:
        out = Path(tmp) / "profile.txt"
        cmd = [qemu, "-L", str(counter.prefix), "-cpu", "cortex-a72", "-plugin", f"{plugin},out={out},tag={tag}",
               "-0", argv[0], str(program), *argv[1:]]
        try:
            done = subprocess.run(cmd, env=dict(env), capture_output=True, text=True, timeout=timeout, cwd=tmp)
        except subprocess.TimeoutExpired:
            raise CalibrationError(f"the profiled guest program did not finish in {timeout:.0f} s: "
                                   f"{list(argv)}") from None
        if done.returncode != 0:
            raise CalibrationError(f"the profiled guest program exited with {done.returncode}: {list(argv)}\n"
                                   f"{done.stderr.strip()[-2000:]}")
        if not out.is_file():
            raise CalibrationError(f"the profile plugin wrote nothing (was it loaded?): {done.stderr.strip()[-2000:]}")
        profile = parse_profile(out.read_text())
    if profile.tag != tag or profile.closings == 0:
        raise CalibrationError(f"the profile of tag {tag} recorded {profile.closings} closings of tag {profile.tag}")
    return profile


def profile_bundle(counter: insn_count.Counter, plugin: Path, bundle_dir: Path, inputs: Path, src: Path,
                   frames: int) -> dict[str, Profile]:
    """The encoder's and the actor's profiles over ``frames`` calls each (one guest process per region,
    after insn_guest.py's warm-up calls, in the counter's fixed environment)."""
    from edgedrive.deploy.bundle import verify_bundle

    verify_bundle(bundle_dir)
    argv = insn_count.guest_argv(bundle_dir, inputs, src, frames)
    env = insn_count.guest_env(src)
    return {name: run_profile(counter, plugin, argv, env, tag) for name, tag in insn_count.REGIONS.items()}


def disassemble(code: bytes, llvm_mc: str) -> tuple[list[str] | None, str]:
    """(instructions, "") of a block's bytes, or (None, why) when llvm-mc cannot decode all of them."""
    done = subprocess.run([llvm_mc, "--disassemble", f"-triple={TRIPLE}", f"-mattr={MATTR}"], input=mc_input(code),
                          capture_output=True, text=True)
    insns = parse_disassembly(done.stdout)
    if done.returncode != 0 or "invalid instruction encoding" in done.stderr or len(insns) != len(code) // 4:
        return None, (done.stderr.strip().splitlines() or ["llvm-mc decoded fewer instructions"])[0][:200]
    return insns, ""


def disassemble_all(blocks: Sequence[Block], llvm_mc: str) -> list[tuple[list[str] | None, str]]:
    """:func:`disassemble` of every block, in one llvm-mc call when every instruction decodes (arm64's
    fixed 4-byte instructions let its output be split back into blocks), else block by block."""
    if not blocks:
        return []
    done = subprocess.run([llvm_mc, "--disassemble", f"-triple={TRIPLE}", f"-mattr={MATTR}"],
                          input="".join(mc_input(b.code) for b in blocks), capture_output=True, text=True)
    insns = parse_disassembly(done.stdout)
    if done.returncode != 0 or done.stderr.strip() or len(insns) != sum(b.n_insns for b in blocks):
        return [disassemble(b.code, llvm_mc) for b in blocks]
    out, at = [], 0
    for b in blocks:
        out.append((insns[at: at + b.n_insns], ""))
        at += b.n_insns
    return out


def run_mca(source: str, llvm_mca: str, iterations: int) -> tuple[dict[str, McaSummary] | None, str]:
    """llvm-mca's summaries of ``source``'s regions, or (None, its error) when it rejects the input."""
    with tempfile.NamedTemporaryFile("w", suffix=".s", prefix="edgedrive-mca-") as f:
        f.write(source)
        f.flush()
        done = subprocess.run([llvm_mca, f"-mtriple={TRIPLE}", f"-mcpu={MCA_CPU}", f"-mattr={MATTR}",
                               f"-iterations={iterations}", "-all-views=false", "-summary-view", f.name],
                              capture_output=True, text=True)
    if done.returncode != 0:
        errors = [line for line in done.stderr.splitlines() if "error" in line]
        return None, (errors or [done.stderr.strip()[:200]])[0][:200]
    return parse_mca(done.stdout), ""


def price_blocks(blocks: Sequence[Block], iterations: int = DEFAULT_ITERATIONS) -> list[PricedBlock]:
    """Each block's llvm-mca cycles per iteration on the Cortex-A72 model, each block a loop of itself.
    All decodable blocks go to llvm-mca at once; if it rejects that input, block by block, so that one
    block it cannot take is reported as rejected instead of losing the rest."""
    llvm_mc, llvm_mca = require_tool("llvm-mc"), require_tool("llvm-mca")
    decoded: dict[str, tuple[Block, list[str]]] = {}
    out: dict[str, PricedBlock] = {}
    for i, (block, (insns, why)) in enumerate(zip(blocks, disassemble_all(blocks, llvm_mc))):
        if insns is None:
            out[f"b{i}"] = PricedBlock(block, "undecodable", detail=why)
        else:
            decoded[f"b{i}"] = (block, insns)
    summaries, _ = run_mca(mca_source({name: insns for name, (_, insns) in decoded.items()}), llvm_mca, iterations)
    for name, (block, insns) in decoded.items():
        why = ""
        if summaries is None or name not in summaries:  # the batch was rejected: find the culprit
            single, why = run_mca(mca_source({name: insns}), llvm_mca, iterations)
            summary = None if single is None else single.get(name)
        else:
            summary = summaries[name]
        if summary is None:
            out[name] = PricedBlock(block, "rejected", detail=why or "no summary from llvm-mca")
        elif summary.instructions_per_iteration != block.n_insns:
            why = f"llvm-mca saw {summary.instructions_per_iteration:g} instructions, the block has {block.n_insns}"
            out[name] = PricedBlock(block, "rejected", detail=why)
        else:
            out[name] = PricedBlock(block, "ok", summary.cycles_per_iteration)
    return [out[f"b{i}"] for i in range(len(blocks))]


def listed_blocks(priced: Sequence[PricedBlock], region_insns: int, listed: int) -> dict[str, Any]:
    """The ``listed`` hottest priced blocks as records, and what the other hot blocks add up to (the
    report stays small: an actor's overhead spreads over thousands of blocks)."""
    rest = priced[listed:]
    ok = [(p.block.executed, p.cpi) for p in rest if p.status == "ok" and p.cpi is not None]
    return {"blocks": [block_record(p, region_insns) for p in priced[:listed]],
            "unlisted_hot_blocks": {"blocks": len(rest), "share": sum(p.block.executed for p in rest) / region_insns,
                                    "cpi_mca": weighted_cpi(ok) if ok else None}}


def calibrate_region(profile: Profile, coverage: float, iterations: int, listed: int = 40) -> dict[str, Any]:
    """A region's CPI_mca and shares (:func:`region_cpi`) plus its hottest blocks as priced."""
    priced = price_blocks(hottest(profile.blocks, coverage), iterations)
    return {**region_cpi(profile, priced), "coverage_target": coverage, **listed_blocks(priced, profile.insns, listed)}


# ---------------------------------------------------------------------------------------------
# The thesis-width reference bundles


def reference_params() -> dict[str, Any]:
    """The composed config with the thesis's VAE widths (``vae=thesis``): the reference models' shapes,
    the actor's widths and state building, the quantizer's settings."""
    from edgedrive.core.compose import compose_params

    return compose_params(["vae=thesis"])


def _write_reference_fp32(directory: Path, params: dict[str, Any], seed: int) -> None:
    """Random, seeded thesis-width encoder and actor exported as the export stage does."""
    import torch

    from edgedrive.deploy import bundle
    from edgedrive.train.agent import ActorMean, StateBuilder, state_dim
    from edgedrive.core.config import from_dict
    from edgedrive.deploy.export import EdgeActor, export_actor, export_encoder
    from edgedrive.train.vae import VAE

    cfg = from_dict(params)
    torch.manual_seed(seed)
    vae = VAE(cfg.vae.latent_dim, 80, 160, list(cfg.vae.channels), cfg.vae.hidden).eval()
    actor = EdgeActor(StateBuilder.from_config(cfg.ppo),
                      ActorMean(state_dim(cfg.vae.latent_dim), list(cfg.ppo.actor_hidden))).eval()
    export_encoder(vae, directory / bundle.ENCODER_FILE, cfg.export.opset)
    export_actor(actor, cfg.vae.latent_dim, directory / bundle.ACTOR_FILE, cfg.export.opset)
    # no torch files behind these models: the manifest's source names the seed and widths instead
    weights = hashlib.sha256(repr((seed, cfg.vae.channels, cfg.vae.hidden, cfg.ppo.actor_hidden)).encode())
    source = f"random-seed-{seed}-{weights.hexdigest()[:16]}"
    bundle.write_manifest(directory, "fp32", cfg.vae.latent_dim, [80, 160, 3], 0.2,
                          {"vae_sha256": source, "policy_sha256": source})


def _write_reference_int8(fp32: Path, directory: Path, params: dict[str, Any], frames, nav, work: Path) -> None:
    """Every Conv / Gemm / MatMul of the fp32 reference static INT8 (QDQ, the project's quantizer and
    settings, no layer kept float, no bias correction), calibrated on real frames and, for the actor, on
    the fp32 encoder's latents of them."""
    from edgedrive.deploy import bundle, quantize
    from edgedrive.core.config import from_dict
    from edgedrive.deploy.export import run_bundle

    q = from_dict(params).quantize
    latents, _ = run_bundle(fp32, frames, nav)
    inputs = {bundle.ENCODER_FILE: {bundle.ENCODER_INPUT: frames},
              bundle.ACTOR_FILE: {bundle.ACTOR_INPUTS[0]: latents, bundle.ACTOR_INPUTS[1]: nav}}
    for name in bundle.FILES:
        pre = work / f"pre-{name}"
        quantize.preprocess(fp32 / name, pre)
        quantize.quantize_int8(pre, directory / name, inputs[name], q.per_channel, q.calibrate_method)
    manifest = bundle.read_bundle(fp32)
    bundle.write_manifest(directory, "int8", manifest["latent_dim"], manifest["image_shape"],
                          manifest["eval_sigma"], manifest["source"])


RECIPE_FILE = ".recipe.json"


def reference_recipe(params: Mapping[str, Any], seed: int, calibration_frames: int, frames_sha256: str) -> dict:
    """What a reference bundle is built from: a cached bundle with another recipe is rebuilt."""
    return {"vae": {k: params["vae"][k] for k in ("channels", "hidden", "latent_dim")},
            "actor_hidden": params["ppo"]["actor_hidden"], "quantize": params["quantize"], "opset":
            params["export"]["opset"], "seed": seed, "calibration_frames": calibration_frames,
            "frames_manifest_sha256": frames_sha256}


def _is_built(directory: Path, recipe: Mapping[str, Any]) -> bool:
    """Whether ``directory`` holds a bundle that verifies and was built from ``recipe``."""
    from edgedrive.deploy.bundle import verify_bundle
    from edgedrive.core.stage import StageError

    try:
        verify_bundle(directory)
        return json.loads((directory / RECIPE_FILE).read_text()) == json.loads(json.dumps(recipe))
    except (StageError, OSError, ValueError):
        return False


def build_reference_bundles(root: Path, frames_dir: Path, calibration_frames: int, seed: int) -> dict[str, Path]:
    """The thesis-width fp32 and all-INT8 bundles under ``root`` (``fp32/``, ``int8/``), built unless one
    from the same recipe is there (each written to a temporary directory, then renamed into place)."""
    import numpy as np

    from edgedrive.core import atomic
    from edgedrive.deploy import quantize
    from edgedrive.core.hashing import sha256_file
    from edgedrive.train.shards import MANIFEST, load_frames

    params = reference_params()
    dirs = {"fp32": Path(root) / "fp32", "int8": Path(root) / "int8"}
    recipe = reference_recipe(params, seed, calibration_frames, sha256_file(Path(frames_dir) / MANIFEST))
    fresh = not _is_built(dirs["fp32"], recipe)
    if fresh:
        with atomic.directory(dirs["fp32"]) as tmp:
            _write_reference_fp32(tmp, params, seed)
            (tmp / RECIPE_FILE).write_text(json.dumps(recipe, sort_keys=True))
    if fresh or not _is_built(dirs["int8"], recipe):
        pixels, nav = load_frames(frames_dir, with_nav=True)
        frames, nav = quantize.calibration_sample(pixels, nav, calibration_frames, seed)
        with atomic.directory(dirs["int8"]) as tmp, tempfile.TemporaryDirectory(prefix="edgedrive-ref-q-") as work:
            _write_reference_int8(dirs["fp32"], tmp, params, frames, np.asarray(nav, np.float32), Path(work))
            (tmp / RECIPE_FILE).write_text(json.dumps(recipe, sort_keys=True))
    return dirs


# ---------------------------------------------------------------------------------------------
# The whole calibration


def per_frame(counts: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """Median instructions per frame of each model and of one inference (encoder + actor)."""
    out = {name: float(counts[name]["median"]) for name in insn_count.REGIONS}
    return {**out, "inference": sum(out.values())}


def bundle_summary(precision: str, counts: Mapping[str, Mapping[str, float]], regions: Mapping[str, dict],
                   reference: Mapping[str, dict]) -> dict[str, Any]:
    """A calibrated bundle's CPI band and estimated Pi 4 milliseconds per model and per inference."""
    insns = per_frame(counts)
    mca = {name: regions[name]["cpi_mca"] for name in insn_count.REGIONS}
    if any(v is None for v in mca.values()):
        raise CalibrationError(f"llvm-mca priced no block of a {precision} region: {mca}")
    optimistic = combined_cpi({name: (insns[name], mca[name]) for name in insn_count.REGIONS})
    ref_precision = REFERENCE_PRECISION[precision]
    band = cpi_band(optimistic, reference[ref_precision]["cpi_ref"])
    ms = {name: [estimated_ms(insns[name], mca[name]), estimated_ms(insns[name], band["pessimistic"])]
          for name in insn_count.REGIONS}
    ms["inference"] = [estimated_ms(insns["inference"], band["optimistic"]),
                       estimated_ms(insns["inference"], band["pessimistic"])]
    return {"precision": precision, "insns_per_frame": insns, "cpi_mca": mca, "reference": ref_precision,
            "band": band, "estimated_ms": ms}


def reference_summary(published: str, counts: Mapping[str, Mapping[str, float]], sizes: Mapping[str, int],
                      regions: Mapping[str, dict] | None) -> dict[str, Any]:
    """CPI_ref of one published figure from the count of its thesis-width bundle (and, if profiled, that
    bundle's own CPI_mca, for the ratio of the real Pi to llvm-mca's steady state)."""
    insns = per_frame(counts)
    out: dict[str, Any] = {"published_ms": PUBLISHED_MS[published], "bundle_precision": REFERENCE_BUNDLE[published],
                           "insns_per_frame": insns, "counts": counts, "bytes": dict(sizes),
                           "thesis_bytes_fp32": THESIS_SIZES_BYTES,
                           "cpi_ref": reference_cpi(PUBLISHED_MS[published], insns["inference"])}
    if regions is not None:
        mca = combined_cpi({name: (insns[name], regions[name]["cpi_mca"]) for name in insn_count.REGIONS})
        out |= {"cpi_mca": mca, "ref_over_mca": out["cpi_ref"] / mca, "regions": regions}
    return out


def markdown_report(result: Mapping[str, Any]) -> str:
    """The short human report: the band, how each number was obtained and how far off it may be."""
    s = result["settings"]
    lines = [
        "# Raspberry Pi 4 CPI calibration",
        "",
        f"Estimated Pi 4 latency = guest instructions x CPI / {CLOCK_HZ / 1e9:g} GHz. Written by "
        "`python -m edgedrive.pi.pi4_calibration`; method, assumptions and error bounds: docs/pi4-cost-model.md.",
        "",
        "## The band per bundle",
        "",
        "| bundle | precision | insns/frame (enc + actor) | CPI optimistic (llvm-mca) | CPI pessimistic (reference) "
        "| est. Pi 4 ms |",
        "|---|---|---|---|---|---|",
    ]
    for path, b in result["bundles"].items():
        ms = b["estimated_ms"]["inference"]
        flag = " (reference < mca: mca used)" if b["band"]["reference_below_mca"] else ""
        lines.append(f"| `{path}` | {b['precision']} | {b['insns_per_frame']['encoder']:,.0f} + "
                     f"{b['insns_per_frame']['actor']:,.0f} | {b['band']['optimistic']:.3f} | "
                     f"{b['band']['pessimistic']:.3f}{flag} (thesis {b['reference'].upper()}) | "
                     f"{ms[0]:.2f} – {ms[1]:.2f} |")
    lines += ["", "## Optimistic: llvm-mca on the hottest blocks", "",
              f"Profiled over {s['profile_frames']} calls per model (after insn_guest.py's warm-up); blocks "
              f"covering {100 * s['coverage']:g} % of each region's instructions priced with `llvm-mca "
              f"-mcpu={MCA_CPU} -iterations={s['iterations']}`, each block a loop of itself.", "",
              "| bundle | model | CPI_mca | hot blocks | priced | undecodable | rejected | cold tail |",
              "|---|---|---|---|---|---|---|---|"]
    for path, regions in result["mca"].items():
        for name, r in regions.items():
            cpi = "–" if r["cpi_mca"] is None else f"{r['cpi_mca']:.3f}"
            lines.append(f"| `{path}` | {name} | {cpi} | {r['hot_blocks']} of {r['blocks_executed']} | "
                         f"{100 * r['share_priced']:.1f} % | {100 * r['share_undecodable']:.2f} % | "
                         f"{100 * r['share_rejected']:.2f} % | {100 * r['share_cold_tail']:.1f} % |")
    lines += ["", "## Pessimistic: the thesis's Pi 4B figures on thesis-width models", "",
              f"Rebuilt with the project's export and quantization (random weights, seed {s['seed']}; INT8 "
              f"all layers, calibrated on {s['calibration_frames']} real frames); counted with insn_count "
              f"({s['processes']} processes x {s['count_frames']} frames, 1 thread).", "",
              "| published | ms | bundle counted | insns/frame (enc + actor) | CPI_ref | its CPI_mca | ref / mca |",
              "|---|---|---|---|---|---|---|"]
    for name, r in result["reference"].items():
        mca = f"{r['cpi_mca']:.3f}" if "cpi_mca" in r else "–"
        ratio = f"{r['ref_over_mca']:.2f}" if "ref_over_mca" in r else "–"
        lines.append(f"| {name.upper()} | {r['published_ms']} | {r['bundle_precision']} "
                     f"({r['bytes']['encoder'] / 1e6:.1f} MB + {r['bytes']['actor'] / 1e3:.0f} kB) | "
                     f"{r['insns_per_frame']['encoder']:,.0f} + {r['insns_per_frame']['actor']:,.0f} | "
                     f"{r['cpi_ref']:.3f} | {mca} | {ratio} |")
    lines += ["", "## How far off this may be", "",
              "- Optimistic end: llvm-mca assumes every load hits L1 and every branch is predicted, and prices "
              "each block as a loop of itself (no cross-block effects); it is a lower bound on the Pi's cycles, "
              "except where LLVM's Cortex-A72 model is itself pessimistic (it treats a write of a scalar FP/SIMD "
              "register as a partial write of the vector register, a false dependence the core does not have). "
              "The cold tail and any unpriced share are assumed to run at the priced blocks' CPI.",
              "- Pessimistic end: the thesis ran TFLite, not onnxruntime, possibly with several threads "
              "(4 cores: its per-instruction figure would then be lower than one core's) and with its own "
              "Python overhead; its encoder was 52.6 MB fp32, the rebuilt one is smaller "
              f"({result['reference']['fp16']['bytes']['encoder'] / 1e6:.1f} MB), so if the thesis executed more "
              "instructions than our rebuild, its true CPI is lower than CPI_ref: the pessimistic end leans high. "
              "FP16 is matched with an fp32 count (TFLite's CPU kernels compute FP16 models in fp32).",
              "- Instruction counts are exact run to run; the band's width is the uncertainty, not noise.", ""]
    return "\n".join(lines)


def calibrate(bundles: Sequence[Path], frames_dir: Path, reference_dir: Path, *, profile_frames: int = 3,
              count_frames: int = 10, processes: int = 3, coverage: float = DEFAULT_COVERAGE,
              iterations: int = DEFAULT_ITERATIONS, calibration_frames: int = 256, seed: int = 0,
              profile_reference: bool = True, log=print) -> dict[str, Any]:
    """The whole calibration: profile and price each bundle, build and count the reference bundles, the
    bands. Returns the JSON document."""
    from edgedrive.deploy.bundle import FILES, read_bundle
    from edgedrive.core.config import from_dict
    from edgedrive.pi.rootfs import cache_root
    from edgedrive.train.shards import load_frames

    require_tool("llvm-mc"), require_tool("llvm-mca")
    src = SRC_DIR
    counter = insn_count.setup_counter(from_dict(reference_params()).edge, src)
    plugin = build_profile_plugin(cache_root())
    refs = build_reference_bundles(reference_dir, frames_dir, calibration_frames, seed)
    pixels, nav = load_frames(frames_dir, with_nav=True)
    settings = {"profile_frames": profile_frames, "count_frames": count_frames, "processes": processes,
                "coverage": coverage, "iterations": iterations, "calibration_frames": calibration_frames, "seed": seed,
                "clock_hz": CLOCK_HZ, "mcpu": MCA_CPU, "mattr": MATTR, "frames_dir": str(frames_dir),
                "reference_dir": str(reference_dir)}
    result: dict[str, Any] = {"settings": settings, "published_ms": PUBLISHED_MS, "mca": {}, "counts": {},
                              "reference": {}, "bundles": {}}
    with tempfile.TemporaryDirectory(prefix="edgedrive-pi4cal-") as tmp:
        count_inputs = insn_count.write_inputs(Path(tmp) / "count.npz", pixels, nav, count_frames)
        profile_inputs = insn_count.write_inputs(Path(tmp) / "profile.npz", pixels, nav, profile_frames)

        def measure(directory: Path, profiled: bool) -> None:
            key = str(directory)
            log(f"counting {key}")
            result["counts"][key] = insn_count.count_bundle(counter.prefix, counter.rootfs, counter.plugin, directory,
                                                            count_inputs, src, count_frames, processes)
            if profiled:
                log(f"profiling {key}")
                profiles = profile_bundle(counter, plugin, directory, profile_inputs, src, profile_frames)
                result["mca"][key] = {name: calibrate_region(p, coverage, iterations) for name, p in profiles.items()}

        for published, precision in REFERENCE_BUNDLE.items():
            directory = refs[precision]
            measure(directory, profile_reference)
            files = read_bundle(directory)["files"]
            sizes = {name.removesuffix(".onnx"): files[name]["bytes"] for name in FILES}
            result["reference"][published] = reference_summary(
                published, result["counts"][str(directory)], sizes, result["mca"].get(str(directory)))
            result["reference"][published]["sha256"] = {name: files[name]["sha256"] for name in FILES}
        for directory in bundles:
            measure(Path(directory), True)
            key = str(directory)
            result["bundles"][key] = bundle_summary(read_bundle(directory)["precision"], result["counts"][key],
                                                    result["mca"][key], result["reference"])
    return result


def main(argv: list[str] | None = None) -> int:
    """``python -m edgedrive.pi.pi4_calibration --bundle DIR [...] --json OUT.json --markdown OUT.md``: the
    Pi 4 CPI band of each bundle (llvm-mca's optimistic CPI, the thesis's measured pessimistic CPI)."""
    import argparse

    from edgedrive.core import atomic
    from edgedrive.pi.rootfs import cache_root

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--bundle", action="append", required=True, type=Path, help="a bundle to calibrate")
    parser.add_argument("--frames-dir", type=Path, default=Path("data/frames"),
                        help="collect's shards: the counted frames and the reference INT8's calibration frames")
    parser.add_argument("--reference-dir", type=Path, default=None,
                        help="where the thesis-width reference bundles are built (default: the emulator's cache)")
    parser.add_argument("--profile-frames", type=int, default=3, help="calls per model in the profile")
    parser.add_argument("--count-frames", type=int, default=10, help="counted frames per process")
    parser.add_argument("--processes", type=int, default=3, help="counted processes per bundle")
    parser.add_argument("--coverage", type=float, default=DEFAULT_COVERAGE,
                        help="share of a region's instructions whose blocks llvm-mca prices")
    parser.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS, help="llvm-mca iterations per block")
    parser.add_argument("--calibration-frames", type=int, default=256, help="real frames for the reference INT8")
    parser.add_argument("--seed", type=int, default=0, help="the reference models' weights and frame sample")
    parser.add_argument("--profile-reference", action=argparse.BooleanOptionalAction, default=True,
                        help="also price the reference bundles with llvm-mca (their ref / mca ratio)")
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--markdown", type=Path)
    args = parser.parse_args(argv)
    reference_dir = args.reference_dir or cache_root() / f"pi4-reference-seed{args.seed}"
    result = calibrate(args.bundle, args.frames_dir, reference_dir, profile_frames=args.profile_frames,
                       count_frames=args.count_frames, processes=args.processes, coverage=args.coverage,
                       iterations=args.iterations, calibration_frames=args.calibration_frames, seed=args.seed,
                       profile_reference=args.profile_reference)
    atomic.write_json(args.json, result)
    if args.markdown:
        atomic.write_text(args.markdown, markdown_report(result))
    for path, b in result["bundles"].items():
        ms = b["estimated_ms"]["inference"]
        print(f"{path} ({b['precision']}): CPI {b['band']['optimistic']:.3f} – {b['band']['pessimistic']:.3f}, "
              f"estimated Pi 4 {ms[0]:.2f} – {ms[1]:.2f} ms per inference")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
