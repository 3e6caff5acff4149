"""The calibration commands' work, for `writing_rl.apps.cli`: record-sim, calibrate, bench.

Before any fit: every recording is loaded and validated (`calibration.recordings`), joint
recordings are checked fittable (`calibration.joint_fit.check_fittable`, naming the file), and
an existing `--out` must be a calibration file (it is merged into). After it: a result that is
not finite is refused with the reason instead of written (the file stays standard JSON).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from calibration.files import write_calibration
from calibration.joint_fit import check_fittable, fit_joints, plot_fit
from calibration.record_sim import record_joint_response, record_tactile_press
from calibration.recordings import JointResponse, RecordingError, TactilePress, load_recording
from calibration.tactile_fit import fit_tactile
from writing_rl.errors import ParameterError
from writing_rl.sim.params import CALIBRATION_KIND, SimParams, read_json_file


def _load_all(paths: list[str], kind: type) -> list:
    recs = [load_recording(p) for p in paths]
    for p, r in zip(paths, recs, strict=True):
        if not isinstance(r, kind):
            raise RecordingError(f"{p}: key 'kind': expected {kind.__name__}, got {r.kind}")
    return recs


def _check_out(out: str) -> None:
    """An existing `--out` is merged into: it must be a calibration file."""
    path = Path(out)
    if not path.exists():
        return
    try:
        doc = read_json_file(path, "calibration file")
    except ParameterError as e:
        raise CalibrationError(f"--out {e}") from None
    if not isinstance(doc, dict) or doc.get("kind") != CALIBRATION_KIND:
        raise CalibrationError(
            f"--out {path}: exists and is not a calibration file (kind {CALIBRATION_KIND!r}); "
            "choose another path"
        )


def _check_finite(value, where: str) -> None:
    """Refuse a result holding NaN or infinity (JSON cannot hold them), naming where."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_finite(v, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise CalibrationError(f"the fit's {where} = {value}: not finite, nothing written")


def calibrate_tactile(paths: list[str], out: str, params: SimParams) -> dict:
    _check_out(out)
    recs = _load_all(paths, TactilePress)
    fingers = {r.finger for r in recs}
    if len(fingers) > 1:
        raise RecordingError(
            f"{paths}: presses of several fingertips {sorted(fingers)}: fit one fingertip per call"
        )
    if not any((r.voltage > 0).any() for r in recs):
        raise RecordingError(f"{paths}: no taxel reads a voltage above 0 V: no curve to fit")
    fit = fit_tactile(recs, params.tactile.v_max)
    bad = [k for k, f in enumerate(fit["flags"]) if f != "ok"]
    curve = fit["curve"]
    if not all(math.isfinite(curve[k]) for k in "abc"):
        raise RecordingError(
            f"{paths}: no taxel could be fitted ({len(bad)} of {len(fit['flags'])} flagged "
            "dead or stuck, the rest without readings): nothing written"
        )
    update = {
        "tactile": {
            "curve_a": curve["a"],
            "curve_b": curve["b"],
            "curve_c": max(curve["c"], 0.0),
            "dead_taxels": sorted(set(params.tactile.dead_taxels) | set(bad)),
        }
    }
    details = {
        "finger": fingers.pop(),
        "per_taxel": {
            k: [None if np.isnan(v) else float(v) for v in fit[k]]
            for k in ("a", "b", "c", "fit_error")
        },
        "flags": fit["flags"],
        "mean_fit_error": fit["mean_fit_error"],
        "converged_fraction": fit["converged_fraction"],
        "dead_zone_samples": fit["dead_zone_samples"],
    }
    _check_finite({"mean_fit_error": details["mean_fit_error"]}, "tactile_fit")
    write_calibration(out, update, "tactile_fit", details, paths)
    return {
        "curve_a": curve["a"],
        "curve_b": curve["b"],
        "curve_c": curve["c"],
        "fit_error": fit["mean_fit_error"],
        "flagged_taxels": bad,
        "out": out,
    }


def calibrate_joints(
    paths: list[str],
    out: str,
    params: SimParams,
    grouping: str,
    generations: int,
    plot: str | None,
    progress: bool,
    *,
    polish: str = "none",
    threads: int = 2,
    popsize: int | None = None,
) -> dict:
    _check_out(out)
    if isinstance(generations, bool) or not isinstance(generations, int) or generations < 1:
        raise CalibrationError(f"--generations {generations!r}: expected an integer >= 1")
    recs = _load_all(paths, JointResponse)
    for p, r in zip(paths, recs, strict=True):
        check_fittable(r, params, str(p))
    fit = fit_joints(
        recs,
        params,
        grouping=grouping,
        max_generations=generations,
        progress=progress,
        polish=polish,
        threads=threads,
        popsize=popsize,
    )
    update = {"hand": {"kp": fit["kp"], "kd": fit["kd"]}}
    _check_finite(fit, "joint_fit")
    write_calibration(out, update, "joint_fit", fit, paths)
    if plot:
        plot_fit(recs, params, fit, plot)
    return {
        "kp": fit["kp"],
        "kd": fit["kd"],
        "groups": fit["groups"],
        "fit_error": fit["fit_error"],
        "rmse_before_rad": fit["rmse_before_rad"],
        "generations": fit["generations"],
        "stopped_by": fit["stopped_by"],
        "wall_s": fit["wall_s"],
        "out": out,
    }


