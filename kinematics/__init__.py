"""The hand's kinematic tree (pytorch-kinematics, from the simulator's MJCF) and batched,
fused fingertip and taxel forward kinematics. Takes tensors; never steps MuJoCo."""

from kinematics.fingers import FusedHandFK
from kinematics.tree import build_chain

__all__ = ["FusedHandFK", "build_chain"]
