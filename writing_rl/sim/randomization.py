"""Domain randomization (Sec. IV-C.3): which parameters vary, by how much, and drawing them.

The table is the parameter table itself: a field of `writing_rl.sim.params` declared with
`randomize=w` varies uniformly within [v (1 - w s), v (1 + w s)] around its configured value v
(the default, or what a parameter or calibration file sets), where `s` is the run's overall
`scale` (0 switches randomization off, 1 is the table). Tuples (per-joint gains) draw each
entry independently. Draws are clipped to each field's allowed range, and the pen's grasp
height to the pen's length, so every draw is a valid `SimParams`. A run may change a row's
half-width, or randomize a field the table leaves fixed (`widths`, `section.name` -> w; the
CLI's `--randomize-widths pen.pad_friction=0.4`): training on a wider range than the one a
policy is judged on (`inhand tools` shades the table's).

Nothing is written twice: `randomization_table` reads the ranges from the field metadata.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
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


def _is_real(value) -> bool:
    values = value if isinstance(value, tuple) else (value,)
    return bool(values) and all(isinstance(v, float) for v in values)


def _numeric_fields(params: SimParams) -> dict[str, tuple]:
    """`section.name` -> (field, section name) of every real-valued field (a float or a tuple
    of floats) with an allowed range: what a draw may vary (counts such as `tactile.rows` not)."""
    out = {}
    for section_field in fields(params):
        section = getattr(params, section_field.name)
        for f in fields(section):
            if "range" in f.metadata and _is_real(getattr(section, f.name)):
                out[f"{section_field.name}.{f.name}"] = (f, section_field.name)
    return out


def check_widths(widths: Mapping[str, float], params: SimParams | None = None) -> None:
    """Refuse (`ParameterError`, naming it) a width override whose path is not a field with an
    allowed range or whose half-width is not in [0, 1)."""
    _check_against(widths, _numeric_fields(SimParams() if params is None else params))


def _check_against(widths: Mapping[str, float], known: Mapping[str, tuple]) -> None:
    for path, w in widths.items():
        if path not in known:
            table = ", ".join(row.path for row in randomization_table())
            raise ParameterError(
                f"randomize width {path!r}: not a real-valued parameter with a range "
                f"(section.name; the table's rows: {table})"
            )
        if not (isinstance(w, int | float) and math.isfinite(w) and 0.0 <= w < 1.0):
            raise ParameterError(f"randomize width {path} = {w!r}: expected a half-width in [0, 1)")


def parse_widths(entries: Iterable[str]) -> dict[str, float]:
    """`section.name=w` strings (the CLI's and a run config's form) -> {path: w}, checked
    (`check_widths`); a malformed entry or a path given twice raises `ParameterError`."""
    out: dict[str, float] = {}
    for entry in entries:
        path, sep, value = str(entry).partition("=")
        try:
            w = float(value) if sep else math.nan
        except ValueError:
            w = math.nan
        if not sep or not math.isfinite(w):
            raise ParameterError(
                f"randomize width {entry!r}: expected section.name=half-width, e.g. "
                "pen.pad_friction=0.4"
            )
        if path in out:
            raise ParameterError(f"randomize width {path!r} is given twice")
        out[path] = w
    check_widths(out)
    return out


def randomization_table(
    params: SimParams | None = None, widths: Mapping[str, float] | None = None
) -> list[RandomizedField]:
    """Every randomized field, in declaration order: the parameter table's half-widths, with
    `widths` (`section.name` -> w, checked) replacing or adding rows (w = 0 removes one)."""
    params = SimParams() if params is None else params
    widths = dict(widths or {})
    known = _numeric_fields(params)
    _check_against(widths, known)
    rows = []
    for path, (f, section) in known.items():
        width = widths.get(path, f.metadata.get("randomize", 0.0))
        if width > 0.0:
            lo, hi = f.metadata["range"]
            rows.append(RandomizedField(section, f.name, width, lo, hi, f.metadata["unit"]))
    return rows


def randomization_ranges(
    params: SimParams, scale: float = 1.0, widths: Mapping[str, float] | None = None
) -> dict[str, tuple]:
    """`section.name` -> (low, high) of the draws around `params` (tuples: per entry)."""
    out = {}
    for row in randomization_table(params, widths):
        v = np.asarray(getattr(getattr(params, row.section), row.name), dtype=float)
        lo, hi = v * (1 - row.width * scale), v * (1 + row.width * scale)
        lo = np.maximum(lo, row.lo) if row.lo is not None else lo
        hi = np.minimum(hi, row.hi) if row.hi is not None else hi
        out[row.path] = (lo, hi)
    return out


def sample_params(
    params: SimParams,
    rng: np.random.Generator,
    scale: float = 1.0,
    widths: Mapping[str, float] | None = None,
) -> SimParams:
    """One randomized copy of `params` (a new, validated `SimParams`), `widths` overriding the
    table's half-widths. The rows draw in declaration order, so changing one row's width leaves
    every other row's draws as they were (for the same `rng`)."""
    if not (0.0 <= scale <= 2.0):
        raise ParameterError(f"randomization scale = {scale!r} is out of range: allowed [0, 2]")
    if scale == 0.0:
        return params
    updates: dict[str, dict] = {}
    for path, (lo, hi) in randomization_ranges(params, scale, widths).items():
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
