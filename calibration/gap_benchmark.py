"""`inhand gap-benchmark`: the gap workflow's test protocol over many seeds.

Per seed the truth is the nominal hand with its per-group gains perturbed by up to 10% (so
the workflow must refit them), plus the scenario's hidden effect; three recordings (step,
chirp, triangle; 1.5 s each, 2 mrad noise, 1 mrad encoder rounding, 1% dropouts). Scenarios:
each library effect alone at a strong magnitude; no-effect controls with white and with
coloured (AR(1), rho = 0.9) noise; an effect outside the library (a command gain of 0.8).

Per scenario: `detection_rate` (the hidden effect is named, accepted or ambiguous),
`false_positive_rate` (any other effect named), `param_rel_err_median`, `ci_coverage` (the
95% interval contains the truth, over detections), `shrink_median` (held-out RMSE before /
after, median over joints and seeds), and for the out-of-library case `unexplained_rate`.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from calibration.gap import run_gap
from calibration.record_sim import record_joint_response
from writing_rl.params import SimParams

STRONG = {
    "coulomb_friction": 0.1,
    "viscous_friction": 1.0,
    "command_delay": 0.03,
    "servo_lag": 0.04,
    "backlash": 0.04,
    "torque_saturation": 0.3,
    "encoder_bias": 0.02,
    "gravity_load": 0.1,
}


def scenarios() -> dict[str, dict]:
    out = {f"{name}_strong": {"effects": {name: v}, "ar1": 0.0} for name, v in STRONG.items()}
    out["control_white"] = {"effects": {}, "ar1": 0.0}
    out["control_coloured"] = {"effects": {}, "ar1": 0.9}
    out["out_of_library"] = {"effects": {"command_gain": 0.8}, "ar1": 0.0}
    return out


def run_case(effects: dict, ar1: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    nominal = SimParams()
    scale = {
        "mcp": 1 + rng.uniform(-0.1, 0.1),
        "pip": 1 + rng.uniform(-0.1, 0.1),
        "spread": 1 + rng.uniform(-0.1, 0.1),
    }
    group = ["mcp", "pip", "spread", "mcp", "pip", "spread", "mcp", "pip"]
    kp = tuple(k * scale[g] for k, g in zip(nominal.hand.kp, group, strict=True))
    truth = nominal.replace(hand={"kp": kp})
    recs = [
        record_joint_response(truth, s, duration=1.5, seed=seed * 10 + i, effects=effects, ar1=ar1)
        for i, s in enumerate(("step", "chirp", "triangle"))
    ]
    return run_gap(recs, nominal, max_effects=2, progress=False)


def benchmark(seeds: int = 5, names: list[str] | None = None, progress: bool = True) -> dict:
    table = {}
    cases = scenarios()
    names = names or list(cases)
    for name in names:
        case = cases[name]
        truth = case["effects"]
        det, fp, errs, cover, shrink, unexplained = [], [], [], [], [], []
        for seed in tqdm(range(seeds), desc=name, disable=not progress):
            rep = run_case(truth, case["ar1"], seed)
            named = {e["name"]: e for e in rep["effects"]}
            in_lib = {k: v for k, v in truth.items() if k in STRONG}
            det.append(all(k in named for k in in_lib) if in_lib else None)
            fp.append(any(k not in in_lib for k in named))
            for k, v in in_lib.items():
                if k in named:
                    (p,) = named[k]["params"].values()
                    errs.append(abs(p["value"] - v) / abs(v))
                    cover.append(p["ci95"][0] <= v <= p["ci95"][1])
            shrink.append(float(np.median([g["shrink"] for g in rep["gap"].values()])))
            unexplained.append(rep["unexplained"]["structure_remains"])
        row = {
            "seeds": seeds,
            "detection_rate": float(np.mean(det)) if det[0] is not None else None,
            "false_positive_rate": float(np.mean(fp)),
            "param_rel_err_median": float(np.median(errs)) if errs else None,
            "ci_coverage": float(np.mean(cover)) if cover else None,
            "shrink_median": float(np.median(shrink)),
            "unexplained_rate": float(np.mean(unexplained)),
        }
        table[name] = row
    return {"scenarios": table, "seeds": list(range(seeds))}
