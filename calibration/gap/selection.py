"""The gap workflow's trials and gates, shared by the joints and the taxels: the split of the
recordings into fit, validation and test trials, the effective sample size and BIC, the gates
a candidate must pass, and one round of the greedy selection.

A candidate is a dict with `name`, `dbic`, `value`, `ci` ([lo, hi]), `held_rmse` and `gates`
(gate name -> passed: `candidate_gates`). The best candidate that passes every gate (lowest
dBIC) is accepted; a runner-up that also passes, is within dBIC 6 and is a listed confound
makes it `ambiguous` (with the experiment that separates them); every other candidate is
rejected with the gates it failed.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.effects import Effect
from calibration.errors import CalibrationError

AMBIGUOUS_DBIC = 6.0
MIN_EFFECTIVE_N = 10.0
BIC_GATE = -10
"""A candidate is accepted, and an accepted effect kept by the backward pass, only where it
lowers BIC by more than 10 (dBIC <= -10)."""
HELD_OUT_RATIO = 0.9
"""A candidate must bring the validation trial's RMSE to 90% of the current model's or less."""


def lag1(residuals: list[np.ndarray]) -> float:
    """The lag-1 autocorrelation in time of residuals, each [T, channels], pooled."""
    num = sum(float((r[1:] * r[:-1]).sum()) for r in residuals)
    den = sum(float((r * r).sum()) for r in residuals)
    return num / max(den, 1e-30)


def effective_n(n: int, residuals: list[np.ndarray]) -> float:
    """n (1 - rho1) / (1 + rho1) (at least `MIN_EFFECTIVE_N`), rho1 the `lag1` of a model's
    own residuals: autocorrelated residuals carry fewer independent samples than they have,
    and plain BIC over-selects on them. A model's own: the nominal model's residual is
    autocorrelated by the very effect being looked for."""
    rho = min(max(lag1(residuals), 0.0), 0.999)
    return max(MIN_EFFECTIVE_N, n * (1 - rho) / (1 + rho))


def delta_bic(sse: float, k: int, sse_base: float, k_base: int, n_eff: float) -> float:
    """BIC(model) - BIC(base), both on the model's effective sample size n_eff."""
    return n_eff * math.log(sse / sse_base) + (k - k_base) * math.log(n_eff)


def split_trials(recs: list, kind: str) -> tuple[list, list, list]:
    """(fit, validation, test) recordings of one subsystem, in the order given: the last is
    the untouched test trial (only the final gap table and plots see it), the one before it
    the validation trial (the held-out gate), the rest fit. With two recordings the second is
    both validation and test (the report says so: `recordings.test_untouched` false)."""
    if len(recs) < 2:
        raise CalibrationError(
            f"the gap workflow needs at least two {kind} recordings (one is held out); "
            "three or more keep the last as an untouched test trial"
        )
    if len(recs) == 2:
        return recs[:1], recs[1:], recs[1:]
    return recs[:-2], recs[-2:-1], recs[-1:]


def every_trial(fit: list, validation: list, test: list) -> list:
    """Each recording of a `split_trials` split once: fit, validation, then test if distinct."""
    return fit + validation + (test if test[0] is not validation[0] else [])


def trial_counts(fit: list, validation: list, test: list) -> dict:
    """The report's `recordings` entry for a `split_trials` split."""
    return {
        "fit": len(fit),
        "validation": len(validation),
        "test": len(test),
        "test_untouched": test[0] is not validation[0],
    }


def candidate_gates(
    d_bic: float,
    value: float,
    half: float,
    null: float,
    held_rmse: float,
    baseline_held: float,
    at_bound: bool,
) -> dict[str, bool]:
    """The gates of a candidate (gate name -> passed, in the order the report lists failures):
    its dBIC, its 95% interval (`value` +- `half`) excluding the effect's `null`, its held-out
    RMSE against the current model's (`baseline_held`), and its value off its bounds."""
    return {
        "delta_bic": d_bic <= BIC_GATE,
        "interval_excludes_null": abs(value - null) > half,
        "held_out_improves_10pct": held_rmse <= HELD_OUT_RATIO * baseline_held,
        "not_at_bound": not at_bound,
    }


