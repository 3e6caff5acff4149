"""The gap workflow for the joints: joint-response recordings against the servo model
(`calibration.gap.joint_refit`); `run_joint_gap` is the joint half of
`calibration.gap.workflow.run_gap`.

1. Replay the recordings with the current model (MuJoCo's warning counters checked: a blown-up
   simulation is a finding, reported, not a residual) and refit its per-group gains: the
   nominal model.
2. Diagnose the residuals (`calibration.gap.diagnostics`): bias, whiteness (lag-1
   autocorrelation, Ljung-Box Q), the command-velocity -> residual cross-correlation (its peak
   lag), the residual conditioned on the sign of the joint velocity, on the posture and on the
   size of the tracking error (amplitude), and its share of power below 5 Hz (spectrum);
   before and after.
3. For every library effect (`calibration.effects`), fit it jointly with the gains (Levenberg-
   Marquardt on finite-difference Jacobians, every column one simulation of one batch; a
   multi-start over the effect's bounds from the current and the prior gains), and score
   it: BIC on the effective sample size (n_eff = n (1 - rho1) / (1 + rho1), rho1 the lag-1
   autocorrelation in time of the candidate's own residual), a 95% interval from the
   Gauss-Newton covariance inflated by n / n_eff, and the RMSE on the validation recording.
   Per round the candidates are ranked cheaply first (the best start's SSE, forward
   simulations only) and the best `RANKED_FITS` fitted, with every confound of an effect
   already accepted (`_confounds_accepted`: a delay accepted first holds a lag's part, so
   the lag added on top ranks badly, while fitted jointly the two share it out). Stiction
   is tried only when a fit recording moves a joint slowly (`SLOW_HOOKS`), else reported
   as not tried, with its experiment; where it is named, its Stribeck velocity is profiled
   over `STRIBECK_BANK`.
4. Accept greedily, one effect per round, while the best candidate passes every gate
   (`calibration.gap.selection`): dBIC <= -10, its interval excludes the null value, held-out
   RMSE improves by >= 10%, not at a bound. A confounded runner-up within dBIC 6 makes the
   effect `ambiguous`, with the experiment that tells them apart.
5. Report what remains (`calibration.gap.structure`): if the final residual still depends on
   the motion and the command (a regression on them, significant on the effective sample size
   and explaining >= 5% of the residual), the gap is `unexplained`, with that share; it is
   never presented as a named effect. Coloured measurement noise does not depend on the
   motion, so it does not pass for structure.

Recordings are split by file (`calibration.gap.selection.split_trials`): the last is the
untouched test trial (the gap table and plots), the one before it the validation trial (the
held-out gate), the rest fit; with only two, the second is both.
After the forward rounds, one backward pass refits without each accepted effect in turn and
drops any that no longer improves BIC by 10 beside the others; then the accepted set is
refitted with the gains.

An effect that enters the model exactly as a nominal parameter does (`Effect.alias`: viscous
friction is joint damping, as the servo's Kd is) is always named `ambiguous` with that
parameter, with the experiment that would separate them: either it won its BIC contest (the
gains' prior held Kd near the given one: it is in the calibration file), or the refitted Kd
exceeds the given one by more than the prior's sd (it is already in that Kd).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calibration.effects import Effect, load_library
from calibration.errors import CalibrationError
from calibration.gap.diagnostics import SLOW_COMMAND_RAD_S, joint_diagnostics, slow_motion_seconds
from calibration.gap.joint_refit import (
    GAIN_PRIOR_LOG_SD,
    GROUPS,
    Model,
    Simulator,
    covariance,
    fit,
    fit_best,
    gains_at_bound,
    half_width,
    multistart,
    observed_frames,
)
from calibration.gap.noise_floor import (
    BOOTSTRAP_RHO_MAX,
    EXCESS_ALPHA,
    EXCESS_LIMIT,
    hold_noise_floor,
)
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
from calibration.gap.structure import joint_features, residual_structure
from calibration.recordings import JointResponse
from writing_rl.sim.params import SimParams

ALIAS_COMPETITOR = {"kd": "servo Kd (nominal gain)"}
"""`Effect.alias` -> the nominal parameter that an aliased effect is `ambiguous` with."""
NOMINAL_ITERATIONS = 25
"""LM iterations of the nominal fit (the gains alone), run to convergence: every candidate is
judged against its best."""
RANKED_FITS = 4
"""Candidates fitted per round, the best by their cheap rank (the rest are `ranked out`)."""
SLOW_HOOKS = ("static_friction",)
"""Hooks of effects that only slow motion shows (stiction: on the protocol's fast recordings
0.1 N m of static excess moves a joint 0.3 mrad at most, under the noise): tried only when a fit
recording moves a joint slowly for `SLOW_MOTION_MIN_S` (`slow_motion_seconds`), else reported
as not tried, with the experiment that would show them. Their replays step the simulation one
physics step at a time, 2-3x the cost of the others."""
SLOW_MOTION_MIN_S = 0.5
"""s of slow command motion a fit recording needs before `SLOW_HOOKS` effects are tried."""
VERTEX_MIN_LOG_STEP = 0.05
"""A profile's parabola vertex closer than this (in log velocity) to a bank point is not fitted."""
STRIBECK_BANK = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
"""rad/s: the Stribeck velocities at which a named stiction is refitted with the gains and the
other effects (`_profile_stribeck`); a parabola in log velocity through the best and its
neighbours gives one more. A real servo's curve is not known in advance: at a fixed 0.05 a
LuGre friction (bristles, a Gaussian curve at 0.02 rad/s; `calibration.gap.outside`) was named
10% low, its interval covering nothing; on its slow triangles the library's curve matches it
best near 0.1-0.2 (the bristles' pre-sliding spreads the breakaway over more speed)."""


