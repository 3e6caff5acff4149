"""`inhand record-sim`: recordings from the simulator, in the real hand's formats, with a
measurement model, so every fit is tested against known answers.

- `joint_response`: the eight finger joints follow a 250 Hz excitation around the open hand
  (step, triangle, sine, chirp, staircase, mixed, slow; each joint phase-shifted), measured
  with Gaussian noise, encoder quantization and dropouts (a dropped sample repeats the last one).
- `tactile_press`: a calibration platform loads one fingertip with a known force profile
  (`even`: ramps up and down to `max_force`; `gap`: presses with holds, every other one on a
  patch); each taxel's voltage follows its own curve F = a b v / (1 - b v) + c (per-taxel
  spread around the configured curve), its dead zone (forces at or below c read 0 V) and
  saturation, plus any hidden taxel effects (`calibration.taxel_model`), noise (white or
  coloured) and quantization; chosen taxels can be dead (always 0 V) or stuck.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.effects import (
    effective_command,
    load_library,
    measurement_bias,
    model_hooks,
    subsystem_of,
)
from calibration.errors import CalibrationError
from calibration.joint_sim import JointReplay
from calibration.recordings import FINGERS, TAXELS, JointResponse, TactilePress
from writing_rl.errors import SimulationInstabilityError
from writing_rl.sim.params import FINGER_JOINTS, SimParams
from writing_rl.sim.simulator import open_hand_q

SIGNALS = ("step", "triangle", "sine", "chirp", "staircase", "mixed", "slow")
SLOW_SCALE, SLOW_PERIODS = 0.1, 4.0
"""`slow`: a triangle of a tenth of the amplitude at four times the period (at the default
0.15 rad and 1 s: 0.015 rad/s, where the servo's damping costs 0.04 N m and a joint with static
friction sticks and slips: the experiment that tells stiction from Coulomb friction)."""
STAIRCASE_LEVELS = (0.04, 0.12, 0.35, 1.0)
"""The staircase's amplitudes (share of `amplitude`), one per quarter period, signs alternating:
steps of every size, so a torque limit shows as an amplitude dependence the gains cannot mimic."""


def _check_effects(effects: dict, subsystem: str, library: dict) -> None:
    """Every effect named must exist (in the library or outside it), act on `subsystem`, and
    have a finite value within its parameter's bounds (the library's lo, hi)."""
    for name, value in effects.items():
        sub = subsystem_of(name, library)  # LibraryError for an unknown name
        if sub != subsystem:
            raise CalibrationError(f"effect {name!r} acts on the {sub}, not on the {subsystem}")
        numeric = isinstance(value, int | float) and not isinstance(value, bool)
        if not numeric or not math.isfinite(value):
            raise CalibrationError(f"effect {name}={value!r}: expected a finite number")
        if name in library:
            p = library[name].param
            if not p.lo <= value <= p.hi:
                raise CalibrationError(
                    f"effect {name}={value!r} is out of range: its {p.name} is allowed "
                    f"[{p.lo}, {p.hi}] {p.unit}".rstrip()
                )


def _check_ar1(ar1: float) -> None:
    """AR(1) noise needs a coefficient in [0, 1): 1 never decorrelates (its innovation's
    scale sqrt(1 - ar1^2) is 0), above 1 it diverges."""
    if isinstance(ar1, bool) or not isinstance(ar1, int | float) or not 0 <= ar1 < 1:
        raise CalibrationError(f"ar1 = {ar1!r}: the AR(1) coefficient is allowed [0, 1)")


def excitation(signal: str, t: np.ndarray, period: float = 1.0) -> np.ndarray:
    """A unit excitation in [-1, 1] at times t [T] (s)."""
    phase = t / period
    if signal == "step":
        return np.where((phase % 1.0) < 0.5, 1.0, -1.0)
    if signal == "triangle":
        return 4.0 * np.abs((phase - 0.25) % 1.0 - 0.5) - 1.0
    if signal == "sine":
        return np.sin(2 * math.pi * phase)
    if signal == "staircase":
        k = np.floor(4.0 * phase).astype(int)
        levels = np.asarray(STAIRCASE_LEVELS)[k % len(STAIRCASE_LEVELS)]
        return np.where(k % 2 == 0, 1.0, -1.0) * levels
    if signal == "mixed":  # a step period, then a sine period, alternating
        step, sine = excitation("step", t, period), excitation("sine", t, period)
        return np.where((phase % 2.0) < 1.0, step, sine)
    if signal == "slow":
        return SLOW_SCALE * excitation("triangle", t, SLOW_PERIODS * period)
    if signal == "chirp":  # 0.5 Hz to 5 Hz over the recording
        f0, f1, dur = 0.5, 5.0, max(float(t[-1]), 1e-9)
        return np.sin(2 * math.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / dur))
    raise CalibrationError(f"unknown signal {signal!r}: expected one of {SIGNALS}")


def joint_commands(
    params: SimParams, signal: str, duration: float, amplitude: float, offset: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t [T] s, the open hand q_open [8] rad, commands q_cmd [T, 8] rad) of a joint-response
    recording: `signal` (amplitude in rad) around the open hand at the control rate, each
    joint 0.11 s later in the excitation than the one before (joints not in lockstep),
    starting `offset` s into its period."""
    rate = params.physics.control_hz
    t = np.arange(int(round(duration * rate)) + 1) / rate
    q_open = open_hand_q(params, 0.25)
    phase = np.arange(8) * 0.11
    q_cmd = q_open + amplitude * np.stack(
        [excitation(signal, t + p + offset) for p in phase], axis=1
    )
    return t, q_open, q_cmd


