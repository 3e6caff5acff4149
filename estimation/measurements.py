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
    active taxels' normal forces), and its unit direction [B, F, 3] (zeros where none); and,
    from the footprint model (`estimation.footprint`), `axis_binormal` [B, F, 3]: w_i n_i x
    a_i, the direction perpendicular to both the contact normal and the pen axis the
    footprint's elongation shows, scaled by the fit's confidence w_i in [0, 1] (zeros, or
    None for all zeros, where there is no such measurement)."""

    in_contact: torch.Tensor
    position: torch.Tensor
    force: torch.Tensor
    direction: torch.Tensor
    axis_binormal: torch.Tensor | None = None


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


def reject_spikes(
    taxel_force: torch.Tensor, rows: int, cols: int, ratio: float, floor: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The taxel-level spike test, before the features: taxel forces [..., rows * cols] (N, in
    the array's row-major order) with every taxel that reads more than `ratio` times the
    largest of its (up to 8) grid neighbours plus `floor` N set to zero, and the mask of those
    [..., rows * cols]. A pad's pressure is smooth over a footprint several taxels wide (the
    peak's neighbours read within ~2x of it), so a taxel far above all its neighbours is a
    spurious reading (a spike inside or outside the footprint), not a contact."""
    shape = taxel_force.shape
    f = taxel_force.reshape(-1, rows, cols)
    pad = torch.nn.functional.pad(f[:, None], (1, 1, 1, 1))[:, 0]
    neighbours = torch.stack(
        [
            pad[:, 1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols]
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
            if dr or dc
        ]
    ).amax(0)
    spike = f > ratio * neighbours + floor
    return torch.where(spike, 0.0, f).reshape(shape), spike.reshape(shape)
