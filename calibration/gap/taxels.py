"""The gap workflow for the taxels: tactile-press recordings against `calibration.taxel_model`
(the refit: `calibration.gap.taxel_refit`); `run_tactile_gap` is the taxel half of
`calibration.gap.workflow.run_gap`.

1. The nominal model is the simulator's: one shared curve (a, b, c) for the fingertip, refitted
   to the fit recordings (dead and stuck taxels, flagged as in `calibration.tactile_fit`, are
   left out). Residuals are model minus measured voltage on every counted sample of every
   taxel (`taxel_refit.counted_samples`: platform force > 0, and the lit stretches of a
   loaded taxel's unloaded neighbours, where crosstalk shows).
2. Diagnostics, before and after (`calibration.gap.diagnostics`): bias, lag-1
   autocorrelation, the residual while loading minus while unloading (hysteresis, creep), its
   trend during holds (creep), the spread of the per-taxel residual-vs-force slopes (gain
   spread), its correlation with the neighbours' load minus the taxel's own (crosstalk), its
   mean at high voltage (saturation) and at light load (a dead zone).
3. Every taxel effect of the library is fitted jointly with the curve (Levenberg-Marquardt on
   finite differences; `taxel_gain_spread` fits one gain per taxel, its Jacobian block taken
   from one simultaneous perturbation since each taxel's reading depends on its own gain; a
   multi-start over the effect's bounds, a 1-D search for thresholds) and scored as the
   joints' are (`calibration.gap.joints`): BIC on the effective sample size (from the
   candidate's own residual), a 95% interval, the held-out RMSE, the bounds.
4. Greedy acceptance with the same gates (`calibration.gap.selection`), confounded runners-up
   marked `ambiguous`; one backward pass drops an effect that no longer improves BIC by 10
   beside the others; the accepted set is refitted together. What remains is judged by the
   taxels' common-mode ratio (`calibration.gap.structure`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calibration.effects import Effect
from calibration.gap.diagnostics import taxel_diagnostics
from calibration.gap.noise_floor import taxel_hold_noise_floor
from calibration.gap.selection import (
    BIC_GATE,
    backward_rejection,
    candidate_gates,
    delta_bic,
    effective_n,
    every_trial,
    judge_round,
    profile_interval,
    profile_limit,
    split_trials,
    trial_counts,
)
from calibration.gap.structure import COMMON_MODE_LIMIT, common_mode_ratio
from calibration.gap.taxel_refit import (
    CurvePrior,
    FrameCount,
    PressData,
    TaxelFit,
    fit_with_line_search,
    starts_for,
    usable_taxels,
    value_and_interval,
)
from calibration.recordings import TactilePress
from calibration.taxel_model import CREEP_TIME
from writing_rl.sim.params import SimParams


class TaxelTrials:
    """The press recordings of one taxel workflow, split (`split_trials`), on the usable taxels;
    `n` is the data rows of a fit's residual (set from the nominal fit)."""

    def __init__(self, recs: list[TactilePress], params: SimParams, library: dict[str, Effect]):
        self.fit, self.held, self.test = split_trials(recs, "tactile")
        self.use, self.flags = usable_taxels(recs)
        grid = (params.tactile.rows, params.tactile.cols)
        self.fit_data = PressData(self.fit, self.use, grid)
        self.held_data = PressData(self.held, self.use, grid)
        # every recording once: the fit trials, the validation trial, the test trial if distinct
        self.all = every_trial(self.fit, self.held, self.test)
        self.extra = self.all[len(self.fit) :]
        self.params, self.library = params, library
        self.n = 0
        self.creep_time = CREEP_TIME  # s: creep's time constant in every fit (`profile_creep_time`)
        self.prior: CurvePrior | None = None
        """The given curve's prior in every fit (set once the noise is known)."""
        self.frames = FrameCount()
        """The frames every fit made here (`fitter`) simulated: the workflow's work (`work`)."""

    def data(self, recs: list[TactilePress]) -> PressData:
        """`recs`' counted samples on the usable taxels."""
        return PressData(recs, self.use, (self.params.tactile.rows, self.params.tactile.cols))

    def fitter(self, free: list[str]) -> TaxelFit:
        """A fit of the curve with the effects `free` on the fit recordings (per-taxel gains
        where the gain spread is among them), creep at `creep_time` (the default until
        `profile_creep_time` fitted one)."""
        f = TaxelFit(self.fit_data, self.params, free, self.library,
                     "taxel_gain_spread" in free, self.prior, self.frames)  # fmt: skip
        f.creep_time = self.creep_time
        return f

    def work(self) -> dict:
        """What the workflow's fits cost so far: the frames they simulated, and that over the
        recordings' frames (`passes`: how many times the model ran over every recording; a
        workflow whose cost is linear in the frames keeps it as the recordings grow)."""
        simulated = self.frames.n
        frames = sum(len(r.force) for r in self.all)
        return {"simulated_frames": int(simulated), "recording_frames": int(frames),
                "passes": simulated / max(frames, 1)}  # fmt: skip

    def simulate_all(self, f: TaxelFit, x: np.ndarray) -> list[np.ndarray]:
        """Voltages [T, taxels] for every recording (`all`), for parameters x of `f`."""
        return f.simulate(x) + f.simulate(x, self.extra)

    def model_n_eff(self, f: TaxelFit, x: np.ndarray) -> float:
        """`effective_n` from the model's own residual (in time, per taxel)."""
        sims = f.simulate(x)
        residuals = [(v - r.voltage)[:, self.use] for r, v in zip(self.fit, sims, strict=True)]
        return effective_n(self.n, residuals)

    def held_rmse(self, f: TaxelFit, x: np.ndarray) -> float:
        """The model's RMSE (V) on the validation trial's counted samples."""
        r = self.held_data.residual(f.simulate(x, self.held))
        return float(np.sqrt(np.mean(r**2)))