def record_joint_response(
    params: SimParams,
    signal: str = "step",
    duration: float = 4.0,
    amplitude: float = 0.15,
    noise_std: float = 0.002,
    quantization: float = 0.001,
    dropout: float = 0.01,
    seed: int = 0,
    effects: dict[str, float] | None = None,
    ar1: float = 0.0,
    offset: float = 0.0,
) -> JointResponse:
    """The fingers' response to `signal` (amplitude in rad) with the gains in `params`, plus
    hidden `effects` (library names, or `calibration.effects.OUT_OF_LIBRARY`, with values) and
    measurement noise coloured as AR(1) with coefficient `ar1` (0: white). The excitation
    starts `offset` s into its period (another trial of the same kind)."""
    rate = params.physics.control_hz
    t, q_open, q_cmd = joint_commands(params, signal, duration, amplitude, offset)
    effects = effects or {}
    library = load_library()
    _check_effects(effects, "joints", library)
    _check_ar1(ar1)
    replay = JointReplay(params, 1)
    driven = effective_command(q_cmd, effects, library, rate)
    q, unstable = replay.replay(
        driven,
        q_open,
        np.asarray(params.hand.kp),
        np.asarray(params.hand.kd),
        model_hooks(effects, library),
    )
    if unstable.any():
        raise SimulationInstabilityError("the simulation went unstable while recording")
    q = q[0] + measurement_bias(effects, library)
    q = measure(q, noise_std, quantization, dropout, np.random.default_rng(seed), ar1)
    meta = {
        "source": "inhand record-sim",
        "kp": list(params.hand.kp),
        "kd": list(params.hand.kd),
        "noise_std": noise_std,
        "quantization": quantization,
        "dropout": dropout,
        "amplitude": amplitude,
        "ar1": ar1,
        "offset": offset,
        "effects": effects,
    }
    return JointResponse(t, q_cmd, q, FINGER_JOINTS, float(rate), signal, meta)


def measure(
    q: np.ndarray,
    noise_std: float,
    quantization: float,
    dropout: float,
    rng: np.random.Generator,
    ar1: float = 0.0,
) -> np.ndarray:
    """Noise (white, or AR(1) coloured with the same variance), quantization, and dropouts
    (zero-order hold) on a [T, J] signal."""
    white = rng.standard_normal(q.shape)
    if ar1 > 0:
        coloured = np.empty_like(white)
        coloured[0] = white[0]
        for k in range(1, len(white)):
            coloured[k] = ar1 * coloured[k - 1] + math.sqrt(1 - ar1**2) * white[k]
        white = coloured
    out = q + noise_std * white
    if quantization > 0:
        out = np.round(out / quantization) * quantization
    drop = rng.random(len(out)) < dropout
    drop[0] = False
    for k in np.flatnonzero(drop):
        out[k] = out[k - 1]
    return out


PATTERNS = ("even", "gap", "point")


