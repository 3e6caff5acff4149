"""`inhand gap-benchmark`: the gap workflow's test protocol over many seeds.

Joints: per seed the truth is the nominal hand with its per-group gains perturbed by up to
10% (so the workflow must refit them), plus the scenario's hidden effects; five recordings
(`JOINT_PROTOCOL`: a staircase, a chirp and a triangle to fit, 1.5 s each; a step then a sine
to validate, a sine then a step to test, 2 s each; 2 mrad noise, 1 mrad encoder rounding, 1%
dropouts). A strong effect changes the held-out response by 3.5x the noise RMS or more, the
gains unchanged (Coulomb friction 0.4 N m: 4.2x, as the research prototype's strong 0.5 N m
at the same Kp of 34; gravity 3.5x; the rest 7x or more); a weak one by 1-3x (the torque
limit's 0.6 N m: 36x).
Taxels: the fingertip's shared curve perturbed by up to 10%, four press recordings
(`run_taxel_case`: two fit, one validation, one test).
Scenarios, for both subsystems: each library effect alone, strong and weak; pairs, including
the confusable ones (delay with servo lag, Coulomb with backlash, hysteresis with creep, gain
spread with crosstalk); no-effect controls with white and with coloured (AR(1), rho = 0.9)
noise; an effect outside the library (a command gain of 0.8; a taxel voltage drift of
5 mV/s), two joint effects outside it simulated by another route (`OUTSIDE`: an
asymmetric servo gain, a position-dependent torque; `calibration.gap.outside`) and three taxel
effects outside it computed by another route (`OUTSIDE_TAXELS`: a rate term, a hysteresis
with rounded corners, a crosstalk of the voltages seen through a point indenter;
`calibration.gap.outside_taxels`); the library's crosstalk through the point indenter too
(`POINT_SCENARIOS`: every other press through a pin array). Stiction shows only where joints
move slowly, so its scenarios (the library's `stiction`, strong and weak; static friction of
0.15 N m over a kinetic 0.05 as a LuGre model, `outside_lugre_stiction`; and on the same
recordings a control and Coulomb friction alone) use `JOINT_PROTOCOL_SLOW`, whose slow
triangles are the experiment that tells stiction from Coulomb friction.

The blind protocol (`benchmark(blind=True)`, `inhand gap-benchmark --blind`) does not tell
the workflow its recordings' make: per seed it draws the noise (`BLIND_NOISE`: 1-4 mrad at the
joints, 1-4 mV at the taxels; white or AR(1) coloured, `BLIND_AR1`, but for the controls,
which keep theirs) and the gains' perturbation (each group's Kp off by 5-20%, either way,
`BLIND_GAIN_PERTURBATION`), and the workflow is given only what a user knows: the gains to a
datasheet's tolerance (`USER_GAIN_PRIOR_SD`). The draws are in each seed's row
(`measurement`).

Per scenario: `detection_rate` (the hidden effect is named, accepted or ambiguous),
`false_positive_rate` (any other effect named), `param_rel_err_median`, `ci_coverage` (the
95% interval contains the truth, over detections), `shrink_median` (the untouched test
trial's RMSE before / after, median over joints and seeds), and for the out-of-library case
`unexplained_rate`.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from calibration.effects import load_library, subsystem_of
from calibration.errors import CalibrationError
from calibration.gap.outside import library_truth, record_outside
from calibration.gap.outside_taxels import record_outside_press
from calibration.gap.workflow import run_gap
from calibration.record_sim import record_joint_response, record_tactile_press
from writing_rl.sim.params import SimParams

STRONG = {
    "coulomb_friction": 0.4,
    "viscous_friction": 1.0,
    "command_delay": 0.03,
    "servo_lag": 0.04,
    "backlash": 0.04,
    "torque_saturation": 0.3,
    "encoder_bias": 0.02,
    "gravity_load": 0.1,
    "stiction": 0.1,
    "taxel_hysteresis": 0.04,
    "taxel_creep": 0.2,
    "taxel_gain_spread": 0.08,
    "taxel_crosstalk": 0.1,
    "taxel_saturation": 1.8,
    "taxel_dead_zone": 0.05,
}
WEAK = {
    "coulomb_friction": 0.1,
    "viscous_friction": 0.3,
    "command_delay": 0.01,
    "servo_lag": 0.015,
    "backlash": 0.015,
    "torque_saturation": 0.6,
    "encoder_bias": 0.005,
    "gravity_load": 0.03,
    "stiction": 0.04,
    "taxel_hysteresis": 0.01,
    "taxel_creep": 0.05,
    "taxel_gain_spread": 0.02,
    "taxel_crosstalk": 0.03,
    "taxel_saturation": 2.05,
    "taxel_dead_zone": 0.015,
}
OUTSIDE = {"asymmetric_kp": 0.15, "position_torque": 0.3, "lugre_stiction": 0.15}
"""Effects simulated by another route (`calibration.gap.outside`): outside the library, Kp 15%
stronger for positive errors (the issue's blind spot: once named `encoder_bias` as a clean
fit), a position-dependent torque of 0.3 N m amplitude (~9 mrad at Kp 34); and a LuGre friction
of 0.15 N m static over 0.05 kinetic, which the library should name as Coulomb friction with
stiction (`outside.library_truth`)."""
OUTSIDE_TAXELS = {"rate_term": 0.01, "smooth_hysteresis": 0.04, "voltage_crosstalk": 0.08}
"""Taxel effects outside the library, computed by another route (`calibration.gap.outside_taxels`):
a rate term of 10 mV per N/s (up to 15 mV on the presses' ramps, 7.5x the noise), and a
hysteresis with rounded corners of the library's strong half-height (0.04 N), which the
library's play operator mimics in part; and a crosstalk of 8% of the neighbours' mean
voltage seen through a point indenter (`POINT_SCENARIOS`), where the library's crosstalk (of
forces, before the curve) mimics the full presses only."""
TAXEL_PROTOCOLS = {"default": "gap", "point": "point"}
"""Taxel protocols: the press pattern of their recordings (`calibration.record_sim.
press_profile`)."""
POINT_SCENARIOS = ("taxel_outside_voltage_crosstalk", "taxel_crosstalk_point")
"""Scenarios pressed through a point indenter every other press (the `point` protocol): the
outside crosstalk, and the library's strong crosstalk the same way (named from the pressed
taxels, which read 1 - chi of their force)."""
GAIN_PERTURBATION = 0.1
"""The truth's per-group Kp is the given one times U(1 - 0.1, 1 + 0.1); the workflow is told the
gains are known to that (`run_gap`'s `gain_prior_sd`), as a user who measured them would be:
with the default 25% a torque limit came back 9-12% off (median, 5 seeds), because in the
overdamped servo only kd / kp and limit / kd are well identified and the prior sets the scale."""
BLIND_NOISE = (0.001, 0.004)
"""The blind protocol's noise sd, drawn uniformly per seed (rad at the joints, V at the taxels)."""
BLIND_AR1 = (0.3, 0.8)
"""Its noise colour: white for half the seeds, else AR(1) with a coefficient drawn in this range
(the controls keep their own: white, and 0.9)."""
BLIND_GAIN_PERTURBATION = (0.05, 0.2)
"""Its per-group Kp error: a size drawn in this range and a sign, per group and seed."""
USER_GAIN_PRIOR_SD = 0.2
"""What the blind protocol tells the joint workflow about the given gains (`run_gap`'s
`gain_prior_sd`): a datasheet's 20%, whatever the seed drew."""
GROUP_NAMES = ("mcp", "pip", "spread")
"""The per-group gains' perturbation is drawn in this order (a seed's truth is fixed by it)."""
JOINT_PROTOCOL = (
    ("staircase", 1.5, 0.0),
    ("chirp", 1.5, 0.0),
    ("triangle", 1.5, 0.0),
    ("mixed", 2.0, 0.0),
    ("mixed", 2.0, 1.0),
)
"""The joint recordings of one seed (signal, duration in s, offset in s), in order: three fit,
then the validation trial (the held-out gate), then the untouched test trial (the gap table):
a step then a sine, and a sine then a step."""
JOINT_PROTOCOL_SLOW = JOINT_PROTOCOL[:2] + (
    ("slow", 2.0, 0.0),
    ("slow", 2.0, 2.0),
    ("slow", 2.0, 1.0),
)
"""The stiction scenarios' recordings: the staircase and the chirp (the gains), then slow
triangles (`calibration.record_sim`'s `slow`: 0.015 rad/s, a reversal every 2 s) to fit,
validate and test: on the protocol's own recordings 0.1 N m of static excess moves the joints
by 0.3 mrad at most, under the noise."""
SLOW_EFFECTS = ("stiction",)
"""Library effects whose scenarios use `JOINT_PROTOCOL_SLOW`."""
OPTIONAL_TRUTH = ("coulomb_friction",)
"""In `outside_lugre_stiction`, the kinetic level (0.05 N m, half the protocol's weak Coulomb
friction) may be named or not: stiction alone then models the whole breakaway level, and its
value is judged against it (`_truth_as_named`)."""
TAXEL_RECORDINGS = 4
"""Press recordings per taxel seed: two fit, one validation, one test."""
CREEP_TIMES = (1.0, 3.0, 8.0)
"""s: the creep time-constant scenarios (`taxel_creep_time_<tau>s`: the strong share, 0.2)."""
CREEP_HOLD_S = 5.0
"""s: the holds of the creep time-constant scenarios' presses (the protocol's own: 1 s), long
enough for the workflow to search time constants to 3 x 5 = 15 s."""
PAIRS = {
    "delay_and_lag": {"command_delay": 0.03, "servo_lag": 0.04},
    "coulomb_and_backlash": {"coulomb_friction": 0.4, "backlash": 0.04},
    "taxel_hysteresis_and_creep": {"taxel_hysteresis": 0.04, "taxel_creep": 0.2},
    "taxel_gain_spread_and_crosstalk": {"taxel_gain_spread": 0.08, "taxel_crosstalk": 0.1},
}


def scenarios() -> dict[str, dict]:
    """Scenario name -> {effects, ar1, subsystem}."""
    lib = load_library()

    def case(effects: dict, ar1: float = 0.0, subsystem: str | None = None) -> dict:
        sub = subsystem or subsystem_of(next(iter(effects)), lib)
        return {"effects": effects, "ar1": ar1, "subsystem": sub}

    out = {f"{name}_strong": case({name: v}) for name, v in STRONG.items()}
    out.update({f"{name}_weak": case({name: v}) for name, v in WEAK.items()})
    for name in SLOW_EFFECTS:
        for size in ("strong", "weak"):
            out[f"{name}_{size}"]["protocol"] = "slow"
    out.update({name: case(effects) for name, effects in PAIRS.items()})
    for sub, prefix in (("joints", ""), ("taxels", "taxel_")):
        out[f"{prefix}control_white"] = {**case({}, 0.0, sub), "control": True}
        out[f"{prefix}control_coloured"] = {**case({}, 0.9, sub), "control": True}
    for tau in CREEP_TIMES:  # creep's time constant, fitted with its share
        out[f"taxel_creep_time_{tau:g}s"] = {
            **case({"taxel_creep": STRONG["taxel_creep"]}),
            "creep_time": tau,
            "hold_s": CREEP_HOLD_S,
        }
    out["out_of_library"] = case({"command_gain": 0.8})
    out["taxel_out_of_library"] = case({"taxel_drift": 0.005})
    for name, value in OUTSIDE.items():  # simulated by another route (`gap.outside`)
        out[f"outside_{name}"] = {"effects": {}, "outside": {name: value}, "ar1": 0.0,
                                  "subsystem": "joints"}  # fmt: skip
        if library_truth(name, value):  # a library effect by another route
            out[f"outside_{name}"].update(protocol="slow", optional=list(OPTIONAL_TRUTH))
    out["control_slow"] = {**case({}, 0.0, "joints"), "control": True, "protocol": "slow"}
    out["coulomb_slow"] = {**case({"coulomb_friction": 0.05}), "protocol": "slow"}
    for name, value in OUTSIDE_TAXELS.items():  # computed by another route (`outside_taxels`)
        out[f"taxel_outside_{name}"] = {"effects": {}, "outside": {name: value}, "ar1": 0.0,
                                        "subsystem": "taxels"}  # fmt: skip
    out["taxel_crosstalk_point"] = case({"taxel_crosstalk": STRONG["taxel_crosstalk"]})
    for name in POINT_SCENARIOS:
        out[name]["protocol"] = "point"
    return out


def run_case(
    effects: dict,
    ar1: float,
    seed: int,
    subsystem: str = "joints",
    gain_prior_sd: float = GAIN_PERTURBATION,
    outside: dict | None = None,
    creep_time: float | None = None,
    hold_s: float = 1.0,
    blind: bool = False,
    control: bool = False,
    protocol: str = "default",
) -> dict:
    """The report for one seed of a scenario; `_truth` holds the values the effects took
    (the gain spread's: the drawn gains' own spread). `gain_prior_sd`: what the joint workflow
    is told about the given gains (by default: the protocol's own perturbation). `outside`
    ({name: value}, joints): the recordings come from `calibration.gap.outside` instead, the
    same protocol simulated by a stepped loop with an effect the library has no hook for (taxels:
    computed by `calibration.gap.outside_taxels`). `creep_time`, `hold_s` (taxels): creep's
    time constant and the presses' holds. `blind`: the seed's noise and gain perturbation are
    drawn (`blind_measurement`; `ar1` kept where `control`) and the workflow is told
    `USER_GAIN_PRIOR_SD` instead of `gain_prior_sd`; `_measurement` holds the draws.
    `protocol`: joints `default` (`JOINT_PROTOCOL`) or `slow` (`JOINT_PROTOCOL_SLOW`); taxels
    `default` (the `gap` presses) or `point` (`TAXEL_PROTOCOLS`)."""
    drawn = blind_measurement(seed, ar1 if control else None) if blind else None
    noise = drawn["noise"] if drawn else None
    ar1 = drawn["ar1"] if drawn else ar1
    if subsystem == "taxels":
        pattern = TAXEL_PROTOCOLS.get(protocol)
        if pattern is None:
            raise CalibrationError(
                f"unknown taxel protocol {protocol!r}: expected one of {list(TAXEL_PROTOCOLS)}"
            )
        report = run_taxel_case(effects, ar1, seed, creep_time, hold_s, outside, noise, pattern)
        if drawn:
            report["_measurement"] = {k: drawn[k] for k in ("noise", "ar1")}
        return report
    rng = np.random.default_rng(seed)
    nominal = SimParams()
    if drawn:
        scale, gain_prior_sd = drawn["gain_scale"], USER_GAIN_PRIOR_SD
    else:
        scale = {g: 1 + rng.uniform(-GAIN_PERTURBATION, GAIN_PERTURBATION) for g in GROUP_NAMES}
    noise = 0.002 if noise is None else noise
    group = ["mcp", "pip", "spread", "mcp", "pip", "spread", "mcp", "pip"]
    kp = tuple(k * scale[g] for k, g in zip(nominal.hand.kp, group, strict=True))
    truth = nominal.replace(hand={"kp": kp})
    # fit on a staircase (steps of every size: a torque limit is an amplitude dependence), a
    # chirp and a triangle; validate and test on a step and a sine (a held-out trial that cannot
    # show an effect cannot confirm it: a step shows a 40 ms servo lag at 1.8x the noise, a sine
    # at 9.9x; a sine shows gravity at 2.5x, a step at 4.2x)
    trials = {"default": JOINT_PROTOCOL, "slow": JOINT_PROTOCOL_SLOW}.get(protocol)
    if trials is None:
        raise CalibrationError(f"unknown joint protocol {protocol!r}: expected default or slow")
    if outside:
        ((name, value),) = outside.items()
        recs = [
            record_outside(truth, name, value, s, d, o, seed * 10 + i, noise, ar1)
            for i, (s, d, o) in enumerate(trials)
        ]
    else:
        recs = [
            record_joint_response(
                truth, s, d, noise_std=noise, seed=seed * 10 + i, effects=effects, ar1=ar1, offset=o
            )  # fmt: skip
            for i, (s, d, o) in enumerate(trials)
        ]
    report = run_gap(recs, nominal, 2, progress=False, gain_prior_sd=gain_prior_sd)
    report["_truth"] = {**effects, **(outside or {})}
    for name, value in (outside or {}).items():  # what the library should name it
        report["_truth"].update(library_truth(name, value))
    if drawn:
        report["_measurement"] = drawn
    return report


def blind_measurement(seed: int, ar1: float | None = None) -> dict:
    """The blind protocol's draws for a seed (their own random stream, so that the truth's other
    draws stay those of the told protocol): `noise` (sd, rad or V), `ar1` (the given one if
    not None), `gain_scale` (per group, Kp's factor) and `gain_error` (its size)."""
    rng = np.random.default_rng([seed, 0xB1])
    noise = float(rng.uniform(*BLIND_NOISE))
    coloured = rng.random() < 0.5
    drawn_ar1 = float(rng.uniform(*BLIND_AR1)) if coloured else 0.0
    size = rng.uniform(*BLIND_GAIN_PERTURBATION, len(GROUP_NAMES))
    sign = np.where(rng.random(len(GROUP_NAMES)) < 0.5, -1.0, 1.0)
    return {
        "noise": noise,
        "ar1": drawn_ar1 if ar1 is None else float(ar1),
        "gain_scale": {
            g: float(1 + sg * sz) for g, sg, sz in zip(GROUP_NAMES, sign, size, strict=True)
        },  # fmt: skip
        "gain_error": float(np.max(size)),
    }


def run_taxel_case(
    effects: dict,
    ar1: float,
    seed: int,
    creep_time: float | None = None,
    hold_s: float = 1.0,
    outside: dict | None = None,
    noise: float | None = None,
    pattern: str = "gap",
) -> dict:
    """Taxels: the shared curve (a, b, c) perturbed by up to 10% (refitted by the workflow),
    the scenario's effects on one sensor (sensor seed = seed), four press recordings at 50 Hz
    (four presses with `hold_s` holds, every other on a patch, 8.8 s with the protocol's 1 s
    holds; 2 mV noise, 0.5 mV rounding); `creep_time`: creep's time constant (s); `outside`
    ({name: value}): the recordings come from `calibration.gap.outside_taxels` instead;
    `noise`: the voltage noise's sd (V; None: the protocol's 2 mV); `pattern`: the presses'
    (`calibration.record_sim.press_profile`: `gap`, or `point`, every other press through a
    pin array)."""
    noise = 0.002 if noise is None else noise
    rng = np.random.default_rng(seed)
    nominal = SimParams()
    t = nominal.tactile
    truth = nominal.replace(
        tactile={
            k: getattr(t, k) * (1 + rng.uniform(-0.1, 0.1))
            for k in ("curve_a", "curve_b", "curve_c")
        }  # fmt: skip
    )
    if outside:
        ((name, value),) = outside.items()
        recs = [
            record_outside_press(
                truth,
                name,
                value,
                seed * 10 + i,
                hold_s=hold_s,
                noise_std=noise,
                ar1=ar1,
                pattern=pattern,
            )
            for i in range(TAXEL_RECORDINGS)
        ]
        report = run_gap(recs, nominal, max_effects=2, progress=False)
        report["_truth"] = dict(outside)
        return report
    recs = [
        record_tactile_press(
            truth,
            seed=seed * 10 + i,
            pattern=pattern,
            presses=4,
            duration=4 * (hold_s + 1.2),
            rate_hz=50.0,
            curve_spread=0.0,
            noise_std=noise,
            effects=effects,
            ar1=ar1,
            sensor_seed=seed,
            creep_time=creep_time,
            hold_s=hold_s,
        )  # fmt: skip
        for i in range(TAXEL_RECORDINGS)
    ]
    report = run_gap(recs, nominal, max_effects=2, progress=False)
    report["_truth"] = dict(effects)
    if creep_time is not None:
        report["_truth"]["creep_time_s"] = creep_time
    if "taxel_gain_spread" in effects:
        report["_truth"]["taxel_gain_spread"] = float(np.std(recs[0].meta["gains"], ddof=1))
    return report


def _summary(rep: dict, seed: int) -> dict:
    """One seed's row of a scenario (small: it crosses process boundaries, and it is kept in
    the JSON so that runs over different seeds can be merged): the effects named with their
    first parameter (value, unit, 95% interval), the truth, the medians over channels of the
    test trial's shrink and of its RMSE after over the noise floor, and the unexplained flag
    (with creep named: `creep_time_s`, its fitted time constant; with stiction:
    `stribeck_velocity_rad_s`, its profiled velocity)."""
    tau = [e["time_constant_s"] for e in rep["effects"] if "time_constant_s" in e]
    vs = [e["stribeck_velocity_rad_s"] for e in rep["effects"] if "stribeck_velocity_rad_s" in e]
    return {
        "seed": seed,
        "named": {e["name"]: next(iter(e["params"].values())) for e in rep["effects"]},
        **({"creep_time_s": tau[0]} if tau else {}),
        **({"stribeck_velocity_rad_s": vs[0]} if vs else {}),
        "truth": rep["_truth"],
        "shrink_median": float(np.median([g["shrink"] for g in rep["gap"].values()])),
        "after_over_floor_median": float(
            np.median(
                [
                    g.get("held_out_rmse_after_rad", g.get("held_out_rmse_after_V"))
                    / max(g.get("noise_floor_rad", g.get("noise_floor_V")), 1e-12)
                    for g in rep["gap"].values()
                ]
            )
        ),
        "unexplained": bool(rep["unexplained"]["structure_remains"]),
        **({"measurement": rep["_measurement"]} if "_measurement" in rep else {}),
    }


def _one(args: tuple) -> tuple:
    name, case, seed, blind = args
    rep = run_case(
        case["effects"],
        case["ar1"],
        seed,
        case["subsystem"],
        outside=case.get("outside"),
        creep_time=case.get("creep_time"),
        hold_s=case.get("hold_s", 1.0),
        blind=blind,
        control=case.get("control", False),
        protocol=case.get("protocol", "default"),
    )
    return name, _summary(rep, seed)


def wilson95(successes: int, n: int) -> list[float]:
    """The Wilson score 95% interval [low, high] of a rate from `successes` of `n` trials
    (z = 1.96; at 10 of 10 it is [0.72, 1.0]: ten seeds cannot show a rate of 0.95)."""
    if n == 0:
        return [0.0, 1.0]
    z = 1.959964
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [float(max(0.0, centre - half)), float(min(1.0, centre + half))]


def _truth_as_named(truth: dict, named: dict, optional: set) -> dict:
    """The truth a seed's named effects are judged against: an optional effect not named is
    dropped, and stiction then carries Coulomb friction's kinetic level too (stiction alone is
    friction that breaks away at its dFs and slides free: the whole level)."""
    out = dict(truth)
    for k in optional & set(truth):
        if k not in named:
            value = out.pop(k)
            if k == "coulomb_friction" and "stiction" in out:
                out["stiction"] += value
    return out


def scenario_row(case: dict, rows: list[dict]) -> dict:
    """A scenario's line of the table from its per-seed rows (`_summary`): detected when every
    effect of the truth is named (but `optional` ones, `OPTIONAL_TRUTH`), a false positive
    when an effect outside the truth is."""
    det, fp, errs, cover, unexplained, tau_errs, tau_cover = [], [], [], [], [], [], []
    optional = set(case.get("optional", ()))
    for r in rows:
        named = r["named"]
        full = {k: v for k, v in r["truth"].items() if k in STRONG}
        in_lib = _truth_as_named(full, named, optional)
        if "creep_time_s" in r["truth"] and "creep_time_s" in r:
            true_tau, tau = r["truth"]["creep_time_s"], r["creep_time_s"]
            tau_errs.append(abs(tau["value"] - true_tau) / true_tau)
            lo, hi = tau["ci95"]
            tau_cover.append((lo is None or lo <= true_tau) and (hi is None or true_tau <= hi))
        if in_lib:
            det.append(all(k in named for k in in_lib))
        fp.append(any(k not in full for k in named))
        for k, v in in_lib.items():
            if k in named:
                p = named[k]
                errs.append(abs(p["value"] - v) / abs(v))
                cover.append(p["ci95"][0] <= v <= p["ci95"][1])
        unexplained.append(r["unexplained"])
    n = len(rows)
    return {
        "seeds": n,
        "seed_list": sorted(r["seed"] for r in rows),
        "subsystem": case["subsystem"],
        "effects": case["effects"],
        "detection_rate": float(np.mean(det)) if det else None,
        "detection_wilson95": wilson95(sum(det), n) if det else None,
        "false_positive_rate": float(np.mean(fp)),
        "false_positive_wilson95": wilson95(sum(fp), n),
        "param_rel_err_median": float(np.median(errs)) if errs else None,
        "param_rel_err_max": float(np.max(errs)) if errs else None,
        "ci_coverage": float(np.mean(cover)) if cover else None,
        **(
            {
                "creep_time_rel_err_median": float(np.median(tau_errs)),
                "creep_time_rel_err_max": float(np.max(tau_errs)),
                "creep_time_ci_coverage": float(np.mean(tau_cover)),
            }
            if tau_errs
            else {}
        ),
        "shrink_median": float(np.median([r["shrink_median"] for r in rows])),
        "after_over_noise_floor_median": float(
            np.median([r["after_over_floor_median"] for r in rows])
        ),
        "unexplained_rate": float(np.mean(unexplained)),
        "per_seed": sorted(rows, key=lambda r: r["seed"]),
    }


def benchmark(
    seeds: int = 5,
    names: list[str] | None = None,
    progress: bool = True,
    jobs: int = 1,
    first_seed: int = 0,
    blind: bool = False,
) -> dict:
    """The protocol's table over `seeds` seeds (first_seed .. first_seed + seeds - 1) per
    scenario, on `jobs` processes (`blind`: the blind protocol, see the module doc). Each
    scenario keeps its per-seed rows (`per_seed`), so that runs over other seeds can be joined
    with `merge`; `protocol` says which protocol made them."""
    cases = scenarios()
    names = names or list(cases)
    unknown = set(names) - set(cases)
    if unknown:
        raise CalibrationError(
            f"unknown scenarios {sorted(unknown)}: expected some of {list(cases)}"
        )
    seed_list = list(range(first_seed, first_seed + seeds))
    work = [(n, cases[n], seed, blind) for n in names for seed in seed_list]
    results: dict[str, list] = {n: [] for n in names}
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs) as pool:
            it = pool.map(_one, work)
            for name, summary in tqdm(it, total=len(work), desc="gap-benchmark",
                                      disable=not progress):  # fmt: skip
                results[name].append(summary)
    else:
        for w in tqdm(work, desc="gap-benchmark", disable=not progress):
            name, summary = _one(w)
            results[name].append(summary)
    table = {name: scenario_row(cases[name], results[name]) for name in names}
    return {"scenarios": table, "seeds": seed_list, "protocol": "blind" if blind else "told"}