@dataclass
class JointTrials:
    """The recordings of one joint workflow, split (`split_trials`), and the simulator that
    replays them; `n` is the data rows of a fit's residual and `frames` the observed frames
    per fit recording (both set from the nominal fit)."""

    sim: Simulator
    library: dict[str, Effect]
    fit: list[JointResponse]
    held: list[JointResponse]
    test: list[JointResponse]
    n: int = 0
    frames: list[int] = field(default_factory=list)

    @property
    def all(self) -> list[JointResponse]:
        """Every recording once: the fit trials, the validation trial, the test trial if
        distinct."""
        return every_trial(self.fit, self.held, self.test)

    def n_eff_of(self, fi: dict) -> float:
        """`effective_n` from a fit's own residual, in time per joint."""
        per_rec = np.split(fi["residual"], np.cumsum([8 * m for m in self.frames])[:-1])
        return effective_n(self.n, [r.reshape(-1, 8) for r in per_rec])

    def held_rmse(self, model: Model) -> float:
        """The model's RMSE (rad) on the validation trial's observed frames."""
        s = self.sim.run(self.held, [model])[0][0]
        return float(np.sqrt(np.mean((s - self.held[0].q)[observed_frames(self.held[0])] ** 2)))


@dataclass
class Selection:
    """Where the greedy selection stands: the current model, its data SSE, parameter count,
    held-out RMSE (rad) and effective sample size, and the report entries so far."""

    model: Model
    sse: float
    k: int
    held: float
    n_eff: float
    accepted: list[dict] = field(default_factory=list)
    rejected: list[dict] = field(default_factory=list)


