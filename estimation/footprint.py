"""The footprint model: where a pad touches the pen, from the shape of its pressure pattern.

The default formulation needs per pad only the direction e from the pad's centre c towards
the pen axis (the contact normal): the axis meets the line {c + s e} (`estimation.default`).
The pressure-weighted mean of the taxel normals estimates e well only when the footprint lies
whole and symmetric inside the taxel patch. On the policy's motion it does not: the footprint
on a cylinder is long along the pen (the pen has no curvature along its axis) and the patch
cuts it off at its ends as the pen tilts in the grasp, and a footprint only a few taxels wide
is quantized by the grid. Measured along the shipped policy's trajectories the mean normal is
1.2-1.4 deg (median) off the true e at every tilt (4.1-4.6 deg p95), its along-axis part
growing from 0.37 deg at 0-5 deg of tilt to 0.94 deg at 20-30 deg; that along-axis part is
what tilts the estimated axis.

The model. Taxel j sits on the shell sphere of radius rho around c, at direction m_j (its
outward normal, so p_j = c + rho m_j). The pen is a cylinder of radius R whose axis, with
direction a, passes at distance D from c along e (a . e = 0). The pen penetrates the shell at
taxel j by the depth

    d_j = R - dist(p_j, axis),    dist^2 = rho^2 (1 - (m_j . a)^2) - 2 rho D (m_j . e) + D^2,

and the simulated pad's pressure is proportional to the local depth (an elastic foundation;
`writing_rl.sim.tactile`: f_j = F d_j / sum_k d_k, so the ratio f_j / d_j is one number per
pad and step, measured constant to ~2% over a footprint). So the taxels measure

    f_j = s max(d_j, 0)      for taxels above the sensor's zero level z,

with an unknown pad stiffness scale s (N/m), and a taxel that reads zero has s d_j <= z. The
fit minimizes over (e, a, D, s), e on the unit sphere (two angles), a perpendicular to it (one
angle about e, starting from the estimator's previous axis):

    sum_active (f_j - s d_j)^2 + sum_zero, alive max(s d_j - z, 0)^2

by Gauss-Newton with Levenberg damping, starting from the mean normal, D from a nominal
penetration and s from the closed-form least squares at the start. Jacobians (perturbing
e -> e + x t_a + y t_b, t_a = a, t_b = e x a, with a -> a - x e so it stays perpendicular,
and a -> a + psi t_b):

    d q / d x = 2 rho^2 (m.a)(m.e) - 2 rho D (m.a),  d q / d y = -2 rho D (m.t_b),
    d q / d D = 2 D - 2 rho (m.e),  d q / d psi = -2 rho^2 (m.a)(m.t_b),
    d d_j / d . = -(d q / d .) / (2 dist)

The axis a shows in the footprint's elongation: the pen has no curvature along its axis, so
the depth falls along it as rho / 2 per rad^2 of the shell and around it ~5x faster
(rho D / (D - rho) / 2). Measured along the shipped policy's trajectories, the fitted a is
0.3-0.6 deg (median) from the true axis, 0.1-0.2 deg for footprints of 15 taxels or more, and
degrees for footprints under 10: each pad's fit returns the axis with its standard deviation
(the residual variance times (J^T J)^-1's psi element), for the estimator's `footprint_axis`
factor. A pad with fewer than `MIN_ACTIVE` active taxels, a fit that does not lower the
cost, a penetration outside (0, R) or a result further than `MAX_SHIFT_RAD` from the mean
normal keep the mean normal and give no axis: the fit never does worse than the measurement
it refines by more than its own noise.

Shapes: n hands, F = 3 pads, T taxels; each pad's own frame (the layout's link frame) or the
world, as long as the directions, centres and axis hint share it; m, N.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from estimation.compiled import _FAST  # the kernels' floating-point freedoms, in one place

MIN_ACTIVE = 5  # taxels: below this the footprint's shape is not resolved (5 unknowns)
MAX_SHIFT_RAD = math.radians(15.0)  # a refined normal further than this from the mean is wrong
AXIS_SIGMA_REF = math.radians(0.25)  # a footprint axis this certain or better counts fully
ITERATIONS = 10


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _cost_and_normal(f, m, use, n_use, thr, zero, e, a, b, rho, radius, dist_d, s, jtj, jtr,
                     build):  # fmt: skip
    """Cost of one pad's fit at (e, a, D, s) over taxels use[:n_use] and, when `build`, its
    Gauss-Newton normal equations (jtj [5, 5] upper triangle, jtr [5]) in the unknowns
    (x, y, D, s, psi)."""
    cost = 0.0
    if build:
        for i in range(5):
            jtr[i] = 0.0
            for k in range(i, 5):
                jtj[i, k] = 0.0
    for u in range(n_use):
        j = use[u]
        me = m[j, 0] * e[0] + m[j, 1] * e[1] + m[j, 2] * e[2]
        ma = m[j, 0] * a[0] + m[j, 1] * a[1] + m[j, 2] * a[2]
        q = rho * rho * (1.0 - ma * ma) - 2.0 * rho * dist_d * me + dist_d * dist_d
        dist = math.sqrt(max(q, 1e-18))
        depth = radius - dist
        pred = s * depth if depth > 0.0 else 0.0
        if f[j] > thr:
            r = f[j] - pred
        elif pred > zero:
            r = zero - pred
        else:
            continue
        cost += r * r
        if build and depth > 0.0:
            mb = m[j, 0] * b[0] + m[j, 1] * b[1] + m[j, 2] * b[2]
            g = s / (2.0 * dist)  # d r / d q  (r = f - s (R - sqrt q))
            j0 = g * (2.0 * rho * rho * ma * me - 2.0 * rho * dist_d * ma)
            j1 = g * (-2.0 * rho * dist_d * mb)
            j2 = g * (2.0 * dist_d - 2.0 * rho * me)
            j3 = -depth
            j4 = g * (-2.0 * rho * rho * ma * mb)
            jtr[0] += j0 * r
            jtr[1] += j1 * r
            jtr[2] += j2 * r
            jtr[3] += j3 * r
            jtr[4] += j4 * r
            jtj[0, 0] += j0 * j0
            jtj[0, 1] += j0 * j1
            jtj[0, 2] += j0 * j2
            jtj[0, 3] += j0 * j3
            jtj[0, 4] += j0 * j4
            jtj[1, 1] += j1 * j1
            jtj[1, 2] += j1 * j2
            jtj[1, 3] += j1 * j3
            jtj[1, 4] += j1 * j4
            jtj[2, 2] += j2 * j2
            jtj[2, 3] += j2 * j3
            jtj[2, 4] += j2 * j4
            jtj[3, 3] += j3 * j3
            jtj[3, 4] += j3 * j4
            jtj[4, 4] += j4 * j4
    return cost


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _solve5(jtj, jtr, lam, out, aug):
    """out = -(jtj + lam diag(jtj)) ^-1 jtr [5] by Gaussian elimination with partial pivoting
    (jtj: its upper triangle; aug [5, 6] work); False if singular."""
    for i in range(5):
        for k in range(5):
            aug[i, k] = jtj[i, k] if k >= i else jtj[k, i]
        aug[i, i] += lam * max(jtj[i, i], 1e-30)
        aug[i, 5] = -jtr[i]
    for c in range(5):
        piv = c
        for r in range(c + 1, 5):
            if abs(aug[r, c]) > abs(aug[piv, c]):
                piv = r
        if abs(aug[piv, c]) < 1e-300:
            return False
        if piv != c:
            for k in range(6):
                aug[c, k], aug[piv, k] = aug[piv, k], aug[c, k]
        for r in range(c + 1, 5):
            w = aug[r, c] / aug[c, c]
            for k in range(c, 6):
                aug[r, k] -= w * aug[c, k]
    for c in range(4, -1, -1):
        v = aug[c, 5]
        for k in range(c + 1, 5):
            v -= aug[c, k] * out[k]
        out[c] = v / aug[c, c]
    return True


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _basis(e, hint, a, b):
    """a: the hint made perpendicular to unit e (unit); b = e x a. False if hint || e."""
    d = hint[0] * e[0] + hint[1] * e[1] + hint[2] * e[2]
    a0, a1, a2 = hint[0] - d * e[0], hint[1] - d * e[1], hint[2] - d * e[2]
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if n < 1e-6:
        return False
    a[0], a[1], a[2] = a0 / n, a1 / n, a2 / n
    b[0] = e[1] * a[2] - e[2] * a[1]
    b[1] = e[2] * a[0] - e[0] * a[2]
    b[2] = e[0] * a[1] - e[1] * a[0]
    return True


@numba.njit(cache=True, fastmath=_FAST)
def fit_pad(f, m, alive, cols, start, hint, rho, radius, thr, zero, out, info, aout, work):
    """One pad: taxel forces f [T] (N), taxel directions m [T, 3] (unit), alive [T], the mean
    normal `start` [3] (unit), the pen axis hint [3]; fills out [3] with the refined
    direction (or `start`) and aout [3] with the pen axis the footprint's elongation shows
    (unit, perpendicular to out; zeros when not refined), and returns True when refined; info
    [4]: the fit's RMS residual over its taxels (N), its penetration (m), scale s (N/m) and
    the axis direction's standard deviation (rad). `work`: `_Work` buffers."""
    use, near, v, jtj, jtj_t, vec5, aug = work
    jtr, jtr_t, step = vec5[0], vec5[1], vec5[2]
    e, a, b, trial, ta, tb, rotated = v[0], v[1], v[2], v[3], v[4], v[5], v[6]
    for i in range(3):
        out[i] = start[i]
        aout[i] = 0.0
    info[0] = info[1] = info[2] = info[3] = np.nan
    n_active = 0
    for j in range(f.shape[0]):
        near[j] = False
        if alive[j] and f[j] > thr:
            n_active += 1
    if n_active < MIN_ACTIVE:
        return False
    # the taxels the fit reads: the active ones and their (alive) grid neighbours; a taxel
    # further out reads zero and the footprint's fit does not reach it
    rows = f.shape[0] // cols
    for j in range(f.shape[0]):
        if alive[j] and f[j] > thr:
            r0, c0 = j // cols, j % cols
            for r in range(max(r0 - 1, 0), min(r0 + 2, rows)):
                for c in range(max(c0 - 1, 0), min(c0 + 2, cols)):
                    near[r * cols + c] = alive[r * cols + c]
    n_use = 0
    for j in range(f.shape[0]):
        if near[j]:
            use[n_use] = j
            n_use += 1
    for i in range(3):
        e[i] = start[i]
    if not _basis(e, hint, a, b):
        return False
    dist_d = rho + radius - min(1e-3, 0.5 * radius)
    # s from the closed-form least squares over the active taxels at the start geometry
    num = den = 0.0
    for u in range(n_use):
        j = use[u]
        if f[j] > thr:
            me = m[j, 0] * e[0] + m[j, 1] * e[1] + m[j, 2] * e[2]
            ma = m[j, 0] * a[0] + m[j, 1] * a[1] + m[j, 2] * a[2]
            q = rho * rho * (1.0 - ma * ma) - 2.0 * rho * dist_d * me + dist_d * dist_d
            depth = radius - math.sqrt(max(q, 1e-18))
            if depth > 0.0:
                num += f[j] * depth
                den += depth * depth
    if den <= 0.0:
        return False
    s = num / den
    cost = _cost_and_normal(f, m, use, n_use, thr, zero, e, a, b, rho, radius, dist_d, s, jtj,
                            jtr, True)  # fmt: skip
    cost0 = cost
    lam = 1e-4
    for _ in range(ITERATIONS):
        if not _solve5(jtj, jtr, lam, step, aug):
            break
        x, y = max(-0.2, min(0.2, step[0])), max(-0.2, min(0.2, step[1]))
        psi = max(-0.3, min(0.3, step[4]))
        for i in range(3):
            trial[i] = e[i] + x * a[i] + y * b[i]
            rotated[i] = a[i] + psi * b[i] - x * e[i]
        nt = math.sqrt(trial[0] ** 2 + trial[1] ** 2 + trial[2] ** 2)
        for i in range(3):
            trial[i] /= nt
        d_new, s_new = dist_d + step[2], s + step[3]
        if not _basis(trial, rotated, ta, tb):
            break
        # the trial's cost and its normal equations in one pass (kept if it is accepted)
        c_new = _cost_and_normal(f, m, use, n_use, thr, zero, trial, ta, tb, rho, radius, d_new,
                                 s_new, jtj_t, jtr_t, True)  # fmt: skip
        if c_new < cost:
            for i in range(3):
                e[i], a[i], b[i] = trial[i], ta[i], tb[i]
            for i in range(5):
                jtr[i] = jtr_t[i]
                for k in range(i, 5):
                    jtj[i, k] = jtj_t[i, k]
            dist_d, s, cost = d_new, s_new, c_new
            lam = max(lam * 0.3, 1e-9)
            if abs(x) + abs(y) + abs(psi) < 1e-7:
                break
        else:
            lam *= 10.0
    penetration = rho + radius - dist_d
    info[0], info[1], info[2] = math.sqrt(cost / max(n_active, 1)), penetration, s
    # the axis direction's standard deviation (rad): the residual variance times (J^T J)^-1's
    # psi element, at the final point (jtj is its normal equations)
    for i in range(5):
        vec5[3, i] = 0.0
    vec5[3, 4] = -1.0  # _solve5 returns -(J^T J)^-1 rhs
    if _solve5(jtj, vec5[3], 0.0, vec5[4], aug) and vec5[4, 4] > 0.0:
        info[3] = math.sqrt(cost / max(n_use - 5, 1) * vec5[4, 4])
    shift = math.acos(max(-1.0, min(1.0, e[0] * start[0] + e[1] * start[1] + e[2] * start[2])))
    if not (cost < cost0 and 0.0 < penetration < radius and s > 0.0 and shift < MAX_SHIFT_RAD):
        return False
    for i in range(3):
        out[i] = e[i]
        aout[i] = a[i]
    return True


