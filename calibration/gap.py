"""`inhand gap`: where simulation and measurement disagree, which effect is missing, and
how much the gap shrinks once it is added. `run_gap` takes joint-response and tactile-press
recordings and merges the two subsystems' reports; the joints' workflow is here
(`run_joint_gap`), the taxels' in `calibration.tactile_gap` (the same steps and gates,
`calibration.selection`), and `write_report` writes both, with every named effect in its
`SimParams` field of the calibration file.

The joints:

1. Replay the recordings with the current model (MuJoCo's warning counters checked: a blown-up
   simulation is a finding, reported, not a residual) and refit its per-group gains: the
   nominal model.
2. Diagnose the residuals: bias, whiteness (lag-1 autocorrelation, Ljung-Box Q), the
   command-velocity -> residual cross-correlation (its peak lag), the residual conditioned on
   the sign of the joint velocity, on the posture and on the size of the tracking error
   (amplitude), and its share of power below 5 Hz (spectrum); before and after.
3. For every library effect (`calibration.effects`), fit it jointly with the gains (Levenberg-
   Marquardt on finite-difference Jacobians, every column one simulation of one batch; a
   multi-start over the effect's bounds from the current and the prior gains), and score
   it: BIC on the effective sample size (n_eff = n (1 - rho1) / (1 + rho1), rho1 the lag-1
   autocorrelation in time of the candidate's own residual), a 95% interval from the
   Gauss-Newton covariance inflated by n / n_eff, and the RMSE on the validation recording.
4. Accept greedily, one effect per round, while the best candidate passes every gate: dBIC <=
   -10, its interval excludes the null value, held-out RMSE improves by >= 10%, not at a bound.
   A confounded runner-up within dBIC 6 makes the effect `ambiguous`, with the experiment
   that tells them apart.
5. Report what remains (`calibration.structure`): if the final residual still depends on the
   motion and the command (a regression on them, significant on the effective sample size and
   explaining >= 5% of the residual), the gap is `unexplained`, with that share; it is never
   presented as a named effect. Coloured measurement noise does not depend on the motion, so
   it does not pass for structure.

Recordings are split by file (`calibration.selection.split_trials`): the last is the untouched
test trial (the gap table and plots), the one before it the validation trial (the held-out
gate), the rest fit; with only two, the second is both.
After the forward rounds, one backward pass refits without each accepted effect in turn and
drops any that no longer improves BIC by 10 beside the others; then the accepted set is
refitted with the gains.

Every fit carries a prior on the gains (log-normal around the given ones, sd `gain_prior_sd`,
default `GAIN_PRIOR_LOG_SD`, bounded at 3 sd): the servo is overdamped, so scaling kp, kd and
the torque limit together leaves the motion unchanged and, without it, a torque limit hides in
gains several times too stiff. An effect that enters the model exactly as a nominal parameter
does (`Effect.alias`: viscous friction is joint damping, as the servo's Kd is) is always named
`ambiguous` with that parameter, with the experiment that would separate them: either it won
its BIC contest (the prior held Kd near the given one: it is in the calibration file), or the
refitted Kd exceeds the given one by more than the prior's sd (it is already in that Kd).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from calibration.effects import (
    Effect,
    effective_command,
    load_library,
    measurement_bias,
    model_hooks,
    params_update,
)
from calibration.errors import CalibrationError
from calibration.joint_fit import GROUPINGS
from calibration.joint_sim import JointReplay
from calibration.recordings import JointResponse, TactilePress, held_frames
from calibration.selection import (
    backward_rejection,
    delta_bic,
    effective_n,
    every_trial,
    judge_round,
    split_trials,
    trial_counts,
)
from calibration.structure import joint_features, residual_structure
from estimation.lm import LMConfig, solve
from writing_rl.sim.params import SimParams, params_to_dict

GROUPS = GROUPINGS["per_group"]
ALIAS_COMPETITOR = {"kd": "servo Kd (nominal gain)"}
"""`Effect.alias` -> the nominal parameter that an aliased effect is `ambiguous` with."""
NOMINAL_ITERATIONS = 25
START_SSE_RATIO = 1.5
RANKED_FITS = 4
"""Candidates fitted per round, the best by their cheap rank (the rest are `ranked out`)."""
GAIN_PRIOR_LOG_SD = 0.25
"""By default the given gains are trusted to about 25% (1 sd, log scale; `run_gap`'s
`gain_prior_sd`, `inhand gap --gain-prior-sd`): a datasheet's tolerance. In the
servo's overdamped regime (tiny inertia) scaling kp, kd and the torque limit together leaves the
motion unchanged, so without a prior a torque limit is absorbed by gains several times too
stiff; with it, a limit explains the data at plausible gains."""
START_STEP_RAD = 0.002
"""The replay would start at the first measured sample, noise and all; stiffer gains kill that
start error sooner (and a saturated slew carries it along), so fitting it pulled a torque
limit's gains 20-35% high (0.397 N m for 0.3 on one seed; 0.3009 with a noise-free first
sample). Each replay therefore fits its start (per model, recording and joint) by one
sensitivity replay from a start shifted by this much, twice the simulation."""
GAIN_RANGE_SD = 3.0
"""The refitted gains stay within 3 prior sd (a factor of 2.1 by default) of the given ones:
far outside it a fit is compensating for a missing effect (and exp() of an unbounded log gain
overflows). Gains that end at this bound are reported (`fitted.gains_at_bound`)."""


@dataclass
class Model:
    """Per-group log gains and the named effects' values."""

    log_kp: np.ndarray  # [3]
    log_kd: np.ndarray  # [3]
    effects: dict[str, float]

    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        kp, kd = np.empty(8), np.empty(8)
        for g, joints in enumerate(GROUPS):
            kp[joints], kd[joints] = math.exp(self.log_kp[g]), math.exp(self.log_kd[g])
        return kp, kd