def run_joint_gap(
    recs: list[JointResponse],
    params: SimParams,
    max_effects: int = 3,
    library: dict[str, Effect] | None = None,
    progress: bool = True,
    gain_prior_sd: float = GAIN_PRIOR_LOG_SD,
) -> dict:
    """The joint half of `run_gap` (its report keys, `_traces` for the plots)."""
    library = load_library() if library is None else library
    fit_recs, held, test = split_trials(recs, "joint")
    names = [n for n in library if library[n].subsystem == "joints"]
    slow_s = slow_motion_seconds(fit_recs)
    untried = [n for n in names if library[n].hook in SLOW_HOOKS and slow_s < SLOW_MOTION_MIN_S]
    names = [n for n in names if n not in untried]
    trials = JointTrials(Simulator(params, library, gain_prior_sd), library, fit_recs, held, test)
    sim = trials.sim
    given = Model(
        np.log([np.mean(np.asarray(params.hand.kp)[g]) for g in GROUPS]),
        np.log([np.mean(np.asarray(params.hand.kd)[g]) for g in GROUPS]),
        {},
    )
    before_all = [s[0] for s in sim.run(trials.all, [given])]
    diag_before = joint_diagnostics(trials.all, before_all)
    # the nominal model converged: every candidate is judged against its best, not against
    # gains that its own refit would go on improving
    sim.prior_weight = diag_before["noise_floor_first_difference_rad"] / sim.gain_prior_sd
    current, info = fit(sim, fit_recs, given, [], library, iterations=NOMINAL_ITERATIONS)
    trials.n = len(info["residual"])
    trials.frames = [int(observed_frames(r).sum()) for r in fit_recs]
    sel = Selection(current, info["sse"], 6, trials.held_rmse(current), trials.n_eff_of(info))
    sel.rejected += [_not_tried(library[n], slow_s) for n in untried]
    _forward_rounds(trials, sel, names, given, max_effects, progress)
    _backward_pass(trials, sel)
    _final_refit(trials, sel, names)
    return _joint_report(trials, sel, before_all, diag_before)


def _forward_rounds(
    trials: JointTrials,
    sel: Selection,
    names: list[str],
    given: Model,
    max_effects: int,
    progress: bool,
) -> None:
    """Up to `max_effects` rounds: rank every effect not yet in the model cheaply (the best
    start's SSE, forward simulations only), fit the best `RANKED_FITS` and every confound of an
    accepted effect (`_confounds_accepted`), and accept the best that passes every gate
    (`judge_round`); stop at a round where none does."""
    from tqdm import tqdm

    bar = tqdm(total=max_effects * len(names), desc="gap", disable=not progress)
    for _ in range(max_effects):
        round_no = len(sel.accepted) + 1
        ranked = {
            name: multistart(trials.sim, trials.fit, sel.model, name, trials.library, prior=given)
            for name in names
            if name not in sel.model.effects
        }
        order = sorted(ranked, key=lambda nm: ranked[nm][1])
        fitted = order[:RANKED_FITS] + [
            nm for nm in order[RANKED_FITS:] if _confounds_accepted(nm, sel.model, trials.library)
        ]
        for name in [nm for nm in order if nm not in fitted]:
            ratio = ranked[name][1] / ranked[order[0]][1]
            sel.rejected.append(_ranked_out(name, round_no, ratio))
        bar.update(len(order) - len(fitted))
        candidates = []
        for name in fitted:
            candidates.append(_candidate(trials, sel, name, ranked[name][0]))
            bar.update(1)
        best, entry, rejected_now = judge_round(
            candidates, trials.library, round_no, "rad", sel.held
        )
        sel.rejected += rejected_now
        if best is None:
            break
        sel.accepted.append(entry)
        sel.model = best["model"]
        sel.held, sel.sse, sel.k = best["held_rmse"], best["sse"], best["k"]
        sel.n_eff = best["n_eff"]
    bar.close()


def _confounds_accepted(name: str, model: Model, library: dict[str, Effect]) -> bool:
    """Whether effect `name` and an effect already in `model` are each other's confounds. Such
    a candidate is always fitted, whatever its cheap rank: the rank adds it on top of the
    accepted effect at its current value, which has absorbed this one's part (blind seed 5: a
    30 ms delay with a 40 ms lag accepted as a 54 ms delay, the lag then ranked out), while
    the joint fit gives that part back."""
    return any(name in library[a].confounds or a in library[name].confounds for a in model.effects)