@numba.njit(cache=True, fastmath=_FAST)
def _work(taxels):
    """One thread's buffers for `fit_pad`: taxel indices and flags [T], seven 3-vectors, two
    5 x 5 normal matrices, five 5-vectors and the elimination's [5, 6]."""
    return (np.empty(taxels, dtype=np.int64), np.empty(taxels, dtype=np.bool_),
            np.empty((7, 3)), np.empty((5, 5)), np.empty((5, 5)), np.empty((5, 5)),
            np.empty((5, 6)))  # fmt: skip


@numba.njit(cache=True, fastmath=_FAST)
def _fit_range(k0, k1, force, directions, alive, cols, start, hint, rho, radius, thr, zero, out, ok,
               info, aout):  # fmt: skip
    per_hand = directions.ndim == 4
    work = _work(force.shape[2])
    for k in range(k0, k1):
        for p in range(force.shape[1]):
            m = directions[k, p] if per_hand else directions[p]
            ok[k, p] = fit_pad(force[k, p], m, alive, cols, start[k, p], hint[k, p], rho,
                               radius[k], thr, zero, out[k, p], info[k, p], aout[k, p],
                               work)  # fmt: skip


@numba.njit(cache=True, fastmath=_FAST, parallel=True)
def _fit_parallel(chunks, force, directions, alive, cols, start, hint, rho, radius, thr, zero,
                  out, ok, info, aout):  # fmt: skip
    n = force.shape[0]
    for c in numba.prange(chunks):
        _fit_range(c * n // chunks, (c + 1) * n // chunks, force, directions, alive, cols,
                   start, hint, rho, radius, thr, zero, out, ok, info, aout)  # fmt: skip


