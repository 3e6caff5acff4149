"""The default formulation's whole estimator step, compiled (numba), one environment at a time.

The same mathematics as `estimation.estimator.Estimator._step_default` with a window of one
step (the in-hand contact blends, the contact lines, the motion model, the batched LM on the
five geometric unknowns with its robust loss, per-element damping and statuses, the hold on
contact loss, the force blend) fused into one loop over the environments: no per-operation
overhead, one pass over memory. `tests/test_estimation.py` checks it against the torch path to 1e-9.
It exists for speed (DESIGN.md: the torch path spends ~1,300 small operations per step);
the torch path stays the reference, and the only path for the paper formulation, windows
longer than one step, Jacobian checks and iteration logs.

State arrays are the estimator's own tensors, seen as numpy arrays (shared memory), float64.
Shapes: n environments stepped, F = 3 fingertips; world frame, m, N.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from estimation.lm import Status

M = 18  # residuals per step: axis_normal 3, contact_line 3, footprint_axis 3, unit_axis 1,
# motion 3 + 2, prior 3
ROBUST = 9  # the first ROBUST rows (the measurement factors) take the robust loss
P = 5  # unknowns: axis u (3), tip x, y (2)
LOSSES = {"squared": 0, "huber": 1, "cauchy": 2}
_RUNNING, _CONVERGED, _MAX_ITER = int(Status.RUNNING), int(Status.CONVERGED), int(Status.MAX_ITER)
_NO_IMPROVEMENT, _NON_FINITE = int(Status.NO_IMPROVEMENT), int(Status.NON_FINITE)
_HELD = int(Status.HELD)

# floating-point freedoms for the compiler: reassociation, contraction, reciprocals; never
# "no NaN / no inf" (the kernels test finiteness)
_FAST = {"reassoc", "contract", "arcp", "nsz"}

# sigma vector order (see `sigma_vector`)
SIGMAS = (
    "axis_normal",
    "contact_line",
    "unit_axis",
    "axis_motion",
    "tip_motion",
    "axis_prior",
    "int_position",
    "int_force",
    "int_consistency",
    "int_force_consistency",
    "wrist_load_balance",
    "ext_force_consistency",
    "footprint_axis",
)


def sigma_vector(sigmas) -> np.ndarray:
    """The default formulation's sigmas [13] in `SIGMAS` order."""
    return np.array([getattr(sigmas, name) for name in SIGMAS], dtype=np.float64)


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _residual(x, pred, a, nrm, bn, g, h, first, up, s, r):
    """geometry_residual for one environment: x [5]; pred [5] the motion model's prediction
    x_t-1 + beta m (x_t-1 - x_t-2); a (the centroids), nrm, bn (the footprints' axis
    binormals) [3, 3]; g [3]; r [18] out."""
    tip0, tip1, tip2 = x[3], x[4], h
    for i in range(3):
        r[i] = g[i] * (nrm[i, 0] * x[0] + nrm[i, 1] * x[1] + nrm[i, 2] * x[2]) / s[0]
    for i in range(3):
        v0, v1, v2 = a[i, 0] - tip0, a[i, 1] - tip1, a[i, 2] - tip2
        w0 = x[1] * nrm[i, 2] - x[2] * nrm[i, 1]  # u x n_i
        w1 = x[2] * nrm[i, 0] - x[0] * nrm[i, 2]
        w2 = x[0] * nrm[i, 1] - x[1] * nrm[i, 0]
        r[3 + i] = g[i] * (v0 * w0 + v1 * w1 + v2 * w2) / s[1]
    for i in range(3):
        r[6 + i] = g[i] * (bn[i, 0] * x[0] + bn[i, 1] * x[1] + bn[i, 2] * x[2]) / s[12]
    r[9] = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2] - 1.0) / s[2]
    linked = 1.0 - first
    for k in range(3):
        r[10 + k] = linked * (x[k] - pred[k]) / s[3]
    for k in range(2):
        r[13 + k] = linked * (x[3 + k] - pred[3 + k]) / s[4]
    for k in range(3):
        r[15 + k] = first * (x[k] - up[k]) / s[5]


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _jacobian_constant(g, first, nrm, bn, s, j):
    """The rows of d r / d x that do not depend on x (axis_normal, footprint_axis, the motion
    and prior factors), and zeros: j [18, 5] out. `_jacobian` fills the rest."""
    for m in range(M):
        for p in range(P):
            j[m, p] = 0.0
    for i in range(3):
        for k in range(3):
            j[i, k] = g[i] * nrm[i, k] / s[0]
            j[6 + i, k] = g[i] * bn[i, k] / s[12]
    linked = 1.0 - first
    for k in range(3):
        j[10 + k, k] = linked / s[3]
    for k in range(2):
        j[13 + k, 3 + k] = linked / s[4]
    for k in range(3):
        j[15 + k, k] = first / s[5]


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _jacobian(x, a, nrm, g, h, s, j):
    """geometry_jacobian's d r / d x rows that depend on x (contact_line, unit_axis), for one
    environment, into j [18, 5] (after `_jacobian_constant`)."""
    for i in range(3):
        v0, v1, v2 = a[i, 0] - x[3], a[i, 1] - x[4], a[i, 2] - h
        w = g[i] / s[1]
        # dl/du = n x v
        j[3 + i, 0] = w * (nrm[i, 1] * v2 - nrm[i, 2] * v1)
        j[3 + i, 1] = w * (nrm[i, 2] * v0 - nrm[i, 0] * v2)
        j[3 + i, 2] = w * (nrm[i, 0] * v1 - nrm[i, 1] * v0)
        # dl/dtip = -(u x n), x and y
        j[3 + i, 3] = -w * (x[1] * nrm[i, 2] - x[2] * nrm[i, 1])
        j[3 + i, 4] = -w * (x[2] * nrm[i, 0] - x[0] * nrm[i, 2])
    for k in range(3):
        j[9, k] = 2.0 * x[k] / s[2]


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _cost(r, loss, scale):
    """`estimation.lm.robust_cost` for one residual vector (the first ROBUST rows robust, the
    rest squared)."""
    c = 0.0
    for i in range(ROBUST, r.shape[0]):
        c += r[i] * r[i]
    if loss == 0:
        for i in range(ROBUST):
            c += r[i] * r[i]
    elif loss == 1:
        for i in range(ROBUST):
            ai = abs(r[i])
            c += r[i] * r[i] if ai <= scale else 2.0 * scale * ai - scale * scale
    else:
        # sum_i log1p(a_i) = log1p(t) with t = prod_i (1 + a_i) - 1, accumulated as
        # t <- t + a + t a (positive terms: no cancellation): one logarithm, not six
        t = 0.0
        for i in range(ROBUST):
            q = r[i] / scale
            t += q * q + t * q * q
        if math.isfinite(t):
            c += scale * scale * math.log1p(t)
        else:  # huge residuals overflow the product: one logarithm each
            for i in range(ROBUST):
                q = r[i] / scale
                c += scale * scale * math.log1p(q * q)
    return 0.5 * c


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _weight(ri, loss, scale):
    if loss == 0:  # (rows from ROBUST on: the caller passes loss 0)
        return 1.0
    if loss == 1:
        ai = abs(ri)
        return 1.0 if ai <= scale else scale / max(ai, 1e-300)
    q = ri / scale
    return 1.0 / (1.0 + q * q)


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _solve5(a, b, out):
    """Solve a [5, 5] out = b [5] by Gaussian elimination with partial pivoting (a, b are
    overwritten). Returns False on a zero pivot."""
    n = 5
    for col in range(n):
        piv = col
        best = abs(a[col, col])
        for row in range(col + 1, n):
            if abs(a[row, col]) > best:
                best, piv = abs(a[row, col]), row
        if best == 0.0 or not math.isfinite(best):
            return False
        if piv != col:
            for k in range(n):
                a[col, k], a[piv, k] = a[piv, k], a[col, k]
            b[col], b[piv] = b[piv], b[col]
        for row in range(col + 1, n):
            f = a[row, col] / a[col, col]
            for k in range(col, n):
                a[row, k] -= f * a[col, k]
            b[row] -= f * b[col]
    for row in range(n - 1, -1, -1):
        acc = b[row]
        for k in range(row + 1, n):
            acc -= a[row, k] * out[k]
        out[row] = acc / a[row, row]
    return True


