"""The simulator's typed, validated parameter set, and its JSON parameter file.

Every physical number of the hand, pen, paper, touch and wrist lives here once, with its unit
and its allowed range as field metadata. Validation is generic (`__post_init__` walks the
fields), so a range is written exactly once (domain randomization and calibration are to read
the same fields, issues 3 and 6).

Units are SI (m, kg, s, N, rad) unless a name says otherwise (`_deg`, `_hz`).
A parameter file is JSON with the same nesting as `SimParams`, e.g.::

    {"hand": {"kp": 33.9, "kd": 2.63}, "pen": {"radius": 0.005}}

Missing keys keep their defaults; unknown keys, wrong types and out-of-range values fail before
any simulation with `ParameterError` naming the key, the value and the allowed range.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from writing_rl.errors import ParameterError

FINGER_JOINTS = (
    "f1_mcp",
    "f1_pip",
    "f2_spread",
    "f2_mcp",
    "f2_pip",
    "f3_spread",
    "f3_mcp",
    "f3_pip",
)
"""The eight actuated finger joints, in actuator order (Sec. III-A: two flexion joints per
finger, a base spread joint on fingers 2 and 3)."""

FLEXION_JOINTS = ("f1_mcp", "f1_pip", "f2_mcp", "f2_pip", "f3_mcp", "f3_pip")
SPREAD_JOINTS = ("f2_spread", "f3_spread")
WRIST_JOINTS = ("wrist_x", "wrist_y", "wrist_z")


def _p(
    default: Any,
    lo: float | None = None,
    hi: float | None = None,
    unit: str = "",
    randomize: float = 0.0,
) -> Any:
    """A dataclass field with its allowed closed range [lo, hi] and unit as metadata.

    `randomize` > 0 makes it a domain-randomized parameter (Sec. IV-C.3): each episode's value
    is drawn uniformly within +-randomize (relative) of the configured value, so the range
    centres on whatever the parameter file (e.g. a calibration) sets; see
    `writing_rl.sim.randomization`.
    """
    return field(
        default=default, metadata={"range": (lo, hi), "unit": unit, "randomize": randomize}
    )


def _check_value(path: str, value: Any, lo: float | None, hi: float | None, unit: str) -> None:
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ParameterError(f"{path}: expected a number, got {v!r}")
        if not math.isfinite(v):
            raise ParameterError(f"{path} = {v!r} is not finite")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ParameterError(
                f"{path} = {v!r} is out of range: allowed [{lo}, {hi}] {unit}".rstrip()
            )


class _Validated:
    """Mixin: validate every ranged field in __post_init__, naming `<section>.<field>`."""

    _section = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            lo, hi = f.metadata.get("range", (None, None))
            if lo is None and hi is None:
                continue
            _check_value(
                f"{self._section}.{f.name}", getattr(self, f.name), lo, hi, f.metadata["unit"]
            )
        self._check()

    def _check(self) -> None:
        """Cross-field checks; overridden where a section has them."""


@dataclass(frozen=True, kw_only=True)
class PenParams(_Validated):
    """The writing tool: a slender cylinder with a small spherical tip (Sec. III-A).

    The pen body's origin is its tip point; its axis is the body +z.
    """

    _section = "pen"
    radius: float = _p(0.004, 1e-3, 0.015, "m", randomize=0.15)
    length: float = _p(0.14, 0.05, 0.30, "m", randomize=0.15)
    mass: float = _p(0.012, 1e-3, 0.2, "kg", randomize=0.4)
    tip_radius: float = _p(0.0012, 2e-4, 0.005, "m")
    tip_length: float = _p(0.012, 1e-3, 0.05, "m")
    pad_friction: float = _p(1.0, 0.05, 3.0, "", randomize=0.25)
    tip_friction: float = _p(0.1, 0.0, 3.0, "", randomize=0.5)
    """Pen tip on paper (a ballpoint rolls: ~0.1). At 0.3 the tip sticks and finger motion only
    tilts the pen: a 3 mm circle of the grasp point moved the tip 0.6 x 1.4 mm, at 0.1 it
    swept 19 x 14 mm (the pen pivots in the grasp, as in handwriting)."""
    grasp_height: float = _p(0.06, 0.02, 0.25, "m", randomize=0.15)
    """Distance from the tip point up the pen axis to the grasp (fingertip contact) height."""

    def _check(self) -> None:
        if self.tip_radius >= self.radius:
            raise ParameterError(
                f"pen.tip_radius = {self.tip_radius} must be smaller than "
                f"pen.radius = {self.radius}"
            )
        if not self.tip_length + 0.01 <= self.grasp_height <= self.length - 0.01:
            raise ParameterError(
                f"pen.grasp_height = {self.grasp_height} is out of range: allowed "
                f"[{self.tip_length + 0.01:.4g}, {self.length - 0.01:.4g}] m "
                "(at least 1 cm above the tip section and below the pen's end)"
            )


@dataclass(frozen=True, kw_only=True)
class HandParams(_Validated):
    """The three-finger hand: geometry and joint position servos (Sec. III-A, IV-C.2).

    Gains are per actuated joint in `FINGER_JOINTS` order: Kp in N m/rad, Kd (joint damping) in
    N m s/rad. Defaults are the paper's calibrated averages Kp 33.90, Kd 2.63.
    """

    _section = "hand"
    kp: tuple[float, ...] = _p((33.90,) * 8, 1e-3, 1e4, "N m/rad", randomize=0.1)
    kd: tuple[float, ...] = _p((2.63,) * 8, 1e-4, 1e3, "N m s/rad", randomize=0.1)
    armature: float = _p(1e-4, 0.0, 1.0, "kg m^2")
    torque_limit: float = _p(2.0, 0.01, 100.0, "N m")
    base_radius: float = _p(0.040, 0.01, 0.1, "m")
    """Horizontal distance from each finger's base axis to the pen axis in the tripod grasp."""
    proximal_length: float = _p(0.050, 0.01, 0.15, "m")
    distal_length: float = _p(0.030, 0.01, 0.15, "m")
    pad_radius: float = _p(0.010, 0.004, 0.03, "m")
    link_radius: float = _p(0.007, 0.002, 0.02, "m")
    grasp_spread_deg: float = _p(60.0, 0.0, 90.0, "deg")
    """Spread of fingers 2 and 3 in the tripod grasp (0: parallel, opposing finger 1)."""
    pad_solref_timeconst: float = _p(0.004, 1e-3, 0.1, "s")
    """Contact softness of the silicone pads (MuJoCo solref time constant)."""
    # servo effects the gap workflow can name (`calibration.effects`), on every finger joint;
    # 0 = absent (`writing_rl.sim.servo` applies the command ones)
    joint_friction: float = _p(0.0, 0.0, 1.0, "N m")
    """Coulomb friction (MuJoCo frictionloss)."""
    joint_viscous: float = _p(0.0, 0.0, 10.0, "N m s/rad")
    """Viscous friction on top of the servo's Kd."""
    joint_load_torque: float = _p(0.0, -1.0, 1.0, "N m")
    """A constant load torque (spring, cable, gravity)."""
    encoder_bias: float = _p(0.0, -0.2, 0.2, "rad")
    """Measured joint angles read this much more than the true ones."""
    command_delay: float = _p(0.0, 0.0, 0.1, "s")
    """Transport delay of the position commands."""
    servo_lag: float = _p(0.0, 0.0, 0.2, "s")
    """Time constant of a first-order low-pass on the commands."""
    backlash: float = _p(0.0, 0.0, 0.2, "rad")
    """Total width of a dead band (play) between the command and what drives the joint."""

    def _check(self) -> None:
        for name in ("kp", "kd"):
            n = len(getattr(self, name))
            if n != len(FINGER_JOINTS):
                raise ParameterError(
                    f"hand.{name} has {n} values: expected {len(FINGER_JOINTS)}, one per joint "
                    f"{FINGER_JOINTS} (or a single number in a parameter file)"
                )