def axis_weight(axis_sd: np.ndarray) -> np.ndarray:
    """The `footprint_axis` factor's weight [...] in [0, 1] from the fits' axis standard
    deviations [...] (rad; NaN: no fit, weight 0): min(1, AXIS_SIGMA_REF / sd)."""
    sd = np.where(np.isfinite(axis_sd) & (axis_sd > 0), axis_sd, np.inf)
    return np.minimum(1.0, AXIS_SIGMA_REF / sd)


def footprint_directions(
    force: np.ndarray,
    directions: np.ndarray,
    alive: np.ndarray,
    cols: int,
    start: np.ndarray,
    axis_hint: np.ndarray,
    *,
    shell_radius: float,
    pen_radius: float | np.ndarray,
    taxel_threshold: float,
    zero_level: float,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Refined contact normals [n, 3, 3] (unit), whether each was refined [n, 3] (bool), the
    fits' RMS residual (N), penetration (m), scale (N/m) and axis standard deviation (rad)
    [n, 3, 4] (NaN: no fit), and the pen axis each footprint's elongation shows [n, 3, 3]
    (unit, perpendicular to the normal, sign as the hint's; zeros where not refined).

    force [n, 3, T] (N, spike-rejected); directions [3, T, 3] or [n, 3, T, 3] (the taxels'
    outward normals, unit); alive [T] (bool, False for the layout's dead taxels); cols the
    taxel grid's columns (T = rows x cols, row-major); start [n, 3, 3] the mean normals
    (unit; any where a pad has no contact); axis_hint [n, 3, 3] the pen axis per pad in the
    same frame (the previous estimate); shell_radius (m) the taxel shell's radius about the
    pad centre, pen_radius (m, one for all or [n], one per hand); taxel_threshold (N) the
    active level; zero_level (N) the level below which the sensor reads zero."""
    force = np.ascontiguousarray(force, dtype=np.float64)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    start = np.ascontiguousarray(start, dtype=np.float64)
    axis_hint = np.ascontiguousarray(axis_hint, dtype=np.float64)
    alive = np.ascontiguousarray(alive, dtype=np.bool_)
    n = force.shape[0]
    radius = np.ascontiguousarray(np.broadcast_to(np.asarray(pen_radius, dtype=np.float64), (n,)))
    out = np.empty((n, force.shape[1], 3))
    ok = np.zeros((n, force.shape[1]), dtype=np.bool_)
    info = np.empty((n, force.shape[1], 4))
    axis_out = np.zeros((n, force.shape[1], 3))
    args = (force, directions, alive, int(cols), start, axis_hint, float(shell_radius),
            radius, float(taxel_threshold), float(zero_level), out, ok, info,
            axis_out)  # fmt: skip
    if threads > 1 and n >= 64:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        _fit_parallel(threads, *args)
    else:
        _fit_range(0, n, *args)
    return out, ok, info, axis_out
