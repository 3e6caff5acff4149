"""The gap workflow for the taxels: tactile-press recordings against `calibration.taxel_model`.

1. The nominal model is the simulator's: one shared curve (a, b, c) for the fingertip, refitted
   to the fit recordings (dead and stuck taxels, flagged as in `calibration.tactile_fit`, are
   left out). Residuals are model minus measured voltage on every loaded sample (platform force
   > 0) of every taxel.
2. Diagnostics, before and after: bias, lag-1 autocorrelation, the residual while loading minus
   while unloading (hysteresis, creep), its trend during holds (creep), the spread of the
   per-taxel residual-vs-force slopes (gain spread), its correlation with the neighbours' load
   minus the taxel's own (crosstalk), its mean at high voltage (saturation) and at light load
   (a dead zone).
3. Every taxel effect of the library is fitted jointly with the curve (Levenberg-Marquardt on
   finite differences; `taxel_gain_spread` fits one gain per taxel, its Jacobian block taken
   from one simultaneous perturbation since each taxel's reading depends on its own gain; a
   multi-start over the effect's bounds, a 1-D search for thresholds) and scored as the
   joints' are (`calibration.gap`): BIC on the effective sample size (from the candidate's own
   residual), a 95% interval, the held-out RMSE, the bounds.
4. Greedy acceptance with the same gates, confounded runners-up marked `ambiguous`; one
   backward pass drops an effect that no longer improves BIC by 10 beside the others; the
   accepted set is refitted together.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.effects import Effect
from calibration.recordings import TactilePress
from calibration.selection import (
    backward_rejection,
    delta_bic,
    effective_n,
    every_trial,
    judge_round,
    lag1,
    split_trials,
    trial_counts,
)
from calibration.taxel_model import TaxelModel, press_voltage
from writing_rl.sim.params import SimParams

GAIN_BOUNDS = (0.5, 2.0)


class PressData:
    """The recordings' platform forces and voltages on the usable taxels, and the rows that
    count (loaded samples)."""

    def __init__(self, recs: list[TactilePress], use: np.ndarray):
        self.recs = recs
        self.use = use
        self.loaded = [r.force[:, use] > 0 for r in recs]

    def residual(self, voltages: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(
            [
                (v[:, self.use] - r.voltage[:, self.use])[m]
                for r, v, m in zip(self.recs, voltages, self.loaded, strict=True)
            ]  # fmt: skip
        )

    def taxel_of_rows(self) -> np.ndarray:
        """The usable-taxel index (0..K-1) of every residual row."""
        return np.concatenate([np.nonzero(m)[1] for m in self.loaded])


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


class TaxelFit:
    """Simulates press recordings for a parameter vector [log a, log b, c, effects..., (log
    gains [K] when `gains`)] and fits it."""

    def __init__(self, data: PressData, params: SimParams, names: list[str], library, gains):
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
        self.v_max = t.v_max
        self.rows_taxel = data.taxel_of_rows()

    def model(self, x: np.ndarray) -> TaxelModel:
        x = np.clip(x, self.lo, self.hi)
        g = len(self.names)
        effects = {n: float(v) for n, v in zip(self.names, x[3 : 3 + g], strict=True)}
        gains = None
        if self.gains:
            gains = np.ones(len(self.data.use))
            gains[self.data.use] = np.exp(x[3 + g :])
        return TaxelModel(math.exp(x[0]), math.exp(x[1]), float(x[2]), effects, gains)

    def simulate(self, x: np.ndarray, recs: list[TactilePress] | None = None) -> list[np.ndarray]:
        m, t = self.model(x), self.params.tactile
        recs = self.data.recs if recs is None else recs
        return [press_voltage(r.force, r.rate_hz, m, t.rows, t.cols, self.v_max) for r in recs]

    def residual(self, x: np.ndarray) -> np.ndarray:
        """The data residual (V); with per-taxel gains one more entry pins their mean log to 0
        (the curve's a carries the common scale)."""
        r = self.data.residual(self.simulate(x))
        if self.gains:
            r = np.append(r, self._pin(len(r)) * np.mean(x[3 + len(self.names) :]))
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
            if keep is not None:  # the other entries held: unit rows, no gradient
                jtj = np.where(keep[:, None] & keep[None, :], jtj, np.diag(~keep * 1.0))
                jtr = np.where(keep, jtr, 0.0)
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
        at_bound = [
            n
            for i, n in enumerate(self.names)
            if 3 + i in self.free_globals
            and min(abs(x[3 + i] - self.lo[3 + i]), abs(x[3 + i] - self.hi[3 + i]))
            < 0.2 * self.steps[3 + i]
        ]
        return x, {"residual": r, "jtj": jtj, "sse": float(cost), "at_bound": at_bound, "g": g}

    def _normal_equations(
        self, x: np.ndarray, r: np.ndarray, only: list[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        g = 3 + len(self.names)
        nd = len(self.rows_taxel)  # data rows (the pin, if any, is the last entry)
        rd = r[:nd]
        jg = np.zeros((nd, g))
        for i in self.free_globals:
            if only is not None and i not in only:
                continue
            step = self.steps[i] if x[i] + self.steps[i] <= self.hi[i] else -self.steps[i]
            xp = x.copy()
            xp[i] += step
            jg[:, i] = (self.residual(xp)[:nd] - rd) / step
        p = len(x)
        jtj = np.zeros((p, p))
        jtr = np.zeros(p)
        jtj[:g, :g] = jg.T @ jg
        jtr[:g] = jg.T @ rd
        if self.gains and (only is None or any(i >= g for i in only)):
            h = 1e-4
            xp = x.copy()
            xp[g:] += h
            jd = (self.residual(xp)[:nd] - rd) / h  # row i: d r_i / d log g_(taxel of row i)
            tax = self.rows_taxel
            jtj[g:, g:] = np.diag(np.bincount(tax, jd * jd, self.k))
            jtr[g:] = np.bincount(tax, jd * rd, self.k)
            cross = np.stack([np.bincount(tax, jg[:, i] * jd, self.k) for i in range(g)])
            jtj[:g, g:] = cross
            jtj[g:, :g] = cross.T
            w = self._pin(nd) / self.k  # the pin's derivative by each log gain
            jtj[g:, g:] += w * w
            jtr[g:] += w * r[nd]
        return jtj, jtr


def diagnostics(data: PressData, voltages: list[np.ndarray], params: SimParams) -> dict:
    """Residual statistics pooled over the recordings' loaded samples (see the module doc)."""
    from writing_rl.sim.tactile import neighbour_matrix

    t = params.tactile
    nb = neighbour_matrix(t.rows, t.cols)
    rs, dfs, fs, vs, holds, nbd, tax = [], [], [], [], [], [], []
    for r, v, m in zip(data.recs, voltages, data.loaded, strict=True):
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
    r, df, f, v = (np.concatenate(a) for a in (rs, dfs, fs, vs))
    hold, nbdiff, tax = np.concatenate(holds), np.concatenate(nbd), np.concatenate(tax)
    flat = np.concatenate([x for x in rs])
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
        "neighbour_correlation": _corr(r, nbdiff),
        "high_voltage_residual_V": _mean(r[hi_v]),
        "light_load_residual_V": _mean(r[light]),
        "noise_floor_V": independent_floor(
            [(vv - rr.voltage)[:, data.use] for rr, vv in zip(data.recs, voltages, strict=True)],
            data.loaded,
        ),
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


def _mean(a: np.ndarray) -> float:
    return float(a.mean()) if a.size else 0.0


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    sel = np.abs(b) > 1e-9
    if sel.sum() < 3 or np.std(a[sel]) == 0:
        return 0.0
    return float(np.corrcoef(a[sel], b[sel])[0, 1])


def run_tactile_gap(
    recs: list[TactilePress],
    params: SimParams,
    library: dict[str, Effect],
    max_effects: int = 3,
    progress: bool = True,
) -> dict:
    """The taxel half of `calibration.gap.run_gap` (same report keys)."""
    from tqdm import tqdm

    fit_recs, held, test = split_trials(recs, "tactile")
    use, flags = usable_taxels(recs)
    fit_data, held_data = PressData(fit_recs, use), PressData(held, use)
    # every recording once: the fit trials, the validation trial, the test trial if distinct
    all_recs = every_trial(fit_recs, held, test)
    extra = all_recs[len(fit_recs) :]
    names = [n for n in library if library[n].subsystem == "taxels"]
    tp = params.tactile
    x_given = np.array([math.log(tp.curve_a), math.log(tp.curve_b), tp.curve_c])

    def fitter(free: list[str], data: PressData = fit_data) -> TaxelFit:
        return TaxelFit(data, params, free, library, "taxel_gain_spread" in free)

    nominal = fitter([])
    before_all = nominal.simulate(x_given) + nominal.simulate(x_given, extra)
    diag_before = diagnostics(PressData(all_recs, use), before_all, params)
    x_cur, info = nominal.fit(x_given)
    current: list[str] = []
    n = len(info["residual"])

    def model_n_eff(f: TaxelFit, x: np.ndarray) -> float:
        """`effective_n` from the model's own residual (in time, per taxel)."""
        sims = f.simulate(x)
        return effective_n(n, [(v - r.voltage)[:, use] for r, v in zip(fit_recs, sims,
                                                                       strict=True)])  # fmt: skip

    def held_rmse(f: TaxelFit, x: np.ndarray) -> float:
        r = held_data.residual(f.simulate(x, held))
        return float(np.sqrt(np.mean(r**2)))

    def n_params(free: list[str]) -> int:
        """The curve and one per effect: the per-taxel gains count as a random effect whose
        one parameter is their spread sigma (127 free gains in the penalty would let the
        autocorrelation that another missing effect leaves veto them; the held-out gate and
        sigma's interval are what guard against fitting noise with them)."""
        return 3 + len(free)

    accepted, rejected = [], []
    base_sse, base_k, base_held = info["sse"], 3, held_rmse(nominal, x_cur)
    cur_fit = nominal
    bar = tqdm(total=max_effects * len(names), desc="gap taxels", disable=not progress)
    for _ in range(max_effects):
        candidates = []
        for name in [n for n in names if n not in current]:
            free = current + [name]
            f = fitter(free)
            fits = [
                _fit_with_line_search(f, x0, 3 + len(current))
                for x0 in _starts(f, cur_fit, x_cur, current, name, library)
            ]
            x, fi = min(fits, key=lambda xf: xf[1]["sse"])
            k = n_params(free)
            n_eff = model_n_eff(f, x)
            d_bic = delta_bic(fi["sse"], k, base_sse, base_k, n_eff)
            value, half = _value_and_interval(f, x, fi, name, n, n_eff)
            p = library[name].param
            h = held_rmse(f, x)
            gates = {
                "delta_bic": d_bic <= -10,
                "interval_excludes_null": abs(value - p.null) > half,
                "held_out_improves_10pct": h <= 0.9 * base_held,
                "not_at_bound": name not in fi["at_bound"],
            }
            candidates.append(
                {
                    "name": name,
                    "fit": f,
                    "x": x,
                    "sse": fi["sse"],
                    "dbic": d_bic,
                    "value": value,
                    "ci": [value - half, value + half],
                    "held_rmse": h,
                    "gates": gates,
                    "k": k,
                    "n_eff": n_eff,
                }
            )
            bar.update(1)
        best, entry, rejected_now = judge_round(
            candidates, library, len(accepted) + 1, "V", base_held
        )
        rejected += rejected_now
        if best is None:
            break
        accepted.append(entry)
        current = current + [best["name"]]
        cur_fit, x_cur = best["fit"], best["x"]
        base_sse, base_k, base_held = best["sse"], best["k"], best["held_rmse"]
    bar.close()
    # one backward pass: an effect that no longer earns its place beside the others is dropped
    for name in list(current) if len(current) > 1 else []:
        rest = [c for c in current if c != name]
        f = fitter(rest)
        i = current.index(name)
        g = 3 + len(current)
        x0 = np.concatenate([x_cur[: 3 + i], x_cur[3 + i + 1 : g]])
        if f.gains:
            x0 = np.concatenate([x0, x_cur[g:]])
        x, fi = f.fit(x0)
        n_eff = model_n_eff(cur_fit, x_cur)
        d_bic = delta_bic(base_sse, base_k, fi["sse"], n_params(rest), n_eff)
        if d_bic > -10:
            current, cur_fit, x_cur = rest, f, x
            base_sse, base_k = fi["sse"], n_params(rest)
            accepted = [e for e in accepted if e["name"] != name]
            rejected.append(backward_rejection(name, "taxels", d_bic))
    if len(current) > 1:
        x_cur = _refit_accepted(cur_fit, x_cur, current, accepted, held_data, held, n, model_n_eff)
    after_all = cur_fit.simulate(x_cur) + cur_fit.simulate(x_cur, extra)
    all_data = PressData(all_recs, use)
    diag_after = diagnostics(all_data, after_all, params)
    # the gap on the untouched test trial (the last recording)
    before_test, after_test, measured = before_all[-1], after_all[-1], test[0].voltage
    test_loaded = PressData(test, use).loaded
    m = test_loaded[0]
    res_b = (before_test - measured)[:, use][m]
    res_a = (after_test - measured)[:, use][m]
    floor = independent_floor([(after_test - measured)[:, use]], test_loaded)
    rmse_b, rmse_a = float(np.sqrt(np.mean(res_b**2))), float(np.sqrt(np.mean(res_a**2)))
    channel = f"{test[0].finger}:taxels"
    common = common_mode_ratio(
        [(v - r.voltage)[:, use] for r, v in zip(all_recs, after_all, strict=True)],
        all_data.loaded,
    )
    final, floor_all = diag_after["rmse_V"], diag_after["noise_floor_V"]
    model = cur_fit.model(x_cur)
    fitted = {"curve_a": model.a, "curve_b": model.b, "curve_c": model.c, **model.effects}
    if model.gains is not None:
        fitted["taxel_gain_spread"] = next(e["params"]["sigma"]["value"] for e in accepted
                                           if e["name"] == "taxel_gain_spread")  # fmt: skip
    return {
        "effects": accepted,
        "rejected": rejected,
        "gap": {
            channel: {
                "held_out_rmse_before_V": rmse_b,
                "held_out_rmse_after_V": rmse_a,
                "shrink": rmse_b / max(rmse_a, 1e-12),
                "noise_floor_V": floor,
            }
        },
        "unexplained": {
            "structure_remains": bool(common > COMMON_MODE_LIMIT),
            "common_mode_ratio": common,
            "test": "the taxels' mean residual against independent noise (1 = none in common)",
            "residual_variance_share": max(0.0, 1.0 - 1.0 / max(common, 1e-12)),
            "rmse_V": final,
            "noise_floor_V": floor_all,
            "lag1_autocorrelation": diag_after["lag1_autocorrelation"],
        },
        "diagnostics": {"before": diag_before, "after": diag_after},
        "fitted": fitted,
        "taxel_flags": {f: int(sum(x == f for x in flags)) for f in ("ok", "dead", "stuck")},
        "recordings": trial_counts(fit_recs, held, test),
        "_traces": {
            "before": before_test[:, use],
            "after": after_test[:, use],
            "measured": measured[:, use],
            "t": test[0].t,
        },
    }


def _refit_accepted(f, x, current, accepted, held_data, held, n, model_n_eff) -> np.ndarray:
    """Step 5: the accepted set refitted together, each effect in turn given a bounded 1-D
    search (a greedy round can leave an earlier effect in a local minimum that a later one
    explains better: hysteresis fitted before creep), then LM on all; the accepted entries get
    the final values, intervals and held-out RMSE."""
    fi = None
    for i in range(len(current)):
        x, fi = _fit_with_line_search(f, x, 3 + i, width_share=0.5)
    if fi is None:
        return x
    n_eff = model_n_eff(f, x)
    h = float(np.sqrt(np.mean(held_data.residual(f.simulate(x, held)) ** 2)))
    for e, name in zip(accepted, current, strict=True):
        value, half = _value_and_interval(f, x, fi, name, n, n_eff)
        ((pname, p),) = e["params"].items()
        e["params"][pname] = {**p, "value": value, "ci95": [value - half, value + half]}
        e["evidence"]["held_out_rmse_after_V"] = h
        e["evidence"]["refitted_with"] = [c for c in current if c != name]
    return x


def _fit_with_line_search(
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

    def sse(v: float) -> float:
        xv = x.copy()
        xv[i] = v
        return float(np.sum(f.residual(xv) ** 2))

    res = minimize_scalar(
        sse,
        bounds=(max(lo, x[i] - width), min(hi, x[i] + width)),
        method="bounded",
        options={"xatol": 1e-4 * (hi - lo)},
    )
    if res.fun < fi["sse"]:
        x = x.copy()
        x[i] = res.x
        x, fi = f.fit(x)
    return x, fi


THRESHOLD_STARTS = 3
"""Starts fitted for a threshold effect (a saturation, a dead zone): the best grid points. The
curve trades off against a threshold (a dead zone against c) and its SSE is a staircase in
it, so from one start the fit keeps the grid point it started at: a 0.05 N dead zone came back
0.033 N (the grid point below) on one seed of ten, with structure left."""


def _starts(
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
    for v in np.linspace(p.lo, p.hi, 13):
        if abs(v - p.null) < 1e-12:
            continue
        x = x0.copy()
        x[g_cur] = v
        if threshold:
            x, fi = f.fit(x, iterations=2, only=[0, 1, 2])
            sse = fi["sse"]
        else:
            sse = float(np.sum(f.residual(x) ** 2))
        scored.append((sse, len(scored), x))
    scored.sort(key=lambda t: (t[0], t[1]))
    return [x for _, _, x in scored[: THRESHOLD_STARTS if threshold else 1]]


def _value_and_interval(f: TaxelFit, x, fi, name: str, n: int, n_eff: float):
    """The effect's value and its 95% half-width (Gauss-Newton covariance inflated by
    n / n_eff). For the gain spread: sigma = the per-taxel gains' spread, less the part their
    own uncertainty explains, with a chi-square interval over the K taxels."""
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
        centered = np.diag(c) - 2 * c.mean(axis=1) + c.mean()
        var_est = float(np.mean(np.clip(centered, 0, None) * gains**2))
        var = max(float(np.var(gains, ddof=1)) - var_est, 0.0)
        sigma = math.sqrt(var)
        half = 1.96 * math.sqrt(var / (2 * max(len(gains) - 1, 1)) + var_est / len(gains))
        return sigma, half
    i = f.names.index(name)
    if f.library[name].hook in STEP_HOOKS:
        return float(x[3 + i]), _profile_half_width(f, x, 3 + i, fi["sse"], s2 * n / n_eff)
    return float(x[3 + i]), 1.96 * math.sqrt(max(cov[3 + i, 3 + i], 0.0))


STEP_HOOKS = ("force_deadband",)
"""Effects whose voltages jump where a sample crosses the parameter (a dead zone's edge): the
SSE is a staircase in it, its derivative zero almost everywhere, so a Gauss-Newton interval
is meaningless; `_profile_half_width` gives theirs."""


def _profile_half_width(f: TaxelFit, x: np.ndarray, i: int, sse0: float, s2_eff: float) -> float:
    """The 95% half-width of entry i from its profile, the others held: how far it can move
    either way before the SSE rises by chi2(1, 0.95) = 3.84 noise variances (`s2_eff`: the
    variance inflated by n / n_eff). Steps outward (growing) to the first value over the limit,
    then bisects the crossing; the larger side is the half-width."""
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
