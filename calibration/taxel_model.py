"""The taxel press model: voltages [T, K] of one fingertip's K taxels under known platform
forces [T, K], with one shared curve and the library's taxel effects. `inhand record-sim
tactile` writes data with it (effects hidden in it) and the gap workflow fits it
(`calibration.gap.taxels`).

Per frame, in this order (the operators are `writing_rl.sim.tactile`'s, so the simulator's signal
model applies a calibrated effect the same way):

    f  = g_k F                        per-taxel gains (taxel_gain_spread; 1 without it)
    f  = (1 - chi) f_k + chi mean_N(k) f    crosstalk between 4-neighbours (taxel_crosstalk)
    f  = creep then play               taxel_creep (share kappa, time constant tau: the
                                       model's `creep_time`, fitted with the share) and
                                       taxel_hysteresis (half-width H, N)
    v  = curve_voltage(f; a, b, c)     the paper's curve, inverted
    v  = 0 where f <= c + delta        a wider dead zone (taxel_dead_zone)
    v  = min(v, v_sat)                 saturation (taxel_saturation; v_max without it)
    v += drift t                       (out of the library: a thermal drift, V/s)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from writing_rl.sim.tactile import (
    creep_play_series,
    crosstalk_mix,
    curve_voltage,
    neighbour_matrix,
)

CREEP_TIME = 1.0  # s: creep's time constant where none was fitted (the simulator's default)
BLOCK_FRAMES = 512
"""Frames per block of `press_voltage`'s frame-wise stages (the curve, the dead zone, the
saturation): 512 x 128 taxels is 0.5 MB, inside the cache; whole 60 s presses (6 MB an
array) cost about 40% more per frame than 15 s ones (`inhand bench gap-cost`)."""


@dataclass
class TaxelModel:
    """A shared curve (a N, b 1/V, c N), named taxel effects (library name -> value), the
    per-taxel gains [K] that `taxel_gain_spread` fits (None: all 1) and creep's time constant
    (s; acts only with `taxel_creep`)."""

    a: float
    b: float
    c: float
    effects: dict[str, float] = field(default_factory=dict)
    gains: np.ndarray | None = None
    creep_time: float = CREEP_TIME


def press_voltage(
    force: np.ndarray,
    rate_hz: float,
    model: TaxelModel,
    rows: int = 8,
    cols: int = 16,
    v_max: float = 3.3,
    drift: float = 0.0,
) -> np.ndarray:
    """Voltages [T, K] (V) from platform forces [T, K] (N) sampled at `rate_hz`."""
    e = model.effects
    f = force if model.gains is None else force * model.gains
    chi = e.get("taxel_crosstalk", 0.0)
    if chi:
        f = crosstalk_mix(f, chi, _neighbours(rows, cols))
    creep, hysteresis = e.get("taxel_creep", 0.0), e.get("taxel_hysteresis", 0.0)
    f = np.asarray(f, dtype=np.float64)  # (a copy only where the forces are not float64)
    if creep > 0.0 or hysteresis > 0.0:
        f = creep_play_series(f, creep, model.creep_time, hysteresis, 1.0 / rate_hz)
    delta = e.get("taxel_dead_zone", 0.0)
    v_sat = e.get("taxel_saturation", v_max)
    v = np.empty(f.shape)
    for s in range(0, len(f), BLOCK_FRAMES):  # the frame-wise stages, a cache-sized block at once
        fb = f[s : s + BLOCK_FRAMES]
        vb = curve_voltage(fb, model.a, model.b, model.c)
        if delta:
            vb = np.where(fb > model.c + delta, vb, 0.0)
        np.minimum(vb, v_sat, out=v[s : s + BLOCK_FRAMES])
    if drift:
        v = v + drift * (np.arange(len(v)) / rate_hz)[:, None]
    return v


_NEIGHBOURS: dict[tuple[int, int], np.ndarray] = {}


def _neighbours(rows: int, cols: int) -> np.ndarray:
    if (rows, cols) not in _NEIGHBOURS:
        _NEIGHBOURS[rows, cols] = neighbour_matrix(rows, cols)
    return _NEIGHBOURS[rows, cols]