def record(
    kind: str,
    out: str,
    params: SimParams,
    signal: str,
    seed: int,
    effects: dict | None = None,
    ar1: float = 0.0,
    pattern: str = "even",
    sensor_seed: int = 0,
) -> str:
    try:
        if kind == "joint":
            rec = record_joint_response(params, signal=signal, seed=seed, effects=effects, ar1=ar1)
        else:
            gap = pattern in ("gap", "point")
            rec = record_tactile_press(
                params,
                seed=seed,
                effects=effects,
                ar1=ar1,
                pattern=pattern,
                sensor_seed=sensor_seed,
                # the gap protocol: one curve for the fingertip (its spread is an effect),
                # four presses with holds
                **({"curve_spread": 0.0, "presses": 4, "duration": 8.8} if gap else {}),
            )
    except ValueError as e:
        raise RecordingError(str(e)) from None
    from calibration.recordings import save_recording

    return str(save_recording(rec, out))


def bench_calibrate(params: SimParams, threads: int = 2, repeats: int = 3) -> dict:
    """Wall time of each fit on simulated recordings, in one run: each fit `repeats` times,
    the fits taking turns (so that a drift of the machine's speed reaches every row alike), and
    the median wall time reported (`wall_s`; every one in `wall_s_runs`): one run of a 1-3 s
    fit moved 30% between two calls on an idle machine.

    Tactile: `fit_tactile` on one press. Joints: two 2 s recordings (a step, a sine) of a hand
    whose shared gains are Kp 30, Kd 3.0, the two shared unknowns fitted from the configured
    gains by CMA-ES with the old settings (popsize 16, one thread, no noise stop), by CMA-ES now
    (its own population, `threads` threads, the noise stop), by CMA-ES with `polish="lm"`, and
    by the least-squares peer alone (`mujoco.minimize.least_squares`, as `mujoco.sysid` drives
    it, replaying through the same batched simulation); each row's gains, their errors against
    the truth, the RMSE, the wall time and `ratio_to_peer` (wall time over the peer's), and for
    the CMA-ES rows the simulated seconds per wall second beside `raw_simulated_s_per_wall_s`,
    the rate of one bare rollout of 16 candidates on both recordings on `threads` threads."""
    from calibration.joint_fit import JointCost, least_squares_fit

    press = record_tactile_press(params, seed=0)
    t0 = time.perf_counter()
    fit_tactile([press], params.tactile.v_max)
    tactile_s = time.perf_counter() - t0
    truth = {"kp": 30.0, "kd": 3.0}
    true_params = params.replace(hand={"kp": [truth["kp"]] * 8, "kd": [truth["kd"]] * 8})
    recs = [
        record_joint_response(true_params, s, duration=2.0, seed=i)
        for i, s in enumerate(("step", "sine"))
    ]
    settings = {
        "cma_old_settings": {"popsize": 16, "threads": 1, "noise_stop": 0.0},
        "cma": {"threads": threads},
        "cma_polish_lm": {"threads": threads, "polish": "lm"},
    }
    if repeats < 1:
        raise ValueError(f"repeats = {repeats}: expected at least 1")
    rows: dict[str, dict] = {}
    walls: dict[str, list[float]] = {name: [] for name in [*settings, "least_squares_peer"]}
    every = list(range(8))
    for _ in range(repeats):
        for name, kw in settings.items():
            fit = fit_joints(recs, params, grouping="shared", progress=False, **kw)
            walls[name].append(fit["wall_s"])
            rows[name] = _joint_row(fit["groups"]["all"], fit["fit_error"], fit["wall_s"], truth)
            keys = ("generations", "evaluations", "popsize", "stopped_by",
                    "simulated_s_per_wall_s")  # fmt: skip
            rows[name] |= {k: fit[k] for k in keys}
        # the peer: least squares alone from the configured gains, through the same simulation
        cost = JointCost(recs, params, [every], every, 2, threads)
        x, peer = least_squares_fit(cost, cost.start_point())
        walls["least_squares_peer"].append(peer["wall_s"])
        rmse = float(np.sqrt(cost.costs(x[None])[0] / cost.samples))
        gains = {"kp": float(np.exp(x[0])), "kd": float(np.exp(x[1]))}
        rows["least_squares_peer"] = _joint_row(gains, rmse, peer["wall_s"], truth) | {
            "iterations": peer["iterations"],
            "rollouts": peer["rollouts"],
        }
    peer_wall = float(np.median(walls["least_squares_peer"]))
    for name, row in rows.items():
        row["wall_s"] = float(np.median(walls[name]))
        row["wall_s_runs"] = walls[name]
        row["ratio_to_peer"] = row["wall_s"] / peer_wall
    bare = JointCost(recs, params, [every], every, 16, threads)
    x16 = np.tile(bare.start_point(), (16, 1))
    bare.residuals(x16)  # warm
    t0 = time.perf_counter()
    bare.residuals(x16)
    raw = time.perf_counter() - t0
    return {
        "tactile_fit_s": tactile_s,
        "tactile_taxels": 128,
        "joints_truth": truth,
        "joints": rows,
        "raw_simulated_s_per_wall_s": 16 * sum(r.t[-1] - r.t[0] for r in recs) / raw,
        "threads": threads,
        "repeats": repeats,
    }


def _joint_row(gains: dict, rmse: float, wall: float, truth: dict) -> dict:
    return {
        "kp": gains["kp"],
        "kd": gains["kd"],
        "kp_rel_err": abs(gains["kp"] - truth["kp"]) / truth["kp"],
        "kd_rel_err": abs(gains["kd"] - truth["kd"]) / truth["kd"],
        "rmse_rad": rmse,
        "wall_s": wall,
    }
