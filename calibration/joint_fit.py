"""`inhand calibrate joints`: position gain Kp and damping Kd per joint group by CMA-ES.

Minimizes sum_t |theta_sim,t - theta_meas,t|^2 over the recordings (Sec. IV-C.2) by replaying
their commands in simulation. Unknowns are log-gains (so Kp, Kd > 0), one pair per group:
`per_group` (default: MCP, PIP and spread joints, the paper notes the groups differ),
`per_joint` (16 unknowns) or `shared` (2). Each CMA-ES generation, every candidate on every
recording, is one `mujoco.batch` rollout (`JointCost`, `calibration.joint_sim.JointReplay`).

A recording's `joint_names` say which model joint each column is (any order); a recording of
some joints calibrates those: the others are held at the open hand, left out of the cost, and
keep their configured gains. `check_fittable` refuses, with the reason, what no fit can use:
a rate other than the servo model's, too short a recording, a joint whose command never
moves, angles far outside the joint's range (a unit error).
"""

from __future__ import annotations

import time

import cma
import numpy as np
from tqdm import tqdm

from calibration.errors import CalibrationError
from calibration.joint_sim import JointReplay
from calibration.recordings import JointResponse
from writing_rl.sim.params import FINGER_JOINTS, SimParams

MIN_DURATION_S = 0.5
"""The shortest recording fitted: several closed-loop time constants of the servo (kd / kp is
about 0.08 s at the nominal gains), so a response is more than its first samples."""
RANGE_MARGIN = 0.5
"""rad a recorded angle may lie beyond its joint's range (backlash, calibration offsets)
before the recording is refused as not in radians or not this hand's."""

GROUPINGS = {
    "per_joint": [[j] for j in range(8)],
    "per_group": [[0, 3, 6], [1, 4, 7], [2, 5]],  # mcp, pip, spread
    "shared": [list(range(8))],
}
GROUP_NAMES = {
    "per_joint": list(FINGER_JOINTS),
    "per_group": ["mcp", "pip", "spread"],
    "shared": ["all"],
}


