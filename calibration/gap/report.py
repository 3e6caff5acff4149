"""The gap workflow's outputs: `write_report` writes DIR/report.json (the report as
`calibration.gap.workflow.run_gap` returns it, less its traces), DIR/report.md (`markdown`:
the named effects, the gap per channel, what remains unexplained, the rejected candidates),
the residual plots (`calibration.gap.plots`) and DIR/calibration.json (`calibration_update`:
every named effect in its `SimParams` field, with the refitted gains and taxel curve).
"""

from __future__ import annotations

import json
from pathlib import Path

from calibration.effects import load_library, not_in_simulator, params_update
from calibration.files import standard_json, write_calibration
from calibration.gap.plots import plot_residuals
from writing_rl.sim.params import SimParams, params_to_dict

SCALE = {"joints": (1e3, "mrad", "rad"), "taxels": (1e3, "mV", "V")}
"""Subsystem -> (factor, unit) that report.md shows its RMSEs in, and the report keys' SI unit."""


def write_report(report: dict, out: str | Path, params: SimParams) -> None:
    """DIR/report.json, DIR/report.md, DIR/residuals_<subsystem>.png and DIR/calibration.json
    (the model the workflow started from, `params`, with the refitted gains and taxel curve and
    every named effect in its `SimParams` field; the simulator loads it with `--params
    DIR/calibration.json`; an earlier run's file there is replaced, not merged)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traces = report.pop("_traces")
    (out / "report.json").write_text(json.dumps(standard_json(report), indent=2, allow_nan=False))
    (out / "report.md").write_text(markdown(report))
    for name, tr in traces.items():
        plot_residuals(tr, out / f"residuals_{name}.png", name)
    withheld = {k for k, v in report.get("calibration", {}).items() if not v["written"]}
    update, details = calibration_update(report["fitted"], withheld)
    # the whole updated model: the one the workflow started from (`params`) with this run's
    # refits and effects, never merged with an earlier run's file in the same folder
    model = _merge_update(params_to_dict(params), update)
    write_calibration(out / "calibration.json", model, "gap_effects", details, [], merge=False)
    report["_traces"] = traces


def markdown(report: dict) -> str:
    """report.md: the named effects, the gap on the test trial, what remains, the rejected."""
    lines = ["# Gap report", ""]
    lines += _effect_lines(report)
    lines += ["", "The gap on the test trial (the last recording of each subsystem):", ""]
    lines += _gap_lines(report)
    lines += ["", *_calibration_lines(report), ""]
    lines += _unexplained_lines(report)
    lines += [
        "",
        "Rejected: " + ", ".join(f"{r['name']} ({r['reason']})" for r in report["rejected"]),
    ]
    return "\n".join(lines) + "\n"


def _effect_lines(report: dict) -> list[str]:
    """The table of named effects: status, value, interval, dBIC, validation RMSE."""
    lines = [
        "| subsystem | effect | status | parameter | value | 95% CI | dBIC | "
        "validation RMSE before -> after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in report["effects"]:
        ((pname, p),) = e["params"].items()
        ev = e["evidence"]
        k, unit, si = SCALE[e["subsystem"]]
        lines.append(
            f"| {e['subsystem']} | {e['name']} | {e['status']}"
            + (f" (vs {e['competing']}: {e['experiment']})" if "competing" in e else "")
            + (
                "; structure remains after it: it may stand in for an effect outside the library"
                if e.get("residual_structure_remains")
                else ""
            )
            + f" | {pname} ({p['unit']}) | {p['value']:.4g} | "
            f"[{p['ci95'][0]:.4g}, {p['ci95'][1]:.4g}] | "
            + ("-" if ev["delta_bic"] is None else f"{ev['delta_bic']:.1f}")
            + " | "
            f"{k * ev[f'held_out_rmse_before_{si}']:.2f} -> "
            f"{k * ev[f'held_out_rmse_after_{si}']:.2f} {unit} |"
        )
        for key, what, symbol, unit, end in PROFILED:  # a scale profiled with the effect
            if key in e:
                tc = e[key]
                ci = [f"{v:.3g}" if v is not None else "open" for v in tc["ci95"]]
                lines.append(
                    f"| {e['subsystem']} | {e['name']} | {what}"
                    + (f" (at the searched range's end: {end})" if tc["at_range_end"] else "")
                    + f" | {symbol} ({unit}) | {tc['value']:.3g} | [{ci[0]}, {ci[1]}] | - | - |"
                )
    return lines


PROFILED = (
    ("time_constant_s", "time constant", "tau", "s", "the holds cannot show more"),
    ("stribeck_velocity_rad_s", "Stribeck velocity", "vs", "rad/s", "the recordings' speeds "
     "cannot show more"),
)  # fmt: skip
"""Scales profiled beside an effect's parameter: (entry key, what, symbol, unit, what the
searched range's end means): creep's time constant, stiction's Stribeck velocity."""


def _gap_lines(report: dict) -> list[str]:
    """How each subsystem's recordings were used, and the gap table per channel."""
    lines = []
    for name, counts in report.get("recordings", {}).items():
        untouched = "untouched" if counts["test_untouched"] else "also the validation trial"
        lines.append(
            f"- {name}: {counts['fit']} fit, {counts['validation']} validation, "
            f"{counts['test']} test ({untouched})"
        )
    lines += ["", "| channel | test RMSE before | after | shrink | noise floor |"]
    lines += ["|---|---|---|---|---|"]
    for ch, g in report["gap"].items():
        si = "rad" if "held_out_rmse_before_rad" in g else "V"
        unit = "mrad" if si == "rad" else "mV"
        lines.append(
            f"| {ch} | {1e3 * g[f'held_out_rmse_before_{si}']:.3f} {unit} | "
            f"{1e3 * g[f'held_out_rmse_after_{si}']:.3f} {unit} | {g['shrink']:.1f}x | "
            f"{1e3 * g[f'noise_floor_{si}']:.3f} {unit} |"
        )
    return lines