def n_params(free: list[str]) -> int:
    """The curve and one per effect: the per-taxel gains count as a random effect whose
    one parameter is their spread sigma (127 free gains in the penalty would let the
    autocorrelation that another missing effect leaves veto them; the held-out gate and
    sigma's interval are what guard against fitting noise with them)."""
    return 3 + len(free)


@dataclass
class Selection:
    """Where the greedy selection stands: the effects in the model (`names`, in the order of
    its parameter vector), its fit and parameters, its data SSE, parameter count and held-out
    RMSE (V), and the report entries so far."""

    names: list[str]
    fit: TaxelFit
    x: np.ndarray
    sse: float
    k: int
    held: float
    accepted: list[dict] = field(default_factory=list)
    rejected: list[dict] = field(default_factory=list)


def run_tactile_gap(
    recs: list[TactilePress],
    params: SimParams,
    library: dict[str, Effect],
    max_effects: int = 3,
    progress: bool = True,
) -> dict:
    """The taxel half of `calibration.gap.workflow.run_gap` (same report keys)."""
    trials = TaxelTrials(recs, params, library)
    names = [n for n in library if library[n].subsystem == "taxels"]
    tp = params.tactile
    x_given = np.array([math.log(tp.curve_a), math.log(tp.curve_b), tp.curve_c])
    before_all = trials.simulate_all(trials.fitter([]), x_given)
    diag_before = taxel_diagnostics(trials.data(trials.all), before_all, params)
    # every fit keeps the curve near the given one (`CURVE_PRIOR_SD`), weighed by the noise
    # (the holds' floor under the given curve, `_noise_floor`): a wider dead zone cannot hide
    # in c
    noise = _noise_floor(trials, before_all, diag_before["noise_floor_V"])["noise_floor_V"]
    trials.prior = CurvePrior(x_given, noise)
    nominal = trials.fitter([])
    x_cur, info = nominal.fit(x_given)
    trials.n = len(info["residual"])
    sel = Selection([], nominal, x_cur, info["sse"], 3, trials.held_rmse(nominal, x_cur))
    _forward_rounds(trials, sel, names, max_effects, progress)
    _backward_pass(trials, sel)
    creep_time = None
    if "taxel_creep" in sel.names:  # its time constant again, with every effect accepted
        creep_time, sel.x, sel.sse = profile_creep_time(trials, sel.fit, sel.x)
    if len(sel.names) > 1 or creep_time is not None:
        sel.x = _refit_accepted(trials, sel)
    if creep_time is not None:
        entry = next(e for e in sel.accepted if e["name"] == "taxel_creep")
        entry["time_constant_s"] = creep_time
    return _taxel_report(trials, sel, before_all, diag_before)