@dataclass(frozen=True, kw_only=True)
class TactileParams(_Validated):
    """The fingertip taxel arrays and the tactile signal model (Sec. IV-C.1, IV-C.2).

    Each pad carries `rows` x `cols` taxels on a curved shell patch (8 x 16 = 128, in the array's
    own order: row-major, rows across the pad, columns along the finger). The voltage curve is the
    paper's F = a * b v / (1 - b v) + c (forces at or below c read 0 V: the curve's dead zone).
    """

    _section = "tactile"
    rows: int = _p(8, 1, 32, "")
    cols: int = _p(16, 1, 32, "")
    fov_cols_deg: float = _p(70.0, 1.0, 180.0, "deg")
    fov_rows_deg: float = _p(50.0, 1.0, 89.0, "deg")
    shell_offset: float = _p(5e-4, 0.0, 3e-3, "m")
    """The taxel shell sits this far outside the pad's collision sphere: load spreads through
    the pad's 1 mm silicone layer, so a taxel feels the pen once it is this close. Without it a
    light contact's footprint (~1.5 mm at 0.4 N) can fall between taxels (~1.2-2 mm apart)."""
    dead_taxels: tuple[int, ...] = ()
    """Taxels (array indices) that never respond: the layout's dead zones (wiring, edges)."""
    dead_corner_taxels: bool = True
    """Also treat the four corner taxels of each array as dead, as on curved flex arrays."""
    taxel_threshold: float = _p(0.01, 0.0, 10.0, "N")
    """A taxel is active above this force."""
    contact_threshold: float = _p(0.05, 0.0, 10.0, "N")
    """A pad is in contact when its active taxels sum above this force."""
    gain: float = _p(1.0, 0.1, 10.0, "")
    gain_spread: float = _p(0.0, 0.0, 0.5, "")
    """Per-taxel gains are drawn once per sensor as gain * (1 + gain_spread * N(0, 1))."""
    noise_std: float = _p(0.003, 0.0, 1.0, "N")
    dropout_prob: float = _p(0.02, 0.0, 1.0, "")
    """Chance per frame that a pad's reading is dropped and its previous frame held (zero-hold)."""
    quantization: float = _p(0.005, 0.0, 1.0, "N")
    """Force resolution after rounding (0 disables rounding)."""
    curve_a: float = _p(0.5, 1e-4, 100.0, "N")
    curve_b: float = _p(0.25, 1e-4, 100.0, "1/V")
    curve_c: float = _p(0.02, 0.0, 10.0, "N")
    v_max: float = _p(3.3, 0.1, 100.0, "V")
    """The ADC's full scale: voltages saturate here (must be below the curve's pole 1/b)."""
    # taxel effects the gap workflow can name (`calibration.effects`); 0 = absent
    crosstalk: float = _p(0.0, 0.0, 0.5, "")
    """A taxel reads (1 - crosstalk) of its own force plus crosstalk x its 4-neighbours' mean
    (an even load reads unchanged)."""
    creep: float = _p(0.0, 0.0, 0.9, "")
    """A step load reads (1 - creep) at once and creeps to the full value with `creep_time`."""
    creep_time: float = _p(1.0, 0.01, 100.0, "s")
    hysteresis: float = _p(0.0, 0.0, 1.0, "N")
    """Half-width of a play (backlash) operator on each taxel's force: loading reads low and
    unloading high by up to this much."""
    deadband: float = _p(0.0, 0.0, 1.0, "N")
    """Forces up to curve_c + deadband read zero (a dead zone wider than the curve's own)."""

    def _check(self) -> None:
        if self.v_max >= 1.0 / self.curve_b:
            raise ParameterError(
                f"tactile.v_max = {self.v_max} must be below the curve's pole 1/curve_b = "
                f"{1.0 / self.curve_b:.4g} V"
            )
        n = self.rows * self.cols
        for i in self.dead_taxels:
            if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < n:
                raise ParameterError(
                    f"tactile.dead_taxels: {i!r} is out of range: allowed integers [0, {n - 1}]"
                )

    @property
    def num_taxels(self) -> int:
        return self.rows * self.cols


