"""The scripted grasp: close the three fingertips on the pen, settle, let go of the pen.

From `HandSim.reset` (open hand, pen held by the `pen_hold` weld with its tip
`wrist.start_clearance` above the paper): every flexion command closes at `close_speed` until
the nominal contact pose (`model.grasp_pose`: pad tangent to the pen, zero force), then servos
the command on the pad force (`force_gain` rad per N of error per cycle; small, because the
position servos lag their command by Kd/Kp ~ 80 ms) until all three pads have been within
`force_tolerance` of `grasp_force` for `hold_time`, and holds; once all three hold, the hand
settles, the weld is released and the pen hangs in the grasp for `settle_time`. The wrist stays
at its start height throughout (it descends afterwards, under the compliant controller).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from writing_rl.sim.simulator import HandSim


@dataclass(frozen=True)
class GraspResult:
    """Per simulation [N]: closed on the pen, cycles it took, pad forces after settling (N)."""

    closed: np.ndarray
    cycles: np.ndarray
    pad_force: np.ndarray  # [N, 3]
    unstable: np.ndarray


def run_grasp(sim: HandSim, ids: np.ndarray | None = None) -> GraspResult:
    """Reset `ids` (None: all) and grasp; other simulations are stepped with held commands."""
    p = sim.params.grasp
    ids = np.arange(sim.num_envs) if ids is None else np.asarray(ids)
    sim.reset(ids)
    idx = sim.index
    dq_max = p.close_speed * sim.control_dt
    unstable = np.zeros(sim.num_envs, dtype=bool)
    q_open = sim.finger_targets()
    q_touch = sim.contact_q()
    ramp = max(1, int(np.ceil(np.abs(q_touch - q_open).max() / dq_max)))
    for k in range(1, ramp + 1):
        sim.set_finger_targets(q_open + (q_touch - q_open) * (k / ramp), ids)
        unstable |= sim.control_step(wrist=False)
    active = np.zeros(sim.num_envs, dtype=bool)
    active[ids] = True
    cycles = np.full(sim.num_envs, ramp, dtype=np.int64)
    max_cycles = int(round(p.max_close_time / sim.control_dt))
    hold_cycles = int(round(p.hold_time / sim.control_dt))
    within = np.zeros(sim.num_envs, dtype=np.int64)
    for _ in range(max_cycles):
        err = p.grasp_force - sim.pad_forces()  # [N, 3]
        ok = (np.abs(err) <= p.force_tolerance * p.grasp_force).all(axis=1)
        within = np.where(ok, within + 1, 0)
        active &= within < hold_cycles
        if not active.any():
            break
        step = np.clip(p.force_gain * err, -dq_max, dq_max) * active[:, None]
        q = sim.finger_targets()
        for f in range(3):
            q[:, idx.flexion[2 * f : 2 * f + 2]] += step[:, f, None]
        sim.set_finger_targets(q)
        unstable |= sim.control_step(wrist=False)
        cycles += active
    closed = ~active
    _settle(sim, p.settle_time / 2, unstable)
    sim.eq_active[ids, idx.pen_hold_eq] = 0.0
    _settle(sim, p.settle_time, unstable)
    return GraspResult(closed=closed, cycles=cycles, pad_force=sim.pad_forces(), unstable=unstable)


def _settle(sim: HandSim, seconds: float, unstable: np.ndarray) -> None:
    for _ in range(int(round(seconds / sim.control_dt))):
        unstable |= sim.control_step(wrist=False)


def descend(sim: HandSim, settle_time: float = 0.3, max_time: float = 3.0) -> np.ndarray:
    """Run the compliant wrist until every simulation is in force mode, then `settle_time` more.

    First records the wrist's load with the pen in the air (`wrist.air_load`, the tare the
    estimator's force balance subtracts).

    Returns [N] bool, True where the wrist reached force mode (the pen tip is on the paper).
    """
    from writing_rl.sim.wrist import WristMode

    unstable = np.zeros(sim.num_envs, dtype=bool)
    sim.wrist.air_load[:] = sim.wrist_load()  # the tare: the pen hangs in the grasp, at rest
    for _ in range(int(round(max_time / sim.control_dt))):
        if (sim.wrist.mode == WristMode.FORCE).all():
            break
        unstable |= sim.control_step()
    for _ in range(int(round(settle_time / sim.control_dt))):
        unstable |= sim.control_step()
    return (sim.wrist.mode == WristMode.FORCE) & ~unstable
