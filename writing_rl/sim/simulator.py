"""N simulations of the hand on `mujoco.batch`: stepping at the control rate, readouts, touch.

`HandSim` owns the model, the batch and its live views. It knows nothing of strokes or rewards.
One `control_step` advances every simulation by one 250 Hz control cycle (`physics.timestep`
substeps), runs the wrist's compliant controller on the resulting tip force, and checks MuJoCo's
warning counters: a simulation whose counters rose is reported as unstable (never silently
absorbed); the caller decides to reset it.

`policy_step` is the fast path the environment uses: one 50 Hz policy step (5 control cycles,
the wrist updated every cycle) with MuJoCo's sensors computed only on the last substep (they
cost ~40% of a step: the tactile shells), so sensor readouts and derived fields describe the
state one substep (2 ms) before the step's end, as after any `mj_step`. The wrist's force input
is then read once per policy step and held for its five cycles, as an estimator running at the
policy rate would give it.

Simulations may run different models (`variants`: one `SimParams` per simulation, compiled
from the same spec, e.g. domain randomization); `snapshot`/`restore` copy whole simulation
states between rows, so a grasped state computed once can start many episodes.

Shapes: N simulations; fingers F = 3; taxels T = 128. Frames: `_w` world.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Sequence

import mujoco
import mujoco.batch
import numpy as np

from writing_rl.sim.model import (
    CONTACT_SLOT_SIZE,
    CONTACT_SLOTS,
    PAD_CONTACT_SLOT_SIZE,
    ModelIndex,
    grasp_pose,
    make_model,
    taxel_frames_body,
)
from writing_rl.sim.params import FINGER_JOINTS, SimParams
from writing_rl.sim.rng import EnvRandom
from writing_rl.sim.servo import ServoCommand
from writing_rl.sim.tactile import TactileSignalModel, taxel_forces
from writing_rl.sim.wrist import CompliantWrist


def _contact_slots(sensordata: np.ndarray, adr: int, size: int) -> np.ndarray:
    """A contact sensor's slots [N, CONTACT_SLOTS, size] (found, then its data)."""
    return sensordata[:, adr : adr + CONTACT_SLOTS * size].reshape(-1, CONTACT_SLOTS, size)


def _contact_normal_sum(sensordata: np.ndarray, adr: int, size: int = CONTACT_SLOT_SIZE):
    """Sum of the normal components of a contact sensor's slots ([N] N)."""
    return np.abs(_contact_slots(sensordata, adr, size)[:, :, 1]).sum(axis=1)


def pad_friction(model: mujoco.MjModel, index: ModelIndex) -> np.ndarray:
    """[3 pads, 3] the pad-pen contacts' friction (sliding, torsional m, rolling m): per
    component the larger of the pad's and the pen barrel's, as MuJoCo mixes them."""
    barrel = model.geom("pen_barrel").id
    return np.maximum(model.geom_friction[index.pad_geom], model.geom_friction[barrel])


def friction_cone_use(slots: np.ndarray, friction: np.ndarray) -> np.ndarray:
    """How much of its elliptic friction cone a contact uses: |(f_t1, f_t2) / mu, tau_n / mu_spin,
    (tau_1, tau_2) / mu_roll| / f_n, from contact-sensor slots [..., 7] (found, force in the
    contact frame normal first, torque likewise) and the contact's friction [..., 3] (sliding,
    torsional, rolling); 1 = on the cone (the contact slides, spins or rolls), 0 where a slot
    holds no contact."""
    f, tq = slots[..., 1:4], slots[..., 4:7]
    mu, spin, roll = friction[..., 0], friction[..., 1], friction[..., 2]
    parts = (
        (f[..., 1] / mu) ** 2 + (f[..., 2] / mu) ** 2
        + (tq[..., 0] / spin) ** 2 + (tq[..., 1] / roll) ** 2 + (tq[..., 2] / roll) ** 2
    )  # fmt: skip
    normal = np.abs(f[..., 0])
    found = (slots[..., 0] > 0) & (normal > 0)
    return np.where(found, np.sqrt(parts) / np.where(found, normal, 1.0), 0.0)


STATE_FIELDS = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl", "eq_active")
"""The MjData fields that make up a simulation's whole state here (no mocap, plugins, user)."""


def open_hand_q(params: SimParams, open_angle: float) -> np.ndarray:
    """Finger joint angles [8] (rad): grasp spread, flexion `open_angle` short of contact."""
    g = grasp_pose(params.hand, params.pen)
    q = np.empty(8)
    q[[2, 5]] = np.radians(params.hand.grasp_spread_deg)
    q[[0, 3, 6]] = g.q_mcp - open_angle
    q[[1, 4, 7]] = g.q_pip - open_angle
    return q


