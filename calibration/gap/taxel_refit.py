"""The taxels' refit: the fingertip's shared curve (a, b, c) with the taxel effects of the
library, against tactile-press recordings (`calibration.taxel_model`).

`PressData` holds the recordings' counted samples (`counted_samples`: the loaded ones and the
lit stretches beside them) on the usable taxels (dead and stuck ones, flagged as in
`calibration.tactile_fit`, are left out; `usable_taxels`); `TaxelFit` simulates
them for a parameter vector [log a, log b, c, effects..., (log gains [K])] and fits it
(Levenberg-Marquardt on finite differences; `taxel_gain_spread` fits one gain per taxel, its
Jacobian block taken from one simultaneous perturbation since each taxel's reading depends on
its own gain). The fits' residuals and normal equations run in `calibration.gap.press_kernel`
(the model frame by frame, straight into the rows and into J^T J), `simulate` (whole
voltages [T, K]) through `calibration.taxel_model.press_voltage`. `starts_for` and
`fit_with_line_search` start and finish a candidate's fit (a grid over the effect's bounds, a
bounded 1-D search for thresholds), `value_and_interval` gives its value and 95% interval.
Which effects to fit and keep is `calibration.gap.taxels`'.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.gap.press_kernel import (
    accumulate_normal,
    neighbour_lists,
    pack_model,
    residual_rows,
)
from calibration.recordings import TactilePress
from calibration.taxel_model import CREEP_TIME, TaxelModel, press_voltage
from writing_rl.sim.params import SimParams
from writing_rl.sim.tactile import neighbour_matrix

GAIN_BOUNDS = (0.5, 2.0)
CURVE_PRIOR_SD = 0.2
"""The given curve (a, b, c) is trusted to about 20% (1 sd; log scale for a and b, relative
for c): what a sensor's own calibration (`inhand calibrate tactile`) or its datasheet gives.
Every fit carries it as pseudo-observations (`CurvePrior`) and stays within
`CURVE_RANGE_SD` of it. Without it a dead zone 0.23 N wider than the curve's own (c = 0.05 N)
was absorbed by the curve: c refitted to 0.225 N, a from 1.0 to 0.26, b 0.25 to 0.36, and a
dead zone of 0.056 named."""
CURVE_RANGE_SD = 3.0
"""The refitted curve stays within 3 prior sd of the given one."""


class PressData:
    """The recordings' platform forces and voltages on the usable taxels, the samples that
    count (`rows`: [T, K] bool per recording, `counted_samples`) on a `grid` of rows x cols
    taxels, and the loaded ones among them (`loaded`: [T, K] per recording, platform force
    > 0; what noise floors, common-mode and force-binned diagnostics read)."""

    def __init__(self, recs: list[TactilePress], use: np.ndarray, grid: tuple[int, int]):
        self.recs = recs
        self.use = use
        self.rows = [counted_samples(r, use, grid) for r in recs]
        self.loaded = [r.force[:, use] > 0 for r in recs]
        # the rows' flat indices into each recording's [T, taxels] array, and their voltages
        columns = np.flatnonzero(use)
        self._flat = []
        for r, m in zip(recs, self.rows, strict=True):
            t, k = np.nonzero(m)
            self._flat.append(t * r.voltage.shape[1] + columns[k])
        self._measured = np.concatenate(
            [r.voltage.ravel()[i] for r, i in zip(recs, self._flat, strict=True)]
        )
        self.row_loaded = np.concatenate(
            [lo[m] for lo, m in zip(self.loaded, self.rows, strict=True)]
        )  # [rows]: the residual row's own taxel is loaded
        self._taxel_of_rows: np.ndarray | None = None
        # the compiled kernels' view (`press_kernel`): per recording its forces, where each
        # frame's rows start ([T + 1]) and each row's taxel, and its slice of the rows
        self._neighbours = neighbour_lists(*grid)
        self._kernel_recs = []
        start = 0
        for r, m in zip(recs, self.rows, strict=True):
            t, k = np.nonzero(m)
            ptr = np.concatenate([[0], np.cumsum(m.sum(axis=1))]).astype(np.int64)
            rows = slice(start, start + len(t))
            force = np.ascontiguousarray(r.force, dtype=np.float64)
            self._kernel_recs.append((force, r.rate_hz, ptr, columns[k].astype(np.int64), rows))
            start += len(t)
        self._row_tax = self.taxel_of_rows().astype(np.int64)

    def residual(self, voltages: list[np.ndarray], extra: int = 0) -> np.ndarray:
        """Simulated minus measured voltage (V) on the counted samples of the usable taxels,
        the rows in `taxel_of_rows`' order (time-major per recording), and `extra` entries
        after them for the caller to fill (written in place: a 60 s fit's rows are ~10 MB)."""
        n = len(self._measured)
        out = np.empty(n + extra)
        start = 0
        for v, i in zip(voltages, self._flat, strict=True):
            np.take(np.ravel(v), i, out=out[start : start + len(i)])
            start += len(i)
        np.subtract(out[:n], self._measured, out=out[:n])
        return out

    def model_residual(self, model: TaxelModel, v_max: float, extra: int = 0) -> np.ndarray:
        """`residual` of `model`'s voltages, simulated frame by frame into the rows
        (`press_kernel.residual_rows`: nothing the length of a recording is built)."""
        n = len(self._measured)
        out = np.empty(n + extra)
        nb, nbn = self._neighbours
        for force, rate, ptr, col, rows in self._kernel_recs:
            s, gains = pack_model(model, rate, v_max, force.shape[1])
            residual_rows(force, s, gains, nb, nbn, ptr, col, self._measured[rows], out[rows])
        return out

    def normal_equations(
        self, models: list[TaxelModel], column: list[int], step: list[float], r: np.ndarray,
        g: int, v_max: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Finite-difference normal equations at residual r [rows (+ extra)]: model i is the
        parameters with global entry column[i] (of g) moved by step[i], or every log gain
        (column -1). Returns J^T J [g, g] and J^T r [g] of the global columns, and of the gain
        column its per-taxel sums d^2, d r [K'] and cross products [g, K'] (`press_kernel.
        accumulate_normal`; d is 0 on rows whose own taxel is unloaded)."""
        k = int(self.use.sum())
        jtj, jtr = np.zeros((g, g)), np.zeros(g)
        gd, gr, gc = np.zeros(k), np.zeros(k), np.zeros((g, k))
        nb, nbn = self._neighbours
        col = np.asarray(column, dtype=np.int64)
        stp = np.asarray(step, dtype=np.float64)
        for force, rate, ptr, cols, rows in self._kernel_recs:
            packed = [pack_model(m, rate, v_max, force.shape[1]) for m in models]
            ss = np.stack([p[0] for p in packed])
            gains = np.stack([p[1] for p in packed])
            accumulate_normal(force, ss, gains, nb, nbn, ptr, cols, self._row_tax[rows],
                              self.row_loaded[rows], self._measured[rows], r[rows], col, stp,
                              jtj, jtr, gd, gr, gc)  # fmt: skip
        return jtj, jtr, gd, gr, gc

    def frames(self) -> int:
        """Frames over the recordings (one simulation's work)."""
        return sum(len(r.force) for r in self.recs)

    def taxel_of_rows(self) -> np.ndarray:
        """The usable-taxel index (0..K-1) of every residual row (computed once: every fit
        reads it)."""
        if self._taxel_of_rows is None:
            self._taxel_of_rows = np.concatenate([np.nonzero(m)[1] for m in self.rows])
        return self._taxel_of_rows


LIT_SHARE = 0.5
"""An unloaded taxel's stretch beside a loaded neighbour counts where it reads a voltage in at
least this share of its samples."""


def counted_samples(rec: TactilePress, use: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """[T, K] bool on the usable taxels `use`: the samples a taxel model is judged on. The
    loaded ones (platform force > 0), and the lit stretches beside a load: a stretch is a
    run of frames in which a taxel is unloaded and a 4-neighbour loaded (a press of that
    neighbour); it counts whole, its 0 V frames included, where the taxel reads a voltage
    (> 0 V) in at least `LIT_SHARE` of them. A pressed taxel's unloaded neighbours are where
    crosstalk shows (through a point indenter only there: a neighbour read at 0.08 of its
    neighbours' mean voltage was never fitted while they were left out). A stretch is chosen
    by what the taxel read over the whole press, not sample by sample, so that a model reading
    a voltage where the taxel read 0 V within it is penalised and a stray reading does not
    bring in a stretch; a stretch that stays dark is left out (the curve reads 0 V below its c,
    so it tells little, and its exact zeros would count as data). The premise is the taxel
    model's own (and the hold floor's): an unloaded taxel reads 0 V. A sensor whose unloaded
    taxels read a noisy baseline would need the stretch's mean tested against that baseline
    instead (about half of a clipped noise's samples read > 0 V)."""
    loaded = rec.force > 0
    beside = ((loaded.astype(float) @ neighbour_matrix(*grid).T) > 0) & ~loaded
    reads = rec.voltage > 0
    lit = np.zeros_like(loaded)
    for k in np.flatnonzero(beside.any(axis=0)):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], beside[:, k].astype(int), [0]])))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            if reads[start:stop, k].mean() >= LIT_SHARE:
                lit[start:stop, k] = True
    return (loaded | lit)[:, use]