@numba.njit(cache=True, fastmath=_FAST)
def _lm(x0, pred, a, nrm, bn, g, h, first, up, s, loss, scale, max_iter, tol, lam0, up_f,
        down_f, lam_max, max_rejects, x_out, r, r_new, j, hm, gv, dx, x_new):  # fmt: skip
    """`estimation.lm.solve` for one environment; returns (cost, status, iterations, damping).
    r, r_new [18], j [18, 5], hm [5, 5], gv, dx, x_new [5]: work buffers."""
    status = _RUNNING
    x0_finite = True
    for p in range(P):
        if math.isfinite(x0[p]):
            x_out[p] = x0[p]
        else:
            x_out[p] = 0.0
            x0_finite = False
    _residual(x_out, pred, a, nrm, bn, g, h, first, up, s, r)
    finite = x0_finite
    for m in range(M):
        if not math.isfinite(r[m]):
            finite = False
    if not finite:
        status = _NON_FINITE
        for m in range(M):
            r[m] = 0.0
    cost = _cost(r, loss, scale)
    lam = lam0
    iters = 0
    rejects = 0
    _jacobian_constant(g, first, nrm, bn, s, j)
    for _it in range(max_iter):
        if status != _RUNNING:
            break
        _jacobian(x_out, a, nrm, g, h, s, j)
        good = True
        for m in range(M):
            for p in range(P):
                if not math.isfinite(j[m, p]):
                    good = False
        if not good:
            status = _NON_FINITE
            break
        for p in range(P):
            gv[p] = 0.0
            for q in range(P):
                hm[p, q] = 0.0
        for m in range(M):  # J^T W J (upper triangle; most rows are sparse) and J^T W r
            w = _weight(r[m], loss if m < ROBUST else 0, scale)
            for p in range(P):
                jp = j[m, p]
                if jp == 0.0:
                    continue
                wj = w * jp
                gv[p] += wj * r[m]
                for q in range(p, P):
                    hm[p, q] += wj * j[m, q]
        for p in range(P):
            for q in range(p):
                hm[p, q] = hm[q, p]
        for p in range(P):
            d = max(hm[p, p], 1e-12)
            hm[p, p] += lam * d + 1e-15
            gv[p] = -gv[p]
        if not _solve5(hm, gv, dx):
            status = _NON_FINITE
            break
        for p in range(P):
            x_new[p] = x_out[p] + dx[p]
        _residual(x_new, pred, a, nrm, bn, g, h, first, up, s, r_new)
        ok_new = True
        for m in range(M):
            if not math.isfinite(r_new[m]):
                ok_new = False
        cost_new = _cost(r_new, loss, scale) if ok_new else cost
        accept = ok_new and cost_new < cost
        iters += 1
        rel_decrease = (cost - cost_new) / max(cost, 1e-300)
        dxn, xn = 0.0, 0.0
        for p in range(P):
            dxn += dx[p] * dx[p]
            xn += x_out[p] * x_out[p]
        small_step = math.sqrt(dxn) <= tol * (math.sqrt(xn) + tol)
        if accept:
            for p in range(P):
                x_out[p] = x_new[p]
            for m in range(M):
                r[m] = r_new[m]
        converged = (accept and rel_decrease < tol) or small_step or cost_new == 0.0
        if accept:
            cost = cost_new
            lam = lam / down_f
            rejects = 0
        else:
            lam = min(lam * up_f, lam_max)
            rejects += 1
        if converged:
            status = _CONVERGED
        elif rejects >= max_rejects:
            status = _NO_IMPROVEMENT
    if status == _RUNNING:
        status = _MAX_ITER
    return cost, status, iters, lam


