"""The hand's kinematics as touch needs it: fingertip links and taxel frames in the world.

`HandKinematics` builds the fused FK (`kinematics.FusedHandFK`) from the simulator's own MJCF
and its taxel layout, and moves touch features from the fingertip link frames to the world
using the measured joint angles and the wrist's stage positions, never the simulator's body
poses. Every pose source and the deployed controller use it; it never steps MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from estimation.measurements import reject_spikes
from kinematics import FusedHandFK, build_chain
from writing_rl.sim.model import FINGERS, make_spec
from writing_rl.sim.params import FINGER_JOINTS, SimParams
from writing_rl.sim.tactile import contact_features, dead_taxel_mask

SPIKE_RATIO = 3.0  # a taxel above 3x its largest neighbour ...
SPIKE_FLOOR = 0.1  # ... plus 0.1 N is a spike (a contact's peak taxel is within ~2x of its)


@dataclass(frozen=True)
class Touch:
    """One step's touch in the fingertips' link frames: the spike-rejected taxel forces
    `clean` [n, 3, T] (N), per pad `in_contact` [n, 3], the pressure-weighted contact position
    `pos_link` [n, 3, 3] (m) and force `force_link` [n, 3, 3] (N, the vector sum of the taxels'
    normal forces), and the links' origins `link_pos` [n, 3, 3] (m, world) and rotations
    `link_rot` [n, 3, 3, 3] (link to world)."""

    clean: np.ndarray
    in_contact: np.ndarray
    pos_link: np.ndarray
    force_link: np.ndarray
    link_pos: np.ndarray
    link_rot: np.ndarray

    def world(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """In contact [n, 3], contact positions [n, 3, 3] (m, world; zeros where none) and
        forces [n, 3, 3] (N, world)."""
        pos = (self.link_rot @ self.pos_link[..., None])[..., 0] + self.link_pos
        force = (self.link_rot @ self.force_link[..., None])[..., 0]
        return self.in_contact, np.where(self.in_contact[..., None], pos, 0.0), force


@dataclass(frozen=True)
class Footprints:
    """One step's touch with the footprint model's refinements, world frame: `in_contact`
    [n, 3]; `position` [n, 3, 3] (m: on the refined normal, midway between the pad's surface
    and the fitted pen surface, where MuJoCo puts the contact; zeros where none); `force`
    [n, 3, 3] (N: the pad's total along the refined normal); `axis_binormal` [n, 3, 3] (w n x
    a, the fitted axis a and its weight `estimation.footprint.axis_weight`; zeros where no
    fit); `refined` [n, 3] (bool); `active_taxels` [n, 3]; `pad_centre` [n, 3, 3] (m) and
    `surface_depth` [n, 3] (m: how far from the pad centre the fitted pen surface lies along
    the normal; NaN where no fit)."""

    in_contact: np.ndarray
    position: np.ndarray
    force: np.ndarray
    axis_binormal: np.ndarray
    refined: np.ndarray
    active_taxels: np.ndarray
    pad_centre: np.ndarray
    surface_depth: np.ndarray

    def contacts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(in_contact, position, force, axis_binormal), the estimator's measurement."""
        return self.in_contact, self.position, self.force, self.axis_binormal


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
        # each pad's taxels lie on a shell sphere about the pad's centre (link frame, m)
        self.pad_radius = params.hand.pad_radius
        self.shell_radius = params.hand.pad_radius + params.tactile.shell_offset
        self.pad_centre = (pos - self.shell_radius * normal).mean(axis=1)  # [3, 3]
        self.alive = ~dead_taxel_mask(params.tactile)  # [T]: the layout's responding taxels
        # the wrist stages are pure translations along x, y, z from the first stage's origin
        self.stage_origin = torch.from_numpy(model.body("wrist_x_stage").pos.copy())

    def links(self, q: np.ndarray, wrist_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fingertip link origins [n, 3, 3] (m, world) and rotations [n, 3, 3, 3]."""
        base = self.stage_origin + torch.from_numpy(wrist_q)
        pos, rot = self.fk.forward(torch.from_numpy(q), base)
        return pos.numpy(), rot.numpy()

    def touch(
        self, measured_taxels: np.ndarray, q: np.ndarray, wrist_q: np.ndarray, tactile
    ) -> Touch:
        """One step's touch in the fingertips' link frames, from measured taxel forces [n, 3, T]
        (N), joint angles [n, 8] and the wrist's stage positions [n, 3]: the taxels with spikes
        rejected (`estimation.measurements.reject_spikes`, `SPIKE_RATIO`, `SPIKE_FLOOR`), the
        per-pad reductions (`writing_rl.sim.tactile.contact_features`, linear in the taxel
        frames, so they run in the link frames of the layout) and the links' poses."""
        clean = self.reject_spikes(measured_taxels, tactile)
        in_contact, pos_link, force_link = contact_features(
            clean, self.layout_pos, self.layout_normal, tactile
        )
        link_pos, link_rot = self.links(q, wrist_q)
        return Touch(clean, in_contact, pos_link, force_link, link_pos, link_rot)

    def footprint_contacts(
        self,
        touch: Touch,
        tactile,
        axis_hint: np.ndarray,
        pen_radius: float | np.ndarray,
        threads: int = 1,
    ) -> Footprints:
        """`touch`'s world features with each pad's contact normal refined by the footprint
        model (`estimation.footprint`), as `Footprints`. `axis_hint` [n, 3]: the pen axis in
        the world (the estimator's previous estimate); `pen_radius` (m, or [n] per hand) the
        pen the estimator assumes. A pad the fit does not resolve keeps its mean normal."""
        from estimation.footprint import axis_weight, footprint_directions

        link_rot = touch.link_rot
        total = np.linalg.norm(touch.force_link, axis=-1, keepdims=True)
        start = np.where(total > 0, touch.force_link / np.maximum(total, 1e-12), 0.0)
        hint = (np.swapaxes(link_rot, -1, -2) @ axis_hint[:, None, :, None])[..., 0]
        e, refined, info, axis_link = footprint_directions(
            touch.clean,
            self.layout_normal,
            self.alive,
            tactile.cols,
            start,
            hint,
            shell_radius=self.shell_radius,
            pen_radius=pen_radius,
            taxel_threshold=tactile.taxel_threshold,
            zero_level=tactile.curve_c + tactile.deadband,
            threads=threads,
        )
        # the contact point: midway between the pad's surface and the pen's (where MuJoCo puts
        # it), the pen's surface lying the fitted penetration inside the taxel shell; a pad
        # the fit did not resolve keeps its pressure-weighted centroid
        pen_surface = self.shell_radius - info[..., 1]
        depth = 0.5 * (self.pad_radius + pen_surface[..., None])
        pos_link = np.where(refined[..., None], self.pad_centre + depth * e, touch.pos_link)
        pos = (link_rot @ pos_link[..., None])[..., 0] + touch.link_pos
        force = total * (link_rot @ e[..., None])[..., 0]
        binormal_link = axis_weight(info[..., 3])[..., None] * np.cross(e, axis_link)
        binormal = (link_rot @ binormal_link[..., None])[..., 0]
        inside = touch.in_contact[..., None]
        active = (touch.clean > tactile.taxel_threshold).sum(-1)
        return Footprints(
            in_contact=touch.in_contact,
            position=np.where(inside, pos, 0.0),
            force=np.where(inside, force, 0.0),
            axis_binormal=np.where(inside & refined[..., None], binormal, 0.0),
            refined=refined & touch.in_contact,
            active_taxels=active,
            pad_centre=(link_rot @ self.pad_centre[None, :, :, None])[..., 0] + touch.link_pos,
            surface_depth=np.where(refined, pen_surface, np.nan),
        )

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