class Simulator:
    """Replays recordings for many models at once (one batch, one rollout per recording)."""

    def __init__(
        self,
        params: SimParams,
        library: dict[str, Effect],
        gain_prior_sd: float = GAIN_PRIOR_LOG_SD,
    ):
        if not gain_prior_sd > 0:
            raise CalibrationError(f"gain_prior_sd must be > 0 (log scale), got {gain_prior_sd}")
        self.params = params
        self.gain_prior_sd = float(gain_prior_sd)
        """The gains' prior sd (log scale)."""
        self.gain_range = GAIN_RANGE_SD * self.gain_prior_sd
        """How far (log scale) the refitted gains may go from the given ones."""
        self._replays: dict[int, JointReplay] = {}
        self.library = library
        self.rate = params.physics.control_hz
        self.unstable = 0
        self.prior_log_gains = np.log(
            [np.mean(np.asarray(g)[j]) for g in (params.hand.kp, params.hand.kd) for j in GROUPS]
        )
        """The given per-group log gains [6] (kp, then kd): the centre of `gain_range` and the
        mean of the gains' prior."""
        self.prior_weight = 0.0
        """Noise sd (rad) / `gain_prior_sd`: the prior's rows in every fit (0: none)."""

    def run(self, recs: list[JointResponse], models: list[Model]) -> list[np.ndarray]:
        """Simulated measurements [n_models, T, 8] per recording."""
        n = len(models)
        if n not in self._replays:
            self._replays[n] = JointReplay(self.params, n)
        replay = self._replays[n]
        kp = np.stack([m.gains()[0] for m in models])
        kd = np.stack([m.gains()[1] for m in models])
        hooks: dict[str, np.ndarray] = {}
        for key in ("frictionloss", "damping", "force_limit", "applied_torque"):
            vals = [model_hooks(m.effects, self.library).get(key) for m in models]
            if any(v is not None for v in vals):
                default = 2.0 if key == "force_limit" else 0.0
                hooks[key] = np.array([default if v is None else v for v in vals])
        out = []
        for r in recs:
            cmd = np.stack(
                [effective_command(r.q_cmd, m.effects, self.library, self.rate) for m in models]
            )
            bias = np.array([measurement_bias(m.effects, self.library) for m in models])
            # the joints start where the first sample says, less the encoder's bias
            q0 = r.q[0][None, :] - bias[:, None]
            q, unstable = replay.replay(cmd, q0, kp, kd, hooks)
            self.unstable += int(unstable.sum())
            # profile out the start's noise: the replay from a start shifted by START_STEP_RAD
            # gives each joint's sensitivity to its start; the least-squares start offset
            # (observed frames) corrects the replay to first order
            shifted, _ = replay.replay(cmd, q0 + START_STEP_RAD, kp, kd, hooks)
            sens = (shifted - q) / START_STEP_RAD  # [n, T, 8]
            keep = _observed(r)
            g, res = sens[:, keep], (r.q[None] - bias[:, None, None] - q)[:, keep]
            offset = (g * res).sum(1) / np.maximum((g * g).sum(1), 1e-12)  # [n, 8] rad
            out.append(q + offset[:, None, :] * sens + bias[:, None, None])
        return out