def judge_round(
    candidates: list[dict],
    library: dict[str, Effect],
    round_no: int,
    unit: str,
    baseline_held: float,
) -> tuple[dict | None, dict | None, list[dict]]:
    """(the accepted candidate or None, its report entry, the rejected entries). `unit` names
    the held-out RMSE keys (`rad`, `V`); `baseline_held` is the held-out RMSE before it."""
    passing = sorted([c for c in candidates if all(c["gates"].values())], key=lambda c: c["dbic"])
    rejected = []
    for c in candidates:
        if c not in passing[:1]:
            failed = [g for g, ok in c["gates"].items() if not ok]
            rejected.append(
                {
                    "name": c["name"],
                    "subsystem": library[c["name"]].subsystem,
                    "round": round_no,
                    "reason": ", ".join(failed)
                    if failed
                    else "passed, but a better candidate was accepted this round",
                    "delta_bic": c["dbic"],
                    "value": c["value"],
                    f"held_out_rmse_{unit}": c["held_rmse"],
                }
            )
    if not passing:
        return None, None, rejected
    best = passing[0]
    eff = library[best["name"]]
    status, competing = "accepted", None
    for other in passing[1:]:
        if other["dbic"] - best["dbic"] < AMBIGUOUS_DBIC and (
            other["name"] in eff.confounds or best["name"] in library[other["name"]].confounds
        ):
            status, competing = "ambiguous", other["name"]
    entry = {
        "name": best["name"],
        "subsystem": eff.subsystem,
        "description": eff.description,
        "params": {
            eff.param.name: {"value": best["value"], "unit": eff.param.unit, "ci95": best["ci"]}
        },
        "evidence": {
            "delta_bic": best["dbic"],
            f"held_out_rmse_before_{unit}": baseline_held,
            f"held_out_rmse_after_{unit}": best["held_rmse"],
            "n_eff": best["n_eff"],
            "detectors": list(eff.detectors),
        },
        "status": status,
        **({"competing": competing, "experiment": eff.experiment} if competing else {}),
    }
    return best, entry, rejected


def backward_rejection(name: str, subsystem: str, delta_bic: float) -> dict:
    """The rejected entry of an effect the backward pass dropped (`delta_bic`: BIC with it
    minus BIC without it, beside the other accepted effects)."""
    return {
        "name": name,
        "subsystem": subsystem,
        "round": "backward",
        "reason": f"backward pass: dBIC {delta_bic:.1f} > {BIC_GATE} beside the other accepted "
        "effects",
        "delta_bic": delta_bic,
    }


def profile_limit(best: float, sse: float, n: int, k: int, n_eff: float) -> float:
    """The objective a profile's 95% interval reaches: its minimum `best` plus chi2(1, 0.95) =
    3.84 noise variances (`sse` over n - k degrees of freedom, inflated by n / n_eff, as for the
    effects' own intervals)."""
    return best + 3.84 * sse / max(n - k, 1) * (n / n_eff)


def profile_interval(taus, values, tau, limit) -> list[float | None]:
    """The 95% interval of a positive scale parameter (a time constant, a velocity) from its
    profile (`values`, SSE at sorted `taus`; `limit`: the SSE the interval's ends reach): a
    parabola in log scale through the minimum and its two neighbours where the minimum is
    inside (a refining search puts them close to it: interpolating linearly to the limit would
    understate the width), else the first crossings of `limit` either way."""
    i = int(np.searchsorted(taus, tau))
    if 0 < i < len(taus) - 1:
        lt = np.log(taus[i - 1 : i + 2])
        a = np.polyfit(lt - lt[1], values[i - 1 : i + 2], 2)[0]
        if a > 0:
            half = math.sqrt((limit - values[i]) / a)
            return [float(tau * math.exp(-half)), float(tau * math.exp(half))]
    return [crossing_of(taus, values, tau, limit, -1), crossing_of(taus, values, tau, limit, 1)]


def crossing_of(taus, values, tau, limit, side: int) -> float | None:
    """Where the profile (`values` at sorted `taus`) first rises over `limit` going from `tau`
    towards `side` (-1 smaller, +1 larger), interpolated in log scale; None if it never does."""
    order = np.nonzero(taus < tau)[0][::-1] if side < 0 else np.nonzero(taus > tau)[0]
    prev_t, prev_v = tau, values[np.searchsorted(taus, tau)]
    for j in order:
        if values[j] > limit:
            w = (limit - prev_v) / max(values[j] - prev_v, 1e-300)
            return float(np.exp(np.log(prev_t) + w * (np.log(taus[j]) - np.log(prev_t))))
        prev_t, prev_v = taus[j], values[j]
    return None
