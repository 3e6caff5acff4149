"""Is there structure left in the residuals? Tests that coloured noise cannot fool, for the
joints and for the taxels, and the noise floors they leave.

The joints:

A missing effect leaves a residual that depends on what the joint was doing: its command, its
motion, its tracking error. Measurement noise, white or coloured, does not. So the test
regresses the residual (simulated minus measured angle) on features of the simulated motion
and the command, pooled over joints and recordings, and asks two things:

- is the fit significant? An F test whose degrees of freedom use the effective sample size of
  the regression's own residual, n_eff = n (1 - rho1) / (1 + rho1) (rho1: its lag-1
  autocorrelation), so AR(1) noise with rho = 0.9 counts ~19x fewer independent samples and
  does not pass for structure;
- does it matter? The share of the residual's mean square the features (and a constant: a
  bias is structure too) explain (R^2).

Structure remains when p < `ALPHA` and R^2 >= `MIN_SHARE`. Unlike a noise floor from first
differences, neither statistic assumes the noise is white.

The taxels: measurement noise is independent from taxel to taxel, white or coloured in time,
while an effect the model lacks moves every loaded taxel the same way. `common_mode_ratio`
compares the mean residual over the loaded taxels with what independent noise would give
(~1); structure remains above `COMMON_MODE_LIMIT`. `independent_floor` is the noise's level
from the same split.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

ALPHA = 0.01
MIN_SHARE = 0.05
FEATURES = (
    "command",
    "response",
    "tracking_error",
    "velocity",
    "velocity_sign",
    "command_velocity",
    "error_lag_20ms",
)
"""Regressors, per joint and control cycle k >= 1 (rad, rad/s or sign): the command q_cmd[k-1]
and the simulated angle q_sim[k] (both relative to the recording's start, not centred: an
error proportional to the excursion is then in their span), their difference, the simulated
velocity and its sign, the command's velocity, and the tracking error 5 cycles (20 ms at
250 Hz) earlier."""


def joint_features(q_cmd: np.ndarray, q_sim: np.ndarray, rate_hz: float) -> np.ndarray:
    """`FEATURES` for one recording: [T - 1, 8, len(FEATURES)] from commands and simulated
    angles [T, 8] (rad; row k of q_sim follows commands 0 .. k-1)."""
    cmd = q_cmd[:-1] - q_cmd[0]
    resp = q_sim[1:] - q_sim[0]
    err = cmd - resp
    vel = np.diff(q_sim, axis=0) * rate_hz
    moving = np.abs(vel) > 1e-3 * max(float(np.abs(vel).max()), 1e-12)
    cmd_vel = np.vstack([np.zeros((1, q_cmd.shape[1])), np.diff(q_cmd[:-1], axis=0)]) * rate_hz
    lagged = np.vstack([np.repeat(err[:1], 5, axis=0), err[:-5]])[: len(err)]
    return np.stack([cmd, resp, err, vel, np.sign(vel) * moving, cmd_vel, lagged], axis=-1)


def residual_structure(
    residuals: list[np.ndarray], features: list[np.ndarray]
) -> dict[str, float | bool]:
    """The test on residuals [T - 1, 8] and their features [T - 1, 8, F], per recording.

    Returns `structure_remains`, `explained_share` (R^2), `p_value`, `f_statistic`,
    `n_eff`, `lag1_autocorrelation` (of the regression's residual) and `noise_rms` [channels]:
    per channel the rms of what the regression leaves, a noise floor that holds for coloured
    noise too (first differences of AR(1) noise with rho = 0.9 see only a third of it)."""
    # pooled per joint: time runs down each joint's column, recordings one after another
    r = np.concatenate(residuals).T.ravel()
    f = np.concatenate(features).transpose(1, 0, 2).reshape(-1, features[0].shape[-1])
    scale = f.std(axis=0)
    f = f[:, scale > 0] / scale[scale > 0]
    k = f.shape[1] + 1  # and an intercept: a bias is structure too
    f = np.hstack([f, np.ones((len(f), 1))])
    coef, *_ = np.linalg.lstsq(f, r, rcond=None)
    fitted = f @ coef
    e = r - fitted
    total = float(r @ r)
    share = float(fitted @ fitted) / max(total, 1e-300)
    rho = float((e[1:] @ e[:-1]) / max(float(e @ e), 1e-300))
    rho = min(max(rho, 0.0), 0.999)
    n = len(r)
    n_eff = max(float(k + 2), n * (1 - rho) / (1 + rho))
    dof = n_eff - k - 1
    f_stat = (share / k) / max((1 - share) / dof, 1e-300)
    p = float(stats.f.sf(f_stat, k, dof)) if math.isfinite(f_stat) else 0.0
    channels = np.sqrt(np.mean(e.reshape(residuals[0].shape[1], -1) ** 2, axis=1))
    return {
        "structure_remains": bool(p < ALPHA and share >= MIN_SHARE),
        "noise_rms": channels.tolist(),
        "explained_share": share,
        "p_value": p,
        "f_statistic": float(f_stat),
        "n_eff": n_eff,
        "lag1_autocorrelation": rho,
    }


COMMON_MODE_LIMIT = 3.0


def common_mode_ratio(residuals: list[np.ndarray], loaded: list[np.ndarray]) -> float:
    """K mean_t(m_t^2) / mean_t(s^2 K / n_t), m_t the mean residual over the n_t loaded taxels
    at time t and s^2 the residual's mean square: ~1 when the taxels' residuals are independent
    (measurement noise, white or coloured in time), >> 1 when they share structure (an effect
    the model lacks moves every loaded taxel the same way)."""
    num, den = 0.0, 0.0
    ms = np.mean(np.concatenate([r[m] for r, m in zip(residuals, loaded, strict=True)]) ** 2)
    for r, m in zip(residuals, loaded, strict=True):
        n_t = m.sum(axis=1)
        rows = n_t > 1
        mean_t = np.where(m, r, 0.0).sum(axis=1)[rows] / n_t[rows]
        num += float(np.sum(mean_t**2))
        den += float(np.sum(ms / n_t[rows]))
    return num / max(den, 1e-300)


def independent_floor(residuals: list[np.ndarray], loaded: list[np.ndarray]) -> float:
    """The measurement noise's level: the RMS of each loaded taxel's residual about the mean
    of the taxels loaded with it, scaled by n / (n - 1). Right for white and coloured noise
    alike; structure the taxels share is not counted."""
    ss, count = 0.0, 0
    for r, m in zip(residuals, loaded, strict=True):
        n_t = m.sum(axis=1)
        rows = n_t > 1
        mean_t = np.where(m, r, 0.0).sum(axis=1)[rows] / n_t[rows]
        dev = np.where(m[rows], r[rows] - mean_t[:, None], 0.0)
        ss += float(np.sum(dev**2 * (n_t[rows] / (n_t[rows] - 1))[:, None]))
        count += int(m[rows].sum())
    return math.sqrt(ss / max(count, 1))