@dataclass(frozen=True, kw_only=True)
class WristParams(_Validated):
    """The arm's Cartesian wrist and its compliant position-force controller (Sec. IV-B.2).

    The arm is a stiff Cartesian position servo; the compliant controller runs at the control
    rate and outputs increments of the vertical position command (eqs. 4, 5 and the transition).
    """

    _section = "wrist"
    servo_kp: float = _p(4000.0, 1.0, 1e6, "N/m")
    servo_damping: float = _p(150.0, 0.0, 1e5, "N s/m")
    hand_mass: float = _p(0.4, 0.01, 10.0, "kg")
    start_clearance: float = _p(0.005, 0.0, 0.1, "m")
    """Height of the pen tip above the paper when the grasp is done and the descent starts."""
    kp_pos: float = _p(0.02, 0.0, 1.0, "1/cycle")
    """Eq. 4 K_{p,w}: fraction of the height error commanded per control cycle."""
    kd_pos: float = _p(0.0, 0.0, 1.0, "s/cycle")
    """Eq. 4 K_{d,w}: velocity feedback (damping) per control cycle."""
    target_depth: float = _p(0.005, 0.0, 0.05, "m")
    """z_target in position mode: this far below the height where the tip would touch."""
    max_speed: float = _p(0.006, 1e-4, 1.0, "m/s")
    """Bound on the commanded vertical speed in position mode (a gentle approach)."""
    kf: float = _p(1e-4, 0.0, 1e-2, "m/(N cycle)")
    """Eq. 5 K_{f,w}: position increment per newton of force error per control cycle."""
    f_desired: float = _p(0.5, 0.0, 20.0, "N")
    f_threshold: float = _p(0.2, 0.0, 20.0, "N")
    transition_cycles: int = _p(10, 1, 10000, "cycles")
    """N: cycles above f_threshold before the transition, and the transition's length."""
    force_filter: float = _p(0.3, 0.0, 1.0, "")
    """First-order filter weight of the new force sample (1: no filtering)."""


