"""Synthetic pen data with known answers: exact taxel readings of a pen of known pose, for
tests and benchmarks (the estimator's oracle)."""

from __future__ import annotations

import math

import torch

D = torch.float64
RADIUS = 0.004


def synthetic_pen(
    axis: torch.Tensor,
    tip_xy: torch.Tensor,
    heights=(0.058, 0.061, 0.064),
    azimuths=(0.0, 2.1, 4.2),
    radius: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact taxel readings of B pens with axes [B, 3] and tips [B, 2] on the plane z = 0: per
    fingertip two taxels at the contact point (on the surface, at staggered `heights` along the
    axis, m), normals pointing into the pen, 0.7 N each. Returns taxel forces [B, 3, 2],
    positions [B, 3, 2, 3] and normals [B, 3, 2, 3]."""
    r = RADIUS if radius is None else radius
    b = axis.shape[0]
    u = axis / axis.norm(dim=-1, keepdim=True)
    tip = torch.cat([tip_xy, torch.zeros(b, 1, dtype=D)], 1)
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=D).expand(b, 3)
    e1 = torch.linalg.cross(u, helper)
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.linalg.cross(u, e1)
    pos, normal = [], []
    for h, az in zip(heights, azimuths, strict=True):
        radial = math.cos(az) * e1 + math.sin(az) * e2
        point = tip + h * u + r * radial
        pos.append(torch.stack([point, point], 1))
        normal.append(torch.stack([-radial, -radial], 1))  # taxel normals point into the pen
    taxel_pos = torch.stack(pos, 1)  # [B, 3, 2, 3]
    taxel_normal = torch.stack(normal, 1)
    force = torch.full((b, 3, 2), 0.7, dtype=D)
    return force, taxel_pos, taxel_normal
