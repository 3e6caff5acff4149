"""The joints' refit: candidate models (per-group gains and named effects), replayed in one
MuJoCo batch, and the Levenberg-Marquardt fit of the gains with the effects.

Every fit carries a prior on the gains (log-normal around the given ones, sd `gain_prior_sd`,
default `GAIN_PRIOR_LOG_SD`, bounded at `GAIN_RANGE_SD` sd): the servo is overdamped, so
scaling kp, kd and the torque limit together leaves the motion unchanged and, without it, a
torque limit hides in gains several times too stiff. Frames the logger held (dropouts) and the
first frame are left out of every residual (`observed_frames`), and each replay fits its start
(`START_STEP_RAD`). A fit's covariance, the intervals from it and the gains at their bound are
here too; which effects to fit and keep is `calibration.gap.joints`'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from calibration.effects import (
    IN_SIMULATION,
    Effect,
    effective_command,
    measurement_bias,
    model_hooks,
)
from calibration.errors import CalibrationError
from calibration.joint_fit import GROUPINGS
from calibration.joint_sim import JointReplay
from calibration.recordings import JointResponse, held_frames
from calibration.static_friction import STRIBECK_VELOCITY
from estimation.lm import LMConfig, solve
from writing_rl.sim.params import SimParams

GROUPS = GROUPINGS["per_group"]
START_SSE_RATIO = 1.5
"""`multistart`: a start whose SSE exceeds the best start's by more than this is not fitted."""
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
        self.stribeck_velocity = STRIBECK_VELOCITY
        """rad/s: stiction's Stribeck velocity in every replay that has it (held in the LM;
        `calibration.gap.joints` profiles it where stiction is named)."""

    def run(self, recs: list[JointResponse], models: list[Model]) -> list[np.ndarray]:
        """Simulated measurements [n_models, T, 8] per recording."""
        n = len(models)
        if n not in self._replays:
            self._replays[n] = JointReplay(self.params, n)
        replay = self._replays[n]
        kp = np.stack([m.gains()[0] for m in models])
        kd = np.stack([m.gains()[1] for m in models])
        hooks: dict[str, np.ndarray] = {}
        for key in IN_SIMULATION:
            vals = [model_hooks(m.effects, self.library).get(key) for m in models]
            if any(v is not None for v in vals):
                default = 2.0 if key == "force_limit" else 0.0
                hooks[key] = np.array([default if v is None else v for v in vals])
        if "static_friction" in hooks:
            hooks["stribeck_velocity"] = self.stribeck_velocity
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
            keep = observed_frames(r)
            g, res = sens[:, keep], (r.q[None] - bias[:, None, None] - q)[:, keep]
            offset = (g * res).sum(1) / np.maximum((g * g).sum(1), 1e-12)  # [n, 8] rad
            out.append(q + offset[:, None, :] * sens + bias[:, None, None])
        return out


def observed_frames(rec: JointResponse) -> np.ndarray:
    """[T] bool: the frames a fit compares (not the first, which the replay starts from, and
    not the dropouts the logger held: `held_frames`)."""
    keep = ~held_frames(rec.q)
    keep[0] = False
    return keep


def _residual(recs, sims_for_model):
    """Simulated minus measured joint angles (rad), observed frames only, all recordings."""
    return np.concatenate(
        [(s - r.q)[observed_frames(r)].ravel() for r, s in zip(recs, sims_for_model, strict=True)]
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


def covariance(fi: dict, n_eff: float) -> np.ndarray | None:
    """The Gauss-Newton covariance of a `fit`'s parameters (its prior rows included, inflated
    by n / n_eff); None where the normal equations are singular."""
    j, r = fi["jacobian"], fi["residual"]
    n, k = len(r), j.shape[1]
    try:
        return np.linalg.inv(j.T @ j) * fi["sse"] / max(n - k, 1) * (n / n_eff)
    except np.linalg.LinAlgError:
        return None


def half_width(fi: dict, i: int, n_eff: float) -> float:
    """The 95% half-width of free effect i of a `fit`; inf where it is not determined."""
    cov = covariance(fi, n_eff)
    return math.inf if cov is None else 1.96 * math.sqrt(max(float(cov[6 + i, 6 + i]), 0.0))


def gains_at_bound(model: Model, sim: Simulator) -> list[str]:
    """Per-group gains within 1% of `Simulator.gain_range` from the given ones (`kp_mcp`, ...)."""
    names = [f"{g}_{j}" for g in ("kp", "kd") for j in ("mcp", "pip", "spread")]
    x = np.concatenate([model.log_kp, model.log_kd])
    far = np.abs(x - sim.prior_log_gains) > 0.99 * sim.gain_range
    return [n for n, f in zip(names, far, strict=True) if f]