def press_profile(
    pattern: str,
    t: np.ndarray,
    max_force: float,
    presses: int,
    rows: int = 8,
    cols: int = 16,
    hold_s: float = 1.0,
) -> np.ndarray:
    """Platform forces [T, rows * cols] (N) at times t [T] (s).

    `even`: `presses` raised-cosine presses of every taxel to `max_force`. `gap` (the gap
    workflow's excitation): presses of rising amplitude (35% to 100% of `max_force`), each a
    0.4 s ramp, a `hold_s` hold (1 s), a 0.4 s release and a 0.4 s rest; every other press
    loads a 2 x 2-block checkerboard patch only (loaded taxels next to unloaded ones). `point`:
    the `gap` presses, every other through a pin array instead of the patch (a point indenter
    under one taxel in every 3 x 3 cell, the cell's other eight unloaded; from one pin press
    to the next the pins move to the cell's next place, a column at a time, the nine places
    in nine pin presses: the protocol's four presses pin two places, 33 of the 128 taxels):
    what a neighbour reads there is crosstalk alone."""
    duration = max(float(t[-1]), 1e-9)
    k = rows * cols
    if pattern == "even":
        profile = max_force * (0.5 - 0.5 * np.cos(2 * math.pi * presses * t / duration))
        return np.repeat(profile[:, None], k, axis=1)
    if pattern not in PATTERNS:
        raise CalibrationError(f"unknown press pattern {pattern!r}: expected one of {PATTERNS}")
    r, c = np.divmod(np.arange(k), cols)
    patch = ((r // 2 + c // 2) % 2 == 0).astype(float)

    def partial(i: int) -> np.ndarray:  # the taxels the i-th press (odd i) loads
        if pattern == "gap":
            return patch
        dr, dc = divmod((i // 2) % 9, 3)
        return (((r - dr) % 3 == 0) & ((c - dc) % 3 == 0)).astype(float)

    released = hold_s + 0.8  # s into a press: ramp 0.4, hold, release 0.4
    period = released + 0.4  # and a 0.4 s rest
    force = np.zeros((len(t), k))
    for i, amp in enumerate(np.linspace(0.35, 1.0, presses) * max_force):
        u = t - i * period
        shape = np.clip(u / 0.4, 0, 1) * np.clip((released - u) / 0.4, 0, 1)
        shape = np.where((u >= 0) & (u < period), shape, 0.0)
        force += amp * shape[:, None] * (partial(i) if i % 2 else np.ones(k))
    return force


def record_tactile_press(
    params: SimParams,
    finger: str = "f1",
    duration: float = 6.0,
    rate_hz: float = 100.0,
    max_force: float = 0.6,
    presses: int = 3,
    curve_spread: float = 0.05,
    noise_std: float = 0.002,
    quantization: float = 0.0005,
    dead: tuple[int, ...] = (),
    stuck: tuple[int, ...] = (),
    seed: int = 0,
    effects: dict[str, float] | None = None,
    ar1: float = 0.0,
    pattern: str = "even",
    sensor_seed: int = 0,
    creep_time: float | None = None,
    hold_s: float = 1.0,
) -> TactilePress:
    """Voltages [T, 128] of one fingertip under a known force profile (N per taxel,
    `press_profile`), through `calibration.taxel_model` with the curve in `params` (per-taxel
    curves spread by `curve_spread`, relative) and hidden taxel `effects` (library names, or
    `taxel_drift` from outside it, with values; `taxel_gain_spread` draws per-taxel gains),
    plus voltage noise, white or AR(1)-coloured with coefficient `ar1`, and quantization;
    chosen taxels can be dead (always 0 V) or stuck (a constant voltage). The per-taxel curves
    and gains belong to the sensor (`sensor_seed`: the same in every recording of it); `seed`
    draws the recording's noise. `creep_time`: creep's time constant (s; default the
    model's, `CREEP_TIME`); `hold_s`: the `gap` pattern's hold."""
    from calibration.taxel_model import CREEP_TIME, TaxelModel, press_voltage

    rng = np.random.default_rng(seed)
    sensor = np.random.default_rng([sensor_seed, sum(map(ord, finger))])
    tp = params.tactile
    effects = dict(effects or {})
    _check_effects(effects, "taxels", load_library())
    _check_ar1(ar1)
    if finger not in FINGERS:
        raise CalibrationError(f"finger {finger!r}: expected one of {FINGERS}")
    t = np.arange(int(round(duration * rate_hz)) + 1) / rate_hz
    force = press_profile(pattern, t, max_force, presses, tp.rows, tp.cols, hold_s)
    a = tp.curve_a * (1 + curve_spread * sensor.standard_normal(TAXELS))
    b = tp.curve_b * (1 + curve_spread * sensor.standard_normal(TAXELS))
    c = tp.curve_c * (1 + curve_spread * sensor.standard_normal(TAXELS))
    sigma = effects.pop("taxel_gain_spread", 0.0)
    gains = 1.0 + sigma * sensor.standard_normal(TAXELS) if sigma else None
    drift = effects.pop("taxel_drift", 0.0)
    creep_time = CREEP_TIME if creep_time is None else float(creep_time)
    model = TaxelModel(a, b, c, effects, gains, creep_time)
    clean = press_voltage(force, rate_hz, model, tp.rows, tp.cols, tp.v_max, drift)
    v = clean + noise_std * _noise(rng, clean.shape, ar1)
    v = np.where(clean > 0, np.clip(v, 0.0, tp.v_max), 0.0)
    if quantization > 0:
        v = np.round(v / quantization) * quantization
    v[:, list(dead)] = 0.0
    for k in stuck:
        v[:, k] = 0.37 * tp.v_max
    meta = {
        "source": "inhand record-sim",
        "curve_a": a.tolist(),
        "curve_b": b.tolist(),
        "curve_c": c.tolist(),
        "dead": list(dead),
        "stuck": list(stuck),
        "noise_std": noise_std,
        "quantization": quantization,
        "ar1": ar1,
        "pattern": pattern,
        **({"creep_time_s": creep_time} if "taxel_creep" in effects else {}),
        "effects": {
            **effects,
            **({"taxel_gain_spread": sigma} if sigma else {}),
            **({"taxel_drift": drift} if drift else {}),
        },  # fmt: skip
        **({"gains": gains.tolist()} if gains is not None else {}),
    }
    return TactilePress(t, force, v, rate_hz, finger, meta)


def _noise(rng: np.random.Generator, shape: tuple, ar1: float) -> np.ndarray:
    """Unit-variance noise [T, ...], white or AR(1) along the first axis."""
    white = rng.standard_normal(shape)
    if ar1 <= 0:
        return white
    out = np.empty_like(white)
    out[0] = white[0]
    for k in range(1, len(white)):
        out[k] = ar1 * out[k - 1] + math.sqrt(1 - ar1**2) * white[k]
    return out