def usable_taxels(recs: list[TactilePress]) -> tuple[np.ndarray, list[str]]:
    """[K] bool (not dead, not stuck) and the flags per taxel."""
    force = np.concatenate([r.force for r in recs])
    volt = np.concatenate([r.voltage for r in recs])
    flags = []
    for k in range(force.shape[1]):
        if np.all(volt[:, k] == 0.0) and force[:, k].max() > 0.05:
            flags.append("dead")
        elif np.ptp(volt[:, k]) < 1e-9 and volt[:, k].max() > 0 and np.ptp(force[:, k]) > 0:
            flags.append("stuck")
        else:
            flags.append("ok")
    return np.array([f == "ok" for f in flags]), flags


class CurvePrior:
    """The given curve as pseudo-observations of a fit's first three entries [log a, log b, c]:
    rows w (log a - log a0) / sd, w (log b - log b0) / sd, w (c - c0) / (sd c0), w = the noise's
    sd (V; the residual's units), so that they weigh as a Gaussian prior of sd `sd` would
    against data of that noise."""

    def __init__(self, x_given: np.ndarray, noise_v: float, sd: float = CURVE_PRIOR_SD):
        self.x0 = np.asarray(x_given, dtype=float)
        self.scale = np.array([sd, sd, sd * max(self.x0[2], 1e-6)])
        self.w = float(noise_v) / self.scale  # [3], V per unit of each entry

    def rows(self, x: np.ndarray) -> np.ndarray:
        return self.w * (x[:3] - self.x0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The entries' range: `CURVE_RANGE_SD` prior sd either side (c within [0, 1] N)."""
        lo = self.x0 - CURVE_RANGE_SD * self.scale
        hi = self.x0 + CURVE_RANGE_SD * self.scale
        return np.array([lo[0], lo[1], max(lo[2], 0.0)]), np.array([hi[0], hi[1], min(hi[2], 1.0)])


class FrameCount:
    """A count of simulated frames that several fits add to (`TaxelFit.frames`)."""

    def __init__(self) -> None:
        self.n = 0


class TaxelFit:
    """Simulates press recordings for a parameter vector [log a, log b, c, effects..., (log
    gains [K] when `gains`)] and fits it (with the curve's `prior`, where given)."""

    def __init__(
        self,
        data: PressData,
        params: SimParams,
        names: list[str],
        library,
        gains,
        prior: CurvePrior | None = None,
        frames: FrameCount | None = None,
    ):
        self.data, self.params, self.names, self.library = data, params, names, library
        self.gains = gains
        self.k = int(data.use.sum())
        t = params.tactile
        p = [library[n].param for n in names]
        # the gain spread's own entry is a placeholder held at its null: the gains carry it
        fixed = [n == "taxel_gain_spread" for n in names]
        self.lo = np.array(
            [-np.inf, -np.inf, 0.0] + [q.null if f else q.lo for q, f in zip(p, fixed, strict=True)]
        )
        self.hi = np.array(
            [np.inf, np.inf, 1.0] + [q.null if f else q.hi for q, f in zip(p, fixed, strict=True)]
        )
        self.free_globals = [i for i in range(3 + len(names)) if i < 3 or not fixed[i - 3]]
        # thresholds (saturation, dead zone) need steps that cross samples
        self.steps = np.array([1e-4, 1e-4, 1e-5] + [1e-2 * (q.hi - q.lo) for q in p])
        if gains:
            lg = np.log(GAIN_BOUNDS)
            self.lo = np.concatenate([self.lo, np.full(self.k, lg[0])])
            self.hi = np.concatenate([self.hi, np.full(self.k, lg[1])])
        self.prior = prior
        if prior is not None:
            self.lo[:3], self.hi[:3] = prior.bounds()
        self.v_max = t.v_max
        self.rows_taxel = data.taxel_of_rows()
        self.creep_time = CREEP_TIME  # s: held in the LM; `profile_creep_time` profiles it
        self.frames = FrameCount() if frames is None else frames
        """Frames simulated (every recording of every `simulate`), shared with the other fits
        of a workflow where given: their work."""

    def model(self, x: np.ndarray) -> TaxelModel:
        x = np.clip(x, self.lo, self.hi)
        g = len(self.names)
        effects = {n: float(v) for n, v in zip(self.names, x[3 : 3 + g], strict=True)}
        gains = None
        if self.gains:
            gains = np.ones(len(self.data.use))
            gains[self.data.use] = np.exp(x[3 + g :])
        return TaxelModel(
            math.exp(x[0]), math.exp(x[1]), float(x[2]), effects, gains, self.creep_time
        )

    def simulate(self, x: np.ndarray, recs: list[TactilePress] | None = None) -> list[np.ndarray]:
        m, t = self.model(x), self.params.tactile
        recs = self.data.recs if recs is None else recs
        self.frames.n += sum(len(r.force) for r in recs)
        return [press_voltage(r.force, r.rate_hz, m, t.rows, t.cols, self.v_max) for r in recs]

    @property
    def simulated_frames(self) -> int:
        return self.frames.n

    def residual(self, x: np.ndarray) -> np.ndarray:
        """The data residual (V); with per-taxel gains one more entry pins their mean log to 0
        (the curve's a carries the common scale); with the curve's prior its three rows last."""
        extra = int(bool(self.gains)) + (3 if self.prior is not None else 0)
        self.frames.n += self.data.frames()
        r = self.data.model_residual(self.model(x), self.v_max, extra)
        n = len(r) - extra
        if self.gains:
            r[n] = self._pin(n) * np.mean(x[3 + len(self.names) :])
        if self.prior is not None:
            r[len(r) - 3 :] = self.prior.rows(np.clip(x, self.lo, self.hi))
        return r

    @staticmethod
    def _pin(n_rows: int) -> float:
        return math.sqrt(n_rows)  # V per unit mean log gain, over all rows

    def fit(
        self, x0: np.ndarray, iterations: int = 30, only: list[int] | None = None
    ) -> tuple[np.ndarray, dict]:
        """Levenberg-Marquardt on the normal equations (dense global block, diagonal gain
        block), on every entry or `only` those; returns x and {residual, jtj, sse, at_bound}."""
        x = np.clip(x0, self.lo, self.hi)
        r = self.residual(x)
        cost = r @ r
        lam = 1e-3
        jtj = np.eye(len(x))
        keep = None if only is None else np.isin(np.arange(len(x)), only)
        for _ in range(iterations):
            jtj, jtr = self._normal_equations(x, r, only)
            # an entry at a bound that the gradient pushes outward is held this iteration (an
            # active set): solving for it and clipping the step afterwards bends the others'
            # step, and the fit crawls along the bound (a curve's c at its prior bound took
            # 30 iterations at 1e-4 of the SSE each, the cap every time)
            free = ~(((x <= self.lo) & (jtr > 0)) | ((x >= self.hi) & (jtr < 0)))
            if keep is not None:
                free &= keep
            if not free.any():  # every entry held: no step can lower the cost
                break
            if not free.all():  # the other entries held: unit rows, no gradient
                jtj = np.where(free[:, None] & free[None, :], jtj, np.diag(~free * 1.0))
                jtr = np.where(free, jtr, 0.0)
            accepted = False
            for _ in range(6):
                a = jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12))
                try:
                    dx = -np.linalg.solve(a, jtr)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                x_new = np.clip(x + dx, self.lo, self.hi)
                r_new = self.residual(x_new)
                c_new = r_new @ r_new
                if c_new < cost:
                    rel = (cost - c_new) / max(cost, 1e-300)
                    x, r, cost, lam, accepted = x_new, r_new, c_new, lam / 10, True
                    break
                lam *= 10
            if not accepted or rel < 1e-9:
                break
        jtj, _ = self._normal_equations(x, r)
        g = 3 + len(self.names)
        objective = float(cost)
        if self.prior is not None:  # the prior's rows leave the residual and its SSE
            r = r[:-3]
            cost = float(r @ r)
        at_bound = [
            n
            for i, n in enumerate(self.names)
            if 3 + i in self.free_globals
            and min(abs(x[3 + i] - self.lo[3 + i]), abs(x[3 + i] - self.hi[3 + i]))
            < 0.2 * self.steps[3 + i]
        ]
        # residual, sse: the data (and the gains' pin), not the curve's prior (the BIC and the
        # intervals compare data); objective: what the fit minimized; jtj carries the prior
        return x, {"residual": r, "jtj": jtj, "sse": float(cost), "objective": objective,
                   "at_bound": at_bound, "g": g}  # fmt: skip

    def _normal_equations(
        self, x: np.ndarray, r: np.ndarray, only: list[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """J^T J and J^T r at x (residual r), J by forward differences: one column per free
        global entry (`only` those, where given), one simultaneous column for every log gain
        (each taxel's reading depends on its own gain), the prior's rows analytic. Every
        perturbed model runs side by side through the recordings once
        (`PressData.normal_equations`)."""
        g = 3 + len(self.names)
        nd = len(self.rows_taxel)  # data rows (the pin, if any, is the last entry)
        models, column, steps = [], [], []
        for i in self.free_globals:
            if only is not None and i not in only:
                continue
            step = self.steps[i] if x[i] + self.steps[i] <= self.hi[i] else -self.steps[i]
            xp = x.copy()
            xp[i] += step
            models.append(self.model(xp))
            column.append(i)
            steps.append(step)
        with_gains = self.gains and (only is None or any(i >= g for i in only))
        if with_gains:
            h = 1e-4
            xp = x.copy()
            xp[g:] += h
            models.append(self.model(xp))
            column.append(-1)
            steps.append(h)
        self.frames.n += len(models) * self.data.frames()
        jtj_g, jtr_g, gd, gr, gc = self.data.normal_equations(
            models, column, steps, r, g, self.v_max
        )
        p = len(x)
        jtj = np.zeros((p, p))
        jtr = np.zeros(p)
        jtj[:g, :g] = jtj_g
        jtr[:g] = jtr_g
        if self.prior is not None:  # the prior's rows, analytic: d row_i / d x_i = w_i
            pr = r[len(r) - 3 :]
            jtj[:3, :3] += np.diag(self.prior.w**2)
            jtr[:3] += self.prior.w * pr
        if with_gains:
            jtj[g:, g:] = np.diag(gd)
            jtr[g:] = gr
            jtj[:g, g:] = gc
            jtj[g:, :g] = gc.T
            w = self._pin(nd) / self.k  # the pin's derivative by each log gain
            jtj[g:, g:] += w * w
            jtr[g:] += w * r[nd]
        return jtj, jtr


def fit_with_line_search(
    f: TaxelFit, x0: np.ndarray, i: int, width_share: float = 0.15
) -> tuple[np.ndarray, dict]:
    """LM, then a bounded 1-D search on entry i (the new effect: thresholds such as a
    saturation or a dead zone have derivatives only where samples cross them), then LM again."""
    from scipy.optimize import minimize_scalar

    x, fi = f.fit(x0)
    if i not in f.free_globals:
        return x, fi
    lo, hi = f.lo[i], f.hi[i]
    width = width_share * (hi - lo)
    # a dead zone trades off against the curve's c at a fixed threshold c + delta: what tells
    # them apart is the voltage just above it (the jump delta leaves), so each value searched
    # gets the curve refitted (a profile along the valley, not a step across it)
    profiled = f.library[f.names[i - 3]].hook in STEP_HOOKS if i >= 3 else False
    best = {"objective": math.inf, "x": x}

    def sse(v: float) -> float:
        xv = x.copy()
        xv[i] = v
        if not profiled:
            return float(np.sum(f.residual(xv) ** 2))
        xv, fv = f.fit(xv, iterations=PROFILE_ITERATIONS, only=[0, 1, 2])
        if fv["objective"] < best["objective"]:
            best.update(objective=fv["objective"], x=xv)
        return fv["objective"]

    res = minimize_scalar(
        sse,
        bounds=(max(lo, x[i] - width), min(hi, x[i] + width)),
        method="bounded",
        options={"xatol": 1e-4 * (hi - lo)},
    )
    if res.fun < fi["objective"]:
        if profiled:
            x = best["x"].copy()
        else:
            x = x.copy()
            x[i] = res.x
        x, fi = f.fit(x)
    return x, fi


PROFILE_ITERATIONS = 3
"""LM iterations of the curve at each dead-zone value `fit_with_line_search` profiles."""


THRESHOLD_STARTS = 3
"""Starts fitted for a threshold effect (a saturation, a dead zone): the best grid points. The
curve trades off against a threshold (a dead zone against c) and its SSE is a staircase in
it, so from one start the fit keeps the grid point it started at: a 0.05 N dead zone came back
0.033 N (the grid point below) on one seed of ten, with structure left."""


def starts_for(
    f: TaxelFit, cur: TaxelFit, x_cur: np.ndarray, current: list[str], name, library
) -> list[np.ndarray]:
    """Starts for fitting the new effect `name` with the kept ones: the current fit's values
    for those, and for the new one the best of a grid (a threshold: the best
    `THRESHOLD_STARTS` grid points, each with the curve briefly refitted)."""
    g_cur = 3 + len(current)
    x0 = np.concatenate([x_cur[:g_cur], [library[name].param.null]])
    if f.gains:
        gains = x_cur[g_cur:] if cur.gains else np.zeros(f.k)
        x0 = np.concatenate([x0, gains])
    p = library[name].param
    if name == "taxel_gain_spread":
        x0[g_cur] = p.null
        return [x0]
    # a grid over the bounds; for thresholds each point with the curve refitted briefly (they
    # trade off against it: a dead zone against c, a saturation against a and b)
    threshold = library[name].hook in ("voltage_clip", "force_deadband")
    scored = []
    # a dead zone's grid is geometric (0.5% of its range up to all of it): a weak one (15 mN)
    # and a wide one (0.26 N) each have a grid point within a fifth of their value
    grid = (
        np.geomspace(p.hi / 200, p.hi, 13)
        if library[name].hook == "force_deadband"
        else np.linspace(p.lo, p.hi, 13)
    )
    for v in grid:
        if abs(v - p.null) < 1e-12:
            continue
        x = x0.copy()
        x[g_cur] = v
        if threshold:
            x, fi = f.fit(x, iterations=2, only=[0, 1, 2])
            sse = fi["objective"]
        else:
            sse = float(np.sum(f.residual(x) ** 2))
        scored.append((sse, len(scored), x))
    scored.sort(key=lambda t: (t[0], t[1]))
    return [x for _, _, x in scored[: THRESHOLD_STARTS if threshold else 1]]


def value_and_interval(f: TaxelFit, x, fi, name: str, n: int, n_eff: float):
    """The effect's value and its 95% half-width (Gauss-Newton covariance inflated by
    n / n_eff). For the gain spread: sigma = the per-taxel gains' spread, less the part their
    own uncertainty explains, with a chi-square interval over the K taxels (where the Gauss-
    Newton covariance is singular: the gains' raw spread and an infinite interval, so the
    candidate fails the interval gate with a number, not NaN)."""
    k = len(x)
    s2 = fi["sse"] / max(n - k, 1)
    free = np.array(f.free_globals + list(range(3 + len(f.names), k)))
    cov = np.full((k, k), np.inf)
    try:  # over the free entries (the gain spread's placeholder is held)
        cov[np.ix_(free, free)] = np.linalg.inv(fi["jtj"][np.ix_(free, free)]) * s2 * (n / n_eff)
    except np.linalg.LinAlgError:
        pass
    g = fi["g"]
    if name == "taxel_gain_spread":
        gains = np.exp(x[g:])
        # the estimates' own variance about their mean (the common mode is the curve's a)
        c = cov[g:, g:]
        with np.errstate(invalid="ignore"):  # inf - inf where the covariance is singular
            centered = np.diag(c) - 2 * c.mean(axis=1) + c.mean()
        var_est = float(np.mean(np.clip(centered, 0, None) * gains**2))
        if not math.isfinite(var_est):  # a singular Jacobian: the gains' errors are unknown
            return math.sqrt(float(np.var(gains, ddof=1))), math.inf
        var = max(float(np.var(gains, ddof=1)) - var_est, 0.0)
        sigma = math.sqrt(var)
        half = 1.96 * math.sqrt(var / (2 * max(len(gains) - 1, 1)) + var_est / len(gains))
        return sigma, half
    i = f.names.index(name)
    if f.library[name].hook in STEP_HOOKS:
        return float(x[3 + i]), profile_half_width(f, x, 3 + i, fi["objective"], s2 * n / n_eff)
    return float(x[3 + i]), 1.96 * math.sqrt(max(cov[3 + i, 3 + i], 0.0))


STEP_HOOKS = ("force_deadband",)
"""Effects whose voltages jump where a sample crosses the parameter (a dead zone's edge): the
SSE is a staircase in it, its derivative zero almost everywhere, so a Gauss-Newton interval
is meaningless; `profile_half_width` gives theirs."""


def profile_half_width(f: TaxelFit, x: np.ndarray, i: int, sse0: float, s2_eff: float) -> float:
    """The 95% half-width of entry i from its profile, the others held: how far it can move
    either way before the objective (`sse0` at x: the SSE and the curve's prior rows) rises by
    chi2(1, 0.95) = 3.84 noise variances (`s2_eff`: the variance inflated by n / n_eff).
    Steps outward (growing) to the first value over the limit, then bisects the crossing; the
    larger side is the half-width."""
    limit = sse0 + 3.84 * s2_eff
    span = f.hi[i] - f.lo[i]

    def sse(v: float) -> float:
        xv = x.copy()
        xv[i] = v
        return float(np.sum(f.residual(xv) ** 2))

    widths = []
    for sign in (-1.0, 1.0):
        ok, step, bad = 0.0, 1e-4 * span, None
        while bad is None:
            d = ok + step
            v = x[i] + sign * d
            if not f.lo[i] <= v <= f.hi[i]:
                break
            if sse(v) > limit:
                bad = d
            else:
                ok, step = d, step * 2.0
        if bad is None:  # the bound is inside the interval
            widths.append(abs((f.hi[i] if sign > 0 else f.lo[i]) - x[i]))
            continue
        for _ in range(12):
            mid = 0.5 * (ok + bad)
            if sse(x[i] + sign * mid) > limit:
                bad = mid
            else:
                ok = mid
        widths.append(bad)
    return float(max(widths))
