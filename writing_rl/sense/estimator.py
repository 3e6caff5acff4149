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
from writing_rl.sense.kinematics import Footprints, HandKinematics, Touch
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


RADIUS_WINDOW = 128  # samples per hand the pen-radius estimate keeps (the latest)
RADIUS_MIN_SAMPLES = 10  # fewer: the nominal radius
RADIUS_MIN_TAXELS = 15  # a footprint at least this large gives a radius sample
RADIUS_RANGE = (0.7, 1.3)  # the estimate is clamped to this share of the nominal radius


class TactileEstimator:
    """The estimator for `num_envs` hands of one parameter set; `kin` shares a
    `HandKinematics` of the same hand. `footprint`: refine each pad's contact normal with the
    footprint model (`estimation.footprint`) before the estimator; default on for the default
    formulation, off for the paper's (which keeps the pressure-weighted means it was written
    for).

    With the footprint model on, the pen's radius is estimated online per hand
    (`pen_radius` [num_envs], m): the footprint fit depends on it (the depth of the pen's
    surface below the taxel shell), the solver's axis line does not, so each well-resolved pad
    (`RADIUS_MIN_TAXELS`) gives a sample R = |centre - axis line| - the fitted surface's depth
    below the pad centre (both free of the radius the fit assumed), and the estimate is the
    median of the latest `RADIUS_WINDOW` samples (the nominal radius until
    `RADIUS_MIN_SAMPLES`; reset with the episode). Replayed on the randomized on-policy
    episodes (radii 3.6-4.5 mm), the episode's median was within 0.05 mm of each pen's."""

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
        self.nominal_radius = float(self.estimator.config.pen_radius)
        self.pen_radius = np.full(num_envs, self.nominal_radius)
        self._radius_samples = np.full((num_envs, RADIUS_WINDOW), np.nan)
        self._radius_next = np.zeros(num_envs, dtype=np.int64)
        self.last: Estimate | None = None
        self.last_contacts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def reset_to_grasp(self, ids: np.ndarray, f_desired: float) -> None:
        """Restart environments `ids` from the known initial pose: the pen upright, its tip at
        the world origin (where the grasp put it), the wrist's force target f_desired (N)."""
        n = len(ids)
        axis = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)
        tip = torch.zeros(n, 3)
        self.estimator.reset(torch.from_numpy(np.asarray(ids)), axis, tip, f_desired)
        self.pen_radius[ids] = self.nominal_radius
        self._radius_samples[ids] = np.nan
        self._radius_next[ids] = 0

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
        self.last_contacts = touch.world()
        footprints, binormal = None, None
        if self.footprint:
            ids_t = torch.from_numpy(np.asarray(ids))
            footprints = self.kin.footprint_contacts(
                touch,
                params.tactile,
                axis_hint=self.estimator.axis[ids_t].numpy(),
                pen_radius=self.pen_radius[ids],
                threads=self.estimator.config.threads,
            )
            in_contact, pos, force, binormal = footprints.contacts()
        else:
            in_contact, pos, force = self.last_contacts
        norm = np.linalg.norm(force, axis=-1, keepdims=True)
        direction = np.where(norm > 0, force / np.maximum(norm, 1e-12), 0.0)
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
        if footprints is not None:
            self._update_radius(np.asarray(ids), footprints, est)
        return est

    def _update_radius(self, ids: np.ndarray, fp: Footprints, est: Estimate) -> None:
        """Add this step's radius samples (see the class docstring) and update `pen_radius`."""
        u, tip = est.axis.numpy(), est.tip.numpy()
        v = fp.pad_centre - tip[:, None, :]
        v = v - (v * u[:, None, :]).sum(-1, keepdims=True) * u[:, None, :]
        sample = np.linalg.norm(v, axis=-1) - fp.surface_depth  # [n, 3]
        lo, hi = (r * self.nominal_radius for r in RADIUS_RANGE)
        good = (fp.refined & (fp.active_taxels >= RADIUS_MIN_TAXELS) & np.isfinite(sample)
                & (sample > lo) & (sample < hi) & ~est.held.numpy()[:, None])  # fmt: skip
        for pad in range(sample.shape[1]):
            rows = ids[good[:, pad]]
            slot = self._radius_next[rows] % RADIUS_WINDOW
            self._radius_samples[rows, slot] = sample[good[:, pad], pad]
            self._radius_next[rows] += 1
        counts = np.isfinite(self._radius_samples[ids]).sum(-1)
        ready = ids[counts >= RADIUS_MIN_SAMPLES]
        if len(ready):
            self.pen_radius[ready] = np.nanmedian(self._radius_samples[ready], axis=-1)
