"""`inhand sim-demo`: grasp, descend, hold 0.5 N on the paper while the fingers draw a circle.

Writes `OUT/summary.json` (keys `force_mode_mean_N`, `force_mode_std_N`, `pen_slip_mm`,
`mujoco_warnings`, and more) and `OUT/sim_demo.png` (pen-tip trace, tip force against time, the
three fingers' taxel images).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from writing_rl.errors import ParameterError, SimulationInstabilityError
from writing_rl.sim.grasp import descend, run_grasp
from writing_rl.sim.params import SimParams
from writing_rl.sim.scripted import flexion_offsets
from writing_rl.sim.simulator import HandSim
from writing_rl.sim.wrist import WristMode


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    circle_radius: float = 0.0015  # m, of the commanded grasp-point circle
    circle_period: float = 2.0  # s
    circles: int = 2
    hold_time: float = 0.5  # s on the paper before the circle starts
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("circle_radius", "circle_period", "hold_time"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                raise ParameterError(f"demo.{name} = {getattr(self, name)!r} must be >= 0")
        if self.circles < 1:
            raise ParameterError(f"demo.circles = {self.circles} must be >= 1")
        if self.seed < 0:
            raise ParameterError(f"demo.seed = {self.seed} must be >= 0")


def run_demo(params: SimParams, config: DemoConfig, progress: bool = True) -> dict:
    """Run the demo in one simulation; returns the time series and the summary."""
    sim = HandSim(params, 1, seed=config.seed)
    grasp = run_grasp(sim)
    in_hand_0 = sim.pen_in_hand()[0]
    on_paper = descend(sim, settle_time=config.hold_time)
    q_hold = sim.finger_targets()
    flex = sim.index.flexion
    n = int(round(config.circles * config.circle_period / sim.control_dt))
    rec = {k: [] for k in ("t", "tip", "force", "mode", "slip")}
    taxel_snapshot = None
    unstable = grasp.unstable.copy() | ~on_paper
    for k in tqdm(range(n), desc="sim-demo", unit="cycle", disable=not progress):
        t = (k + 1) * sim.control_dt
        phase = 2 * math.pi * t / config.circle_period
        d = config.circle_radius * np.array([math.cos(phase) - 1.0, math.sin(phase)])
        q = q_hold.copy()
        q[:, flex] += flexion_offsets(params, d)
        sim.set_finger_targets(q)
        unstable |= sim.control_step()
        tip, _ = sim.pen_pose()
        rec["t"].append(t)
        rec["tip"].append(tip[0])
        rec["force"].append(sim.tip_force()[0])
        rec["mode"].append(int(sim.wrist.mode[0]))
        rec["slip"].append(sim.pen_in_hand()[0] - in_hand_0)
        if k == n // 4:
            taxel_snapshot = sim.tactile.measure(sim.taxel_forces())[0]
    t = np.array(rec["t"])
    tip = np.array(rec["tip"])
    force = np.array(rec["force"])
    mode = np.array(rec["mode"])
    slip = np.array(rec["slip"])
    in_force = mode == WristMode.FORCE
    summary = {
        "force_mode_mean_N": float(force[in_force].mean()) if in_force.any() else float("nan"),
        "force_mode_std_N": float(force[in_force].std()) if in_force.any() else float("nan"),
        "force_target_N": params.wrist.f_desired,
        "pen_slip_mm": float(1000 * np.abs(slip[:, 2]).max()),
        "pen_in_hand_drift_mm": float(1000 * np.linalg.norm(slip, axis=1).max()),
        "tip_trace_extent_mm": (1000 * (tip[:, :2].max(0) - tip[:, :2].min(0))).tolist(),
        "grasp_pad_force_N": grasp.pad_force[0].tolist(),
        "grasp_closed": bool(grasp.closed[0]),
        "force_mode_fraction": float(in_force.mean()),
        "mujoco_warnings": sim.warning_counts(),
        "unstable": bool(unstable[0]),
        "seconds_simulated": float(t[-1]),
    }
    return {
        "summary": summary,
        "t": t,
        "tip": tip,
        "force": force,
        "mode": mode,
        "taxels": taxel_snapshot,
        "params": params,
    }


def plot_demo(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params: SimParams = result["params"]
    fig = plt.figure(figsize=(13, 7.5))
    grid = fig.add_gridspec(2, 3, height_ratios=[1.2, 1])
    ax = fig.add_subplot(grid[0, 0])
    tip = result["tip"] * 1000
    ax.plot(tip[:, 0], tip[:, 1], lw=1.2, color="tab:blue", label="pen tip")
    ax.plot(tip[0, 0], tip[0, 1], "o", color="tab:green", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x / mm")
    ax.set_ylabel("y / mm")
    ax.set_title("Pen-tip trace on the paper")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[0, 1:])
    ax.plot(result["t"], result["force"], lw=1.0, label="tip normal force (ground truth)")
    ax.axhline(params.wrist.f_desired, ls="--", color="k", lw=0.8, label="target")
    ax.set_xlabel("time in the circle phase / s")
    ax.set_ylabel("force / N")
    ax.set_title(
        "Force mode: mean {:.3f} N, std {:.4f} N".format(
            result["summary"]["force_mode_mean_N"], result["summary"]["force_mode_std_N"]
        )
    )
    ax.legend(fontsize=8)
    rows, cols = params.tactile.rows, params.tactile.cols
    taxels = result["taxels"]
    vmax = max(float(taxels.max()), 1e-6) if taxels is not None else 1.0
    for f in range(3):
        ax = fig.add_subplot(grid[1, f])
        img = np.zeros((rows, cols)) if taxels is None else taxels[f].reshape(rows, cols)
        im = ax.imshow(img, cmap="magma", vmin=0, vmax=vmax, origin="lower")
        ax.set_title(f"F{f + 1} taxels, sum {img.sum():.2f} N", fontsize=10)
        ax.set_xlabel("column (along the finger)")
        ax.set_ylabel("row")
    fig.colorbar(im, ax=fig.axes[-3:], shrink=0.8, label="taxel force / N")
    fig.suptitle("inhand sim-demo: grasp, descend, hold, scripted circle")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_demo(result: dict, out: Path) -> dict:
    """Write the summary (standard JSON: a non-finite value is written as null) and the plot;
    a run that went unstable or has a non-finite value raises `SimulationInstabilityError`
    naming it, after the summary is written."""
    out.mkdir(parents=True, exist_ok=True)
    summary = result["summary"]

    from calibration.files import standard_json

    safe = standard_json(summary)
    bad = [k for k in summary if safe[k] != summary[k]]
    (out / "summary.json").write_text(json.dumps(safe, indent=2, allow_nan=False) + "\n")
    if bad or summary.get("unstable"):
        raise SimulationInstabilityError(
            f"{out / 'summary.json'}: the simulation blew up (unstable: "
            f"{summary.get('unstable')}; not finite, written as null: {bad})"
        )
    plot_demo(result, out / "sim_demo.png")
    return summary