def _expand(x: np.ndarray, groups: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """log-gains [n, 2G] -> Kp [n, 8], Kd [n, 8]."""
    kp, kd = np.empty((len(x), 8)), np.empty((len(x), 8))
    g = len(groups)
    for i, joints in enumerate(groups):
        kp[:, joints] = np.exp(x[:, i : i + 1])
        kd[:, joints] = np.exp(x[:, g + i : g + i + 1])
    return kp, kd


def joint_columns(rec: JointResponse) -> list[int]:
    """The model joint (index in FINGER_JOINTS) of each of the recording's columns."""
    return [FINGER_JOINTS.index(n) for n in rec.joint_names]


def full_commands(
    rec: JointResponse, params: SimParams
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The recording's commands [T, 8] and start [8] for all eight joints (those it lacks held
    at the open hand) and its columns' joints."""
    from writing_rl.sim.simulator import open_hand_q

    cols = joint_columns(rec)
    q_open = open_hand_q(params, 0.25)
    q_cmd = np.tile(q_open, (len(rec.t), 1))
    q_cmd[:, cols] = rec.q_cmd
    q0 = q_open.copy()
    q0[cols] = rec.q[0]
    return q_cmd, q0, cols


def check_fittable(rec: JointResponse, params: SimParams, name: str = "recording") -> None:
    """`CalibrationError` naming `name` and the reason if no fit can use the recording."""
    rate = params.physics.control_hz
    if abs(rec.rate_hz - rate) > 1e-6 * rate:
        raise CalibrationError(
            f"{name}: rate_hz {rec.rate_hz:g} is not the servo model's control rate {rate:g} Hz "
            "(the replay steps once per control cycle): record or resample at that rate"
        )
    duration = float(rec.t[-1] - rec.t[0])
    if duration < MIN_DURATION_S:
        raise CalibrationError(
            f"{name}: {len(rec.t)} samples ({duration:.3g} s) are too short to fit gains "
            f"(at least {MIN_DURATION_S} s)"
        )
    still = [n for n, j in zip(rec.joint_names, rec.q_cmd.T, strict=True) if np.ptp(j) == 0]
    if still:
        raise CalibrationError(
            f"{name}: the command of {still} never changes: no response to fit gains to"
        )
    from writing_rl.sim.model import ModelIndex, make_model

    model = make_model(params)
    idx = ModelIndex.of(model)
    ranges = model.jnt_range[model.actuator_trnid[idx.finger_ctrl, 0]][joint_columns(rec)]
    for key in ("q", "q_cmd"):
        a = getattr(rec, key)
        out = (a < ranges[:, 0] - RANGE_MARGIN) | (a > ranges[:, 1] + RANGE_MARGIN)
        if out.any():
            j = int(np.flatnonzero(out.any(axis=0))[0])
            raise CalibrationError(
                f"{name}: {key} of {rec.joint_names[j]} reaches {a[:, j][out[:, j]][0]:.4g} rad, "
                f"outside the joint's range {ranges[j].round(3).tolist()} by more than "
                f"{RANGE_MARGIN} rad (not radians, or not this hand)"
            )


NOISE_STOP = 0.1
"""CMA-ES stops once its best cost has improved by less than this many noise variances
(sigma^2 = best SSE / samples, the residual's own level) over `STALL_GENERATIONS`
generations: what is still being gained is a tenth of what one standard error of the gains
is worth (the SSE rises by one sigma^2 at one standard error from the optimum), and further
generations only chase the noise."""
POLISH_SPREAD = 0.05
"""With `--polish lm`, CMA-ES also stops once its search has narrowed to this standard
deviation in every log-gain (5%): it has found the basin, and least squares, which converges
there in a few steps, finishes. Measured (`inhand bench calibrate`, medians of 3, idle, 23
December): at 2% CMA-ES ran 20 generations and the whole fit took 3.07x the least-squares
peer; at 5% 13 generations, 2.48x, at the same optimum (Kp, Kd 0.0169% / 0.0195% from the
truth, as the peer's)."""
STALL_GENERATIONS = 8
PRIOR_LOG_SD = 0.3
"""CMA-ES's initial step in log-gain: the configured gains are taken as known to about 30%."""


def default_popsize(unknowns: int) -> int:
    """CMA-ES's own population for n unknowns, 4 + floor(3 ln n) (Hansen's default): 6 for
    the shared pair, 9 for the three groups, 12 per joint."""
    return 4 + int(3 * np.log(unknowns))


class JointCost:
    """The fit's residual, simulated for many gain vectors in one batched rollout: log-gains
    x [k, 2G] (Kp of each group, then Kd) -> residuals [k, M] (rad, simulated minus measured
    angle over every recording's fitted columns; inf where the simulation went unstable).
    Every recording of every gain vector is one simulation of the same rollout (recordings
    shorter than the longest hold their last command; their tails are not counted), so a
    CMA-ES generation is one `mujoco.batch` call spread over `threads` threads."""

    def __init__(self, recordings, params, groups, covered, batch: int, threads: int):
        self.recordings, self.groups, self.covered = recordings, groups, covered
        self.kp0 = np.asarray(params.hand.kp, float)
        self.kd0 = np.asarray(params.hand.kd, float)
        self.batch = batch
        self.full = [full_commands(r, params) for r in recordings]
        steps = max(len(r.t) for r in recordings)
        self.q_cmd = np.stack(
            [np.concatenate([c, np.repeat(c[-1:], steps - len(c), 0)]) for c, _, _ in self.full]
        )  # [R, T, 8]
        self.q0 = np.stack([q0 for _, q0, _ in self.full])  # [R, 8]
        self.replay = JointReplay(params, batch * len(recordings), nthread=threads)
        self.samples = sum(r.q.size for r in recordings)
        self.rollouts = 0

    def gains(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kp, Kd [k, 8] for log-gains [k, 2G]; the joints no recording covers keep theirs."""
        kp, kd = _expand(x, self.groups)
        rest = [j for j in range(8) if j not in self.covered]
        kp[:, rest], kd[:, rest] = self.kp0[rest], self.kd0[rest]
        return kp, kd

    def residuals(self, x: np.ndarray) -> np.ndarray:
        out, n_rec = [], len(self.recordings)
        for i in range(0, len(x), self.batch):
            chunk = x[i : i + self.batch]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], self.batch - len(chunk), 0)])
            kp, kd = self.gains(pad)
            # simulation b * R + r: gain vector b on recording r
            q, unstable = self.replay.replay(
                np.tile(self.q_cmd, (self.batch, 1, 1)),
                np.tile(self.q0, (self.batch, 1)),
                np.repeat(kp, n_rec, axis=0),
                np.repeat(kd, n_rec, axis=0),
            )
            self.rollouts += 1
            q = q.reshape(self.batch, n_rec, *q.shape[1:])
            # (a simulation that goes unstable only in a shorter recording's padded tail counts
            # as unstable too: a candidate that unstable is no fit anyway)
            unstable = unstable.reshape(self.batch, n_rec).any(axis=1)
            parts = [
                (q[:, k, : len(r.t)][..., cols] - r.q[None]).reshape(self.batch, -1)
                for k, (r, (_, _, cols)) in enumerate(zip(self.recordings, self.full, strict=True))
            ]
            err = np.concatenate(parts, axis=1)
            out.append(np.where(unstable[:, None], np.inf, err)[: len(chunk)])
        return np.concatenate(out)

    def lm_residual(self, x: np.ndarray) -> np.ndarray:
        """`residuals` in `mujoco.minimize.least_squares`' convention: points as columns,
        x [2G, k] -> [M, k]; an unstable simulation's residuals read 1 rad (large, finite:
        the LM rejects the step)."""
        r = self.residuals(np.atleast_2d(x.T))
        return np.nan_to_num(r, nan=1.0, posinf=1.0, neginf=-1.0).T

    def start_point(self) -> np.ndarray:
        """The configured gains as log-gains [2G]: each group's mean Kp, then its mean Kd."""
        kp = [np.mean(self.kp0[j]) for j in self.groups]
        kd = [np.mean(self.kd0[j]) for j in self.groups]
        return np.log(np.concatenate([kp, kd]))

    def costs(self, x: np.ndarray) -> np.ndarray:
        """The SSE [k] (rad^2) of each gain vector."""
        r = self.residuals(x)
        return np.where(np.isfinite(r).all(axis=1), (np.nan_to_num(r) ** 2).sum(axis=1), np.inf)


def fit_joints(
    recordings: list[JointResponse],
    params: SimParams,
    grouping: str = "per_group",
    popsize: int | None = None,
    max_generations: int = 150,
    seed: int = 0,
    progress: bool = True,
    threads: int = 2,
    polish: str = "none",
    noise_stop: float | None = None,
) -> dict:
    """Fitted gains, RMSE before and after (rad), and the simulated responses for plots.

    CMA-ES over log-gains (`popsize` None: `default_popsize`; the initial step
    `PRIOR_LOG_SD`), each generation one batched rollout of every candidate on every
    recording (`JointCost`) on `threads` MuJoCo threads, stopped by `max_generations`,
    CMA-ES's own criteria or the noise level (`NOISE_STOP`; `noise_stop` 0 turns it off).
    `polish="lm"` stops CMA-ES once its search has narrowed (`POLISH_SPREAD`) and finishes
    from its best with least squares (`mujoco.minimize.least_squares`; each of its residual
    calls, the finite-difference columns included, is one batched rollout)."""
    if grouping not in GROUPINGS:
        raise CalibrationError(f"grouping = {grouping!r}: expected one of {sorted(GROUPINGS)}")
    if polish not in POLISHES:
        raise CalibrationError(f"polish = {polish!r}: expected one of {POLISHES}")
    if not recordings:
        raise CalibrationError("no recordings to fit")
    for name, value, least in (
        ("max_generations", max_generations, 1),
        ("popsize", 2 if popsize is None else popsize, 2),
        ("threads", threads, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise CalibrationError(f"{name} = {value!r}: expected an integer >= {least}")
    for i, r in enumerate(recordings):
        check_fittable(r, params, f"recording {i}")
    covered = sorted({j for r in recordings for j in joint_columns(r)})
    # each group fits the joints of it the recordings cover; a group with none is not fitted
    groups_all, names_all = GROUPINGS[grouping], GROUP_NAMES[grouping]
    keep = [i for i, g in enumerate(groups_all) if set(g) & set(covered)]
    groups = [[j for j in groups_all[i] if j in covered] for i in keep]
    names = [names_all[i] for i in keep]
    unknowns = 2 * len(groups)
    popsize = default_popsize(unknowns) if popsize is None else popsize
    noise_stop = NOISE_STOP if noise_stop is None else noise_stop
    batch = max(popsize, unknowns if polish == "lm" else 0)
    cost = JointCost(recordings, params, groups, covered, batch, threads)
    start = cost.start_point()
    samples = cost.samples
    es = cma.CMAEvolutionStrategy(
        start,
        PRIOR_LOG_SD,
        {"popsize": popsize, "seed": seed + 1, "verbose": -9, "tolfun": 1e-12, "tolx": 1e-6},
    )
    t0 = time.perf_counter()
    sim_seconds = 0.0
    bar = tqdm(total=max_generations, desc="CMA-ES", disable=not progress)
    gen, history, stopped_by = 0, [], "max_generations"
    while gen < max_generations:
        if es.stop():
            stopped_by = "cma: " + ", ".join(sorted(es.stop()))
            break
        x = np.array(es.ask())
        f = cost.costs(x)
        f = np.where(np.isfinite(f), f, 1e6 * (1 + np.nanmax(np.where(np.isfinite(f), f, 0))))
        es.tell(list(x), list(f))
        sim_seconds += popsize * sum(r.t[-1] - r.t[0] for r in recordings)
        gen += 1
        history.append(float(es.result.fbest))
        bar.update(1)
        bar.set_postfix(rmse_rad=f"{np.sqrt(es.result.fbest / samples):.2e}")
        if _at_noise_level(history, samples, noise_stop):
            stopped_by = "noise level"
            break
        if polish == "lm" and float(np.max(es.result.stds)) < POLISH_SPREAD:
            stopped_by = "search spread (least squares finishes)"
            break
    bar.close()
    best = np.asarray(es.result.xbest)
    cma_wall = time.perf_counter() - t0
    polish_report = None
    if polish == "lm":
        best, polish_report = _polish_lm(cost, best)
    wall = time.perf_counter() - t0
    kp, kd = cost.gains(best[None])
    before = float(np.sqrt(cost.costs(start[None])[0] / samples))
    after = float(np.sqrt(cost.costs(best[None])[0] / samples))
    if not np.isfinite(after):
        raise CalibrationError(
            "no gains found that replay the recordings stably (the simulation diverged for "
            "every candidate): check the recordings' units and joint names"
        )
    g = len(groups)
    return {
        "grouping": grouping,
        "kp": kp[0].tolist(),
        "kd": kd[0].tolist(),
        "groups": {
            n: {"kp": float(np.exp(best[i])), "kd": float(np.exp(best[g + i]))}
            for i, n in enumerate(names)
        },
        "joints": [FINGER_JOINTS[j] for j in covered],  # the joints fitted
        "fit_error": after,  # RMSE, rad
        "rmse_before_rad": before if np.isfinite(before) else None,  # None: unstable
        "generations": gen,
        "evaluations": int(es.result.evaluations),
        "popsize": popsize,
        "threads": threads,
        "stopped_by": stopped_by,
        "polish": polish_report,
        "wall_s": wall,
        "cma_wall_s": cma_wall,
        "simulated_s_per_wall_s": sim_seconds / cma_wall,
        "start": {"kp": np.exp(start[:g]).tolist(), "kd": np.exp(start[g:]).tolist()},
    }


POLISHES = ("none", "lm")


def _at_noise_level(history: list[float], samples: int, noise_stop: float) -> bool:
    """True once the best SSE improved by less than `noise_stop` noise variances over the last
    `STALL_GENERATIONS` generations (`NOISE_STOP`)."""
    if noise_stop <= 0 or len(history) <= STALL_GENERATIONS:
        return False
    sigma2 = history[-1] / samples
    return history[-1 - STALL_GENERATIONS] - history[-1] < noise_stop * sigma2


def _polish_lm(cost: JointCost, x0: np.ndarray) -> tuple[np.ndarray, dict]:
    """Least squares from CMA-ES's best (`mujoco.minimize.least_squares` on
    `JointCost.lm_residual`: each residual call, its finite-difference columns included, is one
    batched rollout); the CMA-ES point is kept if least squares does not improve on it."""
    x, report = least_squares_fit(cost, x0)
    f0, f1 = cost.costs(np.stack([x0, x]))
    better = bool(f1 <= f0)
    report |= {"sse_before": float(f0), "sse_after": float(f1), "kept": better}
    return (x if better else x0), report


def least_squares_fit(cost: JointCost, x0: np.ndarray) -> tuple[np.ndarray, dict]:
    """`mujoco.minimize.least_squares` from x0 on the cost's residuals: the solution and
    its iterations, rollouts and wall time (the polish, and the peer `inhand bench calibrate`
    measures CMA-ES against)."""
    import io

    from mujoco import minimize

    rollouts0 = cost.rollouts
    t0 = time.perf_counter()
    x, trace = minimize.least_squares(x0.copy(), cost.lm_residual, verbose=0, output=io.StringIO())
    return x, {
        "method": "lm (mujoco.minimize.least_squares)",
        "iterations": len(trace) - 1,  # the trace ends with the final point's own entry
        "rollouts": cost.rollouts - rollouts0,
        "wall_s": time.perf_counter() - t0,
    }


def plot_fit(recordings: list[JointResponse], params: SimParams, fit: dict, path) -> None:
    """Measured against simulated responses before (configured gains) and after the fit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    replay = JointReplay(params, 1)
    fig, axes = plt.subplots(len(recordings), 2, figsize=(11, 2.8 * len(recordings)), squeeze=False)
    for row, r in enumerate(recordings):
        q_cmd, q0, cols = full_commands(r, params)
        before, _ = replay.replay(q_cmd, q0, np.asarray(params.hand.kp), np.asarray(params.hand.kd))
        after, _ = replay.replay(q_cmd, q0, np.asarray(fit["kp"]), np.asarray(fit["kd"]))
        for col, (label, sim) in enumerate((("before", before[0]), ("after", after[0]))):
            ax = axes[row, col]
            for j, color in enumerate(("tab:blue", "tab:orange", "tab:green")[: len(cols)]):
                ax.plot(r.t, r.q[:, j], color=color, lw=1.0, label=f"{r.joint_names[j]} measured")
                ax.plot(r.t, sim[:, cols[j]], color=color, lw=1.0, ls="--")
            ax.set_title(f"{r.signal}: {label} the fit (dashed: simulated)", fontsize=9)
            ax.set_xlabel("t / s")
            ax.set_ylabel("q / rad")
        axes[row, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