def _observed(rec: JointResponse) -> np.ndarray:
    """[T] bool: the frames a fit compares (not the first, which the replay starts from, and
    not the dropouts the logger held: `held_frames`)."""
    keep = ~held_frames(rec.q)
    keep[0] = False
    return keep


def _residual(recs, sims_for_model):
    """Simulated minus measured joint angles (rad), observed frames only, all recordings."""
    return np.concatenate(
        [(s - r.q)[_observed(r)].ravel() for r, s in zip(recs, sims_for_model, strict=True)]
    )


def _pack(model: Model, names: list[str]) -> np.ndarray:
    return np.concatenate([model.log_kp, model.log_kd, [model.effects[n] for n in names]])


def _unpack(x: np.ndarray, names: list[str], fixed: dict[str, float]) -> Model:
    effects = dict(fixed)
    effects.update({n: float(v) for n, v in zip(names, x[6:], strict=True)})
    return Model(np.asarray(x[0:3]), np.asarray(x[3:6]), effects)


def fit(
    sim: Simulator,
    recs: list[JointResponse],
    start: Model,
    free: list[str],
    library: dict[str, Effect],
    iterations: int = 8,
) -> tuple[Model, dict]:
    """Refit the gains and the effects in `free` (the others in start.effects stay fixed):
    least squares on the recordings plus the gains' prior (`Simulator.prior_weight`). The
    returned `sse`, `residual` are the data's alone; `jacobian` has the prior's 6 rows last."""
    fixed = {k: v for k, v in start.effects.items() if k not in free}
    x0 = _pack(start, free)
    p = len(x0)
    prior = sim.prior_log_gains
    lo = np.concatenate([prior - sim.gain_range, [library[n].param.lo for n in free]])
    hi = np.concatenate([prior + sim.gain_range, [library[n].param.hi for n in free]])
    x0 = np.clip(x0, lo, hi)
    steps = np.concatenate(
        [np.full(6, 1e-3), [1e-3 * (library[n].param.hi - library[n].param.lo) for n in free]]
    )

    def models_for(xs: np.ndarray) -> list[Model]:
        return [_unpack(np.clip(x, lo, hi), free, fixed) for x in xs]

    # the gains' prior as pseudo-observations: w (log g - log g0), w = noise / prior sd
    w = sim.prior_weight
    prior_jac = np.zeros((6, p))
    prior_jac[:, :6] = w * np.eye(6)

    def fun(x: torch.Tensor) -> torch.Tensor:
        xn = x.numpy()
        sims = sim.run(recs, models_for(xn))
        data = _residual(recs, [s[0] for s in sims])
        return torch.from_numpy(np.concatenate([data, w * (xn[0, :6] - prior)]))[None]

    def jac(x: torch.Tensor) -> torch.Tensor:
        base = x.numpy()[0]
        xs = [base] + [base + steps[i] * np.eye(p)[i] for i in range(p)]
        sims = sim.run(recs, models_for(np.stack(xs)))
        r = [_residual(recs, [s[k] for s in sims]) for k in range(p + 1)]
        cols = [(r[i + 1] - r[0]) / steps[i] for i in range(p)]
        return torch.from_numpy(np.concatenate([np.stack(cols, axis=1), prior_jac]))[None]

    res = solve(fun, torch.from_numpy(x0)[None], jac, LMConfig(max_iter=iterations, tol=1e-10))
    x = np.clip(res.x.numpy()[0], lo, hi)
    model = _unpack(x, free, fixed)
    full = fun(torch.from_numpy(x)[None]).numpy()[0]
    j = jac(torch.from_numpy(x)[None]).numpy()[0]
    r = full[:-6]
    at_bound = [
        n
        for i, n in enumerate(free)
        if min(abs(x[6 + i] - lo[6 + i]), abs(x[6 + i] - hi[6 + i])) < 2 * steps[6 + i]
    ]
    return model, {
        "residual": r,
        "jacobian": j,
        "sse": float(r @ r),
        "objective": float(full @ full),
        "at_bound": at_bound,
    }


