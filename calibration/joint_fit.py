"""`inhand calibrate joints`: position gain Kp and damping Kd per joint group by CMA-ES.

Minimizes sum_t |theta_sim,t - theta_meas,t|^2 over the recordings (Sec. IV-C.2) by replaying
their commands in simulation. Unknowns are log-gains (so Kp, Kd > 0), one pair per group:
`per_group` (default: MCP, PIP and spread joints, the paper notes the groups differ),
`per_joint` (16 unknowns) or `shared` (2). Each CMA-ES population is simulated in one
`mujoco.batch` rollout per recording (`calibration.joint_sim.JointReplay`).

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


def fit_joints(
    recordings: list[JointResponse],
    params: SimParams,
    grouping: str = "per_group",
    popsize: int = 16,
    max_generations: int = 150,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Fitted gains, RMSE before and after (rad), and the simulated responses for plots."""
    if grouping not in GROUPINGS:
        raise CalibrationError(f"grouping = {grouping!r}: expected one of {sorted(GROUPINGS)}")
    if not recordings:
        raise CalibrationError("no recordings to fit")
    for name, value, least in (("max_generations", max_generations, 1), ("popsize", popsize, 2)):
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
    kp0, kd0 = np.asarray(params.hand.kp, float), np.asarray(params.hand.kd, float)
    replay = JointReplay(params, popsize)
    start = np.log(
        np.concatenate([[np.mean(kp0[j]) for j in groups], [np.mean(kd0[j]) for j in groups]])
    )
    samples = sum(r.q.size for r in recordings)
    full = [full_commands(r, params) for r in recordings]

    def gains(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kp, kd = _expand(x, groups)
        rest = [j for j in range(8) if j not in covered]
        kp[:, rest], kd[:, rest] = kp0[rest], kd0[rest]
        return kp, kd

    def costs(x: np.ndarray) -> np.ndarray:
        kp, kd = gains(x)
        total = np.zeros(len(x))
        for r, (q_cmd, q0, cols) in zip(recordings, full, strict=True):
            q, unstable = replay.replay(q_cmd, q0, kp, kd)
            err = ((q[..., cols] - r.q[None]) ** 2).sum(axis=(1, 2))
            total += np.where(unstable, np.inf, err)
        return total

    def evaluate(x: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(x), popsize):
            chunk = x[i : i + popsize]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], popsize - len(chunk), 0)])
            out.append(costs(pad)[: len(chunk)])
        return np.concatenate(out)

    es = cma.CMAEvolutionStrategy(
        start,
        0.3,
        {"popsize": popsize, "seed": seed + 1, "verbose": -9, "tolfun": 1e-12, "tolx": 1e-6},
    )
    t0 = time.perf_counter()
    sim_seconds = 0.0
    bar = tqdm(total=max_generations, desc="CMA-ES", disable=not progress)
    gen = 0
    while not es.stop() and gen < max_generations:
        x = np.array(es.ask())
        f = evaluate(x)
        f = np.where(np.isfinite(f), f, 1e6 * (1 + np.nanmax(np.where(np.isfinite(f), f, 0))))
        es.tell(list(x), list(f))
        sim_seconds += popsize * sum(r.t[-1] - r.t[0] for r in recordings)
        gen += 1
        bar.update(1)
        bar.set_postfix(rmse_rad=f"{np.sqrt(es.result.fbest / samples):.2e}")
    bar.close()
    wall = time.perf_counter() - t0
    best = np.asarray(es.result.xbest)
    kp, kd = gains(best[None])
    before = float(np.sqrt(evaluate(start[None])[0] / samples))
    after = float(np.sqrt(evaluate(best[None])[0] / samples))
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
        "wall_s": wall,
        "simulated_s_per_wall_s": sim_seconds / wall,
        "start": {"kp": np.exp(start[:g]).tolist(), "kd": np.exp(start[g:]).tolist()},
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
