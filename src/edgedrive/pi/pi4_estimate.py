"""The estimated Raspberry Pi 4 latency of a counted inference: guest instructions x cycles per
instruction / clock, as a band from the optimistic to the pessimistic CPI (docs/pi4-cost-model.md says
where the band comes from and how far off it may be). Pure functions."""

from __future__ import annotations

import math


def estimate_ms(instructions: float, cpi: float, clock_ghz: float) -> float:
    """Milliseconds for ``instructions`` at ``cpi`` cycles each on a ``clock_ghz`` core."""
    if not (math.isfinite(instructions) and instructions >= 0):
        raise ValueError(f"instructions must be a finite count >= 0, got {instructions!r}")
    if not (cpi > 0 and clock_ghz > 0):
        raise ValueError(f"cpi and clock_ghz must be > 0, got {cpi!r}, {clock_ghz!r}")
    return instructions * cpi / (clock_ghz * 1e6)


def estimate_band(instructions: float, optimistic_cpi: float, pessimistic_cpi: float, clock_ghz: float) -> dict[str, float]:
    """The optimistic and pessimistic estimated ms of ``instructions``."""
    if optimistic_cpi > pessimistic_cpi:
        raise ValueError(f"the optimistic CPI ({optimistic_cpi}) exceeds the pessimistic one ({pessimistic_cpi})")
    return {"optimistic": estimate_ms(instructions, optimistic_cpi, clock_ghz),
            "pessimistic": estimate_ms(instructions, pessimistic_cpi, clock_ghz)}


def loop_band(compute_ms: dict[str, float], comm_ms: float) -> dict[str, float]:
    """A PIL step on a Pi 4: estimated compute (the band) + measured communication."""
    if not (math.isfinite(comm_ms) and comm_ms >= 0):
        raise ValueError(f"comm_ms must be a finite time >= 0, got {comm_ms!r}")
    return {end: ms + comm_ms for end, ms in compute_ms.items()}
