"""The calibration file: one versioned JSON that the simulator, the environment and the export
load by path (`writing_rl.sim.params.load_params` accepts it wherever a parameter file goes).

    {"kind": "inhand-calibration", "version": 1,
     "params": {"hand": {"kp": [...], "kd": [...]},
                "tactile": {"curve_a": ..., "curve_b": ..., "curve_c": ..., "dead_taxels": [...]}},
     "tactile_fit": {... per-taxel parameters, errors, flags ...},
     "joint_fit": {... gains per group, RMSE before and after ...},
     "recordings": [...], "created": "..."}

Writing into an existing calibration file merges: a tactile fit keeps the joint fit and vice
versa. Domain randomization centres on these values (its ranges are relative).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from writing_rl.json_text import standard_json  # noqa: F401 (re-exported)
from writing_rl.sim.params import (
    CALIBRATION_KIND,
    CALIBRATION_VERSION,
    params_from_dict,
)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_calibration(
    path: str | Path,
    params_update: dict,
    section: str,
    details: dict,
    recordings: list[str],
    merge: bool = True,
) -> dict:
    """Merge `params_update` (SimParams nesting) and the fit's `details` into the file
    (`merge=False`: replace it; the old file stays until the new one is written whole)."""
    path = Path(path)
    doc = {"kind": CALIBRATION_KIND, "version": CALIBRATION_VERSION, "params": {}}
    if merge and path.exists():
        doc = json.loads(path.read_text())
    doc["params"] = _merge(doc.get("params", {}), params_update)
    params_from_dict(doc["params"])  # the result must be a valid parameter set
    doc[section] = details
    doc.setdefault("recordings", [])
    doc["recordings"] = sorted(set(doc["recordings"]) | set(recordings))
    doc["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(path)  # atomic
    return doc