def multistart(
    sim: Simulator, recs, base: Model, name: str, library, prior: Model | None = None
) -> tuple[list[Model], float]:
    """Starts for the fit of effect `name` and the best start's SSE (the candidate's cheap
    rank): for the current gains and (if given) the prior ones, the best of 11 values across
    the effect's bounds (one batch). Gains refitted without the effect have absorbed part of
    it (a torque limit makes them stiff and damped), so the truth can lie nearer the prior
    gains, in another basin: each start is fitted."""
    p = library[name].param
    grid = [v for v in np.linspace(p.lo, p.hi, 12) if abs(v - p.null) > 1e-12][:11]
    gains = [base] + ([prior] if prior is not None else [])
    models = [
        Model(g.log_kp, g.log_kd, {**base.effects, name: float(v)}) for g in gains for v in grid
    ]
    sims = sim.run(recs, models)
    sse = np.array(
        [float(np.sum(_residual(recs, [s[k] for s in sims]) ** 2)) for k in range(len(models))]
    ).reshape(len(gains), len(grid))
    best = sse.min(axis=1)
    # a start far worse than the best one is not worth a fit
    keep = [g for g in range(len(gains)) if best[g] <= START_SSE_RATIO * best.min()]
    return [models[g * len(grid) + int(np.argmin(sse[g]))] for g in keep], float(best.min())


def fit_best(
    sim: Simulator, recs, starts: list[Model], free: list[str], library, iterations: int = 8
) -> tuple[Model, dict]:
    """`fit` from every start; the lowest objective (SSE plus the gains' prior) wins."""
    fits = [fit(sim, recs, s, free, library, iterations) for s in starts]
    return min(fits, key=lambda f: f[1]["objective"])


# --- diagnostics ------------------------------------------------------------------------------


def diagnostics(recs: list[JointResponse], sims: list[np.ndarray]) -> dict[str, float]:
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
        # white noise only: first differences of coloured noise see a fraction of it
        "noise_floor_first_difference_rad": float(
            np.sqrt(np.mean(np.diff(r_all, axis=0) ** 2) / 2)
        ),
    }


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


# --- the workflow -----------------------------------------------------------------------------


def run_gap(
    recs: list[JointResponse | TactilePress],
    params: SimParams,
    max_effects: int = 3,
    library: dict[str, Effect] | None = None,
    progress: bool = True,
    gain_prior_sd: float = GAIN_PRIOR_LOG_SD,
) -> dict:
    """The gap workflow on joint-response recordings, tactile-press recordings, or both (each
    subsystem on its own recordings, at least two of its kind: the last is held out), merged
    into one report: `effects`, `rejected`, `gap` (per channel), `unexplained` (any subsystem;
    each under `subsystems`), `diagnostics` and `fitted` per subsystem. `gain_prior_sd`: how
    well the given servo gains are known (1 sd, log scale: 0.1 = about 10%)."""
    from calibration.tactile_gap import run_tactile_gap

    library = load_library() if library is None else library
    joints = [r for r in recs if isinstance(r, JointResponse)]
    taxels = [r for r in recs if isinstance(r, TactilePress)]
    parts = {}
    if joints:
        parts["joints"] = run_joint_gap(
            joints, params, max_effects, library, progress, gain_prior_sd
        )
    if taxels:
        parts["taxels"] = run_tactile_gap(taxels, params, library, max_effects, progress)
    if not parts:
        raise CalibrationError("the gap workflow needs joint-response or tactile-press recordings")
    unexplained = {k: p["unexplained"] for k, p in parts.items()}
    for p in parts.values():
        for e in p["effects"]:
            # named, but not a clean fit: it may be the library's nearest to an effect outside it
            e["residual_structure_remains"] = bool(p["unexplained"]["structure_remains"])
    return {
        "effects": [e for p in parts.values() for e in p["effects"]],
        "rejected": [r for p in parts.values() for r in p["rejected"]],
        "gap": {ch: g for p in parts.values() for ch, g in p["gap"].items()},
        "unexplained": {
            "structure_remains": any(u["structure_remains"] for u in unexplained.values()),
            "residual_variance_share": max(
                u["residual_variance_share"] for u in unexplained.values()
            ),
            "subsystems": unexplained,
        },
        "diagnostics": {k: p["diagnostics"] for k, p in parts.items()},
        "fitted": {k: p["fitted"] for k, p in parts.items()},
        "recordings": {k: p["recordings"] for k, p in parts.items()},
        **({"unstable_simulations": parts["joints"]["unstable_simulations"]} if joints else {}),
        **({"taxel_flags": parts["taxels"]["taxel_flags"]} if taxels else {}),
        "_traces": {k: p["_traces"] for k, p in parts.items()},
    }


