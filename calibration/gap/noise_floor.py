"""The joints' measurement-noise floor from what a model cannot absorb: the recordings' hold
segments.

A floor estimated from the fit's own residual takes in every model error the fit leaves (a
position-dependent torque left the residual 2.6x the true noise, and that was then called the
floor), so the residual could never be judged against it. While a joint's command holds still
and the servo has settled, the true angle is constant or drifts slowly (a friction offset, a
stiction stop, a bias, a gravity sag: each a constant on the hold), so the measured angle's
wiggle about a low-order trend there is the measurement noise alone. `hold_noise_floor` takes
the final model's residual (simulated minus measured, rad) on those frames: per hold segment
(the command constant on that joint, the first `SETTLE_S` skipped, split at the logger's
dropouts), the residual detrended by a line and a settling tail (what is left of a transient
the model tracks imperfectly is smooth), and the noise, white plus AR(1), from the deviations'
lag-0, lag-1 and lag-2 sums by the method of moments:

    E[d' A_k d] = s_ar^2 tr(P A_k P C(rho)) + s_w^2 tr(P A_k P),   k = 0, 1, 2,

P the projection off the trend and tail, C(rho)_ij = rho^|i - j|, A_k the symmetric lag-k
matrix (A_0 = I), summed over segments: for each rho the lag-0 and lag-1 sums give the two
variances, and rho is the one whose variances also match the lag-2 sum (white alone unless
the lag-1 sum says otherwise). Detrending a 60-frame segment of AR(1) noise with rho = 0.9
removes much of its variance; the moments correct for exactly that.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

SETTLE_S = 0.12
"""Seconds of a hold skipped before its frames count (the servo's Kd / Kp is ~80 ms)."""
MIN_SEGMENT = 12
"""Frames a hold segment needs (after the settle, between dropouts) to count."""
MIN_FRAMES = 120
"""Hold frames a joint needs in all for its own floor (else the pooled one stands in)."""
TREND_ORDER = 1
"""The trend removed from each segment: a polynomial in time of this order."""
EXCESS_LIMIT = 1.10
"""The residual RMS over the hold floor above which (with the structure test's p below
`EXCESS_ALPHA`) the model misses something: 10% above the noise is a misfit of 46% of the
noise's own RMS. Measured
(seeds 0-1): in-library effects fitted and the controls 0.95-1.05 (coloured noise the widest);
an asymmetric servo gain that a gravity load mimicked 1.16-1.18, unfitted 1.33-1.35."""
TAIL_S = 0.12
"""The time constant (s) of the settling tail removed beside the trend: what is left of a
transient the model tracks imperfectly decays at about the servo's rate (Kd / Kp ~80 ms) or
slower (0.12 s: a position-dependent torque softens the servo)."""
RHO_MAX = 0.95
"""The largest AR(1) coefficient the moments consider. Beyond it a 60-frame hold holds under
three correlation times and cannot tell coloured noise from a smooth misfit left on the hold:
with 0.98 a position-dependent torque's hold residual read as 1.6x the true noise, with 0.95
1.2-1.3x, while AR(1) noise came back within 0.98-1.10x at rho = 0.9 and 0.87-1.07x at 0.95
(2-4 mrad, five seeds of the protocol's recordings; white noise 0.98-1.00x)."""
EXCESS_ALPHA = 1e-6
"""The structure test's p value with which an excess over the floor counts at once. The floor
is uncertain under coloured noise (0.86x the truth in one AR(1) 0.9 control seed, where the
residual then stood 1.18x above it with p = 0.005 by chance), so without that evidence the
excess counts only where the residual also stands above the floor's own upper bound
(`noise_floor_upper_rad`, `BOOTSTRAP_QUANTILE` of a bootstrap over the hold segments): the
mimicked asymmetric gain had p ~1e-33 under white noise, but p > 1e-6 under AR(1) noise of
0.59 (blind seed 9: residual 1.146x the floor, 1.097x its bound)."""
LAGS = (0, 1, 2)
"""The deviations' lag sums the moments match: variance, lag 1, lag 2."""


def hold_segments(q_cmd: np.ndarray, observed: np.ndarray, rate_hz: float) -> list[list[slice]]:
    """Per joint, the frame ranges [start, stop) where its command has held for `SETTLE_S`
    and still holds (row k of q follows commands 0 .. k-1: frame k is settled when commands
    k - 1 - settle .. k - 1 are equal), cut at frames the fit does not see (`observed` [T]
    False: the first frame, the logger's dropouts) and at least `MIN_SEGMENT` long."""
    settle = max(1, int(round(SETTLE_S * rate_hz)))
    t_len, joints = q_cmd.shape
    same = np.zeros((t_len, joints), dtype=bool)
    same[1:] = q_cmd[1:] == q_cmd[:-1]  # command k equals command k - 1
    out: list[list[slice]] = []
    frames = np.arange(t_len)
    for j in range(joints):
        # run[k]: commands k - run .. k all equal (frames since the last change)
        run = frames - np.maximum.accumulate(np.where(same[:, j], 0, frames))
        good = np.zeros(t_len, dtype=bool)
        good[1:] = run[:-1] >= settle  # frame k follows command k - 1
        good &= observed
        out.append(_runs(good))
    return out


def _runs(mask: np.ndarray) -> list[slice]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    pairs = zip(edges[::2], edges[1::2], strict=True)
    return [slice(a, b) for a, b in pairs if b - a >= MIN_SEGMENT]


@lru_cache(maxsize=512)
def _segment_matrices(length: int, rate_hz: float) -> tuple[np.ndarray, ...]:
    """(P, P A_1 P, P A_2 P) for a segment of `length` frames: P projects off the polynomial
    trend and a settling tail exp(-t / TAIL_S) (t in s at `rate_hz`), A_k is the
    symmetric lag-k matrix (d' A_k d = sum_t d_t d_{t+k})."""
    s = np.linspace(-1.0, 1.0, length)
    tail = np.exp(-(np.arange(length) / rate_hz) / TAIL_S)
    x = np.column_stack([np.vander(s, TREND_ORDER + 1), tail])
    p = np.eye(length) - x @ np.linalg.pinv(x)
    out = [p]
    for lag in LAGS[1:]:
        a = np.zeros((length, length))
        idx = np.arange(length - lag)
        a[idx, idx + lag] = a[idx + lag, idx] = 0.5
        out.append(p @ a @ p)
    return tuple(out)


@lru_cache(maxsize=512)
def _diagonal_sums(length: int, rate_hz: float) -> np.ndarray:
    """[len(LAGS), length]: per lag-k matrix M_k of `_segment_matrices`, the sums of its
    diagonals at offset d (both sides), so that tr(M_k C(rho)) = sum_d rho^d D[k, d]."""
    out = np.zeros((len(LAGS), length))
    for k, m in enumerate(_segment_matrices(length, rate_hz)):
        out[k, 0] = np.trace(m)
        for d in range(1, length):
            out[k, d] = 2.0 * np.trace(m, offset=d)
    return out


def _expected(lengths: dict[int, int], rho: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Per lag k in `LAGS`: the sum over segments (lengths -> count) of tr(P A_k P C(rho)),
    the AR(1) part's expected lag-k sum per unit variance, and of tr(P A_k P), the white
    part's."""
    ar, white = np.zeros(len(LAGS)), np.zeros(len(LAGS))
    for length, count in lengths.items():
        d = _diagonal_sums(length, rate_hz)
        ar += count * (d @ rho ** np.arange(length))
        white += count * d[:, 0]
    return ar, white


def _moments(deviations: list[np.ndarray]) -> tuple[np.ndarray, dict[int, int]]:
    """The deviations' lag-k sums (k in `LAGS`) and their segment lengths (-> count)."""
    sums = np.array([sum(float(d[k:] @ d[: len(d) - k]) for d in deviations) for k in LAGS])
    lengths: dict[int, int] = {}
    for d in deviations:
        lengths[len(d)] = lengths.get(len(d), 0) + 1
    return sums, lengths


def _variances(sums: np.ndarray, lengths: dict[int, int], rho: float, rate_hz: float) -> np.ndarray:
    """(AR(1) variance, white variance) matching the lag-0 and lag-1 sums at `rho`, each >= 0."""
    ar, white = _expected(lengths, rho, rate_hz)
    m = np.array([[ar[0], white[0]], [ar[1], white[1]]])
    v = np.linalg.lstsq(m, sums[:2], rcond=1e-9)[0]  # rho -> 0: the two parts coincide
    if v.min() < 0:  # one part alone: the one that fits lag 0 and lag 1 best
        cands = [np.array([sums[0] / ar[0], 0.0]), np.array([0.0, sums[0] / white[0]])]
        v = min(cands, key=lambda c: float(np.sum((m @ c - sums[:2]) ** 2)))
    return v


def _solve(sums: np.ndarray, lengths: dict[int, int], rate_hz: float) -> tuple[float, np.ndarray]:
    """rho in [0.02, RHO_MAX] (grid, then golden refinement) whose variances also match the lag-2
    sum; returns (rho, (AR(1) variance, white variance))."""

    def miss(rho: float) -> float:
        v = _variances(sums, lengths, rho, rate_hz)
        ar, white = _expected(lengths, rho, rate_hz)
        return abs(float(v @ [ar[2], white[2]]) - sums[2])

    grid = np.linspace(0.02, RHO_MAX, 40)
    best = int(np.argmin([miss(r) for r in grid]))
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(30):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        lo, hi = (lo, b) if miss(a) < miss(b) else (a, hi)
    rho = 0.5 * (lo + hi)
    return rho, _variances(sums, lengths, rho, rate_hz)


def _detrend(r: np.ndarray, rate_hz: float) -> np.ndarray:
    return _segment_matrices(len(r), rate_hz)[0] @ r


def _looks_white(sums: np.ndarray, white_part: np.ndarray, frames: float) -> bool:
    """White unless the lag-1 sum says otherwise (3 standard errors of a white lag-1
    correlation over these frames): with little colour the AR(1) part is unidentified and its
    rho wanders to the bound, where the detrending removes most of it and the moments then
    blow it up. `white_part`: the white part's expected lag sums per unit variance."""
    return bool(sums[1] / sums[0] - white_part[1] / white_part[0] < 3.0 / math.sqrt(frames))


def _pooled_floor(
    sums: np.ndarray, lengths: dict[int, int], rate_hz: float
) -> tuple[float, float, float, float]:
    """(floor RMS, rho, AR(1) variance, white variance) from detrended hold segments' lag sums
    and lengths (`_moments`)."""
    frames = sum(length * count for length, count in lengths.items())
    white_part = _expected(lengths, 0.0, rate_hz)[1]
    if _looks_white(sums, white_part, frames):
        rho, var_ar, var_white = 0.0, 0.0, sums[0] / white_part[0]
    else:
        rho, (var_ar, var_white) = _solve(sums, lengths, rate_hz)
    return math.sqrt(var_ar + var_white), rho, float(var_ar), float(var_white)


BOOTSTRAP_RESAMPLES = 400
BOOTSTRAP_QUANTILE = 0.995
"""The floor's upper bound (`noise_floor_upper_rad`): this quantile of the floor re-estimated
(rho included) on `BOOTSTRAP_RESAMPLES` resamples of the hold segments with replacement (the
segments are the independent units: coloured noise is correlated within a hold, not across
holds). How far the floor itself may be off, so that a residual above it is judged against
its own uncertainty rather than a fixed p value of the motion regression."""


BOOTSTRAP_RHO_MAX = 0.8
"""The largest AR(1) coefficient (the floor's own estimate) at which the bootstrap bound is
trusted. A bootstrap sees the floor's spread, not its bias, and at high rho the moments read
low on the protocol's holds (blind control seed 5, AR(1) 0.9: the floor 0.85x the truth and
its bound 1.01x below the residual of a right model); at 0.55-0.6 the floor came within 1% of
the truth (blind seeds 4, 7, 9)."""


def _bootstrap_upper(pooled: list[np.ndarray], rate_hz: float) -> float:
    """`BOOTSTRAP_QUANTILE` of the pooled floor over segment resamples (a fixed seed: the same
    recordings give the same bound). Each resample re-solves the floor as `_pooled_floor`
    does, with rho taken on a 0.01 grid (no golden refinement): the expected lag sums per
    segment length and grid rho are computed once, so a resample is a few matrix products."""
    rng = np.random.default_rng(0)
    seg_sums = np.array([_moments([d])[0] for d in pooled])  # [S, lags]
    lengths, seg_kind = np.unique([len(d) for d in pooled], return_inverse=True)
    rhos = np.arange(0.02, RHO_MAX + 1e-9, 0.01)
    diag = [_diagonal_sums(int(n), rate_hz) for n in lengths]  # [lags, n] each
    white = np.array([d[:, 0] for d in diag])  # [U, lags]
    # [U, G, lags]: the AR(1) part's expected lag sums per segment length and grid rho
    coloured = np.array([[d @ r ** np.arange(d.shape[1]) for r in rhos] for d in diag])
    n = len(pooled)
    floors = np.empty(BOOTSTRAP_RESAMPLES)
    for b in range(BOOTSTRAP_RESAMPLES):
        idx = rng.integers(0, n, n)
        count = np.bincount(seg_kind[idx], minlength=len(lengths)).astype(float)
        sums = seg_sums[idx].sum(axis=0)
        w = count @ white  # [lags]
        frames = float(count @ lengths)
        if _looks_white(sums, w, frames):
            floors[b] = math.sqrt(sums[0] / w[0])
            continue
        ar = np.einsum("u,ugk->gk", count, coloured)  # [G, lags]
        # (AR(1) variance, white variance) matching lags 0 and 1 at each grid rho (Cramer)
        det = ar[:, 0] * w[1] - ar[:, 1] * w[0]
        v_ar = (sums[0] * w[1] - sums[1] * w[0]) / det
        v_w = (ar[:, 0] * sums[1] - ar[:, 1] * sums[0]) / det
        bad = (v_ar < 0) | (v_w < 0)  # one part alone: the one that fits lags 0 and 1 best
        only_ar, only_w = sums[0] / ar[:, 0], sums[0] / w[0]
        miss_ar = (ar[:, 1] * only_ar - sums[1]) ** 2
        miss_w = (w[1] * only_w - sums[1]) ** 2
        v_ar = np.where(bad, np.where(miss_ar < miss_w, only_ar, 0.0), v_ar)
        v_w = np.where(bad, np.where(miss_ar < miss_w, 0.0, only_w), v_w)
        miss = np.abs(v_ar * ar[:, 2] + v_w * w[2] - sums[2])
        g = int(np.argmin(miss))
        floors[b] = math.sqrt(v_ar[g] + v_w[g])
    return float(np.quantile(floors, BOOTSTRAP_QUANTILE))


def hold_noise_floor(
    residuals: list[np.ndarray], commands: list[np.ndarray], observed: list[np.ndarray],
    rate_hz: float,
) -> dict | None:  # fmt: skip
    """The measurement noise's RMS (rad) from the hold segments, or None where the recordings
    hold too little (fewer than `MIN_FRAMES` hold frames over every joint: a sine or a chirp
    never holds).

    residuals [T, J] (simulated minus measured, rad), commands [T, J] (rad) and observed [T]
    (bool, `joint_refit.observed_frames`), one per recording. Returns `noise_floor_rad` (all
    joints pooled), `per_joint_rad` [J] (a joint with fewer than `MIN_FRAMES` of its own gets
    the pooled value), `ar1` (the noise's lag-1 coefficient, one for all joints), `frames`
    and `segments` (counted), `coloured_share` (the AR(1) part's share of the variance),
    `noise_floor_upper_rad` (the pooled floor's bootstrap bound, `_bootstrap_upper`) and
    `source`. With white noise the bound stands 2-4% above the floor, under `EXCESS_LIMIT`,
    so there an excess over 1.10x counts without the regression's p (the white floor is
    known to about 1%: a right model stands 10 sd below that excess)."""
    joints = residuals[0].shape[1]
    per_joint: list[list[np.ndarray]] = [[] for _ in range(joints)]
    for r, cmd, obs in zip(residuals, commands, observed, strict=True):
        for j, segs in enumerate(hold_segments(cmd, obs, rate_hz)):
            per_joint[j] += [_detrend(r[s, j], rate_hz) for s in segs]
    pooled = [d for devs in per_joint for d in devs]
    frames = sum(len(d) for d in pooled)
    if frames < MIN_FRAMES:
        return None
    floor, rho, var_ar, var_white = _pooled_floor(*_moments(pooled), rate_hz)
    joint_floor = []
    for devs in per_joint:
        if sum(len(d) for d in devs) < MIN_FRAMES:
            joint_floor.append(floor)
            continue
        j_sums, j_lengths = _moments(devs)
        if rho == 0.0:
            joint_floor.append(math.sqrt(j_sums[0] / _expected(j_lengths, 0.0, rate_hz)[1][0]))
        else:
            var = _variances(j_sums, j_lengths, rho, rate_hz)
            joint_floor.append(math.sqrt(float(np.sum(var))))
    return {
        "noise_floor_rad": floor,
        "per_joint_rad": joint_floor,
        "ar1": rho,
        "coloured_share": var_ar / max(var_ar + var_white, 1e-300),
        "noise_floor_upper_rad": _bootstrap_upper(pooled, rate_hz),
        "frames": frames,
        "segments": len(pooled),
        "source": "hold segments",
    }


def taxel_hold_noise_floor(
    residuals: list[np.ndarray], forces: list[np.ndarray], rate_hz: float
) -> dict | None:
    """The taxels' measurement noise (V) from the presses' holds, as `hold_noise_floor` finds
    the joints': per taxel, the frames where its platform force has held for `SETTLE_S` and
    loads it (an unloaded taxel reads 0 V and tells nothing of the noise), the residual
    detrended on each hold (a curve or gain misfit is a constant there, a creep misfit a smooth
    drift), white plus AR(1) by the moments. residuals and forces [T, K] per recording
    (simulated minus measured, V; N). Returns `hold_noise_floor`'s keys with `noise_floor_V`
    and `per_taxel_V` for the joints' `_rad` ones, or None where the presses hold too little."""
    commands = [np.where(f > 0, f, np.nan) for f in forces]  # NaN never holds
    observed = [np.arange(len(f)) > 0 for f in forces]
    out = hold_noise_floor(residuals, commands, observed, rate_hz)
    if out is None:
        return None
    out["noise_floor_V"] = out.pop("noise_floor_rad")
    out["noise_floor_upper_V"] = out.pop("noise_floor_upper_rad")
    out["per_taxel_V"] = out.pop("per_joint_rad")
    return out