@dataclass(frozen=True, kw_only=True)
class GraspParams(_Validated):
    """The scripted grasp (`writing_rl.sim.grasp`)."""

    _section = "grasp"
    grasp_force: float = _p(1.5, 0.05, 20.0, "N")
    """Pad normal force at which a closing finger stops and holds."""
    close_speed: float = _p(0.5, 0.01, 10.0, "rad/s")
    """Fastest closing (or opening) rate of each flexion command."""
    force_gain: float = _p(1.5e-4, 1e-6, 0.1, "rad/(N cycle)")
    force_tolerance: float = _p(0.05, 0.001, 0.5, "")
    hold_time: float = _p(0.1, 0.0, 5.0, "s")
    """The grasp is closed once every pad force has stayed within `force_tolerance` (a fraction
    of `grasp_force`) for this long."""
    max_close_time: float = _p(1.5, 0.01, 10.0, "s")
    settle_time: float = _p(0.3, 0.0, 5.0, "s")


@dataclass(frozen=True, kw_only=True)
class PhysicsParams(_Validated):
    """Integration settings (why: see `writing_rl.sim.model`, the comment on the timestep)."""

    _section = "physics"
    timestep: float = _p(0.002, 2.5e-4, 0.004, "s")
    control_hz: float = _p(250.0, 1.0, 2000.0, "Hz")
    policy_hz: float = _p(50.0, 1.0, 500.0, "Hz")
    paper_solref_timeconst: float = _p(0.004, 5e-4, 0.1, "s")
    impratio: float = _p(50.0, 1.0, 100.0, "")
    iterations: int = _p(30, 1, 1000, "")

    def _check(self) -> None:
        for name, hz in (("control_hz", self.control_hz), ("policy_hz", self.policy_hz)):
            steps = 1.0 / (hz * self.timestep)
            if abs(steps - round(steps)) > 1e-6:
                raise ParameterError(
                    f"physics.{name} = {hz} is not a whole number of timesteps of {self.timestep} s"
                )
        ratio = self.control_hz / self.policy_hz
        if abs(ratio - round(ratio)) > 1e-6 or ratio < 1:
            raise ParameterError(
                f"physics.control_hz / physics.policy_hz = {ratio:.4g} must be a whole number >= 1"
            )

    @property
    def substeps_per_control(self) -> int:
        return round(1.0 / (self.control_hz * self.timestep))

    @property
    def controls_per_policy(self) -> int:
        return round(self.control_hz / self.policy_hz)

    @property
    def substeps_per_policy(self) -> int:
        return self.substeps_per_control * self.controls_per_policy


@dataclass(frozen=True, kw_only=True)
class SimParams:
    """The root of the simulator's parameters."""

    hand: HandParams = field(default_factory=HandParams)
    pen: PenParams = field(default_factory=PenParams)
    tactile: TactileParams = field(default_factory=TactileParams)
    wrist: WristParams = field(default_factory=WristParams)
    grasp: GraspParams = field(default_factory=GraspParams)
    physics: PhysicsParams = field(default_factory=PhysicsParams)

    def replace(self, **sections: Mapping[str, Any]) -> SimParams:
        """A copy with some fields changed, e.g. `replace(pen={"mass": 0.02})` (validated)."""
        return params_from_dict(_merge(params_to_dict(self), sections))


