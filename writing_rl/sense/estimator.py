"""The tactile estimator on the hand's raw inputs, with no simulator in sight.

Each step, for the environments asked: the measured taxel forces (the tactile signal model's
output), the taxels' world frames from kinematics (`HandKinematics` on the measured joint
angles and the wrist's stage position), and the wrist's load against its tare give the
estimator's inputs (`estimation.Estimator`). The estimator knows the nominal pen (radius,
mass), not a randomized one. The simulator's pose source (`writing_rl.task.estimator_source`)
and the deployed controller (`writing_rl.deploy.controller`) both wrap this class.
"""

from __future__ import annotations

import numpy as np
import torch

from estimation.estimator import Estimate, Estimator, EstimatorConfig
from estimation.measurements import ContactMeasurement
from writing_rl.sense.kinematics import HandKinematics, Touch
from writing_rl.sim.params import SimParams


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


class TactileEstimator:
    """The estimator for `num_envs` hands of one parameter set; `kin` shares a
    `HandKinematics` of the same hand. `footprint`: refine each pad's contact normal with the
    footprint model (`estimation.footprint`) before the estimator; default on for the default
    formulation, off for the paper's (which keeps the pressure-weighted means it was written
    for)."""

    def __init__(
        self,
        params: SimParams,
        num_envs: int,
        formulation: str = "default",
        *,
        kin: HandKinematics | None = None,
        footprint: bool | None = None,
        **config,
    ):
        self.name = f"estimator:{formulation}"
        self.kin = HandKinematics(params) if kin is None else kin
        self.estimator = Estimator(estimator_config(params, formulation, **config), num_envs)
        self.footprint = formulation == "default" if footprint is None else bool(footprint)
        self.last: Estimate | None = None
        self.last_contacts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def reset_to_grasp(self, ids: np.ndarray, f_desired: float) -> None:
        """Restart environments `ids` from the known initial pose: the pen upright, its tip at
        the world origin (where the grasp put it), the wrist's force target f_desired (N)."""
        n = len(ids)
        axis = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)
        tip = torch.zeros(n, 3)
        self.estimator.reset(torch.from_numpy(np.asarray(ids)), axis, tip, f_desired)

    def estimate_from(
        self,
        measured_taxels: np.ndarray,
        q: np.ndarray,
        wrist_q: np.ndarray,
        f_meas: np.ndarray,
        ids: np.ndarray,
        params: SimParams,
        touch: Touch | None = None,
    ) -> Estimate:
        """The estimate from raw inputs: taxel forces [n, 3, T] (N), joint angles [n, 8],
        wrist stage positions [n, 3] and the wrist-load force measurement [n] (N); `touch`:
        `HandKinematics.touch` of the same inputs, if already computed. Its world features
        are kept as `last_contacts` (the policy's touch features); with the footprint model
        on, the estimator reads `HandKinematics.footprint_contacts` instead."""
        if touch is None:
            touch = self.kin.touch(measured_taxels, q, wrist_q, params.tactile)
        contacts = touch.world()
        self.last_contacts = contacts
        if self.footprint:
            ids_t = torch.from_numpy(np.asarray(ids))
            contacts = self.kin.footprint_contacts(
                touch,
                params.tactile,
                axis_hint=self.estimator.axis[ids_t].numpy(),
                pen_radius=self.estimator.config.pen_radius,
                threads=self.estimator.config.threads,
            )
        in_contact, pos, force = contacts[:3]
        norm = np.linalg.norm(force, axis=-1, keepdims=True)
        direction = np.where(norm > 0, force / np.maximum(norm, 1e-12), 0.0)
        binormal = contacts[3] if len(contacts) > 3 else None
        meas = ContactMeasurement(
            *(
                torch.from_numpy(np.ascontiguousarray(v))
                for v in (in_contact, pos, force, direction)
            ),
            None if binormal is None else torch.from_numpy(np.ascontiguousarray(binormal)),
        )
        est = self.estimator.step_contacts(
            meas,
            torch.from_numpy(np.asarray(f_meas, dtype=float)),
            torch.from_numpy(np.asarray(ids)),
        )
        self.last = est
        return est
