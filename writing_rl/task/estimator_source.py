"""The tactile estimator as the environment's pose source (replacing the privileged one).

The simulator adapter around `writing_rl.sense.estimator.TactileEstimator`: it reads the
measured joint angles, the wrist's stage positions and the wrist's load against its tare from
`HandSim` and hands them, with the measured taxel forces, to the estimator.
"""

from __future__ import annotations

import numpy as np

from writing_rl.sense.estimator import TactileEstimator
from writing_rl.sense.kinematics import HandKinematics, Touch
from writing_rl.sim.simulator import HandSim
from writing_rl.task.sources import PoseEstimate


class EstimatorSource(TactileEstimator):
    """A `PoseSource` backed by the tactile estimator, for one simulator batch."""

    def __init__(
        self,
        sim: HandSim,
        formulation: str = "default",
        *,
        kin: HandKinematics | None = None,
        **config,
    ):
        super().__init__(sim.params, sim.num_envs, formulation, kin=kin, **config)

    def reset(self, sim: HandSim, ids: np.ndarray) -> None:
        self.reset_to_grasp(ids, sim.params.wrist.f_desired)

    def estimate(
        self,
        sim: HandSim,
        measured_taxels: np.ndarray,
        ids: np.ndarray,
        touch: Touch | None = None,
    ) -> PoseEstimate:
        est = self.estimate_from(
            measured_taxels,
            sim.finger_qpos()[ids],
            sim.wrist_stages()[ids],
            sim.wrist.air_load[ids] - sim.wrist_load()[ids],
            ids,
            sim.params,
            touch,
        )
        return PoseEstimate(
            pen_axis=est.axis.numpy(), tip_pos=est.tip.numpy(), tip_force=est.tip_force.numpy()
        )