def merge(runs: list[dict]) -> dict:
    """One table from benchmark results over different seeds (their `per_seed` rows joined per
    scenario; a scenario in some runs only keeps the seeds it has). A seed twice in a scenario
    is refused: it would count one recording set twice."""
    cases = scenarios()
    rows: dict[str, list] = {}
    protocols = {run.get("protocol", "told") for run in runs}
    if len(protocols) > 1:
        raise CalibrationError(
            "these runs mix the told and the blind protocol (`protocol`): their seeds' "
            "recordings differ, so they do not join into one table"
        )
    for i, run in enumerate(runs):
        for name, row in run.get("scenarios", {}).items():
            if name not in cases:
                raise CalibrationError(f"run {i}: unknown scenario {name!r}")
            if "per_seed" not in row:
                raise CalibrationError(
                    f"run {i}, scenario {name!r}: no per_seed rows (written by an older "
                    "gap-benchmark); rerun it"
                )
            rows.setdefault(name, []).extend(row["per_seed"])
    for name, rs in rows.items():
        seen = [r["seed"] for r in rs]
        twice = sorted({s for s in seen if seen.count(s) > 1})
        if twice:
            raise CalibrationError(f"scenario {name!r}: seeds {twice} are in more than one run")
    table = {name: scenario_row(cases[name], rs) for name, rs in rows.items()}
    all_seeds = sorted({r["seed"] for rs in rows.values() for r in rs})
    return {"scenarios": table, "seeds": all_seeds, "protocol": protocols.pop() if runs else "told"}