def _ranked_out(name: str, round_no: int, ratio: float) -> dict:
    """The rejected entry of a candidate not fitted (`ratio`: its best start's SSE over the
    best candidate's)."""
    return {
        "name": name,
        "subsystem": "joints",
        "round": round_no,
        "reason": f"ranked out: its best start's SSE is {ratio:.2f}x the best candidate's "
        f"(only the best {RANKED_FITS} are fitted)",
        "delta_bic": None,
    }


def _has_slow_effect(model: Model, library: dict[str, Effect]) -> bool:
    """Whether the model names a `SLOW_HOOKS` effect (stiction)."""
    return any(library[n].hook in SLOW_HOOKS for n in model.effects)


def _not_tried(effect: Effect, slow_s: float) -> dict:
    """The rejected entry of a `SLOW_HOOKS` effect that the fit recordings cannot show
    (`slow_s`: their longest slow stretch, s)."""
    return {
        "name": effect.name,
        "subsystem": "joints",
        "round": "not tried",
        "reason": f"not tried: no fit recording moves a joint slower than {SLOW_COMMAND_RAD_S} "
        f"rad/s for {SLOW_MOTION_MIN_S} s (the longest: {slow_s:.2f} s), where it would show; "
        f"the experiment: {effect.experiment}",
        "delta_bic": None,
    }


def _candidate(trials: JointTrials, sel: Selection, name: str, starts: list[Model]) -> dict:
    """Effect `name` fitted from `starts` jointly with the gains and the effects already
    accepted (one that absorbed part of this one, a lag standing in for a delay, gives it
    back), scored against the current model: a candidate for `judge_round`."""
    free = [*sel.model.effects, name]
    model, fi = fit_best(trials.sim, trials.fit, starts, free, trials.library)
    k = 6 + len(sel.model.effects) + 1
    n_eff = trials.n_eff_of(fi)
    d_bic = delta_bic(fi["sse"], k, sel.sse, sel.k, n_eff)
    half = half_width(fi, len(free) - 1, n_eff)
    value = model.effects[name]
    h = trials.held_rmse(model)
    null = trials.library[name].param.null
    return {
        "name": name,
        "model": model,
        "sse": fi["sse"],
        "dbic": d_bic,
        "value": value,
        "ci": [value - half, value + half],
        "held_rmse": h,
        "gates": candidate_gates(d_bic, value, half, null, h, sel.held, name in fi["at_bound"]),
        "k": k,
        "n_eff": n_eff,
    }


def _backward_pass(trials: JointTrials, sel: Selection) -> None:
    """One backward pass: each accepted effect (where there are several) refitted away in turn,
    and dropped where it no longer earns its place beside the others (BIC on the full model's
    effective sample size, as it was judged going forward)."""
    for name in list(sel.model.effects) if len(sel.model.effects) > 1 else []:
        current = sel.model
        rest = [e for e in current.effects if e != name]
        start = Model(current.log_kp, current.log_kd, {e: current.effects[e] for e in rest})
        model, fi = fit(trials.sim, trials.fit, start, rest, trials.library)
        d_bic = delta_bic(sel.sse, sel.k, fi["sse"], sel.k - 1, sel.n_eff)
        if d_bic > BIC_GATE:
            sel.model, sel.sse, sel.k = model, fi["sse"], sel.k - 1
            sel.n_eff = trials.n_eff_of(fi)
            sel.accepted = [e for e in sel.accepted if e["name"] != name]
            sel.rejected.append(backward_rejection(name, "joints", d_bic))


