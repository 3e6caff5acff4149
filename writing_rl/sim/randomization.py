"""Domain randomization (Sec. IV-C.3): which parameters vary, by how much, and drawing them.

The table is the parameter table itself: a field of `writing_rl.sim.params` declared with
`randomize=w` varies uniformly within [v (1 - w s), v (1 + w s)] around its configured value v
(the default, or what a parameter or calibration file sets), where `s` is the run's overall
`scale` (0 switches randomization off, 1 is the table). Tuples (per-joint gains) draw each
entry independently. Draws are clipped to each field's allowed range, and the pen's grasp
height to the pen's length, so every draw is a valid `SimParams`.

Nothing is written twice: `randomization_table` reads the ranges from the field metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from writing_rl.errors import ParameterError
from writing_rl.sim.params import SimParams


@dataclass(frozen=True)
class RandomizedField:
    """One row of the table: `section.name`, relative half-width, allowed range, unit."""

    section: str
    name: str
    width: float
    lo: float | None
    hi: float | None
    unit: str

    @property
    def path(self) -> str:
        return f"{self.section}.{self.name}"


def randomization_table(params: SimParams | None = None) -> list[RandomizedField]:
    """Every randomized field, in declaration order."""
    params = SimParams() if params is None else params
    rows = []
    for section_field in fields(params):
        section = getattr(params, section_field.name)
        for f in fields(section):
            width = f.metadata.get("randomize", 0.0)
            if width > 0.0:
                lo, hi = f.metadata["range"]
                rows.append(
                    RandomizedField(section_field.name, f.name, width, lo, hi, f.metadata["unit"])
                )
    return rows


def randomization_ranges(params: SimParams, scale: float = 1.0) -> dict[str, tuple]:
    """`section.name` -> (low, high) of the draws around `params` (tuples: per entry)."""
    out = {}
    for row in randomization_table(params):
        v = np.asarray(getattr(getattr(params, row.section), row.name), dtype=float)
        lo, hi = v * (1 - row.width * scale), v * (1 + row.width * scale)
        lo = np.maximum(lo, row.lo) if row.lo is not None else lo
        hi = np.minimum(hi, row.hi) if row.hi is not None else hi
        out[row.path] = (lo, hi)
    return out


def sample_params(params: SimParams, rng: np.random.Generator, scale: float = 1.0) -> SimParams:
    """One randomized copy of `params` (a new, validated `SimParams`)."""
    if not (0.0 <= scale <= 2.0):
        raise ParameterError(f"randomization scale = {scale!r} is out of range: allowed [0, 2]")
    if scale == 0.0:
        return params
    updates: dict[str, dict] = {}
    for path, (lo, hi) in randomization_ranges(params, scale).items():
        section, name = path.split(".")
        value = np.asarray(rng.uniform(lo, hi))
        value = tuple(float(x) for x in value) if value.ndim else float(value)
        updates.setdefault(section, {})[name] = value
    pen = updates.get("pen", {})
    if "grasp_height" in pen:
        length = pen.get("length", params.pen.length)
        tip = pen.get("tip_length", params.pen.tip_length)
        pen["grasp_height"] = float(np.clip(pen["grasp_height"], tip + 0.01, length - 0.01))
    return params.replace(**updates)