@numba.njit(cache=True, fastmath=_FAST)
def default_step(*args):
    """One estimator step for environments `ids` [n] (`_default_range`'s arguments after its
    range): measurements [n, 3(, 3)] (possibly non-finite), `bad_in` [n, 3] fingertips already
    known bad, f_meas [n] (N). Updates the state arrays (indexed by environment) in place and
    fills the outputs (indexed by position in `ids`). One thread."""
    _default_range(0, args[0].shape[0], *args)


@numba.njit(cache=True, fastmath=_FAST, parallel=True)
def default_step_parallel(chunks, *args):
    """`default_step` in `chunks` ranges of environments on numba's threads (the environments
    are independent: the same results)."""
    n = args[0].shape[0]
    for c in numba.prange(chunks):
        _default_range(c * n // chunks, (c + 1) * n // chunks, *args)


@numba.njit(cache=True, fastmath=_FAST)
def _default_range(
    k_start, k_end,
    ids, in_contact, position, force, direction, binormal, bad_in, f_meas, has_f_meas,
    contact_pos, contact_force, tip_force, first_state, axis_prior, x_state, win_x,
    win_a, win_n, win_b, win_g, win_first, axis_state, tip_state, x_state2, age_state,
    s, radius, offset, plane, pen_mass, gravity, beta,
    loss, scale, max_iter, tol, lam0, up_f, down_f, lam_max, max_rejects,
    out_axis, out_tip, out_force, out_pos, out_fint, out_gate, out_status, out_iters,
    out_held, out_x, out_cost, out_lam, out_lm_status,
):  # fmt: skip
    """`default_step` for the environments at positions k_start..k_end-1 of `ids`.

    Inputs per position k of `ids`: in_contact, bad_in [n, 3] bool, position, force, direction
    and the footprints' axis binormals [n, 3, 3] (m, N, unit, 1; world), f_meas [n] (N; used
    when has_f_meas). State per environment
    e (read and written): contact_pos, contact_force [B, 3, 3], tip_force [B], first_state [B]
    bool, axis_prior [B, 3], x_state [B, 5] and win_x [B, 1, 5] (the solution: axis u, tip
    x, y), win_a (the centroids), win_n, win_b [B, 1, 3, 3], win_g [B, 1, 3], win_first [B, 1],
    axis_state, tip_state [B, 3], x_state2 [B, 5] (the solution a step before x_state) and
    age_state [B] (steps since the episode's start). Constants: s the sigmas (`SIGMAS` order),
    pen radius and shell offset (m; unused by the default factors), plane height (m), pen mass
    (kg), gravity (m/s^2), the motion model's beta, the LM's settings (`LMConfig`;
    loss as `LOSSES`). Outputs per position: axis, tip [n, 3], force [n], contact positions
    and forces [n, 3, 3], gates [n, 3], status, iterations [n], held [n], the LM's x [n, 5],
    cost, damping and own status [n]."""
    a = np.empty((3, 3))
    nrm = np.empty((3, 3))
    bn = np.empty((3, 3))
    g = np.empty(3)
    x0 = np.empty(P)
    pred = np.empty(P)
    xs = np.empty(P)
    r, r_new, j = np.empty(M), np.empty(M), np.empty((M, P))
    hm, gv, dx, x_new = np.empty((P, P)), np.empty(P), np.empty(P), np.empty(P)
    for k in range(k_start, k_end):
        e = ids[k]
        first = first_state[e]
        # fingertips with non-finite inputs read as out of contact; the step is flagged
        any_bad = False
        for f in range(3):
            bad = bad_in[k, f]
            for c in range(3):
                if not (math.isfinite(position[k, f, c]) and math.isfinite(force[k, f, c])):
                    bad = True
            any_bad = any_bad or bad
            gate = in_contact[k, f] and not bad
            g[f] = 1.0 if gate else 0.0
            out_gate[k, f] = gate
            for c in range(3):
                pm = position[k, f, c] if not bad else 0.0
                fm = force[k, f, c] if not bad else 0.0
                dm = direction[k, f, c] if not bad else 0.0
                if not math.isfinite(dm):
                    dm = 0.0
                # a first step takes the in-hand contact from the measurement
                pp = pm if (first and gate) else contact_pos[e, f, c]
                fp = fm if (first and gate) else contact_force[e, f, c]
                wm = g[f] / (s[6] * s[6])
                wp = 1.0 / (s[8] * s[8])
                xi = (wm * pm + wp * pp) / (wm + wp)
                wm = g[f] / (s[7] * s[7])
                wp = 1.0 / (s[9] * s[9])
                fi = (wm * fm + wp * fp) / (wm + wp)
                out_pos[k, f, c] = xi
                out_fint[k, f, c] = fi
                a[f, c] = pm if gate else 0.0
                nrm[f, c] = dm
                bv = binormal[k, f, c] if gate else 0.0
                bn[f, c] = bv if math.isfinite(bv) else 0.0
        fm_k = 0.0
        if has_f_meas:
            fm_k = f_meas[k]
            if not math.isfinite(fm_k):
                fm_k = tip_force[e]
                any_bad = True
        else:
            fm_k = pen_mass * gravity
            for f in range(3):
                fm_k -= out_fint[k, f, 2]
        fv = 1.0 if first else 0.0
        bm = beta if age_state[e] >= 2 else 0.0
        for p in range(P):
            x0[p] = x_state[e, p]
            pred[p] = x0[p] + bm * (x0[p] - x_state2[e, p])
        cost, status, iters, lam = _lm(
            x0, pred, a, nrm, bn, g, plane, fv, axis_prior[e], s, loss, scale, max_iter, tol, lam0,
            up_f, down_f, lam_max, max_rejects, xs, r, r_new, j, hm, gv, dx, x_new,
        )  # fmt: skip
        held = g[0] == 0.0 and g[1] == 0.0 and g[2] == 0.0
        if held:
            for p in range(P):
                xs[p] = x0[p]
        for p in range(P):
            out_x[k, p] = xs[p]
            x_state2[e, p] = x0[p]
            x_state[e, p] = xs[p]
            win_x[e, 0, p] = xs[p]
        out_cost[k], out_lam[k], out_lm_status[k], out_iters[k] = cost, lam, status, iters
        for f in range(3):
            win_g[e, 0, f] = g[f]
            for c in range(3):
                win_a[e, 0, f, c] = a[f, c]
                win_n[e, 0, f, c] = nrm[f, c]
                win_b[e, 0, f, c] = bn[f, c]
        win_first[e, 0] = fv
        un = max(math.sqrt(xs[0] * xs[0] + xs[1] * xs[1] + xs[2] * xs[2]), 1e-12)
        for c in range(3):
            out_axis[k, c] = xs[c] / un
            axis_state[e, c] = out_axis[k, c]
        out_tip[k, 0], out_tip[k, 1], out_tip[k, 2] = xs[3], xs[4], plane
        for c in range(3):
            tip_state[e, c] = out_tip[k, c]
        f_prev = fm_k if first else tip_force[e]
        wm = 1.0 / (s[10] * s[10])
        wp = 1.0 / (s[11] * s[11])
        out_force[k] = (wm * fm_k + wp * f_prev) / (wm + wp)
        tip_force[e] = out_force[k]
        for f in range(3):
            for c in range(3):
                contact_pos[e, f, c] = out_pos[k, f, c]
                contact_force[e, f, c] = out_fint[k, f, c]
        first_state[e] = False
        age_state[e] += 1
        out_held[k] = held
        st = _HELD if held else status
        out_status[k] = _NON_FINITE if any_bad else st


@numba.njit(cache=True, fastmath=_FAST)
def measure(*args):
    """`estimation.measurements.contact_measurement` with `Estimator.step`'s input check
    (`_measure_range`'s arguments after its range): taxels [n, 3, T] (N) with world positions
    and normals [n, 3, T, 3]; a fingertip with any non-finite input is `bad` [n, 3] and reads as
    no contact. Fills the [n, 3(, 3)] outputs."""
    _measure_range(0, args[0].shape[0], *args)


@numba.njit(cache=True, fastmath=_FAST, parallel=True)
def measure_parallel(chunks, *args):
    """`measure` in `chunks` ranges of environments on numba's threads."""
    n = args[0].shape[0]
    for c in numba.prange(chunks):
        _measure_range(c * n // chunks, (c + 1) * n // chunks, *args)


@numba.njit(cache=True, fastmath=_FAST)
def _measure_range(k_start, k_end, taxel_force, taxel_pos, taxel_normal, taxel_threshold,
                   contact_threshold, in_contact, position, force, direction, bad):  # fmt: skip
    """`measure` for environments k_start..k_end-1: taxel_force [n, 3, T] (N), taxel_pos and
    taxel_normal [n, 3, T, 3] (m, unit), thresholds (N); fills in_contact, bad [n, 3] and
    position, force, direction [n, 3, 3]."""
    nf, nt = taxel_force.shape[1], taxel_force.shape[2]
    for k in range(k_start, k_end):
        for f in range(nf):
            # one pass: the active taxels' sums, and a sum of every input (NaN or inf in any
            # input makes it non-finite: the fingertip is bad)
            every = 0.0
            total = 0.0
            p0 = p1 = p2 = 0.0
            f0 = f1 = f2 = 0.0
            for t in range(nt):
                w = taxel_force[k, f, t]
                x0, x1, x2 = taxel_pos[k, f, t, 0], taxel_pos[k, f, t, 1], taxel_pos[k, f, t, 2]
                n0, n1, n2 = (taxel_normal[k, f, t, 0], taxel_normal[k, f, t, 1],
                              taxel_normal[k, f, t, 2])  # fmt: skip
                every += w + x0 + x1 + x2 + n0 + n1 + n2
                w = w if w > taxel_threshold else 0.0
                total += w
                p0 += w * x0
                p1 += w * x1
                p2 += w * x2
                f0 += w * n0
                f1 += w * n1
                f2 += w * n2
            ok = math.isfinite(every)
            bad[k, f] = not ok
            if not ok:
                total = p0 = p1 = p2 = 0.0
            touching = total > contact_threshold
            in_contact[k, f] = touching
            inv = 1.0 / total if touching else 0.0
            if not touching:
                f0 = f1 = f2 = 0.0
            position[k, f, 0], position[k, f, 1], position[k, f, 2] = p0 * inv, p1 * inv, p2 * inv
            force[k, f, 0], force[k, f, 1], force[k, f, 2] = f0, f1, f2
            norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            d = 1.0 / max(norm, 1e-12) if norm > 0 else 0.0
            direction[k, f, 0], direction[k, f, 1], direction[k, f, 2] = f0 * d, f1 * d, f2 * d