GOAL_SEEDS = 10
"""Seeds a goal needs before it counts as met (the issue's: ten seeds)."""
GOAL_MARKED = 0.9
"""The share of seeds an out-of-library scenario must be marked unexplained in."""
GOAL_CREEP_ERROR = 0.2
"""Creep's time constant and share, relative error at most."""


def goals(result: dict) -> dict:
    """The issue's goals read off a table (`benchmark` or `merge`), each with `met` (False
    until every scenario it reads has `GOAL_SEEDS` seeds) and what it read:

    - `out_of_library_marked`: every scenario whose truth holds no library effect (an effect
      outside the library, by the library's route or another) marked unexplained (structure
      remains, so every effect it names is marked `residual_structure_remains`) in at least
      `GOAL_MARKED` of its seeds;
    - `controls_clean`: no control names an effect or calls structure unexplained;
    - `creep_time`: creep named in every seed at each time constant, its time constant and share
      within `GOAL_CREEP_ERROR`;
    - `stiction`: the strong stiction and the LuGre friction (0.15 over 0.05 N m) named in at
      least 9 of 10 seeds, nothing outside the truth named in more than 1 of 10;
    - `strong_effects`: every strong library effect named in every seed (the protocol's own
      goal)."""
    table = result.get("scenarios", {})

    def outside(row: dict) -> bool:
        truths = [r["truth"] for r in row["per_seed"]]
        return bool(truths) and all(t and not any(k in STRONG for k in t) for t in truths)

    def enough(rows: dict) -> bool:
        return bool(rows) and all(r["seeds"] >= GOAL_SEEDS for r in rows.values())

    picks = {
        "out_of_library_marked": {n: r for n, r in table.items() if outside(r)},
        "controls_clean": {n: r for n, r in table.items() if "control" in n},
        "creep_time": {n: r for n, r in table.items() if n.startswith("taxel_creep_time_")},
        "stiction": {
            n: r for n, r in table.items() if n in ("stiction_strong", "outside_lugre_stiction")
        },  # fmt: skip
        "strong_effects": {n: r for n, r in table.items() if n.endswith("_strong")},
    }
    checks = {
        "out_of_library_marked": lambda r: r["unexplained_rate"] >= GOAL_MARKED,
        "controls_clean": lambda r: r["false_positive_rate"] == 0 and r["unexplained_rate"] == 0,
        "creep_time": lambda r: (
            r["detection_rate"] == 1.0
            and (r.get("creep_time_rel_err_max") or 0.0) <= GOAL_CREEP_ERROR
            and (r["param_rel_err_max"] or 0.0) <= GOAL_CREEP_ERROR
        ),
        "stiction": lambda r: r["detection_rate"] >= 0.9 and r["false_positive_rate"] <= 0.1,
        "strong_effects": lambda r: r["detection_rate"] == 1.0,
    }
    out = {}
    for goal, rows in picks.items():
        failing = sorted(n for n, r in rows.items() if not checks[goal](r))
        out[goal] = {
            "met": enough(rows) and not failing,
            "scenarios": sorted(rows),
            "failing": failing,
            "seeds_min": min((r["seeds"] for r in rows.values()), default=0),
        }
    return out


