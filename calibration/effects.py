"""The candidate-effect library of the gap workflow, as data, and how each effect enters the
joint simulation (`calibration.joint_sim`) or the measurement.

Each entry: `name`, `subsystem`, `params` (name, unit, null value, physical bounds), `hook`
(how it enters: a MuJoCo model field, the command signal, the measured signal, or an applied
torque), `field` (the `SimParams` field that carries it into the simulator from a calibration
file), `alias` (a nominal parameter it is indistinguishable from, if any), `detectors` (the
diagnostics that point to it), `confounds` (effects it is confused with) and `experiment` (the
excitation that tells them apart). `load_library` validates it: unique names, null inside the
bounds, known hooks, detectors and aliases, confounds that exist.

Joint effects apply to every finger joint with one shared value (a hand-level parameter); the
nominal per-group gains are refitted with them. Taxel effects apply to every taxel of a
fingertip (`calibration.taxel_model`); the shared taxel curve is refitted with them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.errors import CalibrationError

HOOKS = (
    "frictionloss",
    "damping",
    "command_delay",
    "command_lag",
    "command_backlash",
    "force_limit",
    "measure_bias",
    "applied_torque",
    "static_friction",
    "command_gain",
    # taxels (calibration.taxel_model)
    "taxel_gain",
    "neighbour_coupling",
    "force_creep",
    "force_play",
    "force_deadband",
    "voltage_clip",
    "voltage_drift",
)
DETECTORS = (
    "reversal_jump",
    "breakaway",
    "sign_velocity_map",
    "xcorr_lag",
    "phase_slope",
    "amplitude_dependence",
    "bias",
    "posture_map",
    "velocity_correlation",
    "load_unload_map",
    "hold_drift",
    "per_taxel_scale",
    "neighbour_correlation",
    "high_force_residual",
    "low_force_residual",
)


@dataclass(frozen=True)
class EffectParam:
    name: str
    unit: str
    null: float
    lo: float
    hi: float


@dataclass(frozen=True)
class Effect:
    name: str
    subsystem: str
    param: EffectParam
    hook: str
    detectors: tuple[str, ...]
    confounds: tuple[str, ...]
    experiment: str
    description: str
    field: str = ""
    """Where the simulator carries it: `section.name` of `writing_rl.sim.params.SimParams`."""
    alias: str = ""
    """A nominal parameter that enters the model exactly as this effect does (`ALIASES`), so
    no recording of the joint's motion tells them apart: the workflow judges the effect by
    how far the refitted nominal parameter strays from its given value instead."""


ALIASES = ("kd",)


LIBRARY_DATA = [
    {
        "name": "coulomb_friction",
        "field": "hand.joint_friction",
        "subsystem": "joints",
        "hook": "frictionloss",
        "param": {"name": "Fc", "unit": "N m", "null": 0.0, "lo": 0.0, "hi": 0.5},
        "detectors": ["reversal_jump", "sign_velocity_map"],
        "confounds": ["backlash", "stiction"],
        "experiment": "triangles at three speeds: friction is a force, backlash an angle",
        "description": "joint friction opposing motion, -Fc sign(qdot)",
    },
    {
        "name": "stiction",
        "subsystem": "joints",
        "hook": "static_friction",
        "param": {"name": "dFs", "unit": "N m", "null": 0.0, "lo": 0.0, "hi": 0.3},
        "detectors": ["breakaway", "reversal_jump"],
        "confounds": ["coulomb_friction", "backlash"],
        "experiment": "slow triangles (`inhand record-sim joint --signal slow`): a stuck joint "
        "waits for the breakaway torque at every reversal and start from rest, then jumps; "
        "Coulomb friction lags by its level alone, backlash by an angle at any speed",
        "description": "static friction above the kinetic level: a stuck joint breaks away at "
        "Fc + dFs (Fc: coulomb_friction's, else 0), then slides at Fc "
        "(`calibration.static_friction`; the simulator has no such effect yet)",
    },
    {
        "name": "viscous_friction",
        "field": "hand.joint_viscous",
        "subsystem": "joints",
        "hook": "damping",
        "param": {"name": "b", "unit": "N m s/rad", "null": 0.0, "lo": 0.0, "hi": 5.0},
        "detectors": ["velocity_correlation"],
        "confounds": [],
        "experiment": "back-drive the joints with the servo off: its Kd vanishes, the "
        "friction stays (in position control both are joint damping)",
        "description": "extra joint damping -b qdot",
        "alias": "kd",
    },
    {
        "name": "command_delay",
        "field": "hand.command_delay",
        "subsystem": "joints",
        "hook": "command_delay",
        "param": {"name": "tau", "unit": "s", "null": 0.0, "lo": 0.0, "hi": 0.1},
        "detectors": ["xcorr_lag", "phase_slope"],
        "confounds": ["servo_lag"],
        "experiment": "a chirp to 20 Hz: a delay's phase grows linearly, a lag's gain rolls off",
        "description": "transport delay of the position command",
    },
    {
        "name": "servo_lag",
        "field": "hand.servo_lag",
        "subsystem": "joints",
        "hook": "command_lag",
        "param": {"name": "T", "unit": "s", "null": 0.0, "lo": 0.0, "hi": 0.1},
        "detectors": ["phase_slope", "amplitude_dependence"],
        "confounds": ["command_delay"],
        "experiment": "a chirp to 20 Hz: a delay's phase grows linearly, a lag's gain rolls off",
        "description": "a first-order low-pass on the position command",
    },
    {
        "name": "backlash",
        "field": "hand.backlash",
        "subsystem": "joints",
        "hook": "command_backlash",
        "param": {"name": "width", "unit": "rad", "null": 0.0, "lo": 0.0, "hi": 0.1},
        "detectors": ["reversal_jump", "sign_velocity_map"],
        "confounds": ["coulomb_friction", "stiction"],
        "experiment": "triangles at three speeds: friction is a force, backlash an angle",
        "description": "a dead band of the given width between command and joint",
    },
    {
        "name": "torque_saturation",
        "field": "hand.torque_limit",
        "subsystem": "joints",
        "hook": "force_limit",
        "param": {"name": "tau_max", "unit": "N m", "null": 2.0, "lo": 0.05, "hi": 2.0},
        "detectors": ["amplitude_dependence"],
        "confounds": [],
        "experiment": "steps of increasing amplitude",
        "description": "the servo's torque limit (the model's is the null value)",
    },
    {
        "name": "encoder_bias",
        "field": "hand.encoder_bias",
        "subsystem": "joints",
        "hook": "measure_bias",
        "param": {"name": "bias", "unit": "rad", "null": 0.0, "lo": -0.1, "hi": 0.1},
        "detectors": ["bias"],
        "confounds": ["gravity_load"],
        "experiment": "slow sweeps across the range: a load varies with posture, a bias does not",
        "description": "a constant offset of the measured angle",
    },
    {
        "name": "gravity_load",
        "field": "hand.joint_load_torque",
        "subsystem": "joints",
        "hook": "applied_torque",
        "param": {"name": "tau_g", "unit": "N m", "null": 0.0, "lo": -0.5, "hi": 0.5},
        "detectors": ["bias", "posture_map"],
        "confounds": ["encoder_bias"],
        "experiment": "slow sweeps across the range: a load varies with posture, a bias does not",
        "description": "a constant load torque on every joint (spring, cable, gravity)",
    },
]

LIBRARY_DATA += [
    {
        "name": "taxel_hysteresis",
        "field": "tactile.hysteresis",
        "subsystem": "taxels",
        "hook": "force_play",
        "param": {"name": "H", "unit": "N", "null": 0.0, "lo": 0.0, "hi": 0.2},
        "detectors": ["load_unload_map"],
        "confounds": ["taxel_creep"],
        "experiment": "presses with long holds: creep drifts during a hold, hysteresis does not",
        "description": "a play operator on each taxel's force: loading reads low, unloading high",
    },
    {
        "name": "taxel_creep",
        "field": "tactile.creep",
        "subsystem": "taxels",
        "hook": "force_creep",
        "param": {"name": "kappa", "unit": "1", "null": 0.0, "lo": 0.0, "hi": 0.5},
        "detectors": ["hold_drift", "load_unload_map"],
        "confounds": ["taxel_hysteresis"],
        "experiment": "presses with long holds: creep drifts during a hold, hysteresis does not",
        "description": "a share kappa of a load arrives with a first-order lag (its time constant "
        "fitted with the share, `time_constant_s`)",
    },
    {
        "name": "taxel_gain_spread",
        "field": "tactile.gain_spread",
        "subsystem": "taxels",
        "hook": "taxel_gain",
        "param": {"name": "sigma", "unit": "1", "null": 0.0, "lo": 0.0, "hi": 0.5},
        "detectors": ["per_taxel_scale"],
        "confounds": ["taxel_crosstalk"],
        "experiment": "patch presses: crosstalk lights the unloaded neighbours, a gain does not",
        "description": "per-taxel gains g_k (sigma: their spread), one fitted per taxel",
    },
    {
        "name": "taxel_crosstalk",
        "field": "tactile.crosstalk",
        "subsystem": "taxels",
        "hook": "neighbour_coupling",
        "param": {"name": "chi", "unit": "1", "null": 0.0, "lo": 0.0, "hi": 0.3},
        "detectors": ["neighbour_correlation"],
        "confounds": ["taxel_gain_spread"],
        "experiment": "patch presses: crosstalk lights the unloaded neighbours, a gain does not",
        "description": "a taxel reads a share chi of its 4-neighbours' mean force",
    },
    {
        "name": "taxel_saturation",
        "field": "tactile.v_max",
        "subsystem": "taxels",
        "hook": "voltage_clip",
        "param": {"name": "v_sat", "unit": "V", "null": 3.3, "lo": 0.5, "hi": 3.3},
        "detectors": ["high_force_residual"],
        "confounds": [],
        "experiment": "presses to the full force range",
        "description": "the readout saturates below the ADC's full scale",
    },
    {
        "name": "taxel_dead_zone",
        "field": "tactile.deadband",
        "subsystem": "taxels",
        "hook": "force_deadband",
        "param": {"name": "delta", "unit": "N", "null": 0.0, "lo": 0.0, "hi": 0.5},
        "detectors": ["low_force_residual"],
        "confounds": [],
        "experiment": "slow light presses near the threshold",
        "description": "forces up to c + delta read zero (the curve's own dead zone is c)",
    },
]

# effects that can be injected into simulated data but are NOT in the library: the workflow
# must report them as unexplained structure, never as a clean fit
OUT_OF_LIBRARY = {
    "command_gain": {
        "hook": "command_gain",
        "subsystem": "joints",
        "null": 1.0,
        "description": "the servo tracks gain x command (a miscalibrated zero)",
    },
    "taxel_drift": {
        "hook": "voltage_drift",
        "subsystem": "taxels",
        "null": 0.0,
        "description": "every taxel's voltage drifts at this rate (V/s; a thermal drift)",
    },
}


def _is_param_field(path: str) -> bool:
    from dataclasses import fields

    from writing_rl.sim.params import SimParams

    section, _, name = path.partition(".")
    sections = {f.name: f.default_factory for f in fields(SimParams)}
    if section not in sections:
        return False
    return name in {f.name for f in fields(sections[section]())}


def params_update(effects: dict[str, float], library: dict[str, Effect]) -> dict:
    """{section: {field: value}} for named effects (a calibration file's `params`); an effect
    the simulator has no field for (`Effect.field` empty) is left out (`not_in_simulator`)."""
    out: dict = {}
    for name, value in effects.items():
        if not library[name].field:
            continue
        section, _, field_name = library[name].field.partition(".")
        out.setdefault(section, {})[field_name] = float(value)
    return out


def not_in_simulator(effects: dict[str, float], library: dict[str, Effect]) -> list[str]:
    """The named effects the simulator cannot carry (no `SimParams` field): a calibration file
    keeps their values in its details only."""
    return sorted(n for n in effects if n in library and not library[n].field)


def subsystem_of(name: str, library: dict[str, Effect]) -> str:
    """`joints` or `taxels`, for a library or out-of-library effect name."""
    if name in library:
        return library[name].subsystem
    if name in OUT_OF_LIBRARY:
        return OUT_OF_LIBRARY[name]["subsystem"]
    raise LibraryError(
        f"unknown effect {name!r}: expected one of {sorted(library) + sorted(OUT_OF_LIBRARY)}"
    )


class LibraryError(CalibrationError):
    """An effect library entry or lookup is invalid (a name, a parameter, a range)."""


def load_library(data: list[dict] | None = None) -> dict[str, Effect]:
    """The validated library, by name."""
    data = LIBRARY_DATA if data is None else data
    out: dict[str, Effect] = {}
    for i, e in enumerate(data):
        where = f"effect library entry {i} ({e.get('name', '?')})"
        for key in (
            "name",
            "subsystem",
            "hook",
            "param",
            "detectors",
            "confounds",
            "experiment",
            "description",
        ):
            if key not in e:
                raise LibraryError(f"{where}: missing key {key!r}")
        if e["name"] in out:
            raise LibraryError(f"{where}: duplicate name")
        if e["hook"] not in HOOKS:
            raise LibraryError(f"{where}: unknown hook {e['hook']!r}: expected one of {HOOKS}")
        bad = set(e["detectors"]) - set(DETECTORS)
        if bad:
            raise LibraryError(f"{where}: unknown detectors {sorted(bad)}")
        p = EffectParam(**e["param"])
        if not (p.lo <= p.null <= p.hi) or not p.lo < p.hi:
            raise LibraryError(f"{where}: null {p.null} must lie in [lo, hi] = [{p.lo}, {p.hi}]")
        field_name = e.get("field", "")
        if field_name and not _is_param_field(field_name):
            raise LibraryError(f"{where}: field {field_name!r} is not a SimParams field")
        alias = e.get("alias", "")
        if alias and alias not in ALIASES:
            raise LibraryError(f"{where}: unknown alias {alias!r}: expected one of {ALIASES}")
        out[e["name"]] = Effect(
            e["name"],
            e["subsystem"],
            p,
            e["hook"],
            tuple(e["detectors"]),
            tuple(e["confounds"]),
            e["experiment"],
            e["description"],
            field_name,
            alias,
        )
    for eff in out.values():
        missing = set(eff.confounds) - set(out)
        if missing:
            raise LibraryError(f"effect {eff.name}: confounds unknown effects {sorted(missing)}")
    return out


# --- applying effects -------------------------------------------------------------------------


def shift_command(q_cmd: np.ndarray, tau: float, rate_hz: float) -> np.ndarray:
    """Delay a command [T, J] by tau seconds (linear interpolation; the first sample holds)."""
    if tau <= 0:
        return q_cmd
    t = np.arange(len(q_cmd)) / rate_hz
    return np.stack([np.interp(t - tau, t, q_cmd[:, j]) for j in range(q_cmd.shape[1])], 1)


def lag_command(q_cmd: np.ndarray, time_constant: float, rate_hz: float) -> np.ndarray:
    """A first-order low-pass of the command (exact discretization, starts settled)."""
    if time_constant <= 0:
        return q_cmd
    a = 1.0 - math.exp(-1.0 / (rate_hz * time_constant))
    out = np.empty_like(q_cmd)
    out[0] = q_cmd[0]
    for k in range(1, len(q_cmd)):
        out[k] = out[k - 1] + a * (q_cmd[k] - out[k - 1])
    return out


def backlash_command(q_cmd: np.ndarray, width: float) -> np.ndarray:
    """A dead band (play) of total `width` between the command and what drives the joint."""
    if width <= 0:
        return q_cmd
    half = 0.5 * width
    out = np.empty_like(q_cmd)
    out[0] = q_cmd[0]
    for k in range(1, len(q_cmd)):
        out[k] = np.clip(out[k - 1], q_cmd[k] - half, q_cmd[k] + half)
    return out


def effective_command(
    q_cmd: np.ndarray, effects: dict[str, float], library: dict[str, Effect], rate_hz: float
) -> np.ndarray:
    """The command after the command-signal effects, in a fixed order (delay, lag, play)."""
    q = q_cmd
    hooks = {
        library[n].hook if n in library else OUT_OF_LIBRARY[n]["hook"]: v
        for n, v in effects.items()
    }
    if "command_gain" in hooks:
        q = q[0] + hooks["command_gain"] * (q - q[0])
    q = shift_command(q, hooks.get("command_delay", 0.0), rate_hz)
    q = lag_command(q, hooks.get("command_lag", 0.0), rate_hz)
    return backlash_command(q, hooks.get("command_backlash", 0.0))


IN_SIMULATION = ("frictionloss", "damping", "force_limit", "applied_torque", "static_friction")
"""The hooks that act inside the joint replay (`calibration.joint_sim.JointReplay`)."""


def model_hooks(effects: dict[str, float], library: dict[str, Effect]) -> dict[str, float]:
    """The effects that act inside the simulation, by hook."""
    return {
        library[n].hook: v
        for n, v in effects.items()
        if n in library and library[n].hook in IN_SIMULATION
    }


def measurement_bias(effects: dict[str, float], library: dict[str, Effect]) -> float:
    return sum(v for n, v in effects.items() if n in library and library[n].hook == "measure_bias")