def _final_refit(trials: JointTrials, sel: Selection, names: list[str]) -> None:
    """The accepted set refitted with the gains; its entries get the final values, intervals
    and held-out RMSE, an aliased one is `ambiguous` with the nominal parameter, and an aliased
    effect not accepted is judged from how far the refitted nominal parameters stray from the
    given ones (`_alias_entry`)."""
    library = trials.library
    current, final_fit = fit(trials.sim, trials.fit, sel.model, list(sel.model.effects), library)
    stribeck = None
    if _has_slow_effect(current, library):
        current, final_fit, stribeck = _profile_stribeck(trials, current, final_fit)
    sel.model = current
    final_held, n_eff = trials.held_rmse(current), trials.n_eff_of(final_fit)
    for i, name in enumerate(current.effects):  # the report gives the final values
        entry = next(e for e in sel.accepted if e["name"] == name)
        ((pname, p),) = entry["params"].items()
        value, half = current.effects[name], half_width(final_fit, i, n_eff)
        entry["params"][pname] = {**p, "value": value, "ci95": [value - half, value + half]}
        entry["evidence"]["held_out_rmse_after_rad"] = final_held
        if stribeck is not None and library[name].hook in SLOW_HOOKS:
            entry["stribeck_velocity_rad_s"] = stribeck
        if library[name].alias:  # won against a Kd held near the given one by the prior
            entry["status"] = "ambiguous"
            entry["competing"] = ALIAS_COMPETITOR[library[name].alias]
            entry["experiment"] = library[name].experiment
    for name in [n for n in names if library[n].alias and n not in current.effects]:
        entry = _alias_entry(name, library[name], current, final_fit, trials.sim, n_eff, final_held)
        if entry is not None:
            sel.accepted.append(entry)


def _profile_stribeck(trials: JointTrials, model: Model, fitted: dict) -> tuple[Model, dict, dict]:
    """Stiction's Stribeck velocity for `model` (fitted at the simulator's current one:
    `fitted`), profiled: the model refitted (gains and every effect) at each of
    `STRIBECK_BANK`, and at the vertex of a parabola in log velocity through the best and its
    neighbours (unless it lies within `VERTEX_MIN_LOG_STEP` of a bank point), each judged by the
    fits' own objective (the data's SSE plus the gains' prior). The simulator keeps the best
    velocity; returns (its model, its fit, the report entry). The 95% interval is where the
    profile's objective stays within chi2(1, 0.95) = 3.84 noise variances of its minimum (the
    variance inflated by n / n_eff, as for the effects' own intervals); an end the profile does
    not cross within the bank is None. The selection's dBIC and the backward pass judged
    stiction at the default velocity; its value, interval and held-out RMSE in the report are
    those at the profiled one (conditional on it)."""
    sim, free = trials.sim, list(model.effects)
    profile = {sim.stribeck_velocity: (model, fitted)}

    def objective_at(vs: float) -> float:
        if vs not in profile:
            sim.stribeck_velocity = vs
            profile[vs] = fit(sim, trials.fit, model, free, trials.library)
        return profile[vs][1]["objective"]

    bank = np.array(STRIBECK_BANK)
    objectives = np.array([objective_at(float(v)) for v in bank])
    i = int(np.argmin(objectives))
    if 0 < i < len(bank) - 1:
        lv = np.log(bank[i - 1 : i + 2])
        a, b, _ = np.polyfit(lv, objectives[i - 1 : i + 2], 2)
        vertex = -b / (2 * a) if a > 0 else lv[1]
        # a vertex next to a bank point adds nothing and would make the interval's parabola
        # pass through two near-identical points
        if np.min(np.abs(vertex - np.log(bank))) > VERTEX_MIN_LOG_STEP:
            objective_at(float(np.exp(np.clip(vertex, lv[0], lv[2]))))
    best = min(profile, key=lambda v: profile[v][1]["objective"])
    sim.stribeck_velocity = best
    best_model, best_fit = profile[best]
    vss = np.array(sorted(profile))
    values = np.array([profile[v][1]["objective"] for v in vss])
    k = 6 + len(free) + 1
    limit = profile_limit(
        best_fit["objective"], best_fit["sse"], trials.n, k, trials.n_eff_of(best_fit)
    )
    entry = {
        "value": float(best),
        "ci95": profile_interval(vss, values, best, limit),
        "unit": "rad/s",
        "searched_rad_s": [float(bank[0]), float(bank[-1])],
        "at_range_end": bool(best <= bank[0] or best >= bank[-1]),
    }
    return best_model, best_fit, entry


