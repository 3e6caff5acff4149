"""The taxel refit's residual and normal equations, fused frame by frame (compiled).

`calibration.taxel_model.press_voltage` simulates a whole recording stage by stage: gains, the
crosstalk mix, creep and play, the curve, the dead zone, the saturation, each over [T, K]
arrays. A minute at 100 Hz on 128 taxels is 6 MB an array, and the refit's Levenberg-Marquardt
then gathers its residual rows from them and builds its normal equations from a Jacobian of
(rows x entries): at 4 x 60 s the working set left the 32 MB cache and the cost per simulated
frame rose 19% from 15 to 60 s presses (`inhand bench gap-cost`).

Here the same model runs one frame at a time on K floats that stay in the first-level cache,
and each frame's counted rows are written (`residual_rows`) or their products accumulated
straight into J^T J and J^T r (`accumulate_normal`: every perturbed model of the finite
differences runs side by side, each with its own creep and play state), so nothing the length
of a recording is built but the residual itself. The arithmetic is `press_voltage`'s, in its
order (the tests hold the two within 1e-12 V; the crosstalk's neighbour mean is summed over
the 2-4 neighbours instead of a dense [K, K] product, so the last bits may differ).

A model is packed per recording as `SCALARS` (`pack_model`) and per-taxel gains [K].
"""

from __future__ import annotations

import numba
import numpy as np

from calibration.taxel_model import TaxelModel

SCALARS = ("a", "b", "c", "chi", "creep", "alpha", "hysteresis", "threshold", "v_sat", "dynamic")
"""A packed model's entries: the curve (a N, b 1/V, c N), crosstalk share, creep share and its
lag's per-frame weight alpha = 1 - exp(-dt / creep time), play half-width (N), the dead zone's
threshold c + delta (N; -inf without a dead zone), the saturation (V), and 1.0 where creep or
play acts."""
_A, _B, _C, _CHI, _CREEP, _ALPHA, _H, _THRESH, _VSAT, _DYN = range(len(SCALARS))


