"""Batched forward kinematics of the three fingers, fused, and the taxels in the world frame.

pytorch-kinematics evaluates any tree generically (4x4 matrices per frame, level by level):
8-15 ms for a batch of 1024 here. The hand is three serial fingers of equal depth (base, with
an optional spread hinge; proximal, flexion hinge; distal, flexion hinge), so `FusedHandFK`
takes the same tree's constants from the pytorch-kinematics chain (static offsets, joint axes)
and evaluates all three fingers at once as [B, 3] stacks of 3x3 rotations and translations:
with each level's static rotation S and hinge axis k folded into constants, a level is
S R(k, q) = S + sin q (S K) + (1 - cos q) (S K^2) (Rodrigues, K = [k]x): a few batched
multiply-adds and two 3x3 products per level.

Shapes: B configurations, F = 3 fingers, T taxels. Angles in rad, lengths in m. Frames: `base`
is the frame the chain's transforms end in (the hand body's parent, the wrist's last stage),
placed in the world by a pure translation `base_pos` [B, 3] (the wrist is a Cartesian stage).
"""

from __future__ import annotations

from collections.abc import Sequence

import pytorch_kinematics as pk
import torch

from kinematics.errors import KinematicsError


def _skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices [..., 3, 3] of vectors [..., 3]."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)],
        -2,
    )


class FusedHandFK:
    """Fingertip (distal link) frames of three fingers from the eight actuated joint angles."""

    def __init__(
        self,
        chain: pk.Chain,
        joint_names: Sequence[str],
        tip_links: Sequence[str],
        dtype: torch.dtype = torch.float64,
    ):
        """`joint_names`: the order of the angles passed to `forward` (8 here); `tip_links`:
        the distal link of each finger. Each finger's path from the root must be three
        frames deep (base, proximal, distal) with at most one joint per frame."""
        self.dtype = dtype
        index_of = chain.frame_to_idx  # name -> index into the chain's per-frame tensors
        names = list(joint_names)
        offsets = chain._static_offsets.to(dtype)  # [frames, 4, 4]: link @ joint offsets
        axes = chain.axes.to(dtype)
        chain_joints = chain.get_joint_parameter_names()
        parent = chain._direct_parent_idx
        root_idx = index_of[chain._root.name]
        rot0, pos0, axis, q_index = [], [], [], []  # per finger
        for tip in tip_links:
            path = [index_of[tip]]
            while parent[path[-1]] >= 0:
                path.append(int(parent[path[-1]]))
            path = path[::-1]
            if path[0] != root_idx or len(path) != 4:
                raise KinematicsError(f"{tip!r}: expected root -> base -> proximal -> distal")
            rot0.append(offsets[path[1:], :3, :3])
            pos0.append(offsets[path[1:], :3, 3])
            a, k = [], []
            for f in path[1:]:
                jt = int(chain.joint_type_indices[f])
                if jt == 0:  # fixed: a hinge held at 0
                    a.append(torch.tensor([0.0, 0.0, 1.0], dtype=dtype))
                    k.append(-1)
                elif jt == 1:
                    j = int(chain.joint_indices[f])
                    a.append(axes[j])
                    k.append(names.index(chain_joints[j]))
                else:
                    raise KinematicsError(f"{tip!r}: only hinge joints are supported")
            axis.append(torch.stack(a))
            q_index.append(k)
        root_offset = offsets[root_idx]
        self.root_rot = root_offset[:3, :3]  # [3, 3] the root link's placement in `base`
        self.root_pos = root_offset[:3, 3]
        rot0 = torch.stack(rot0)  # [F, 3 levels, 3, 3] static rotations S
        k = _skew(torch.stack(axis))  # [F, 3, 3, 3] hinge axes as K
        # S R(k, q) = S + sin q (S K) + (1 - cos q) (S K^2), per finger and level
        self._s, self._sk, self._skk = rot0, rot0 @ k, rot0 @ k @ k
        self.pos0 = torch.stack(pos0)  # [F, 3, 3] static translations
        q_index = torch.tensor(q_index)  # [F, 3], -1: fixed
        self.q_mask = (q_index >= 0).to(dtype)
        self.q_index = q_index.clamp(min=0)
        self.num_joints = len(names)

    def forward(
        self, q: torch.Tensor, base_pos: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Distal link origins [B, F, 3] (m) and rotations [B, F, 3, 3] (link to world) from
        joint angles q [B, J] and the base frame's world position [B, 3] (default 0)."""
        q = q.to(self.dtype)
        angles = q[:, self.q_index] * self.q_mask  # [B, F, 3]
        sin = torch.sin(angles)[..., None, None]
        vers = (1.0 - torch.cos(angles))[..., None, None]
        local = self._s + sin * self._sk + vers * self._skk  # [B, F, 3, 3, 3]
        rot = self.root_rot.expand(q.shape[0], 3, 3, 3)
        pos = self.root_pos.expand(q.shape[0], 3, 3)
        for level in range(3):
            pos = pos + (rot @ self.pos0[:, level, :, None])[..., 0]
            rot = rot @ local[:, :, level]
        if base_pos is not None:
            pos = pos + base_pos.to(self.dtype)[:, None, :]
        return pos, rot

    def taxels(
        self,
        q: torch.Tensor,
        taxel_pos_link: torch.Tensor,
        taxel_normal_link: torch.Tensor,
        base_pos: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every taxel's world position [B, F, T, 3] (m) and outward normal [B, F, T, 3] from
        joint angles [B, J] and the taxel layout in each distal link's frame ([F, T, 3])."""
        pos, rot = self.forward(q, base_pos)
        rt = rot.transpose(-1, -2)[:, :, None]  # [B, F, 1, 3, 3]
        p = (taxel_pos_link.to(self.dtype)[None, :, :, None, :] @ rt)[..., 0, :]
        n = (taxel_normal_link.to(self.dtype)[None, :, :, None, :] @ rt)[..., 0, :]
        return p + pos[:, :, None, :], n