CREEP_TIME_MIN = 0.1
"""s: the shortest creep time constant tried (5 frames at 50 Hz)."""
CREEP_TIME_HOLDS = 3.0
"""The longest creep time constant tried is this many times the recordings' longest hold: a
hold shows the lag's curvature up to about that; beyond it creep's share and time constant
trade off (the drift over a hold is only their ratio), and the report says the time constant
is at least the range's end."""
CREEP_TIME_BANK = 9
"""Time constants in the first, log-spaced pass over the range; a bounded search between the
best one's neighbours refines it."""


def longest_hold_s(recs: list[TactilePress]) -> float:
    """The longest stretch (s) of any recording over which the platform force is constant on
    every taxel and loads some."""
    best = 0.0
    for r in recs:
        steady = np.all(np.abs(np.diff(r.force, axis=0)) < 1e-9, axis=1)
        steady &= r.force[1:].max(axis=1) > 0
        run = longest = 0
        for s in steady:
            run = run + 1 if s else 0
            longest = max(longest, run)
        best = max(best, longest / r.rate_hz)
    return best


def profile_creep_time(
    trials: TaxelTrials, f: TaxelFit, x0: np.ndarray
) -> tuple[dict, np.ndarray, float]:
    """Creep's time constant for fit `f` (its effects include `taxel_creep`), profiled: the
    model refitted (LM on every entry, from x0) at each of `CREEP_TIME_BANK` time constants
    log-spaced from `CREEP_TIME_MIN` to `CREEP_TIME_HOLDS` x the fit recordings' longest hold,
    then a bounded search between the best one's neighbours. `f` and `trials` keep the best
    time constant; returns (the report entry, its parameters, their SSE). The 95% interval
    is where the profile's SSE stays within chi2(1, 0.95) = 3.84 noise variances of its
    minimum (the variance inflated by n / n_eff, as for the effects' own intervals); an end
    the profile does not cross within the range is None."""
    from scipy.optimize import minimize_scalar

    hold = longest_hold_s(trials.fit)
    top = max(CREEP_TIME_HOLDS * hold, 2.0 * CREEP_TIME_MIN)
    profile: dict[float, tuple[float, np.ndarray]] = {}

    def sse_at(tau: float) -> float:
        if tau not in profile:
            f.creep_time = tau
            x, fi = f.fit(x0, iterations=10)
            profile[tau] = (fi["sse"], x)
        return profile[tau][0]

    bank = np.geomspace(CREEP_TIME_MIN, top, CREEP_TIME_BANK)
    sses = [sse_at(float(t)) for t in bank]
    i = int(np.argmin(sses))
    lo, hi = bank[max(i - 1, 0)], bank[min(i + 1, len(bank) - 1)]
    minimize_scalar(lambda lt: sse_at(float(np.exp(lt))), bounds=(np.log(lo), np.log(hi)),
                    method="bounded", options={"xatol": 1e-4})  # fmt: skip
    tau = min(profile, key=lambda t: profile[t][0])
    sse, x = profile[tau]
    f.creep_time = trials.creep_time = tau
    n = max(trials.n, len(x) + 1)
    limit = profile_limit(sse, sse, n, len(x), trials.model_n_eff(f, x))
    taus = np.array(sorted(profile))
    values = np.array([profile[t][0] for t in taus])
    entry = {
        "value": float(tau),
        "ci95": profile_interval(taus, values, tau, limit),
        "unit": "s",
        "searched_s": [float(bank[0]), float(bank[-1])],
        "longest_hold_s": hold,
        "at_range_end": bool(tau >= 0.99 * bank[-1] or tau <= 1.01 * bank[0]),
    }
    return entry, x, sse


