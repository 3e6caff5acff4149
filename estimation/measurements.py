"""What the estimator sees each step, as tensors: taxel forces with their kinematic frames,
reduced to per-fingertip contact measurements.

Shapes: B environments, F = 3 fingertips, T taxels. World frame, m, N.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ContactMeasurement:
    """Per fingertip: in contact [B, F] (bool), pressure-weighted contact position [B, F, 3]
    (m; zeros where not in contact), force on the pen [B, F, 3] (N, the vector sum of the
    active taxels' normal forces), and its unit direction [B, F, 3] (zeros where none)."""

    in_contact: torch.Tensor
    position: torch.Tensor
    force: torch.Tensor
    direction: torch.Tensor


def contact_measurement(
    taxel_force: torch.Tensor,
    taxel_pos: torch.Tensor,
    taxel_normal: torch.Tensor,
    taxel_threshold: float,
    contact_threshold: float,
) -> ContactMeasurement:
    """Threshold the taxels [B, F, T] (N), weight their positions [B, F, T, 3] (m) by pressure
    and sum their outward normals [B, F, T, 3]; a fingertip is in contact when its active
    taxels carry more than `contact_threshold` N. Contact loss gives zeros, never 0/0."""
    active = torch.where(taxel_force > taxel_threshold, taxel_force, torch.zeros_like(taxel_force))
    total = active.sum(-1)
    in_contact = total > contact_threshold
    inv = torch.where(in_contact, 1.0 / torch.where(in_contact, total, torch.ones_like(total)), 0.0)
    position = (active[..., None, :] @ taxel_pos)[..., 0, :] * inv[..., None]
    force = (active[..., None, :] @ taxel_normal)[..., 0, :]
    force = torch.where(in_contact[..., None], force, torch.zeros_like(force))
    norm = force.norm(dim=-1, keepdim=True)
    direction = torch.where(norm > 0, force / norm.clamp_min(1e-12), torch.zeros_like(force))
    return ContactMeasurement(in_contact, position, force, direction)
