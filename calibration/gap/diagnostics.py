"""The gap workflow's residual diagnostics, before and after the named effects: statistics that
point to an effect (each library entry's `detectors`), reported, never gated on.

Joints (`joint_diagnostics`): bias, whiteness (lag-1 autocorrelation, Ljung-Box Q), the
command-velocity -> residual cross-correlation (its peak lag), the residual conditioned on the
sign of the joint velocity, on the posture and on the size of the tracking error (amplitude),
its share of power below 5 Hz (spectrum), and its step across reversals and first moves,
signed by the new direction (a breakaway). Taxels (`taxel_diagnostics`): bias, lag-1
autocorrelation, the residual while loading minus while unloading (hysteresis, creep), its
trend during holds (creep), the spread of the per-taxel residual-vs-force slopes (gain
spread), its correlation with the neighbours' load minus the taxel's own (crosstalk), its mean
at high voltage (saturation) and at light load (a dead zone).
"""

from __future__ import annotations

import math

import numpy as np

from calibration.gap.selection import lag1
from calibration.gap.structure import independent_floor
from calibration.gap.taxel_refit import PressData
from calibration.recordings import JointResponse
from writing_rl.sim.params import SimParams


def joint_diagnostics(recs: list[JointResponse], sims: list[np.ndarray]) -> dict[str, float]:
    """Residual statistics pooled over recordings and joints (sims: [T, 8] per recording)."""
    res = [(s - r.q)[1:] for r, s in zip(recs, sims, strict=True)]
    vel = [np.gradient(r.q_cmd, axis=0)[1:] for r in recs]
    r_all = np.concatenate(res)
    flat = r_all - r_all.mean(0)
    rho1 = float((flat[1:] * flat[:-1]).sum() / max((flat**2).sum(), 1e-30))
    n = len(flat)
    acf = [float((flat[k:] * flat[:-k]).sum() / max((flat**2).sum(), 1e-30)) for k in range(1, 11)]
    q_lb = float(n * (n + 2) * sum(a**2 / (n - k) for k, a in enumerate(acf, start=1)))
    lags = list(range(-10, 11))
    xc = []
    v_all = np.concatenate(vel)
    for k in lags:
        a = v_all[max(0, -k) : len(v_all) - max(0, k)]
        b = r_all[max(0, k) : len(r_all) - max(0, -k)]
        xc.append(float(np.mean([np.corrcoef(a[:, j], b[:, j])[0, 1] for j in range(8)])))
    moving = np.abs(v_all) > 1e-4
    pos = r_all[moving & (v_all > 0)].mean() if (moving & (v_all > 0)).any() else 0.0
    neg = r_all[moving & (v_all < 0)].mean() if (moving & (v_all < 0)).any() else 0.0
    return {
        "rmse_rad": float(np.sqrt((r_all**2).mean())),
        "bias_rad": float(r_all.mean()),
        "lag1_autocorrelation": rho1,
        "ljung_box_q10": q_lb,
        "xcorr_peak_lag": int(lags[int(np.argmax(np.abs(xc)))]),
        "xcorr_peak": float(xc[int(np.argmax(np.abs(xc)))]),
        "sign_velocity_difference_rad": float(pos - neg),
        **_maps(recs, sims, r_all, flat),
        "breakaway_residual_rad": _breakaway(recs, res, vel),
        # white noise only: first differences of coloured noise see a fraction of it
        "noise_floor_first_difference_rad": float(
            np.sqrt(np.mean(np.diff(r_all, axis=0) ** 2) / 2)
        ),
    }


SLOW_COMMAND_RAD_S = 0.03
"""rad/s: a command moving slower than this (and faster than 1e-3 rad/s: not holding) is slow
motion, where a joint with static friction sticks and slips (`slow_motion_seconds`)."""


def slow_motion_seconds(recs: list[JointResponse]) -> float:
    """s: the longest stretch, over the recordings and their joints, in which one joint's command
    moves at a speed in (1e-3, `SLOW_COMMAND_RAD_S`] rad/s; 0 with none. The protocol's fast
    recordings give 0.01 s or less (a sine's or chirp's turning points), `record-sim`'s `slow`
    triangle its whole half period (2 s)."""
    best = 0.0
    for r in recs:
        speed = np.abs(np.gradient(r.q_cmd, axis=0)) * r.rate_hz
        slow = (speed > 1e-3) & (speed <= SLOW_COMMAND_RAD_S)
        for j in range(slow.shape[1]):
            edges = np.diff(np.concatenate([[0], slow[:, j].astype(np.int8), [0]]))
            runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
            if len(runs):
                best = max(best, float(runs.max()) / r.rate_hz)
    return best


BREAKAWAY_WINDOW_S = 0.2
"""s: the windows before and after a command reversal or a start from rest that `_breakaway`
compares."""


def _breakaway(recs: list[JointResponse], res: list[np.ndarray], vel: list[np.ndarray]) -> float:
    """The residual's step (rad) across each reversal of a joint's command and its first move
    (a move after a hold in the same direction is not counted): its mean over the
    `BREAKAWAY_WINDOW_S` after, less its mean over the one before, signed by the new direction
    (positive: the joint set off later than the model, as a stuck joint waiting for its
    breakaway torque does); 0 with no events. `vel`: each recording's command velocity."""
    steps = []
    for r, e, v in zip(recs, res, vel, strict=True):
        w = max(int(BREAKAWAY_WINDOW_S * r.rate_hz), 1)
        sign = np.where(np.abs(v) > 1e-6, np.sign(v), 0.0)
        for j in range(sign.shape[1]):
            last = 0.0
            for k in np.flatnonzero(sign[:, j]):
                if sign[k, j] != last:  # a reversal, or the first move after rest
                    before = e[max(k - w, 0) : k, j]
                    step = e[k : k + w, j].mean() - (before.mean() if len(before) else 0.0)
                    steps.append(sign[k, j] * step)
                last = sign[k, j]
    return float(np.mean(steps)) if steps else 0.0