def _forward_rounds(
    trials: TaxelTrials, sel: Selection, names: list[str], max_effects: int, progress: bool
) -> None:
    """Up to `max_effects` rounds: fit every effect not yet in the model with those that are,
    and accept the best that passes every gate (`judge_round`); stop at a round where none
    does."""
    from tqdm import tqdm

    bar = tqdm(total=max_effects * len(names), desc="gap taxels", disable=not progress)
    for _ in range(max_effects):
        candidates = []
        for name in [n for n in names if n not in sel.names]:
            candidates.append(_candidate(trials, sel, name))
            bar.update(1)
        best, entry, rejected_now = judge_round(
            candidates, trials.library, len(sel.accepted) + 1, "V", sel.held
        )
        sel.rejected += rejected_now
        if best is None:
            break
        sel.accepted.append(entry)
        sel.names = sel.names + [best["name"]]
        sel.fit, sel.x = best["fit"], best["x"]
        sel.sse, sel.k, sel.held = best["sse"], best["k"], best["held_rmse"]
        trials.creep_time = sel.fit.creep_time  # creep's, where the accepted fit has it
    bar.close()


def _candidate(trials: TaxelTrials, sel: Selection, name: str) -> dict:
    """Effect `name` fitted with the curve and the effects already in the model, from its
    starts (`starts_for`; the lowest SSE wins), scored against the current model: a
    candidate for `judge_round`."""
    library = trials.library
    free = sel.names + [name]
    f = trials.fitter(free)
    fits = [
        fit_with_line_search(f, x0, 3 + len(sel.names))
        for x0 in starts_for(f, sel.fit, sel.x, sel.names, name, library)
    ]
    x, fi = min(fits, key=lambda xf: xf[1]["sse"])
    creep_time = None
    if name == "taxel_creep":  # its time constant with its share, before it is judged
        creep_time, x, _ = profile_creep_time(trials, f, x)
        x, fi = f.fit(x, iterations=1)
    k = n_params(free)
    n_eff = trials.model_n_eff(f, x)
    d_bic = delta_bic(fi["sse"], k, sel.sse, sel.k, n_eff)
    value, half = value_and_interval(f, x, fi, name, trials.n, n_eff)
    h = trials.held_rmse(f, x)
    null = library[name].param.null
    return {
        "name": name,
        "fit": f,
        "x": x,
        "sse": fi["sse"],
        "dbic": d_bic,
        "value": value,
        "ci": [value - half, value + half],
        "held_rmse": h,
        "gates": candidate_gates(d_bic, value, half, null, h, sel.held, name in fi["at_bound"]),
        "k": k,
        "n_eff": n_eff,
        "creep_time": creep_time,
    }


def _backward_pass(trials: TaxelTrials, sel: Selection) -> None:
    """One backward pass: each accepted effect (where there are several) refitted away in turn
    (the others from their current values), and dropped where it no longer earns its place
    beside the others (BIC on the full model's effective sample size)."""
    for name in list(sel.names) if len(sel.names) > 1 else []:
        current = sel.names
        rest = [c for c in current if c != name]
        f = trials.fitter(rest)
        i = current.index(name)
        g = 3 + len(current)
        x0 = np.concatenate([sel.x[: 3 + i], sel.x[3 + i + 1 : g]])
        if f.gains:
            x0 = np.concatenate([x0, sel.x[g:]])
        x, fi = f.fit(x0)
        n_eff = trials.model_n_eff(sel.fit, sel.x)
        d_bic = delta_bic(sel.sse, sel.k, fi["sse"], n_params(rest), n_eff)
        if d_bic > BIC_GATE:
            sel.names, sel.fit, sel.x = rest, f, x
            sel.sse, sel.k = fi["sse"], n_params(rest)
            sel.accepted = [e for e in sel.accepted if e["name"] != name]
            sel.rejected.append(backward_rejection(name, "taxels", d_bic))


