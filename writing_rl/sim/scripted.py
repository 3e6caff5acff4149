"""Scripted finger motions: moving the grasp point sideways with the flexion joints.

Each finger can only push its pad along its own closing direction u_i (the spread joints hold
the grasp), so a sideways displacement d of the grasp is shared out as a radial move
r_i = d . u_i of each pad (for three fingers 120 degrees apart, sum_i (d . u_i) u_i = 1.5 d).
A pad moves radially without moving vertically by solving the finger's planar 2x2 Jacobian at
its grasp pose: in the finger frame the pad centre is x = L1 sin q1 + L2 sin(q1 + q2),
z = -(L1 cos q1 + L2 cos(q1 + q2)).
"""

from __future__ import annotations

import math

import numpy as np

from writing_rl.sim.model import grasp_pose
from writing_rl.sim.params import SimParams


def closing_directions(params: SimParams) -> np.ndarray:
    """Each finger's closing direction in the grasp, world xy [3, 2] (unit)."""
    s = math.radians(params.hand.grasp_spread_deg)
    angles = [0.0, math.pi + s, math.pi - s]
    return np.array([[math.cos(a), math.sin(a)] for a in angles])


def pad_jacobian(params: SimParams) -> np.ndarray:
    """d (x, z) / d (q_mcp, q_pip) of a finger's pad centre at its grasp pose [2, 2] (m/rad,
    finger frame: x radial, z vertical)."""
    hand = params.hand
    g = grasp_pose(hand, params.pen)
    l1, l2 = hand.proximal_length, hand.distal_length
    c1, s1 = math.cos(g.q_mcp), math.sin(g.q_mcp)
    cp, sp = math.cos(g.distal_pitch), math.sin(g.distal_pitch)
    return np.array([[l1 * c1 + l2 * cp, l2 * cp], [l1 * s1 + l2 * sp, l2 * sp]])


def radial_jacobian_inverse(params: SimParams) -> np.ndarray:
    """Joint increments (d q_mcp, d q_pip) per metre of radial pad motion at constant height [2]."""
    return np.linalg.solve(pad_jacobian(params), np.array([1.0, 0.0]))


def flexion_offsets(params: SimParams, displacement_xy: np.ndarray) -> np.ndarray:
    """Flexion command offsets [..., 6] (rad, FLEXION_JOINTS order) that move the grasp point by
    `displacement_xy` [..., 2] (m, world)."""
    radial = displacement_xy @ closing_directions(params).T  # [..., 3]
    per_joint = radial[..., :, None] * radial_jacobian_inverse(params)  # [..., 3, 2]
    return per_joint.reshape(*radial.shape[:-1], 6)
