"""`inhand gap`: where simulation and measurement disagree, which effect is missing, and how
much the gap shrinks once it is added. `run_gap` takes joint-response and tactile-press
recordings, runs each subsystem's workflow on its own recordings (`calibration.gap.joints`,
`calibration.gap.taxels`: the same steps and gates, `calibration.gap.selection`) and merges
their reports; `calibration.gap.report.write_report` writes the result.
"""

from __future__ import annotations

import numpy as np

from calibration.effects import Effect, load_library
from calibration.errors import CalibrationError
from calibration.gap.joint_refit import GAIN_PRIOR_LOG_SD
from calibration.gap.joints import run_joint_gap
from calibration.gap.report import SCALE
from calibration.gap.taxels import run_tactile_gap
from calibration.recordings import JointResponse, TactilePress
from writing_rl.sim.params import SimParams


def held_out_verdict(subsystem: str, gap: dict) -> dict:
    """Whether a subsystem's refit goes into calibration.json: only when it is no worse on
    the untouched test trial than the model it started from (the RMS over the subsystem's
    channels of the test-trial RMSE, before and after, SI units). A refit that makes the
    held-out trial worse is reported and not written: the file keeps the given model."""
    si = SCALE[subsystem][2]
    before = float(np.sqrt(np.mean([g[f"held_out_rmse_before_{si}"] ** 2 for g in gap.values()])))
    after = float(np.sqrt(np.mean([g[f"held_out_rmse_after_{si}"] ** 2 for g in gap.values()])))
    written = bool(after <= before)
    return {
        "written": written,
        f"test_rmse_before_{si}": before,
        f"test_rmse_after_{si}": after,
        "reason": (
            "no worse on the test trial"
            if written
            else "the refit made the held-out test trial worse: the given model is kept"
        ),
    }


def run_gap(
    recs: list[JointResponse | TactilePress],
    params: SimParams,
    max_effects: int = 3,
    library: dict[str, Effect] | None = None,
    progress: bool = True,
    gain_prior_sd: float = GAIN_PRIOR_LOG_SD,
) -> dict:
    """The gap workflow on joint-response recordings, tactile-press recordings, or both (each
    subsystem on its own recordings, at least two of its kind: the last is held out), merged
    into one report: `effects`, `rejected`, `gap` (per channel), `unexplained` (any subsystem;
    each under `subsystems`), `calibration` (per subsystem: whether its refit is written,
    `held_out_verdict`), `diagnostics` and `fitted` per subsystem (and with presses
    `taxel_flags` and `taxel_work`: the frames the taxel fits simulated). `gain_prior_sd`: how
    well the given servo gains are known (1 sd, log scale: 0.1 = about 10%)."""
    library = load_library() if library is None else library
    joints = [r for r in recs if isinstance(r, JointResponse)]
    taxels = [r for r in recs if isinstance(r, TactilePress)]
    parts = {}
    if joints:
        parts["joints"] = run_joint_gap(
            joints, params, max_effects, library, progress, gain_prior_sd
        )
    if taxels:
        parts["taxels"] = run_tactile_gap(taxels, params, library, max_effects, progress)
    if not parts:
        raise CalibrationError("the gap workflow needs joint-response or tactile-press recordings")
    unexplained = {k: p["unexplained"] for k, p in parts.items()}
    calibration = {k: held_out_verdict(k, p["gap"]) for k, p in parts.items()}
    for p in parts.values():
        for e in p["effects"]:
            # named, but not a clean fit: it may be the library's nearest to an effect outside it
            e["residual_structure_remains"] = bool(p["unexplained"]["structure_remains"])
    return {
        "effects": [e for p in parts.values() for e in p["effects"]],
        "rejected": [r for p in parts.values() for r in p["rejected"]],
        "gap": {ch: g for p in parts.values() for ch, g in p["gap"].items()},
        "unexplained": {
            "structure_remains": any(u["structure_remains"] for u in unexplained.values()),
            "residual_variance_share": max(
                u["residual_variance_share"] for u in unexplained.values()
            ),
            "subsystems": unexplained,
        },
        "calibration": calibration,
        "diagnostics": {k: p["diagnostics"] for k, p in parts.items()},
        "fitted": {k: p["fitted"] for k, p in parts.items()},
        "recordings": {k: p["recordings"] for k, p in parts.items()},
        **({"unstable_simulations": parts["joints"]["unstable_simulations"]} if joints else {}),
        **({"taxel_flags": parts["taxels"]["taxel_flags"]} if taxels else {}),
        **({"taxel_work": parts["taxels"]["work"]} if taxels else {}),
        "_traces": {k: p["_traces"] for k, p in parts.items()},
    }