def run_joint_gap(
    recs: list[JointResponse],
    params: SimParams,
    max_effects: int = 3,
    library: dict[str, Effect] | None = None,
    progress: bool = True,
    gain_prior_sd: float = GAIN_PRIOR_LOG_SD,
) -> dict:
    """The joint half of `run_gap`."""
    from tqdm import tqdm

    library = load_library() if library is None else library
    fit_recs, held, test = split_trials(recs, "joint")
    names = [n for n in library if library[n].subsystem == "joints"]
    sim = Simulator(params, library, gain_prior_sd)
    given = Model(
        np.log([np.mean(np.asarray(params.hand.kp)[g]) for g in GROUPS]),
        np.log([np.mean(np.asarray(params.hand.kd)[g]) for g in GROUPS]),
        {},
    )
    # every recording once: the fit trials, the validation trial, the test trial if distinct
    all_recs = every_trial(fit_recs, held, test)
    before_all = [s[0] for s in sim.run(all_recs, [given])]
    diag_before = diagnostics(all_recs, before_all)
    # the nominal model converged: every candidate is judged against its best, not against
    # gains that its own refit would go on improving
    sim.prior_weight = diag_before["noise_floor_first_difference_rad"] / sim.gain_prior_sd
    current, info = fit(sim, fit_recs, given, [], library, iterations=NOMINAL_ITERATIONS)
    n = len(info["residual"])
    frames = [int(_observed(r).sum()) for r in fit_recs]

    def n_eff_of(fi: dict) -> float:
        """`effective_n` from a fit's own residual, in time per joint."""
        per_rec = np.split(fi["residual"], np.cumsum([8 * m for m in frames])[:-1])
        return effective_n(n, [r.reshape(-1, 8) for r in per_rec])

    def held_rmse(model: Model) -> float:
        s = sim.run(held, [model])[0][0]
        return float(np.sqrt(np.mean((s - held[0].q)[_observed(held[0])] ** 2)))

    accepted, rejected = [], []
    base_held, base_sse, base_k = held_rmse(current), info["sse"], 6
    base_n_eff = n_eff_of(info)
    bar = tqdm(total=max_effects * len(names), desc="gap", disable=not progress)
    for _ in range(max_effects):
        candidates = []
        # rank cheaply (the best start's SSE, forward simulations only), fit the best few
        ranked = {
            name: multistart(sim, fit_recs, current, name, library, prior=given)
            for name in names
            if name not in current.effects
        }
        order = sorted(ranked, key=lambda nm: ranked[nm][1])
        for name in order[RANKED_FITS:]:
            rejected.append(
                {
                    "name": name,
                    "subsystem": "joints",
                    "round": len(accepted) + 1,
                    "reason": f"ranked out: its best start's SSE is "
                    f"{ranked[name][1] / ranked[order[0]][1]:.2f}x the best candidate's "
                    f"(only the best {RANKED_FITS} are fitted)",
                    "delta_bic": None,
                }
            )
        bar.update(len(order[RANKED_FITS:]))
        for name in order[:RANKED_FITS]:
            starts = ranked[name][0]
            # jointly with the effects already accepted: one that absorbed part of this one
            # (a lag standing in for a delay) gives it back
            free = [*current.effects, name]
            model, fi = fit_best(sim, fit_recs, starts, free, library)
            k = 6 + len(current.effects) + 1
            n_eff = n_eff_of(fi)
            d_bic = delta_bic(fi["sse"], k, base_sse, base_k, n_eff)
            half = _half_width(fi, len(free) - 1, n_eff)
            value = model.effects[name]
            p = library[name].param
            h = held_rmse(model)
            gates = {
                "delta_bic": d_bic <= -10,
                "interval_excludes_null": abs(value - p.null) > half,
                "held_out_improves_10pct": h <= 0.9 * base_held,
                "not_at_bound": name not in fi["at_bound"],
            }
            candidates.append(
                {
                    "name": name,
                    "model": model,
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
            candidates, library, len(accepted) + 1, "rad", base_held
        )
        rejected += rejected_now
        if best is None:
            break
        accepted.append(entry)
        current = best["model"]
        base_held, base_sse, base_k = best["held_rmse"], best["sse"], best["k"]
        base_n_eff = best["n_eff"]
    bar.close()
    # one backward pass: an effect that no longer earns its place beside the others is dropped
    for name in list(current.effects) if len(current.effects) > 1 else []:
        rest = [e for e in current.effects if e != name]
        start = Model(current.log_kp, current.log_kd, {e: current.effects[e] for e in rest})
        model, fi = fit(sim, fit_recs, start, rest, library)
        # on the full model's effective sample size, as it was judged going forward
        d_bic = delta_bic(base_sse, base_k, fi["sse"], base_k - 1, base_n_eff)
        if d_bic > -10:
            current, base_sse, base_k = model, fi["sse"], base_k - 1
            base_n_eff = n_eff_of(fi)
            accepted = [e for e in accepted if e["name"] != name]
            rejected.append(backward_rejection(name, "joints", d_bic))
    # refit the accepted set (gains and effects together) and judge the aliased effects from
    # how far the refitted nominal parameters stray from the given ones
    current, final_fit = fit(sim, fit_recs, current, list(current.effects), library)
    final_held, n_eff = held_rmse(current), n_eff_of(final_fit)
    for i, name in enumerate(current.effects):  # the report gives the final values
        entry = next(e for e in accepted if e["name"] == name)
        ((pname, p),) = entry["params"].items()
        value, half = current.effects[name], _half_width(final_fit, i, n_eff)
        entry["params"][pname] = {**p, "value": value, "ci95": [value - half, value + half]}
        entry["evidence"]["held_out_rmse_after_rad"] = final_held
        if library[name].alias:  # won against a Kd held near the given one by the prior
            entry["status"] = "ambiguous"
            entry["competing"] = ALIAS_COMPETITOR[library[name].alias]
            entry["experiment"] = library[name].experiment
    for name in [n for n in names if library[n].alias and n not in current.effects]:
        entry = _alias_entry(name, library[name], current, final_fit, sim, n_eff, final_held)
        if entry is not None:
            accepted.append(entry)
    after_all = [s[0] for s in sim.run(all_recs, [current])]
    diag_after = diagnostics(all_recs, after_all)
    kp, kd = current.gains()
    structure = residual_structure(
        [(s - r.q)[1:] for r, s in zip(all_recs, after_all, strict=True)],
        [joint_features(r.q_cmd, s, sim.rate) for r, s in zip(all_recs, after_all, strict=True)],
    )
    # the gap on the untouched test trial (the last recording)
    before_test, after_test, measured = before_all[-1], after_all[-1], test[0].q
    seen = _observed(test[0])
    gap = {}
    for j, joint in enumerate(test[0].joint_names):
        b = float(np.sqrt(np.mean((before_test - measured)[seen, j] ** 2)))
        a = float(np.sqrt(np.mean((after_test - measured)[seen, j] ** 2)))
        gap[joint] = {
            "held_out_rmse_before_rad": b,
            "held_out_rmse_after_rad": a,
            "shrink": b / max(a, 1e-12),
            "noise_floor_rad": structure["noise_rms"][j],
        }
    floor = float(np.sqrt(np.mean(np.square(structure["noise_rms"]))))
    final = diag_after["rmse_rad"]
    return {
        "effects": accepted,
        "rejected": rejected,
        "gap": gap,
        "unexplained": {
            "structure_remains": structure["structure_remains"],
            "residual_variance_share": structure["explained_share"],
            "rmse_rad": final,
            "noise_floor_rad": floor,
            "lag1_autocorrelation": diag_after["lag1_autocorrelation"],
            "structure_test": structure,
        },
        "diagnostics": {"before": diag_before, "after": diag_after},
        "fitted": {
            "kp": kp.tolist(),
            "kd": kd.tolist(),
            "effects": dict(current.effects),
            "gains_at_bound": _gains_at_bound(current, sim),
            "gain_prior_sd": sim.gain_prior_sd,
        },
        "unstable_simulations": sim.unstable,
        "recordings": trial_counts(fit_recs, held, test),
        "_traces": {
            "before": before_test,
            "after": after_test,
            "measured": measured,
            "t": test[0].t,
        },
    }


def _covariance(fi: dict, n_eff: float) -> np.ndarray | None:
    """The Gauss-Newton covariance of a `fit`'s parameters (its prior rows included, inflated
    by n / n_eff); None where the normal equations are singular."""
    j, r = fi["jacobian"], fi["residual"]
    n, k = len(r), j.shape[1]
    try:
        return np.linalg.inv(j.T @ j) * fi["sse"] / max(n - k, 1) * (n / n_eff)
    except np.linalg.LinAlgError:
        return None


def _half_width(fi: dict, i: int, n_eff: float) -> float:
    """The 95% half-width of free effect i of a `fit`; inf where it is not determined."""
    cov = _covariance(fi, n_eff)
    return math.inf if cov is None else 1.96 * math.sqrt(max(float(cov[6 + i, 6 + i]), 0.0))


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
    cov = _covariance(fi, n_eff)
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


def _gains_at_bound(model: Model, sim: Simulator) -> list[str]:
    """Per-group gains within 1% of `Simulator.gain_range` from the given ones (`kp_mcp`, ...)."""
    names = [f"{g}_{j}" for g in ("kp", "kd") for j in ("mcp", "pip", "spread")]
    x = np.concatenate([model.log_kp, model.log_kd])
    far = np.abs(x - sim.prior_log_gains) > 0.99 * sim.gain_range
    return [n for n, f in zip(names, far, strict=True) if f]


def write_report(report: dict, out: str | Path, params: SimParams) -> None:
    """DIR/report.json, DIR/report.md, DIR/residuals_<subsystem>.png and DIR/calibration.json
    (the model the workflow started from, `params`, with the refitted gains and taxel curve and
    every named effect in its `SimParams` field; the simulator loads it with `--params
    DIR/calibration.json`; an earlier run's file there is replaced, not merged)."""
    from calibration.files import write_calibration

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traces = report.pop("_traces")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    scale = {"joints": (1e3, "mrad", "rad"), "taxels": (1e3, "mV", "V")}
    lines = ["# Gap report", ""]
    lines += [
        "| subsystem | effect | status | parameter | value | 95% CI | dBIC | "
        "validation RMSE before -> after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in report["effects"]:
        ((pname, p),) = e["params"].items()
        ev = e["evidence"]
        k, unit, si = scale[e["subsystem"]]
        lines.append(
            f"| {e['subsystem']} | {e['name']} | {e['status']}"
            + (f" (vs {e['competing']}: {e['experiment']})" if "competing" in e else "")
            + (
                "; structure remains after it: it may stand in for an effect outside the library"
                if e.get("residual_structure_remains")
                else ""
            )
            + f" | {pname} ({p['unit']}) | {p['value']:.4g} | "
            f"[{p['ci95'][0]:.4g}, {p['ci95'][1]:.4g}] | "
            + ("-" if ev["delta_bic"] is None else f"{ev['delta_bic']:.1f}")
            + " | "
            f"{k * ev[f'held_out_rmse_before_{si}']:.2f} -> "
            f"{k * ev[f'held_out_rmse_after_{si}']:.2f} {unit} |"
        )
    lines += ["", "The gap on the test trial (the last recording of each subsystem):", ""]
    for name, counts in report.get("recordings", {}).items():
        untouched = "untouched" if counts["test_untouched"] else "also the validation trial"
        lines.append(
            f"- {name}: {counts['fit']} fit, {counts['validation']} validation, "
            f"{counts['test']} test ({untouched})"
        )
    lines += ["", "| channel | test RMSE before | after | shrink | noise floor |"]
    lines += ["|---|---|---|---|---|"]
    for ch, g in report["gap"].items():
        si = "rad" if "held_out_rmse_before_rad" in g else "V"
        unit = "mrad" if si == "rad" else "mV"
        lines.append(
            f"| {ch} | {1e3 * g[f'held_out_rmse_before_{si}']:.3f} {unit} | "
            f"{1e3 * g[f'held_out_rmse_after_{si}']:.3f} {unit} | {g['shrink']:.1f}x | "
            f"{1e3 * g[f'noise_floor_{si}']:.3f} {unit} |"
        )
    lines.append("")
    for name, u in report["unexplained"]["subsystems"].items():
        si = "rad" if name == "joints" else "V"
        unit = "mrad" if si == "rad" else "mV"
        if "common_mode_ratio" in u:
            test = (
                f"common-mode ratio {u['common_mode_ratio']:.2f}, "
                f"{100 * u['residual_variance_share']:.0f}% of the residual variance unexplained"
            )
        else:
            st = u["structure_test"]
            test = (
                f"noise floor {1e3 * u[f'noise_floor_{si}']:.3f} {unit}; the motion and the "
                f"command explain {100 * st['explained_share']:.1f}% of the residual, "
                f"p = {st['p_value']:.2g} on n_eff = {st['n_eff']:.0f}"
            )
        lines.append(
            f"{name}: unexplained structure remains: {u['structure_remains']} (residual "
            f"{1e3 * u[f'rmse_{si}']:.3f} {unit}, {test})."
        )
    lines += [
        "",
        "Rejected: " + ", ".join(f"{r['name']} ({r['reason']})" for r in report["rejected"]),
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    for name, tr in traces.items():
        _plot(tr, out / f"residuals_{name}.png", name)
    update: dict = {}
    details: dict = {"note": "fitted by inhand gap"}
    fitted = report["fitted"]
    library = load_library()
    if "joints" in fitted:
        j = fitted["joints"]
        update = _merge_update(update, {"hand": {"kp": j["kp"], "kd": j["kd"]}})
        update = _merge_update(update, params_update(j["effects"], library))
        details["joint_effects"] = j["effects"]
    if "taxels" in fitted:
        t = dict(fitted["taxels"])
        curve = {k: t.pop(k) for k in ("curve_a", "curve_b", "curve_c")}
        update = _merge_update(update, {"tactile": curve})
        update = _merge_update(update, params_update(t, library))
        details["taxel_effects"] = t
    # the whole updated model: the one the workflow started from (`params`) with this run's
    # refits and effects, never merged with an earlier run's file in the same folder
    model = _merge_update(params_to_dict(params), update)
    write_calibration(out / "calibration.json", model, "gap_effects", details, [], merge=False)
    report["_traces"] = traces


def _merge_update(a: dict, b: dict) -> dict:
    return {k: {**a.get(k, {}), **b.get(k, {})} for k in {**a, **b}}


def _plot(traces: dict, path: Path, subsystem: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traces["t"]
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for ax, key in zip(axes, ("before", "after"), strict=True):
        r = (traces[key] - traces["measured"]) * 1000
        if subsystem == "joints":
            for j in range(3):
                ax.plot(t, r[:, j], lw=0.8)
            ax.set_ylabel("residual / mrad")
        else:  # taxels: the spread over taxels and their mean
            ax.fill_between(t, r.min(axis=1), r.max(axis=1), color="0.8", lw=0)
            ax.plot(t, r.mean(axis=1), lw=0.8, color="C0")
            ax.set_ylabel("residual / mV")
        ax.set_title(
            f"{subsystem}: test-trial residual (sim - measured), {key} the named effects",
            fontsize=9,
        )
    axes[-1].set_xlabel("t / s")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