def _joint_report(
    trials: JointTrials, sel: Selection, before_all: list[np.ndarray], diag_before: dict
) -> dict:
    """The joints' part of the report for the selected model: diagnostics after, the
    structure test on every recording and the gap on the untouched test trial."""
    sim, current, test = trials.sim, sel.model, trials.test
    all_recs = trials.all
    after_all = [s[0] for s in sim.run(all_recs, [current])]
    diag_after = joint_diagnostics(all_recs, after_all)
    kp, kd = current.gains()
    structure = residual_structure(
        [(s - r.q)[1:] for r, s in zip(all_recs, after_all, strict=True)],
        [joint_features(r.q_cmd, s, sim.rate) for r, s in zip(all_recs, after_all, strict=True)],
    )
    before_test, after_test = before_all[-1], after_all[-1]
    floor = _noise_floor(all_recs, after_all, structure, sim.rate)
    return {
        "effects": sel.accepted,
        "rejected": sel.rejected,
        "gap": _test_gap(test[0], before_test, after_test, floor["per_joint_rad"]),
        "unexplained": {
            "structure_remains": structure["structure_remains"] or floor["exceeded"],
            "residual_variance_share": structure["explained_share"],
            "rmse_rad": diag_after["rmse_rad"],
            "noise_floor_rad": floor["noise_floor_rad"],
            "noise_floor": floor,
            "lag1_autocorrelation": diag_after["lag1_autocorrelation"],
            "structure_test": structure,
        },
        "diagnostics": {"before": diag_before, "after": diag_after},
        "fitted": {
            "kp": kp.tolist(),
            "kd": kd.tolist(),
            "effects": dict(current.effects),
            **(
                {"stribeck_velocity_rad_s": sim.stribeck_velocity}
                if _has_slow_effect(current, trials.library)
                else {}
            ),
            "gains_at_bound": gains_at_bound(current, sim),
            "gain_prior_sd": sim.gain_prior_sd,
        },
        "unstable_simulations": sim.unstable,
        "recordings": trial_counts(trials.fit, trials.held, test),
        "_traces": {
            "before": before_test,
            "after": after_test,
            "measured": test[0].q,
            "t": test[0].t,
        },
    }


def _noise_floor(
    recs: list[JointResponse], sims: list[np.ndarray], structure: dict, rate_hz: float
) -> dict:
    """The noise floor the residual is judged against: from the recordings' hold segments
    (`hold_noise_floor`: what no model error reaches), or, where they hold too little, the
    structure regression's leftover (source `residual`: it absorbs model error, so it cannot
    show one). `exceeded`: the residual on the observed frames is more than `EXCESS_LIMIT`
    times the hold floor and either the structure test is overwhelming (p < EXCESS_ALPHA) or
    the residual stands above the floor's own upper bound (`noise_floor_upper_rad`, a
    bootstrap over the hold segments, where the noise's rho is at most `BOOTSTRAP_RHO_MAX`:
    under coloured noise the regression's p is weak, while the floor's uncertainty is
    measured): a misfit the motion features explain too little of
    to pass the share gate (an out-of-library effect that a named one mimics) still leaves
    the residual above the noise."""
    res = [s - r.q for r, s in zip(recs, sims, strict=True)]
    seen = [observed_frames(r) for r in recs]
    hold = hold_noise_floor(res, [r.q_cmd for r in recs], seen, rate_hz)
    observed = np.concatenate([r[m] for r, m in zip(res, seen, strict=True)])
    rmse = float(np.sqrt(np.mean(observed**2)))
    regression = float(np.sqrt(np.mean(np.square(structure["noise_rms"]))))
    if hold is None:
        return {
            "noise_floor_rad": regression,
            "per_joint_rad": list(structure["noise_rms"]),
            "source": "residual (the structure regression's leftover: it absorbs model error)",
            "residual_rmse_rad": rmse,
            "residual_over_floor": rmse / max(regression, 1e-300),
            "exceeded": False,
        }
    ratio = rmse / max(hold["noise_floor_rad"], 1e-300)
    return {
        **hold,
        "regression_floor_rad": regression,
        "residual_rmse_rad": rmse,
        "residual_over_floor": ratio,
        "limit": EXCESS_LIMIT,
        "residual_over_floor_upper": rmse / max(hold["noise_floor_upper_rad"], 1e-300),
        "exceeded": bool(
            ratio > EXCESS_LIMIT
            and (
                structure["p_value"] < EXCESS_ALPHA
                or (hold["ar1"] <= BOOTSTRAP_RHO_MAX and rmse > hold["noise_floor_upper_rad"])
            )
        ),
    }


