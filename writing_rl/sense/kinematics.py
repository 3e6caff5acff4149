"""The hand's kinematics as touch needs it: fingertip links and taxel frames in the world.

`HandKinematics` builds the fused FK (`kinematics.FusedHandFK`) from the simulator's own MJCF
and its taxel layout, and moves touch features from the fingertip link frames to the world
using the measured joint angles and the wrist's stage positions, never the simulator's body
poses. Every pose source and the deployed controller use it; it never steps MuJoCo.
"""

from __future__ import annotations

import numpy as np
import torch

from estimation.measurements import reject_spikes
from kinematics import FusedHandFK, build_chain
from writing_rl.sim.model import FINGERS, make_spec
from writing_rl.sim.params import FINGER_JOINTS, SimParams
from writing_rl.sim.tactile import contact_features

SPIKE_RATIO = 3.0  # a taxel above 3x its largest neighbour ...
SPIKE_FLOOR = 0.1  # ... plus 0.1 N is a spike (a contact's peak taxel is within ~2x of its)


class HandKinematics:
    """Fused FK of the simulator's hand, from its own MJCF, with its taxel layout."""

    def __init__(self, params: SimParams):
        from writing_rl.sim.model import ModelIndex, make_model, taxel_frames_body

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
        (the layout), and kinematics moves the three results to the world. Taxel spikes are
        rejected first (`estimation.measurements.reject_spikes`, `SPIKE_RATIO`, `SPIKE_FLOOR`)."""
        measured_taxels = self.reject_spikes(measured_taxels, tactile)
        in_contact, pos_link, force_link = contact_features(
            measured_taxels, self.layout_pos, self.layout_normal, tactile
        )
        link_pos, link_rot = self.links(q, wrist_q)
        pos = (link_rot @ pos_link[..., None])[..., 0] + link_pos
        force = (link_rot @ force_link[..., None])[..., 0]
        return in_contact, np.where(in_contact[..., None], pos, 0.0), force

    @staticmethod
    def reject_spikes(measured_taxels: np.ndarray, tactile) -> np.ndarray:
        """Measured taxel forces [n, 3, T] (N) with the spikes (`reject_spikes`) zeroed."""
        clean, _ = reject_spikes(
            torch.from_numpy(np.asarray(measured_taxels, dtype=np.float64)),
            tactile.rows,
            tactile.cols,
            SPIKE_RATIO,
            SPIKE_FLOOR,
        )
        return clean.numpy()

    def taxels(self, q: np.ndarray, wrist_q: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """World taxel positions and normals [n, 3, T, 3] from joint angles [n, 8] and the
        wrist's stage positions [n, 3]."""
        base = self.stage_origin + torch.from_numpy(wrist_q)
        return self.fk.taxels(torch.from_numpy(q), self.taxel_pos, self.taxel_normal, base)