def _maps(recs, sims, r_all: np.ndarray, flat: np.ndarray) -> dict[str, float]:
    """The conditional maps and the spectrum: the residual's correlation with the posture
    (the simulated angle's excursion: a load or a bias varies with it), the correlation of
    its size with the size of the tracking error (an amplitude dependence: a torque limit,
    backlash), and the share of its power below 5 Hz (white noise: 5 / 125 = 4% at 250 Hz)."""
    rate = recs[0].rate_hz
    posture = np.concatenate([(s - s.mean(0))[1:] for s in sims])
    track = np.concatenate([np.abs(r.q_cmd[:-1] - s[1:]) for r, s in zip(recs, sims, strict=True)])

    def corr(a: np.ndarray, b: np.ndarray) -> float:
        a, b = a - a.mean(), b - b.mean()
        return float((a * b).sum() / max(math.sqrt(float((a * a).sum() * (b * b).sum())), 1e-30))

    power = np.abs(np.fft.rfft(flat, axis=0)) ** 2
    freq = np.fft.rfftfreq(len(flat), 1.0 / rate)
    return {
        "posture_correlation": corr(r_all.ravel(), posture.ravel()),
        "amplitude_dependence": corr(np.abs(r_all).ravel(), track.ravel()),
        "low_frequency_power_share": float(power[freq < 5.0].sum() / max(power.sum(), 1e-30)),
    }


def taxel_diagnostics(data: PressData, voltages: list[np.ndarray], params: SimParams) -> dict:
    """Residual statistics pooled over the recordings' counted samples (`PressData.rows`: the
    loaded ones and their lit neighbours; see the module doc; V): the RMSE, bias and the
    neighbour correlation on all of them, what is binned by force or load (hysteresis, creep,
    the slopes, saturation, light load) on the loaded ones, and the independent floor on the
    loaded ones (a noise estimate: a lit neighbour's misfit is not noise)."""
    from writing_rl.sim.tactile import neighbour_matrix

    t = params.tactile
    nb = neighbour_matrix(t.rows, t.cols)
    rs, dfs, fs, vs, holds, nbd, tax, los = [], [], [], [], [], [], [], []
    for r, v, m, lo in zip(data.recs, voltages, data.rows, data.loaded, strict=True):
        res = (v - r.voltage)[:, data.use]
        f = r.force[:, data.use]
        df = np.gradient(r.force, axis=0)[:, data.use]
        # time since the load last changed (s), per taxel
        steady = np.abs(np.gradient(r.force, axis=0)) < 1e-9
        since = np.zeros_like(r.force)
        for k in range(1, len(r.force)):
            since[k] = np.where(steady[k], since[k - 1] + 1.0 / r.rate_hz, 0.0)
        rs.append(res[m])
        dfs.append(df[m])
        fs.append(f[m])
        vs.append(r.voltage[:, data.use][m])
        holds.append(since[:, data.use][m])
        nbd.append(((r.force @ nb.T) - r.force)[:, data.use][m])
        tax.append(np.nonzero(m)[1])
        los.append(lo[m])
    flat = np.concatenate(rs)
    nbdiff_all = np.concatenate(nbd)
    rs, dfs, fs, vs, holds, tax = ([x[lo] for x, lo in zip(a, los, strict=True)]
                                   for a in (rs, dfs, fs, vs, holds, tax))  # fmt: skip
    r, df, f, v = (np.concatenate(a) for a in (rs, dfs, fs, vs))
    hold, tax = np.concatenate(holds), np.concatenate(tax)
    rho1 = lag1([(vv - rr.voltage)[:, data.use] for rr, vv in zip(data.recs, voltages,
                                                                    strict=True)])  # fmt: skip
    loading, unloading = df > 1e-9, df < -1e-9
    in_hold = (hold > 0.2) & (f > 0)
    slopes = []
    for k in range(int(data.use.sum())):
        sel = tax == k
        if sel.sum() > 3 and np.ptp(f[sel]) > 0:
            slopes.append(np.polyfit(f[sel], r[sel], 1)[0])
    hi_v = v >= np.quantile(v, 0.9) if len(v) else np.zeros(0, bool)
    light = f < params.tactile.curve_c + 0.05
    return {
        "rmse_V": float(np.sqrt(np.mean(flat**2))),
        "bias_V": float(flat.mean()),
        "lag1_autocorrelation": rho1,
        "load_minus_unload_V": _mean(r[loading]) - _mean(r[unloading]),
        "hold_trend_V_per_s": float(np.polyfit(hold[in_hold], r[in_hold], 1)[0])
        if in_hold.sum() > 3
        else 0.0,
        "taxel_slope_spread_V_per_N": float(np.std(slopes)) if slopes else 0.0,
        "neighbour_correlation": _corr(flat, nbdiff_all),
        "high_voltage_residual_V": _mean(r[hi_v]),
        "light_load_residual_V": _mean(r[light]),
        "noise_floor_V": independent_floor(
            [(vv - rr.voltage)[:, data.use] for rr, vv in zip(data.recs, voltages, strict=True)],
            data.loaded,
        ),
    }


def _mean(a: np.ndarray) -> float:
    return float(a.mean()) if a.size else 0.0


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    sel = np.abs(b) > 1e-9
    if sel.sum() < 3 or np.std(a[sel]) == 0:
        return 0.0
    return float(np.corrcoef(a[sel], b[sel])[0, 1])
