"""The fingers in free air, replaying joint commands, for many gain sets in one batch.

`JointReplay(params, n)` holds a `mujoco.batch.Batch` of n copies of the hand with per-
simulation position gains and joint damping (`expand`ed model fields), the pen moved out of
reach. `replay(q_cmd, q0, kp, kd)` runs every simulation through the same 250 Hz command
sequence in one `Batch.rollout` call and returns the joint angles: row k is the state after k
control cycles, so q[0] = q0 and q[k] follows commands 0 .. k-1 (recordings use the same
convention). Unstable simulations (MuJoCo's warning counters) are reported, not absorbed.
With static friction (`hooks["static_friction"]`, `calibration.static_friction`) the replay
steps the batch one physics step at a time instead, the breakaway torque computed between steps.
"""

from __future__ import annotations

import mujoco
import mujoco.batch
import numpy as np

from calibration.static_friction import STRIBECK_VELOCITY, StaticFriction
from writing_rl.sim.model import ModelIndex, make_model
from writing_rl.sim.params import SimParams


class JointReplay:
    def __init__(self, params: SimParams, num_sims: int, nthread: int = 1):
        self.params = params
        self.model = make_model(params)
        self.index = ModelIndex.of(self.model)
        self.num_sims = num_sims
        self.batch = mujoco.batch.Batch(self.model, num_sims, nthread)
        idx = self.index
        self._gain = self.batch.expand("actuator_gainprm")
        self._bias = self.batch.expand("actuator_biasprm")
        self._damping = self.batch.expand("dof_damping")
        self._frictionloss = self.batch.expand("dof_frictionloss")
        self._forcerange = self.batch.expand("actuator_forcerange")
        self._forcerange0 = self._forcerange.copy()
        self._finger_dof = self.model.jnt_dofadr[self.model.actuator_trnid[idx.finger_ctrl, 0]]
        self.substeps = params.physics.substeps_per_control
        self.qpos = self.batch.bind("qpos")
        self.qvel = self.batch.bind("qvel")
        self.ctrl = self.batch.bind("ctrl")
        self.eq_active = self.batch.bind("eq_active")

    def set_gains(self, kp: np.ndarray, kd: np.ndarray, hooks: dict | None = None) -> None:
        """Per-simulation gains [n, 8] (N m/rad), joint damping [n, 8] (N m s/rad) and the
        in-simulation effects (`hooks`: `frictionloss`, `damping` (extra), `force_limit`,
        each [n] or a number, shared by the finger joints)."""
        hooks = hooks or {}
        n = self.num_sims
        col = lambda v: np.broadcast_to(np.asarray(v, dtype=float), (n,))[:, None]  # noqa: E731
        ctrl = self.index.finger_ctrl
        self._gain[:, ctrl, 0] = kp
        self._bias[:, ctrl, 1] = -kp
        self._damping[:, self._finger_dof] = kd + col(hooks.get("damping", 0.0))
        self._frictionloss[:, self._finger_dof] = col(hooks.get("frictionloss", 0.0))
        limit = hooks.get("force_limit")
        self._forcerange[:] = self._forcerange0
        if limit is not None:
            self._forcerange[:, ctrl, 0] = -col(limit)
            self._forcerange[:, ctrl, 1] = col(limit)

    def replay(
        self,
        q_cmd: np.ndarray,
        q0: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        hooks: dict | None = None,
    ):
        """Joint angles [n, T, 8] (rad) for commands q_cmd [T, 8] (or one per simulation,
        [n, T, 8]) from q0 [8] (or [n, 8]), and [n] bool (True where the simulation went unstable).
        `hooks` also takes `applied_torque` ([n] or a number, N m on every finger joint) and
        `static_friction` ([n] or a number: the static excess above `frictionloss`, N m) with
        `stribeck_velocity` (a number, rad/s: its curve's velocity scale; default
        `calibration.static_friction.STRIBECK_VELOCITY`)."""
        idx, n = self.index, self.num_sims
        hooks = hooks or {}
        self.set_gains(np.broadcast_to(kp, (n, 8)), np.broadcast_to(kd, (n, 8)), hooks)
        q_cmd = np.broadcast_to(q_cmd, (n, *q_cmd.shape[-2:]))
        self.batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos = self.qpos.copy()
        qpos[:, idx.finger_qpos] = q0
        qpos[:, idx.pen_qpos : idx.pen_qpos + 7] = [0.5, 0.0, 0.05, 1, 0, 0, 0]  # out of reach
        self.qpos[:] = qpos
        self.qvel[:] = 0.0
        self.eq_active[:] = 0.0
        ctrl = self.ctrl.copy()
        ctrl[:, idx.finger_ctrl] = q0
        ctrl[:, idx.wrist_ctrl] = 0.0
        self.ctrl[:] = ctrl
        applied = self.batch.bind("qfrc_applied")
        torque = np.broadcast_to(np.asarray(hooks.get("applied_torque", 0.0), float), (n,))
        rows = np.zeros_like(applied)
        rows[:, self._finger_dof] = torque[:, None]
        applied[:] = rows
        self.batch.forward()
        warnings_before = self.batch.warning[:, :, 1].sum(axis=1).copy()
        steps = q_cmd.shape[1] - 1
        excess = np.broadcast_to(np.asarray(hooks.get("static_friction", 0.0), float), (n,))
        if (excess > 0).any():
            q = self._stepped(q_cmd, q0, ctrl, rows, excess, hooks)
            unstable = self.batch.warning[:, :, 1].sum(axis=1) > warnings_before
            return q, unstable
        control = np.repeat(ctrl[:, None, :], steps * self.substeps, axis=1)
        control[:, :, idx.finger_ctrl] = np.repeat(q_cmd[:, :-1], self.substeps, axis=1)
        out = self.batch.rollout(
            steps * self.substeps,
            control=control,
            control_spec=int(mujoco.mjtState.mjSTATE_CTRL),
            record=("qpos",),
        )
        qpos_t = out["qpos"][:, self.substeps - 1 :: self.substeps, :][:, :, idx.finger_qpos]
        q = np.concatenate([np.broadcast_to(q0, (n, 8))[:, None, :], qpos_t], axis=1)
        unstable = self.batch.warning[:, :, 1].sum(axis=1) > warnings_before
        return q, unstable

    def _stepped(self, q_cmd, q0, ctrl, load_rows, excess, hooks) -> np.ndarray:
        """`replay`'s loop with static friction: one physics step at a time, the friction torque
        (`StaticFriction`, on the drive Kp (u - q) clipped as the actuator clips it, plus the
        load) written into `qfrc_applied` before each; joint angles [n, T, 8]."""
        idx, n = self.index, self.num_sims
        kinetic = np.broadcast_to(np.asarray(hooks.get("frictionloss", 0.0), float), (n,))
        vs = float(hooks.get("stribeck_velocity", STRIBECK_VELOCITY))
        friction = StaticFriction(excess, kinetic, stribeck_velocity=vs)
        kp = self._gain[:, idx.finger_ctrl, 0]
        lo, hi = self.model.actuator_ctrlrange[idx.finger_ctrl].T
        f_lo = self._forcerange[:, idx.finger_ctrl, 0]
        f_hi = self._forcerange[:, idx.finger_ctrl, 1]
        applied = self.batch.bind("qfrc_applied")
        load = load_rows[:, self._finger_dof]
        steps = q_cmd.shape[1] - 1
        q = np.empty((n, steps + 1, 8))
        q[:, 0] = np.broadcast_to(q0, (n, 8))
        rows = load_rows.copy()
        for k in range(steps):
            ctrl[:, idx.finger_ctrl] = q_cmd[:, k]
            self.ctrl[:] = ctrl
            target = np.clip(q_cmd[:, k], lo, hi)
            for _ in range(self.substeps):
                qj = self.qpos[:, idx.finger_qpos]
                drive = np.clip(kp * (target - qj), f_lo, f_hi) + load
                velocity = self.qvel[:, self._finger_dof]
                rows[:, self._finger_dof] = load - friction.torque(drive, velocity)
                applied[:] = rows
                self.batch.step(nstep=1)
            q[:, k + 1] = self.qpos[:, idx.finger_qpos]
        return q