def _test_gap(
    test: JointResponse, before: np.ndarray, after: np.ndarray, noise_rms: list[float]
) -> dict:
    """Per joint, the test trial's RMSE (rad, observed frames) before and after, their ratio
    and the noise floor (`_noise_floor`'s per joint)."""
    seen = observed_frames(test)
    gap = {}
    for j, joint in enumerate(test.joint_names):
        b = float(np.sqrt(np.mean((before - test.q)[seen, j] ** 2)))
        a = float(np.sqrt(np.mean((after - test.q)[seen, j] ** 2)))
        gap[joint] = {
            "held_out_rmse_before_rad": b,
            "held_out_rmse_after_rad": a,
            "shrink": b / max(a, 1e-12),
            "noise_floor_rad": noise_rms[j],
        }
    return gap


def _alias_entry(
    name: str, effect: Effect, model: Model, fi: dict, sim: Simulator, n_eff: float, held: float
) -> dict | None:
    """The report entry of an effect aliased with the servo's Kd (`Effect.alias`), or None.

    Its value is the damping the refit added to the given Kd, b = mean over joints of
    (kd_fit - kd_given) with a 95% interval from the fit's covariance (its prior rows
    included; inflated by n / n_eff). It is named, `ambiguous` with the servo's Kd, when that
    interval excludes 0 and b exceeds the gains' prior sd (`Simulator.gain_prior_sd`) of the given
    Kd: more damping than the given gains' tolerance allows. The refitted Kd already holds it:
    the calibration file does not add it again (`held`: the model's held-out RMSE, rad)."""
    if effect.alias != "kd":
        raise CalibrationError(f"effect {name}: unknown alias {effect.alias!r}")
    counts = np.array([len(g) for g in GROUPS], dtype=float)
    kd_fit = np.exp(model.log_kd)
    kd_given = np.exp(sim.prior_log_gains[3:6])
    value = float(counts @ (kd_fit - kd_given) / counts.sum())
    grad = np.zeros(fi["jacobian"].shape[1])
    grad[3:6] = kd_fit * counts / counts.sum()
    cov = covariance(fi, n_eff)
    if cov is None:
        return None
    half = 1.96 * math.sqrt(max(float(grad @ cov @ grad), 0.0))
    given = float(counts @ kd_given / counts.sum())
    tolerance = given * (math.exp(sim.gain_prior_sd) - 1.0)
    if not (value - half > 0 and value > tolerance):
        return None
    return {
        "name": name,
        "subsystem": effect.subsystem,
        "description": effect.description,
        "params": {
            effect.param.name: {
                "value": value,
                "unit": effect.param.unit,
                "ci95": [value - half, value + half],
            }
        },
        "evidence": {
            "delta_bic": None,
            "kd_given": given,
            "kd_refitted": float(counts @ kd_fit / counts.sum()),
            "tolerance": tolerance,
            "held_out_rmse_before_rad": held,
            "held_out_rmse_after_rad": held,
            "n_eff": n_eff,
            "detectors": list(effect.detectors),
            "note": "aliased with the servo's Kd: the refitted damping exceeds the given Kd "
            "beyond its tolerance; already in the refitted kd (not added again)",
        },
        "status": "ambiguous",
        "competing": ALIAS_COMPETITOR["kd"],
        "experiment": effect.experiment,
    }