def pack_model(
    model: TaxelModel, rate_hz: float, v_max: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """(scalars [len(SCALARS)], gains [k]) of `model` for a recording sampled at `rate_hz`."""
    e = model.effects
    creep, hysteresis = e.get("taxel_creep", 0.0), e.get("taxel_hysteresis", 0.0)
    delta = e.get("taxel_dead_zone", 0.0)
    dt = 1.0 / rate_hz
    s = np.zeros(len(SCALARS))
    s[_A], s[_B], s[_C] = model.a, model.b, model.c
    s[_CHI] = e.get("taxel_crosstalk", 0.0)
    s[_CREEP] = creep
    s[_ALPHA] = 1.0 - np.exp(-dt / model.creep_time)
    s[_H] = hysteresis
    s[_THRESH] = model.c + delta if delta else -np.inf
    s[_VSAT] = e.get("taxel_saturation", v_max)
    s[_DYN] = 1.0 if (creep > 0.0 or hysteresis > 0.0) else 0.0
    gains = np.ones(k) if model.gains is None else np.asarray(model.gains, dtype=np.float64)
    return s, gains


def neighbour_lists(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """([K, 4] int, [K] int): each taxel's 4-neighbours on the rows x cols grid (row-major;
    unused slots -1) and their number, in `writing_rl.sim.tactile.neighbour_matrix`'s order."""
    k = rows * cols
    idx = np.full((k, 4), -1, dtype=np.int64)
    n = np.zeros(k, dtype=np.int64)
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                if 0 <= r + dr < rows and 0 <= c + dc < cols:
                    idx[i, n[i]] = (r + dr) * cols + c + dc
                    n[i] += 1
    return idx, n


@numba.njit(cache=True, inline="always")
def _frame(force, t, s, gains, nb, nbn, scratch, mixed, lagged, play, out):
    """Model `s` on frame t of force [T, K]: voltages into out [K] (scratch, mixed [K]: the
    gained and the mixed forces; lagged, play [K]: creep's and play's state, advanced). The
    stages are separate loops over the taxels, each with its scalars in locals, so that they
    vectorize."""
    k = force.shape[1]
    chi, creep, alpha, h = s[_CHI], s[_CREEP], s[_ALPHA], s[_H]
    a, b, c, thresh, v_sat = s[_A], s[_B], s[_C], s[_THRESH], s[_VSAT]
    for j in range(k):
        scratch[j] = force[t, j] * gains[j]
    f = scratch
    if chi != 0.0:
        for j in range(k):
            m = 0.0
            w = 1.0 / nbn[j]
            for q in range(nbn[j]):
                m += scratch[nb[j, q]] * w
            mixed[j] = (1.0 - chi) * scratch[j] + chi * m
        f = mixed
    if s[_DYN] != 0.0:
        if t > 0:
            for j in range(k):
                lagged[j] = lagged[j] + alpha * (f[j] - lagged[j])
                y = (1.0 - creep) * f[j] + creep * lagged[j]
                play[j] = min(max(play[j], y - h), y + h)
        else:
            for j in range(k):
                lagged[j] = f[j]
                play[j] = (1.0 - creep) * f[j] + creep * lagged[j]
        f = play
    for j in range(k):
        y = max(f[j] - c, 0.0) / a
        v = y / ((y + 1.0) * b)
        v = v if f[j] > thresh else 0.0
        out[j] = min(v, v_sat)


@numba.njit(cache=True)
def residual_rows(force, s, gains, nb, nbn, row_ptr, row_col, measured, out):
    """out[j] = the model's voltage at row j's (frame, taxel) minus measured[j] (V), rows
    time-major: frame t's are row_ptr[t]:row_ptr[t + 1], taxel row_col[j] of force [T, K]."""
    k = force.shape[1]
    scratch, mixed, v = np.empty(k), np.empty(k), np.empty(k)
    lagged, play = np.empty(k), np.empty(k)
    for t in range(force.shape[0]):
        if row_ptr[t + 1] == row_ptr[t] and s[_DYN] == 0.0:
            continue  # a frame without rows and no state to carry
        _frame(force, t, s, gains, nb, nbn, scratch, mixed, lagged, play, v)
        for j in range(row_ptr[t], row_ptr[t + 1]):
            out[j] = v[row_col[j]] - measured[j]


@numba.njit(cache=True)
def accumulate_normal(
    force, ss, gains, nb, nbn, row_ptr, row_col, row_tax, row_loaded, measured, r,
    column, step, jtj, jtr, gain_diag, gain_jtr, gain_cross,
):  # fmt: skip
    """Adds one recording's finite-difference normal equations. Model p (ss [P, S], gains
    [P, K]) is the fit's parameters with entry column[p] moved by step[p] (column -1: every
    log gain moved by step[p]); its Jacobian column on row j is ((v_p - measured) - r) / step,
    r the residual at the parameters [rows]. Global columns add to jtj [G, G] and jtr [G];
    the gain model's column d (0 on rows whose own taxel is unloaded) adds d^2 and d r to its
    row's usable taxel row_tax[j] (gain_diag, gain_jtr [K']) and d_i d to gain_cross [G, K']."""
    p_n, k = ss.shape[0], force.shape[1]
    scratch, mixed = np.empty(k), np.empty(k)
    v = np.empty((p_n, k))
    lagged, play = np.empty((p_n, k)), np.empty((p_n, k))
    d = np.zeros(p_n)
    for t in range(force.shape[0]):
        rows = row_ptr[t + 1] > row_ptr[t]
        for p in range(p_n):
            if rows or ss[p, _DYN] != 0.0:  # a model with state runs every frame
                _frame(force, t, ss[p], gains[p], nb, nbn, scratch, mixed, lagged[p], play[p], v[p])
        for j in range(row_ptr[t], row_ptr[t + 1]):
            c = row_col[j]
            rj = r[j]
            for p in range(p_n):
                d[p] = ((v[p, c] - measured[j]) - rj) / step[p]
            for p in range(p_n):
                i = column[p]
                if i < 0:
                    continue
                jtr[i] += d[p] * rj
                for q in range(p_n):
                    if column[q] >= 0:
                        jtj[i, column[q]] += d[p] * d[q]
            for p in range(p_n):
                if column[p] >= 0 or not row_loaded[j]:
                    continue
                g = row_tax[j]
                gain_diag[g] += d[p] * d[p]
                gain_jtr[g] += d[p] * rj
                for q in range(p_n):
                    if column[q] >= 0:
                        gain_cross[column[q], g] += d[q] * d[p]
