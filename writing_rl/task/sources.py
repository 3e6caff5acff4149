"""Where the policy's pen-pose and extrinsic-contact observations come from.

The paper's policy sees the pen axis p_obj (relative to its initial pose p_prior), the
extrinsic contact position x_ext and force f_ext, all estimated from touch (Sec. IV-A). A
`PoseSource` supplies them each policy step; the same f_ext feeds the wrist's force control.

`PrivilegedSource` reads them from the simulator: privileged information a real hand does not
have. It is the stand-in until the tactile estimator (issue 4) provides an estimating source.
Whatever the source, the environment also reports the simulator's ground truth under its own
`truth` keys, which never enter the policy's observation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from writing_rl.sim.simulator import HandSim


@dataclass(frozen=True)
class PoseEstimate:
    """Per environment: pen axis [N, 3] (unit, world), tip / extrinsic contact position [N, 3]
    (m, world), tip normal force f_ext [N] (N)."""

    pen_axis: np.ndarray
    tip_pos: np.ndarray
    tip_force: np.ndarray


class PoseSource(Protocol):
    name: str

    def reset(self, sim: HandSim, ids: np.ndarray) -> None: ...

    def estimate(
        self, sim: HandSim, measured_taxels: np.ndarray, ids: np.ndarray, touch=None
    ) -> PoseEstimate:
        """The estimate for environments `ids` after a step or reset ([n, ...] arrays), from
        their measured taxel forces [n, 3, T] (N) and the simulator's proprioception (joint
        angles, wrist height); `touch`: the link-frame touch the environment already computed
        from them (`HandKinematics.touch`). Only those environments' state advances."""
        ...


class PrivilegedSource:
    """Simulator ground truth as the 'estimate' (privileged: for training baselines only)."""

    name = "privileged"

    def reset(self, sim: HandSim, ids: np.ndarray) -> None:
        pass

    def estimate(
        self, sim: HandSim, measured_taxels: np.ndarray, ids: np.ndarray, touch=None
    ) -> PoseEstimate:
        tip, axis = sim.pen_pose()
        return PoseEstimate(pen_axis=axis[ids], tip_pos=tip[ids], tip_force=sim.tip_force()[ids])