def _merge(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def params_to_dict(params: SimParams) -> dict[str, Any]:
    """The parameters as plain JSON-able data (tuples become lists)."""
    out: dict[str, Any] = {}
    for f in fields(params):
        section = getattr(params, f.name)
        out[f.name] = {
            g.name: list(v) if isinstance(v := getattr(section, g.name), tuple) else v
            for g in fields(section)
        }
    return out


def _coerce(path: str, f: dataclasses.Field, value: Any) -> Any:
    """Convert JSON data to the field's type, with errors that name the key."""
    default = f.default
    if isinstance(default, tuple) or f.name == "dead_taxels":
        if (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and f.name != "dead_taxels"
        ):
            return (value,) * len(default)  # one number for every joint
        if not isinstance(value, list | tuple):
            raise ParameterError(f"{path}: expected a list, got {value!r}")
        return tuple(value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterError(f"{path}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or value != int(value)
        ):
            raise ParameterError(f"{path}: expected an integer, got {value!r}")
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterError(f"{path}: expected a number, got {value!r}")
        return float(value)
    return value


def params_from_dict(data: Mapping[str, Any]) -> SimParams:
    """Build and validate `SimParams` from nested data; unknown keys are errors."""
    if not isinstance(data, Mapping):
        raise ParameterError(f"parameters: expected an object, got {type(data).__name__}")
    sections = {f.name: f for f in fields(SimParams)}
    kwargs: dict[str, Any] = {}
    for name, section_data in data.items():
        if name not in sections:
            raise ParameterError(
                f"unknown parameter section {name!r}: expected one of {sorted(sections)}"
            )
        cls = sections[name].default_factory  # type: ignore[misc]
        if not isinstance(section_data, Mapping):
            raise ParameterError(f"{name}: expected an object, got {section_data!r}")
        known = {f.name: f for f in fields(cls)}
        section_kwargs = {}
        for key, value in section_data.items():
            if key not in known:
                raise ParameterError(
                    f"unknown parameter {name}.{key}: expected one of {sorted(known)}"
                )
            section_kwargs[key] = _coerce(f"{name}.{key}", known[key], value)
        kwargs[name] = cls(**section_kwargs)
    return SimParams(**kwargs)


MAX_JSON_BYTES = 64 << 20
"""A JSON input file (parameters, a run's config, an export's manifest) larger than this is
refused before reading."""


def read_json_file(path: str | Path, what: str = "JSON file") -> Any:
    """The data of a JSON file, or `ParameterError` naming the file and what is wrong with it:
    missing, a folder, unreadable, too large, not UTF-8, not JSON, nested too deep."""
    path = Path(path)
    try:
        if path.is_dir():
            raise ParameterError(f"{path}: a folder, not a {what}")
        if path.stat().st_size > MAX_JSON_BYTES:
            raise ParameterError(f"{path}: larger than {MAX_JSON_BYTES} bytes, not a {what}")
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ParameterError(f"{path}: {what} not found") from None
    except OSError as e:
        raise ParameterError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise ParameterError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ParameterError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise ParameterError(f"{path}: JSON nested too deeply") from None


CALIBRATION_KIND = "inhand-calibration"
CALIBRATION_VERSION = 1


def load_params(path: str | Path | None) -> SimParams:
    """Read a JSON parameter file or a calibration file (None: the defaults).

    A calibration file (`inhand calibrate ...`) is JSON with `"kind": "inhand-calibration"`,
    a `"version"`, the fitted simulator parameters under `"params"` (this file's nesting) and
    the fits' details beside them; only `"params"` is applied."""
    if path is None:
        return SimParams()
    path = Path(path)
    data = read_json_file(path, "parameter file")
    if isinstance(data, dict) and data.get("kind") == CALIBRATION_KIND:
        if data.get("version") != CALIBRATION_VERSION:
            raise ParameterError(
                f"{path}: calibration file version {data.get('version')!r} is not supported "
                f"(expected {CALIBRATION_VERSION})"
            )
        data = data.get("params", {})
    try:
        return params_from_dict(data)
    except ParameterError as e:
        raise ParameterError(f"{path}: {e}") from None


def save_params(params: SimParams, path: str | Path) -> None:
    Path(path).write_text(json.dumps(params_to_dict(params), indent=2) + "\n")
