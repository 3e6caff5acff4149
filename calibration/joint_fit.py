"""`inhand calibrate joints`: position gain Kp and damping Kd per joint group by CMA-ES.

Minimizes sum_t |theta_sim,t - theta_meas,t|^2 over the recordings (Sec. IV-C.2) by replaying
their commands in simulation. Unknowns are log-gains (so Kp, Kd > 0), one pair per group:
`per_group` (default: MCP, PIP and spread joints, the paper notes the groups differ),
`per_joint` (16 unknowns) or `shared` (2). Each CMA-ES population is simulated in one
`mujoco.batch` rollout per recording (`calibration.joint_sim.JointReplay`).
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
    groups = GROUPINGS[grouping]
    replay = JointReplay(params, popsize)
    start = np.log(
        np.concatenate(
            [
                [np.mean(np.asarray(params.hand.kp)[j]) for j in groups],
                [np.mean(np.asarray(params.hand.kd)[j]) for j in groups],
            ]
        )
    )
    samples = sum(len(r.t) for r in recordings)

    def costs(x: np.ndarray) -> np.ndarray:
        kp, kd = _expand(x, groups)
        total = np.zeros(len(x))
        for r in recordings:
            q, unstable = replay.replay(r.q_cmd, r.q[0], kp, kd)
            err = ((q - r.q[None]) ** 2).sum(axis=(1, 2))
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
        bar.set_postfix(rmse_rad=f"{np.sqrt(es.result.fbest / (samples * 8)):.2e}")
    bar.close()
    wall = time.perf_counter() - t0
    best = np.asarray(es.result.xbest)
    kp, kd = _expand(best[None], groups)
    before = float(np.sqrt(evaluate(start[None])[0] / (samples * 8)))
    after = float(np.sqrt(evaluate(best[None])[0] / (samples * 8)))
    names = GROUP_NAMES[grouping]
    g = len(groups)
    return {
        "grouping": grouping,
        "kp": kp[0].tolist(),
        "kd": kd[0].tolist(),
        "groups": {
            n: {"kp": float(np.exp(best[i])), "kd": float(np.exp(best[g + i]))}
            for i, n in enumerate(names)
        },
        "fit_error": after,  # RMSE, rad
        "rmse_before_rad": before,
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
        before, _ = replay.replay(
            r.q_cmd, r.q[0], np.asarray(params.hand.kp), np.asarray(params.hand.kd)
        )
        after, _ = replay.replay(r.q_cmd, r.q[0], np.asarray(fit["kp"]), np.asarray(fit["kd"]))
        for col, (label, sim) in enumerate((("before", before[0]), ("after", after[0]))):
            ax = axes[row, col]
            for j, color in ((0, "tab:blue"), (1, "tab:orange"), (2, "tab:green")):
                ax.plot(r.t, r.q[:, j], color=color, lw=1.0, label=f"{r.joint_names[j]} measured")
                ax.plot(r.t, sim[:, j], color=color, lw=1.0, ls="--")
            ax.set_title(f"{r.signal}: {label} the fit (dashed: simulated)", fontsize=9)
            ax.set_xlabel("t / s")
            ax.set_ylabel("q / rad")
        axes[row, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
