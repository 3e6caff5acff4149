"""The tactile estimator as the environment's pose source (replacing the privileged one).

Each step, for the environments asked: the measured taxel forces (the tactile signal model's
output), the taxels' world frames from kinematics (`kinematics.FusedHandFK` on the measured
joint angles and the wrist's stage position, never the simulator's body poses), and the wrist's
load against its tare give the estimator's inputs (`estimation.Estimator`). The estimator knows
the nominal pen (radius, mass), not a randomized one.
"""

from __future__ import annotations

import numpy as np
import torch

from estimation.estimator import Estimate, Estimator, EstimatorConfig
from estimation.measurements import ContactMeasurement
from kinematics import FusedHandFK, build_chain
from writing_rl.model import FINGERS, make_spec
from writing_rl.params import FINGER_JOINTS, SimParams
from writing_rl.sim import HandSim
from writing_rl.sources import PoseEstimate
from writing_rl.tactile import contact_features


def estimator_config(params: SimParams, formulation: str = "default", **kw) -> EstimatorConfig:
    """The estimator's constants from the simulator's nominal parameters."""
    t = params.tactile
    return EstimatorConfig(
        formulation=formulation,
        pen_radius=params.pen.radius,
        pen_mass=params.pen.mass,
        contact_offset=t.shell_offset,
        plane_height=0.0,
        taxel_threshold=t.taxel_threshold,
        contact_threshold=t.contact_threshold,
        **kw,
    )


class HandKinematics:
    """Fused FK of the simulator's hand, from its own MJCF, with its taxel layout."""

    def __init__(self, params: SimParams):
        from writing_rl.model import ModelIndex, make_model, taxel_frames_body

        xml = make_spec(params).to_xml()
        chain = build_chain(xml, root="hand")
        self.fk = FusedHandFK(chain, FINGER_JOINTS, tuple(f"{f}_distal" for f in FINGERS))
        model = make_model(params)
        pos, normal = taxel_frames_body(model, ModelIndex.of(model))
        self.taxel_pos = torch.from_numpy(pos)
        self.taxel_normal = torch.from_numpy(normal)
        self.layout_pos, self.layout_normal = pos, normal
        # the wrist stages are pure translations along x, y, z from the first stage's origin
        self.stage_origin = torch.from_numpy(model.body("wrist_x_stage").pos.copy())

    def links(self, q: np.ndarray, wrist_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fingertip link origins [n, 3, 3] (m, world) and rotations [n, 3, 3, 3]."""
        base = self.stage_origin + torch.from_numpy(wrist_q)
        pos, rot = self.fk.forward(torch.from_numpy(q), base)
        return pos.numpy(), rot.numpy()

    def contacts(
        self, measured_taxels: np.ndarray, q: np.ndarray, wrist_q: np.ndarray, tactile
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Touch features in the world frame from measured taxel forces [n, 3, T] (N), joint
        angles [n, 8] and the wrist's stage positions [n, 3]: in contact [n, 3], pressure-
        weighted contact positions [n, 3, 3] (m, zeros where none) and forces [n, 3, 3] (N).
        The reduction is linear in the taxel frames: it runs in each fingertip's link frame
        (the layout), and kinematics moves the three results to the world."""
        in_contact, pos_link, force_link = contact_features(
            measured_taxels, self.layout_pos, self.layout_normal, tactile
        )
        link_pos, link_rot = self.links(q, wrist_q)
        pos = (link_rot @ pos_link[..., None])[..., 0] + link_pos
        force = (link_rot @ force_link[..., None])[..., 0]
        return in_contact, np.where(in_contact[..., None], pos, 0.0), force

    def taxels(self, q: np.ndarray, wrist_q: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """World taxel positions and normals [n, 3, T, 3] from joint angles [n, 8] and the
        wrist's stage positions [n, 3]."""
        base = self.stage_origin + torch.from_numpy(wrist_q)
        return self.fk.taxels(torch.from_numpy(q), self.taxel_pos, self.taxel_normal, base)


class EstimatorSource:
    """A `PoseSource` backed by the tactile estimator."""

    def __init__(
        self,
        sim: HandSim | None,
        formulation: str = "default",
        *,
        params: SimParams | None = None,
        num_envs: int | None = None,
        kin: HandKinematics | None = None,
        **config,
    ):
        """For a simulator (`sim`), or stand-alone (`params`, `num_envs`: the controller);
        `kin` shares a `HandKinematics` of the same hand."""
        params = sim.params if sim is not None else params
        num_envs = sim.num_envs if sim is not None else num_envs
        self.name = f"estimator:{formulation}"
        self.kin = HandKinematics(params) if kin is None else kin
        self.estimator = Estimator(estimator_config(params, formulation, **config), num_envs)
        self.last: Estimate | None = None

    def reset(self, sim: HandSim | None, ids: np.ndarray, f_desired: float = 0.5) -> None:
        n = len(ids)
        axis = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)  # the known initial pose: upright
        tip = torch.zeros(n, 3)  # at the world origin, where the grasp put the pen
        f0 = sim.params.wrist.f_desired if sim is not None else f_desired
        self.estimator.reset(torch.from_numpy(np.asarray(ids)), axis, tip, f0)

    def estimate(
        self,
        sim: HandSim,
        measured_taxels: np.ndarray,
        ids: np.ndarray,
        contacts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> PoseEstimate:
        idx = sim.index
        est = self.estimate_from(
            measured_taxels,
            sim.finger_qpos()[ids],
            sim.qpos[ids][:, idx.wrist_qpos],
            sim.wrist.air_load[ids] - sim.wrist_load()[ids],
            ids,
            sim.params,
            contacts,
        )
        return PoseEstimate(
            pen_axis=est.axis.numpy(), tip_pos=est.tip.numpy(), tip_force=est.tip_force.numpy()
        )

    def estimate_from(
        self,
        measured_taxels: np.ndarray,
        q: np.ndarray,
        wrist_q: np.ndarray,
        f_meas: np.ndarray,
        ids: np.ndarray,
        params: SimParams,
        contacts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> Estimate:
        """The estimate from raw inputs: taxel forces [n, 3, T] (N), joint angles [n, 8],
        wrist stage positions [n, 3] and the wrist-load force measurement [n] (N); `contacts`:
        `HandKinematics.contacts` of the same inputs, if already computed."""
        if contacts is None:
            contacts = self.kin.contacts(measured_taxels, q, wrist_q, params.tactile)
        in_contact, pos, force = contacts
        norm = np.linalg.norm(force, axis=-1, keepdims=True)
        direction = np.where(norm > 0, force / np.maximum(norm, 1e-12), 0.0)
        meas = ContactMeasurement(
            *(
                torch.from_numpy(np.ascontiguousarray(v))
                for v in (in_contact, pos, force, direction)
            )
        )
        est = self.estimator.step_contacts(
            meas,
            torch.from_numpy(np.asarray(f_meas, dtype=float)),
            torch.from_numpy(np.asarray(ids)),
        )
        self.last = est
        self.last_contacts = (in_contact, pos, force)
        return est
