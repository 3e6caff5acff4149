"""Standard JSON out of reports that may hold NaN: Python's `json` writes NaN and Infinity
literals, which are not JSON (a strict reader refuses them)."""

from __future__ import annotations

import json
import math

import numpy as np


def standard_json(value):
    """`value` (dicts, lists, tuples, numbers) with every non-finite float as None, for
    `json.dumps(..., allow_nan=False)`. The evaluation, the gap report, `inhand estimate
    --json`, the sim-demo summary and every JSON a command prints write through it."""
    if isinstance(value, dict):
        return {k: standard_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [standard_json(v) for v in value]
    if isinstance(value, float | np.floating) and not math.isfinite(value):
        return None
    return value


def dumps(value, indent: int | None = None) -> str:
    """`value` as standard JSON text (non-finite floats as null)."""
    return json.dumps(standard_json(value), indent=indent, allow_nan=False)