def _refit_accepted(trials: TaxelTrials, sel: Selection) -> np.ndarray:
    """The last step: the accepted set refitted together, each effect in turn given a bounded
    1-D search (a greedy round can leave an earlier effect in a local minimum that a later one
    explains better: hysteresis fitted before creep), then LM on all; the accepted entries get
    the final values, intervals and held-out RMSE. Returns the refitted parameters."""
    f, x, current = sel.fit, sel.x, sel.names
    fi = None
    for i in range(len(current)):
        x, fi = fit_with_line_search(f, x, 3 + i, width_share=0.5)
    if fi is None:
        return x
    n_eff = trials.model_n_eff(f, x)
    h = trials.held_rmse(f, x)
    for e, name in zip(sel.accepted, current, strict=True):
        value, half = value_and_interval(f, x, fi, name, trials.n, n_eff)
        ((pname, p),) = e["params"].items()
        e["params"][pname] = {**p, "value": value, "ci95": [value - half, value + half]}
        e["evidence"]["held_out_rmse_after_V"] = h
        e["evidence"]["refitted_with"] = [c for c in current if c != name]
    return x


def _taxel_report(
    trials: TaxelTrials, sel: Selection, before_all: list[np.ndarray], diag_before: dict
) -> dict:
    """The taxels' part of the report for the selected model: diagnostics after, the
    common-mode test on every recording and the gap on the untouched test trial."""
    use, test = trials.use, trials.test
    after_all = trials.simulate_all(sel.fit, sel.x)
    all_data = trials.data(trials.all)
    diag_after = taxel_diagnostics(all_data, after_all, trials.params)
    before_test, after_test, measured = before_all[-1], after_all[-1], test[0].voltage
    common = common_mode_ratio(
        [(v - r.voltage)[:, use] for r, v in zip(trials.all, after_all, strict=True)],
        all_data.loaded,
    )
    floor = _noise_floor(trials, after_all, diag_after["noise_floor_V"])
    model = sel.fit.model(sel.x)
    fitted = {"curve_a": model.a, "curve_b": model.b, "curve_c": model.c, **model.effects}
    if "taxel_creep" in model.effects:
        fitted["creep_time_s"] = model.creep_time
    if model.gains is not None:
        fitted["taxel_gain_spread"] = next(e["params"]["sigma"]["value"] for e in sel.accepted
                                           if e["name"] == "taxel_gain_spread")  # fmt: skip
    return {
        "effects": sel.accepted,
        "rejected": sel.rejected,
        "gap": _test_gap(trials, before_test, after_test, floor["noise_floor_V"]),
        "unexplained": {
            "structure_remains": bool(common > COMMON_MODE_LIMIT or floor["exceeded"]),
            "common_mode_ratio": common,
            "test": "the taxels' mean residual against independent noise (1 = none in common), "
            "and the residual against the hold floor (per taxel too)",
            "residual_variance_share": max(
                0.0, 1.0 - 1.0 / max(common, 1e-12), 1.0 - 1.0 / floor["residual_over_floor"] ** 2
            ),
            "rmse_V": diag_after["rmse_V"],
            "noise_floor_V": floor["noise_floor_V"],
            "noise_floor": floor,
            "lag1_autocorrelation": diag_after["lag1_autocorrelation"],
        },
        "diagnostics": {"before": diag_before, "after": diag_after},
        "fitted": fitted,
        "taxel_flags": {f: int(sum(x == f for x in trials.flags)) for f in ("ok", "dead", "stuck")},
        "recordings": trial_counts(trials.fit, trials.held, test),
        "work": trials.work(),
        "_traces": {
            "before": before_test[:, use],
            "after": after_test[:, use],
            "measured": measured[:, use],
            "t": test[0].t,
        },
    }


TAXEL_EXCESS_LIMIT = 1.10
"""The taxels' residual RMS over their hold floor above which the model misses something
(`_noise_floor`). Measured on the protocol's presses (seed 0): the controls (white, AR(1) 0.9)
and creep and the gain spread fitted 0.97-1.00; per-taxel curves 2-5% apart around the shared
one 3.1-3.2, the residual-based floor then 1.00 (the issue's blind spot: 16 mV against 5 mV of
noise called the floor)."""
TAXEL_ABOVE_SHARE = 0.25
"""The share of taxels whose own residual RMS exceeds `TAXEL_ABOVE_FACTOR` x the floor above
which the report says the shared curve does not fit them (each taxel its own misfit: per-
taxel curves, `inhand calibrate tactile`); measured with noise alone (the controls and
in-library fits above) the largest taxel stood 1.06-1.12x the floor."""
TAXEL_ABOVE_FACTOR = 1.5


