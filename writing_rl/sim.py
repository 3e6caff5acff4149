"""N simulations of the hand on `mujoco.batch`: stepping at the control rate, readouts, touch.

`HandSim` owns the model, the batch and its live views. It knows nothing of strokes or rewards.
One `control_step` advances every simulation by one 250 Hz control cycle (`physics.timestep`
substeps), runs the wrist's compliant controller on the resulting tip force, and checks MuJoCo's
warning counters: a simulation whose counters rose is reported as unstable (never silently
absorbed); the caller decides to reset it.

Shapes: N simulations; fingers F = 3; taxels T = 128. Frames: `_w` world.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import mujoco.batch
import numpy as np

from writing_rl.model import (
    CONTACT_SLOT_SIZE,
    CONTACT_SLOTS,
    ModelIndex,
    grasp_pose,
    make_model,
    taxel_frames_body,
)
from writing_rl.params import SimParams
from writing_rl.tactile import TactileSignalModel, taxel_forces
from writing_rl.wrist import CompliantWrist

ForceSource = Callable[["HandSim"], np.ndarray]
"""Gives the wrist controller its f_ext [N] (N) each control cycle."""


def ground_truth_tip_force(sim: HandSim) -> np.ndarray:
    """The simulator's pen-tip normal force on the paper [N] (N): privileged."""
    return sim.tip_force()


def _contact_normal_sum(sensordata: np.ndarray, adr: int) -> np.ndarray:
    """Sum of the normal components of a contact sensor's slots ([N] N)."""
    block = sensordata[:, adr : adr + CONTACT_SLOTS * CONTACT_SLOT_SIZE].reshape(
        -1, CONTACT_SLOTS, CONTACT_SLOT_SIZE
    )
    return np.abs(block[:, :, 1]).sum(axis=1)


class HandSim:
    """The batched simulator. Construct, `reset`, then `control_step` repeatedly."""

    def __init__(
        self,
        params: SimParams,
        num_envs: int = 1,
        *,
        seed: int = 0,
        nthread: int = 1,
        force_source: ForceSource = ground_truth_tip_force,
    ):
        self.params = params
        self.num_envs = num_envs
        self.model = make_model(params)
        self.index = ModelIndex.of(self.model)
        self.batch = mujoco.batch.Batch(self.model, num_envs, nthread)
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
        self.rng = np.random.default_rng(seed)
        self.tactile = TactileSignalModel(params.tactile, num_envs, self.rng)
        self.force_source = force_source
        physics = params.physics
        self.control_dt = physics.timestep * physics.substeps_per_control
        self.wrist = CompliantWrist(params.wrist, num_envs, self.control_dt)
        self._warnings_seen = np.zeros(num_envs, dtype=np.int64)
        idx = self.index
        # the taxel layout in each distal link's frame, [3, T, 3] each (one source: the model)
        self._taxel_pos_body, self._taxel_normal_body = taxel_frames_body(self.model, idx)
        self._distal_body = self.model.geom_bodyid[idx.taxel_geom]  # [3]
        self.unstable_total = 0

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
        g = grasp_pose(p.hand, p.pen)
        q = np.zeros(8)
        q[idx.spread] = np.radians(p.hand.grasp_spread_deg)
        q[idx.flexion[0::2]] = g.q_mcp - open_angle
        q[idx.flexion[1::2]] = g.q_pip - open_angle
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
        self.eq_active[ids, idx.pen_hold_eq] = 1.0
        self.batch.forward(ids)
        self._warnings_seen[ids] = self._warning_counts()[ids]
        self.tactile.reset(ids)
        self.wrist.reset(ids, 0.0, self.z_touch - p.wrist.target_depth)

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
        self.unstable_total += int(unstable.sum())
        return unstable

    def control_step(self, wrist: bool = True) -> np.ndarray:
        """One control cycle (1 / control_hz): physics, then the wrist controller.

        Returns [N] bool, True where MuJoCo's warning counters rose in this cycle.
        """
        unstable = self.physics_step(self.params.physics.substeps_per_control)
        if wrist:
            idx = self.index
            z = self.qpos[:, idx.wrist_qpos[2]]
            zdot = self.qvel[:, idx.wrist_qvel[2]]
            self.ctrl[:, idx.wrist_ctrl[2]] = self.wrist.update(z, zdot, self.force_source(self))
        return unstable

    # --- readouts --------------------------------------------------------------------------

    def tip_force(self) -> np.ndarray:
        """Pen-tip normal force on the paper [N] (N), ground truth."""
        return _contact_normal_sum(self.sensordata, self.index.tip_contact_adr)

    def pad_forces(self) -> np.ndarray:
        """Contact normal force of each pad on the pen [N, 3] (N), ground truth."""
        return np.stack(
            [_contact_normal_sum(self.sensordata, a) for a in self.index.pad_contact_adr], axis=1
        )

    def taxel_depth(self) -> np.ndarray:
        """Pen penetration depth at each taxel [N, 3, T] (m)."""
        idx = self.index
        t = idx.num_taxels
        return np.stack([self.sensordata[:, a : a + t] for a in idx.tactile_adr], axis=1)

    def taxel_forces(self) -> np.ndarray:
        """True per-taxel normal forces [N, 3, T] (N) (see `writing_rl.tactile`)."""
        return taxel_forces(self.taxel_depth(), self.pad_forces())

    def taxel_frames_w(self) -> tuple[np.ndarray, np.ndarray]:
        """Taxel positions [N, 3, T, 3] (m) and outward normals [N, 3, T, 3], world frame."""
        b = self._distal_body
        pos = self.xpos[:, b]  # [N, 3, 3]
        rot = self.xmat[:, b].reshape(-1, 3, 3, 3)  # [N, F, 3, 3]
        p = np.einsum("nfij,ftj->nfti", rot, self._taxel_pos_body) + pos[:, :, None, :]
        n = np.einsum("nfij,ftj->nfti", rot, self._taxel_normal_body)
        return p, n

    def pen_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pen tip position [N, 3] (m, world) and unit axis [N, 3] (world)."""
        b = self.index.pen_body
        axis = self.xmat[:, b].reshape(-1, 3, 3)[:, :, 2]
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
        return self.qpos[:, self.index.finger_qpos].copy()

    def set_finger_targets(self, q: np.ndarray, ids: np.ndarray | None = None) -> None:
        """Write finger position commands [N, 8] (rad), clipped to the joint ranges."""
        lo = self.model.actuator_ctrlrange[self.index.finger_ctrl, 0]
        hi = self.model.actuator_ctrlrange[self.index.finger_ctrl, 1]
        sel = slice(None) if ids is None else ids
        rows = self.ctrl[sel]
        rows[:, self.index.finger_ctrl] = np.clip(q, lo, hi)
        self.ctrl[sel] = rows

    def finger_targets(self) -> np.ndarray:
        return self.ctrl[:, self.index.finger_ctrl].copy()

    def warning_counts(self) -> dict[str, int]:
        """MuJoCo's warning counters summed over simulations, by warning name."""
        totals = self.batch.warning[:, :, 1].sum(axis=0)
        return {
            name.removeprefix("mjWARN_"): int(totals[int(w)])
            for name, w in mujoco.mjtWarning.__members__.items()
            if name != "mjNWARNING"
        }