def _without_sensors(model: mujoco.MjModel) -> mujoco.MjModel:
    quiet = copy.copy(model)
    quiet.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    return quiet


class HandSim:
    """The batched simulator. Construct, `reset`, then `control_step` repeatedly."""

    def __init__(
        self,
        params: SimParams,
        num_envs: int = 1,
        *,
        seed: int | Sequence[int] = 0,
        nthread: int = 1,
        variants: Sequence[SimParams] | None = None,
    ):
        """`params` sets the batch's model, its touch and wrist; `variants` (one per
        simulation) gives each simulation its own model. `seed`: an int (simulation i draws
        from seed + i) or one seed per simulation."""
        self.params = params
        self.num_envs = num_envs
        self.model = make_model(params)
        self.index = ModelIndex.of(self.model)
        self.batch = mujoco.batch.Batch(self.model, num_envs, nthread)
        seeds = [seed + i for i in range(num_envs)] if isinstance(seed, int) else list(seed)
        if len(seeds) != num_envs:
            raise ValueError(f"{len(seeds)} seeds for {num_envs} simulations")
        b = self.batch
        self.qpos = b.bind("qpos")
        self.qvel = b.bind("qvel")
        self.ctrl = b.bind("ctrl")
        self.eq_active = b.bind("eq_active")
        self.sensordata = b.bind("sensordata")
        self.xpos = b.bind("xpos")
        self.xquat = b.bind("xquat")
        self.xmat = b.bind("xmat")
        self.geom_xpos = b.bind("geom_xpos")
        self.rng = EnvRandom(seeds)
        self.tactile = TactileSignalModel(
            params.tactile, num_envs, self.rng, dt=1.0 / params.physics.policy_hz
        )
        physics = params.physics
        self.control_dt = physics.timestep * physics.substeps_per_control
        self.wrist = CompliantWrist(params.wrist, num_envs, self.control_dt)
        # calibrated servo effects on the finger commands (writing_rl.sim.servo); off by default
        self.servo = ServoCommand(params.hand, num_envs, physics.control_hz)
        self._command = np.zeros((num_envs, len(FINGER_JOINTS)))
        self._encoder_bias = params.hand.encoder_bias
        self._warnings_seen = np.zeros(num_envs, dtype=np.int64)
        idx = self.index
        # the taxel layout in each distal link's frame, [3, T, 3] each (one source: the model)
        self._taxel_pos_body, self._taxel_normal_body = taxel_frames_body(self.model, idx)
        self._distal_body = self.model.geom_bodyid[idx.taxel_geom]  # [3]
        self.unstable_total = 0
        self.control_log: list[np.ndarray] | None = None
        """If a list, `policy_step` appends each control cycle's ctrl [N, nu] (benchmarks)."""
        self.variant_params: list[SimParams] = [params] * num_envs
        self._stage_offset = np.zeros((num_envs, 3))  # variant's wrist stage origin - nominal
        self._models: list[mujoco.MjModel] = [self.model] * num_envs
        self._quiet: list[mujoco.MjModel] = [_without_sensors(self.model)] * num_envs
        self._open_q = np.tile(open_hand_q(params, 0.0), (num_envs, 1))  # + open angle
        self._pad_friction = np.tile(pad_friction(self.model, self.index), (num_envs, 1, 1))
        if variants is not None:
            if len(variants) != num_envs:
                raise ValueError(f"{len(variants)} variants for {num_envs} simulations")
            models = [make_model(v) for v in variants]
            self.assign_models(
                np.arange(num_envs), models, [_without_sensors(m) for m in models], variants
            )

    def assign_models(
        self,
        ids: np.ndarray,
        models: Sequence[mujoco.MjModel],
        quiet_models: Sequence[mujoco.MjModel],
        variants: Sequence[SimParams],
    ) -> None:
        """Run simulations `ids` on `models` (and their sensor-less twins `quiet_models`,
        used inside `policy_step`), compiled from `variants`. Takes effect at the next call."""
        for i, m, q, v in zip(ids, models, quiet_models, variants, strict=True):
            self._models[i], self._quiet[i], self.variant_params[i] = m, q, v
            self._open_q[i] = open_hand_q(v, 0.0)
            self._pad_friction[i] = pad_friction(m, self.index)
            stage = "wrist_x_stage"
            self._stage_offset[i] = m.body(stage).pos - self.model.body(stage).pos
        self.batch.set_models(self._models)

    # --- state -----------------------------------------------------------------------------

    def _ids(self, ids: np.ndarray | None) -> np.ndarray:
        return np.arange(self.num_envs) if ids is None else np.asarray(ids, dtype=np.int64)

    def reset(self, ids: np.ndarray | None = None, open_angle: float = 0.15) -> None:
        """Reset to the open hand around a pen held in place by the `pen_hold` weld.

        The spread joints sit at the grasp spread, the flexion joints at `open_angle` (rad) less
        than the nominal grasp, the pen tip `wrist.start_clearance` above the paper.
        """
        ids = self._ids(ids)
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        idx, p = self.index, self.params
        q = self._open_q[ids].copy()
        q[:, idx.flexion] -= open_angle
        rows = self.qpos[ids]
        rows[:, idx.finger_qpos] = q
        rows[:, idx.wrist_qpos] = 0.0
        rows[:, idx.pen_qpos : idx.pen_qpos + 7] = [0, 0, p.wrist.start_clearance, 1, 0, 0, 0]
        self.qpos[ids] = rows
        self.qvel[ids] = 0.0
        ctrl = self.ctrl[ids]
        ctrl[:, idx.finger_ctrl] = q
        ctrl[:, idx.wrist_ctrl] = 0.0
        self.ctrl[ids] = ctrl
        self._command[ids] = q
        self.servo.settle(ids, q)
        self.eq_active[ids, idx.pen_hold_eq] = 1.0
        self.batch.forward(ids)
        self._warnings_seen[ids] = self._warning_counts()[ids]
        self.tactile.reset(ids)
        self.wrist.reset(ids, 0.0, self.z_touch - p.wrist.target_depth)

    def models_of(self, i: int) -> tuple[mujoco.MjModel, mujoco.MjModel]:
        """Simulation i's model and its sensor-less twin."""
        return self._models[i], self._quiet[i]

    @contextlib.contextmanager
    def sensors_off(self) -> Iterator[None]:
        """Inside the block, every simulation runs without sensors (benchmarks)."""
        self.batch.set_models(self._quiet)
        try:
            yield
        finally:
            self.batch.set_models(self._models)

    def contact_q(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Each simulation's nominal contact pose [n, 8] (rad): pads tangent to the pen."""
        return self._open_q[self._ids(ids)].copy()

    def snapshot(self, ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Copies of the simulations' whole states and wrist states, by field, [n, ...]."""
        ids = self._ids(ids)
        snap = {f: self.batch.bind(f)[ids].copy() for f in STATE_FIELDS}
        snap.update({f"wrist.{k}": v for k, v in self.wrist.state(ids).items()})
        return snap

    def restore(self, ids: np.ndarray, snap: dict[str, np.ndarray], rows: np.ndarray) -> None:
        """Set simulations `ids` to rows `rows` of `snap` (from `snapshot`) and recompute.

        The tactile model's state (gains, held frame) is reset, from each simulation's stream.
        """
        ids = np.asarray(ids, dtype=np.int64)
        for f in STATE_FIELDS:
            self.batch.bind(f)[ids] = snap[f][rows]
        self.wrist.set_state(
            ids, {k.removeprefix("wrist."): v[rows] for k, v in snap.items() if k[:6] == "wrist."}
        )
        self.batch.forward(ids)
        self._warnings_seen[ids] = self._warning_counts()[ids]
        self.tactile.reset(ids)
        command = self.ctrl[ids][:, self.index.finger_ctrl]
        self._command[ids] = command
        self.servo.settle(ids, command)

    @property
    def z_touch(self) -> float:
        """The wrist z coordinate (m) at which the pen tip reaches the paper, nominally."""
        return -self.params.wrist.start_clearance

    def _warning_counts(self) -> np.ndarray:
        return self.batch.warning[:, :, 1].astype(np.int64).sum(axis=1)

    # --- stepping --------------------------------------------------------------------------

    def physics_step(self, nstep: int, ids: np.ndarray | None = None) -> np.ndarray:
        """Advance `nstep` substeps with the current controls; [N] bool, True where unstable."""
        self.batch.step(ids, nstep=nstep)
        counts = self._warning_counts()
        unstable = counts > self._warnings_seen
        self._warnings_seen = counts
        return unstable

    def control_step(self, wrist: bool = True, f_ext: np.ndarray | None = None) -> np.ndarray:
        """One control cycle (1 / control_hz): physics, then the wrist controller on the force
        input `f_ext` [N] (N; None: the simulator's true tip force, read after the physics).

        Returns [N] bool, True where MuJoCo's warning counters rose in this cycle.
        """
        self._drive_servos()
        unstable = self.physics_step(self.params.physics.substeps_per_control)
        self.unstable_total += int(unstable.sum())
        if wrist:
            idx = self.index
            z = self.qpos[:, idx.wrist_qpos[2]]
            zdot = self.qvel[:, idx.wrist_qvel[2]]
            force = self.tip_force() if f_ext is None else f_ext
            self.ctrl[:, idx.wrist_ctrl[2]] = self.wrist.update(z, zdot, force)
        return unstable

    def policy_step(self, f_ext: np.ndarray | None = None) -> np.ndarray:
        """One policy step (`physics.controls_per_policy` control cycles), sensors on its last
        substep only; the wrist updates every cycle on the force input `f_ext` [N] (N), read
        at the step's start (the writing task passes its pose source's estimate; None: the
        simulator's true tip force, privileged).

        Returns [N] bool, True where MuJoCo's warning counters rose during the step.
        """
        phys = self.params.physics
        idx = self.index
        f_ext = self.tip_force() if f_ext is None else np.asarray(f_ext, dtype=float)
        unstable = np.zeros(self.num_envs, dtype=bool)
        self.batch.set_models(self._quiet)
        for cycle in range(phys.controls_per_policy):
            self._drive_servos()
            last = cycle == phys.controls_per_policy - 1
            if last:
                if phys.substeps_per_control > 1:
                    unstable |= self.physics_step(phys.substeps_per_control - 1)
                self.batch.set_models(self._models)
                unstable |= self.physics_step(1)
            else:
                unstable |= self.physics_step(phys.substeps_per_control)
            z = self.qpos[:, idx.wrist_qpos[2]]
            zdot = self.qvel[:, idx.wrist_qvel[2]]
            self.ctrl[:, idx.wrist_ctrl[2]] = self.wrist.update(z, zdot, f_ext)
            if self.control_log is not None:
                self.control_log.append(self.ctrl.copy())
        self.unstable_total += int(unstable.sum())
        return unstable

    # --- readouts --------------------------------------------------------------------------

    def wrist_load(self) -> np.ndarray:
        """The wrist servo's upward force on the hand [N] (N): its position error times its
        stiffness, minus its damping (proprioception: command, height, velocity)."""
        w, idx = self.params.wrist, self.index
        z = self.qpos[:, idx.wrist_qpos[2]]
        zdot = self.qvel[:, idx.wrist_qvel[2]]
        return w.servo_kp * (self.ctrl[:, idx.wrist_ctrl[2]] - z) - w.servo_damping * zdot

    def tip_force(self) -> np.ndarray:
        """Pen-tip normal force on the paper [N] (N), ground truth."""
        return _contact_normal_sum(self.sensordata, self.index.tip_contact_adr)

    def pad_forces(self) -> np.ndarray:
        """Contact normal force of each pad on the pen [N, 3] (N), ground truth."""
        size = PAD_CONTACT_SLOT_SIZE
        adr = self.index.pad_contact_adr
        return np.stack([_contact_normal_sum(self.sensordata, a, size) for a in adr], axis=1)

    def pad_cone_use(self) -> np.ndarray:
        """[N, 3] per pad, the most any of its contacts with the pen uses of its friction cone
        (`friction_cone_use`: 1 = the pad slides, spins or rolls on the pen; 0 = no contact),
        ground truth. A grasp that carries the pen keeps it under 1; fingers that move
        against each other along the pen hold it there, and the pen walks."""
        size = PAD_CONTACT_SLOT_SIZE
        slots = [_contact_slots(self.sensordata, a, size) for a in self.index.pad_contact_adr]
        use = [friction_cone_use(s, self._pad_friction[:, k, None, :]) for k, s in enumerate(slots)]
        return np.stack([u.max(axis=1) for u in use], axis=1)

    def taxel_depth(self) -> np.ndarray:
        """Pen penetration depth at each taxel [N, 3, T] (m)."""
        idx = self.index
        t = idx.num_taxels
        return np.stack([self.sensordata[:, a : a + t] for a in idx.tactile_adr], axis=1)

    def taxel_forces(self) -> np.ndarray:
        """True per-taxel normal forces [N, 3, T] (N) (see `writing_rl.sim.tactile`)."""
        return taxel_forces(self.taxel_depth(), self.pad_forces())

    def distal_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Each fingertip link's origin [N, 3, 3] (m, world) and rotation [N, 3, 3, 3]
        (body to world): the frame of `taxel_frames_body`."""
        b = self._distal_body
        return self.xpos[:, b], self.xmat[:, b].reshape(-1, 3, 3, 3)

    def taxel_frames_body(self) -> tuple[np.ndarray, np.ndarray]:
        """Taxel positions [3, T, 3] (m) and outward normals [3, T, 3], fingertip link frames."""
        return self._taxel_pos_body, self._taxel_normal_body

    def taxel_frames_w(self) -> tuple[np.ndarray, np.ndarray]:
        """Taxel positions [N, 3, T, 3] (m) and outward normals [N, 3, T, 3], world frame."""
        pos, rot = self.distal_pose()
        p = self._taxel_pos_body[None] @ np.swapaxes(rot, -1, -2) + pos[:, :, None, :]
        n = self._taxel_normal_body[None] @ np.swapaxes(rot, -1, -2)
        return p, n

    def pen_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pen tip position [N, 3] (m, world) and unit axis [N, 3] (world)."""
        b = self.index.pen_body
        axis = self.xmat[:, b].reshape(-1, 3, 3)[:, :, 2].copy()
        return self.xpos[:, b].copy(), axis

    def pen_in_hand(self) -> np.ndarray:
        """The three pad centres' centroid in the pen's frame [N, 3] (m): moves when the pen
        slips in the grasp."""
        idx = self.index
        pads = self.geom_xpos[:, idx.pad_geom].mean(axis=1)
        b = idx.pen_body
        rot = self.xmat[:, b].reshape(-1, 3, 3)
        return np.einsum("nji,nj->ni", rot, pads - self.xpos[:, b])

    def finger_qpos(self) -> np.ndarray:
        """The measured finger joint angles [N, 8] (rad): the encoders, with their calibrated
        bias (`HandParams.encoder_bias`)."""
        q = self.qpos[:, self.index.finger_qpos].copy()
        return q + self._encoder_bias if self._encoder_bias else q

    def set_finger_targets(self, q: np.ndarray, ids: np.ndarray | None = None) -> None:
        """Command finger positions [N, 8] (rad), clipped to the joint ranges (with calibrated
        servo effects, they reach the actuators through `writing_rl.sim.servo` each cycle)."""
        lo = self.model.actuator_ctrlrange[self.index.finger_ctrl, 0]
        hi = self.model.actuator_ctrlrange[self.index.finger_ctrl, 1]
        sel = slice(None) if ids is None else ids
        q = np.clip(q, lo, hi)
        self._command[sel] = q
        if not self.servo.active:
            rows = self.ctrl[sel]
            rows[:, self.index.finger_ctrl] = q
            self.ctrl[sel] = rows

    def set_wrist_xy(self, xy: np.ndarray, ids: np.ndarray | None = None) -> None:
        """Command the wrist stage's x and y [N, 2] (m, from the stage's start): the arm
        carrying the hand over the paper (stiff position servos; z is the compliant wrist's)."""
        sel = slice(None) if ids is None else ids
        rows = self.ctrl[sel]
        rows[:, self.index.wrist_ctrl[:2]] = xy
        self.ctrl[sel] = rows

    def wrist_stages(self) -> np.ndarray:
        """The wrist's stage positions [N, 3] (m) from the nominal model's stage origin: the
        slides' positions plus where this simulation's variant put the stage (the simulated
        set-up starts the palm at a height that follows the pen's grasp, so a randomized pen
        moves it by up to ~8 mm). What the arm's own kinematics measure, and what
        `HandKinematics` (built on the nominal model) needs; equal to the slides' positions on
        the nominal model."""
        return self.qpos[:, self.index.wrist_qpos] + self._stage_offset

    def wrist_xy(self) -> np.ndarray:
        """The wrist stage's measured x and y [N, 2] (m, from the stage's start)."""
        return self.qpos[:, self.index.wrist_qpos[:2]].copy()

    def finger_targets(self) -> np.ndarray:
        """The commanded finger positions [N, 8] (rad)."""
        return self._command.copy()

    def _drive_servos(self) -> None:
        """One control cycle of the servo command path (only with calibrated servo effects)."""
        if self.servo.active:
            self.ctrl[:, self.index.finger_ctrl] = self.servo(self._command)

    def warning_counts(self) -> dict[str, int]:
        """MuJoCo's warning counters summed over simulations, by warning name."""
        totals = self.batch.warning[:, :, 1].sum(axis=0)
        return {
            name.removeprefix("mjWARN_"): int(totals[int(w)])
            for name, w in mujoco.mjtWarning.__members__.items()
            if name != "mjNWARNING"
        }