def _noise_floor(trials: TaxelTrials, sims: list[np.ndarray], independent_v: float) -> dict:
    """The floor the taxels' residual is judged against: from the presses' holds
    (`taxel_hold_noise_floor`: a curve or gain misfit is constant on a hold, so the wiggle
    there is the noise alone), or, where they hold too little, the taxels' deviations from
    their common mean (`independent_floor`, `independent_v`: it absorbs a misfit each taxel
    has on its own). `exceeded`: the residual RMS over the hold floor above
    `TAXEL_EXCESS_LIMIT`; `taxels_above_share`: the share of taxels whose own residual exceeds
    `TAXEL_ABOVE_FACTOR` x the floor, and `shared_curve_fits` False where it passes
    `TAXEL_ABOVE_SHARE`."""
    use = trials.use
    res = [(v - r.voltage)[:, use] for r, v in zip(trials.all, sims, strict=True)]
    data = trials.data(trials.all)
    counted, loaded = data.rows, data.loaded
    rmse = float(
        np.sqrt(np.mean(np.concatenate([x[m] for x, m in zip(res, counted, strict=True)]) ** 2))
    )
    hold = taxel_hold_noise_floor(res, [r.force[:, use] for r in trials.all], trials.all[0].rate_hz)
    if hold is None:
        return {
            "noise_floor_V": independent_v,
            "source": "the taxels' deviations from their common mean (absorbs a misfit each "
            "taxel has on its own)",
            "residual_rmse_V": rmse,
            "residual_over_floor": rmse / max(independent_v, 1e-300),
            "exceeded": False,
        }
    floor_v = hold["noise_floor_V"]
    # each taxel's own residual on its loaded samples (a lit neighbour's misfit is crosstalk's,
    # not the taxel's curve)
    per = [np.concatenate([x[m[:, k], k] for x, m in zip(res, loaded, strict=True)])
           for k in range(int(use.sum()))]  # fmt: skip
    per = np.array([np.sqrt(np.mean(p**2)) for p in per if len(p)])  # taxels ever loaded
    above = float(np.mean(per > TAXEL_ABOVE_FACTOR * floor_v)) if len(per) else 0.0
    ratio = rmse / max(floor_v, 1e-300)
    return {
        **{k: v for k, v in hold.items() if k != "per_taxel_V"},
        "independent_floor_V": independent_v,
        "residual_rmse_V": rmse,
        "residual_over_floor": ratio,
        "limit": TAXEL_EXCESS_LIMIT,
        "exceeded": bool(ratio > TAXEL_EXCESS_LIMIT),
        "taxels_above_share": above,
        "shared_curve_fits": bool(above <= TAXEL_ABOVE_SHARE),
    }


def _test_gap(trials: TaxelTrials, before: np.ndarray, after: np.ndarray, floor: float) -> dict:
    """The test trial's RMSE (V, counted samples of the usable taxels) before and after, their
    ratio and the noise floor (`_noise_floor`'s), as one channel `<finger>:taxels`."""
    use, test = trials.use, trials.test[0]
    m = trials.data(trials.test).rows[0]
    res_b = (before - test.voltage)[:, use][m]
    res_a = (after - test.voltage)[:, use][m]
    rmse_b, rmse_a = float(np.sqrt(np.mean(res_b**2))), float(np.sqrt(np.mean(res_a**2)))
    return {
        f"{test.finger}:taxels": {
            "held_out_rmse_before_V": rmse_b,
            "held_out_rmse_after_V": rmse_a,
            "shrink": rmse_b / max(rmse_a, 1e-12),
            "noise_floor_V": floor,
        }
    }