def markdown(result: dict) -> str:
    """The table as Markdown: one line per scenario (rates with their Wilson 95% intervals)."""

    def rate(row: dict, key: str) -> str:
        v = row[key]
        if v is None:
            return "-"
        lo, hi = row[key.replace("_rate", "_wilson95")]
        return f"{v:.2f} [{lo:.2f}, {hi:.2f}]"

    def num(v: float | None) -> str:
        return "-" if v is None else f"{v:.3g}"

    lines = [
        "| scenario | seeds | detected [95%] | false pos. [95%] | param err (median, max) "
        "| CI coverage | shrink | after / floor | unexplained |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in result["scenarios"].items():
        err = (
            "-"
            if r["param_rel_err_median"] is None
            else (f"{num(r['param_rel_err_median'])}, {num(r['param_rel_err_max'])}")
        )
        if "creep_time_rel_err_median" in r:  # creep's time constant beside its share
            err += (
                f"; tau {num(r['creep_time_rel_err_median'])}, {num(r['creep_time_rel_err_max'])}"
            )
        lines.append(
            f"| {name} | {r['seeds']} | {rate(r, 'detection_rate')} "
            f"| {rate(r, 'false_positive_rate')} | {err} | {num(r['ci_coverage'])} "
            f"| {num(r['shrink_median'])} | {num(r['after_over_noise_floor_median'])} "
            f"| {num(r['unexplained_rate'])} |"
        )
    lines += ["", "Goals (met only with ten seeds of each scenario they read):", ""]
    for goal, g in goals(result).items():
        state = "met" if g["met"] else "not met"
        failing = f"; failing: {', '.join(g['failing'])}" if g["failing"] else ""
        lines.append(f"- {goal}: {state} ({len(g['scenarios'])} scenarios, at least "
                     f"{g['seeds_min']} seeds{failing})")  # fmt: skip
    return "\n".join(lines) + "\n"
