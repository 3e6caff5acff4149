"""The hand's kinematic tree, from the simulator's own MJCF, with pytorch-kinematics.

`build_chain(mjcf, root)` is the one place that adapts pytorch-kinematics 0.10 to MuJoCo 4: its
MJCF reader looks joint types up in a table keyed by `mujoco.mjtJoint` members, while MuJoCo 4
hands out `numpy.int32` values, which do not compare equal to those members, so every hinge
raised `KeyError`. The table is re-keyed by plain integers (equal to both; idempotent); nothing
else of the library is changed.

The chain must be rooted at the hand body: pytorch-kinematics rejects free joints and bodies
with several joints (the wrist stages each have one slide, but the pen is free), and the hand's
pose in the world is the wrist's business (`FusedHandFK` takes it as an input).
"""

from __future__ import annotations

import mujoco
import pytorch_kinematics as pk
import pytorch_kinematics.mjcf as pk_mjcf
import torch

from kinematics.errors import KinematicsError


def _patch_joint_types() -> None:
    table = pk_mjcf.JOINT_TYPE_MAP
    items = [(int(kind), name) for kind, name in table.items()]
    table.clear()
    table.update(items)


def build_chain(mjcf: str, root: str, dtype: torch.dtype = torch.float64) -> pk.Chain:
    """The kinematic tree below body `root` of the MJCF string `mjcf`, in `dtype`.

    Transforms are from each frame to the frame of `root`'s parent body (the root's own
    placement is its link offset)."""
    _patch_joint_types()
    model = mujoco.MjModel.from_xml_string(mjcf)
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root) < 0:
        raise KinematicsError(f"the MJCF has no body named {root!r}")
    return pk.build_chain_from_mjcf(mjcf, body=root).to(dtype=dtype)