def _calibration_lines(report: dict) -> list[str]:
    """Per subsystem, whether calibration.json holds its refit, and the test RMSEs why."""
    lines = []
    for name, v in report.get("calibration", {}).items():
        k, unit, si = SCALE[name]
        rmse = (
            f"test RMSE {k * v[f'test_rmse_before_{si}']:.3f} -> "
            f"{k * v[f'test_rmse_after_{si}']:.3f} {unit}"
        )
        if v["written"]:
            lines.append(f"calibration.json: the {name}' refit written ({rmse}).")
            effects = report.get("fitted", {}).get(name, {}).get("effects", {})
            missing = not_in_simulator(effects, load_library())
            if missing:
                lines.append(
                    f"The simulator has no field for {', '.join(missing)}: calibration.json "
                    "keeps its value in `details` only, and `--params` runs without it."
                )
        else:
            lines.append(
                f"calibration.json: the {name}' refit NOT written ({rmse}): it made the held-out "
                "test trial worse; the file keeps the given model for them."
            )
    return lines


def _unexplained_lines(report: dict) -> list[str]:
    """Per subsystem, whether structure remains and the test that says so."""
    lines = []
    for name, u in report["unexplained"]["subsystems"].items():
        si = "rad" if name == "joints" else "V"
        unit = "mrad" if si == "rad" else "mV"
        if "common_mode_ratio" in u:
            floor = u.get("noise_floor", {})
            test = (
                f"common-mode ratio {u['common_mode_ratio']:.2f}, "
                f"{100 * u['residual_variance_share']:.0f}% of the residual variance unexplained"
            )
            if "residual_over_floor" in floor:
                test += (
                    f"; noise floor {1e3 * u['noise_floor_V']:.3f} mV from the "
                    f"{floor['source']}, the residual {floor['residual_over_floor']:.2f}x it"
                    + (f" (above {floor['limit']:.2f}x: a misfit)" if floor.get("exceeded") else "")
                )
            if floor.get("shared_curve_fits") is False:
                test += (
                    f"; {100 * floor['taxels_above_share']:.0f}% of the taxels stand above "
                    "1.5x it on their own: the shared curve does not fit them (per-taxel curves: "
                    "`inhand calibrate tactile`)"
                )
        else:
            st = u["structure_test"]
            floor = u.get("noise_floor", {})
            source = floor.get("source", "residual")
            excess = (
                f", the residual {floor['residual_over_floor']:.2f}x it"
                + (f" (above {floor['limit']:.2f}x: a misfit)" if floor.get("exceeded") else "")
                if "residual_over_floor" in floor
                else ""
            )
            test = (
                f"noise floor {1e3 * u[f'noise_floor_{si}']:.3f} {unit} from the {source}"
                f"{excess}; the motion and the command explain "
                f"{100 * st['explained_share']:.1f}% of the residual, "
                f"p = {st['p_value']:.2g} on n_eff = {st['n_eff']:.0f}"
            )
        lines.append(
            f"{name}: unexplained structure remains: {u['structure_remains']} (residual "
            f"{1e3 * u[f'rmse_{si}']:.3f} {unit}, {test})."
        )
    return lines


def calibration_update(fitted: dict, withheld: set[str] = frozenset()) -> tuple[dict, dict]:
    """(the `SimParams` update, the calibration file's details) from a report's `fitted`: the
    joints' refitted gains and named effects, the taxels' curve and named effects; nothing of
    a `withheld` subsystem (its refit was worse on the test trial: the given model stays),
    which the details name."""
    update: dict = {}
    details: dict = {"note": "fitted by inhand gap"}
    if withheld:
        details["withheld"] = sorted(withheld)
    library = load_library()
    fitted = {k: v for k, v in fitted.items() if k not in withheld}
    if "joints" in fitted:
        j = fitted["joints"]
        update = _merge_update(update, {"hand": {"kp": j["kp"], "kd": j["kd"]}})
        update = _merge_update(update, params_update(j["effects"], library))
        details["joint_effects"] = j["effects"]
        if "stribeck_velocity_rad_s" in j:  # the velocity stiction's excess was fitted at
            details["stribeck_velocity_rad_s"] = j["stribeck_velocity_rad_s"]
        missing = not_in_simulator(j["effects"], library)
        if missing:  # named, but the simulator cannot carry them: here for the record only
            details["not_in_simulator"] = missing
    if "taxels" in fitted:
        t = dict(fitted["taxels"])
        curve = {k: t.pop(k) for k in ("curve_a", "curve_b", "curve_c")}
        if "creep_time_s" in t:  # creep's fitted time constant, beside its share
            curve["creep_time"] = t.pop("creep_time_s")
        update = _merge_update(update, {"tactile": curve})
        update = _merge_update(update, params_update(t, library))
        details["taxel_effects"] = t
    return update, details


def _merge_update(a: dict, b: dict) -> dict:
    return {k: {**a.get(k, {}), **b.get(k, {})} for k in {**a, **b}}
