"""Taxel press recordings with effects from outside the effect library, computed by another
route than the library's own code: the gap workflow must not call them a clean fit.

`record_outside_press` takes the gap protocol's excitation (`calibration.record_sim.
press_profile`: the platform forces, which are the experiment, not the model) and computes the
voltages here, frame by frame, without `calibration.taxel_model` or `writing_rl.sim.tactile`:
the paper's curve F = a b v / (1 - b v) + c inverted in closed form, one shared curve, then an
effect the library has no hook for:

- `rate_term`: the voltage of a loaded taxel rises by `value` x dF/dt (V per N/s; the force's
  rate by a backward difference): a piezoresistive element answering the rate of loading,
  reading high while loading and low while unloading (the library's hysteresis reads the
  other way round, and its creep lags instead of leading);
- `smooth_hysteresis`: the force read is F - `value` z with a Duhem state z that moves towards
  sign(dF/dt) at a rate set by the force travelled, dz = (|dF| / `SMOOTH_TRAVEL_N`)
  (sign(dF) - z): a hysteresis loop with rounded corners, where the library's play operator
  has sharp ones, so the library mimics part of it;
- `voltage_crosstalk`: each taxel's voltage gains `value` x the mean voltage of its
  4-neighbours (coupling between the taxels' lines, after the curve): under a point indenter
  (`press_profile`'s `point` pattern) the pressed taxel reads as without it and its unloaded
  neighbours read `value` / 4 of its voltage (inside the grid; / 3, / 2 at its edges). The
  library's crosstalk mixes forces before the curve (the pressed taxel reads less, a
  neighbour reads only above the curve's c), so it can mimic the full presses' rise and not
  the neighbours.

The measurement is drawn here too (Gaussian voltage noise, white or AR(1), 0.5 mV rounding,
0 V where no force is read).
"""

from __future__ import annotations

import math

import numpy as np

from calibration.errors import CalibrationError
from calibration.record_sim import press_profile
from calibration.recordings import TactilePress
from writing_rl.sim.params import SimParams

OUTSIDE_TAXEL_EFFECTS = {
    "rate_term": "a loaded taxel's voltage rises by value x dF/dt (V per N/s)",
    "smooth_hysteresis": "a Duhem hysteresis of half-height value (N) with rounded corners",
    "voltage_crosstalk": "a taxel's voltage gains value x its 4-neighbours' mean voltage",
}
SMOOTH_TRAVEL_N = 0.1
"""N: the force travel over which `smooth_hysteresis`'s state covers 1 - 1/e of its way."""


def _voltage(force: np.ndarray, a: float, b: float, c: float, v_max: float) -> np.ndarray:
    """The curve solved for v: F - c = a b v / (1 - b v) gives v = (F - c) / (b (a + F - c));
    0 V at or below c, at most v_max."""
    excess = np.maximum(force - c, 0.0)
    return np.minimum(excess / (b * (a + excess)), v_max)


def _neighbour_mean(v: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """[T, rows * cols]: each taxel's mean over its 4-neighbours on the grid (row-major),
    fewer at the edges."""
    grid = v.reshape(len(v), rows, cols)
    total = np.zeros_like(grid)
    count = np.zeros((rows, cols))
    total[:, 1:] += grid[:, :-1]
    total[:, :-1] += grid[:, 1:]
    total[:, :, 1:] += grid[:, :, :-1]
    total[:, :, :-1] += grid[:, :, 1:]
    count[1:] += 1
    count[:-1] += 1
    count[:, 1:] += 1
    count[:, :-1] += 1
    return (total / count).reshape(len(v), rows * cols)


def _duhem(force: np.ndarray, half: float) -> np.ndarray:
    """The force read [T, K] through `smooth_hysteresis` of half-height `half` (N)."""
    z = np.zeros(force.shape[1])
    out = np.empty_like(force)
    out[0] = force[0]
    for k in range(1, len(force)):
        step = force[k] - force[k - 1]
        z = z + (np.abs(step) / SMOOTH_TRAVEL_N) * (np.sign(step) - z)
        z = np.clip(z, -1.0, 1.0)
        out[k] = force[k] - half * z
    return out


def record_outside_press(
    params: SimParams,
    effect: str,
    value: float,
    seed: int = 0,
    presses: int = 4,
    hold_s: float = 1.0,
    rate_hz: float = 50.0,
    max_force: float = 0.6,
    noise_std: float = 0.002,
    ar1: float = 0.0,
    finger: str = "f1",
    pattern: str = "gap",
) -> TactilePress:
    """A press recording of fingertip `finger` with the curve of `params.tactile` and the
    outside `effect` at `value`, under the gap protocol's presses (`press_profile`'s `gap`
    pattern, or `point`: `presses` presses with `hold_s` holds, the duration the protocol gives
    them)."""
    if effect not in OUTSIDE_TAXEL_EFFECTS:
        raise CalibrationError(
            f"unknown outside taxel effect {effect!r}: expected one of "
            f"{sorted(OUTSIDE_TAXEL_EFFECTS)}"
        )
    if not (math.isfinite(value) and value >= 0):
        raise CalibrationError(f"outside taxel effect {effect}={value}: expected a value >= 0")
    tp = params.tactile
    t = np.arange(int(round(presses * (hold_s + 1.2) * rate_hz)) + 1) / rate_hz
    force = press_profile(pattern, t, max_force, presses, tp.rows, tp.cols, hold_s)
    read = _duhem(force, value) if effect == "smooth_hysteresis" else force
    clean = _voltage(read, tp.curve_a, tp.curve_b, tp.curve_c, tp.v_max)
    if effect == "rate_term":
        rate = np.vstack([np.zeros((1, force.shape[1])), np.diff(force, axis=0) * rate_hz])
        clean = np.where(clean > 0, np.clip(clean + value * rate, 0.0, tp.v_max), 0.0)
    if effect == "voltage_crosstalk":
        clean = np.minimum(clean + value * _neighbour_mean(clean, tp.rows, tp.cols), tp.v_max)
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(clean.shape)
    for k in range(1, len(noise)) if ar1 > 0 else ():
        noise[k] = ar1 * noise[k - 1] + math.sqrt(1.0 - ar1 * ar1) * noise[k]
    v = np.where(clean > 0, np.clip(clean + noise_std * noise, 0.0, tp.v_max), 0.0)
    v = np.round(v / 0.0005) * 0.0005
    meta = {
        "source": "calibration.gap.outside_taxels",
        "outside_effect": {effect: value},
        "noise_std": noise_std,
        "quantization": 0.0005,
        "ar1": ar1,
        "pattern": pattern,
        "dead": [],
        "stuck": [],
    }
    return TactilePress(t, force, v, rate_hz, finger, meta)
