"""The grasp-frame action: six channels that move the three pads together, not joint by joint.

In joint space (`action_mode="delta"`) one action entry turns one flexion joint, so moving the
pen means the policy coordinating six joints; when it does not, the fingers push against each
other along the pen, and the shipped writer's pads were measured on their friction cones
~97-99% of the running steps (README, "Why the pen walks in the grasp"). Here the channels are
the grasp's own motions, each with its own scale (metres of pad-centre motion per policy step
at |a| = 1, `GRASP_SCALES`):

    0, 1  move:    every pad by (a0, a1) along world x, y (each finger takes the share along
                   its own closing direction c_i: a finger moves only in its plane, and a pad's
                   motion across that plane is left to rolling on the pen)
    2     squeeze: every pad towards the pen by a2 (closing)
    3     lift:    every pad up by a3
    4, 5  shear:   the pads up and down against each other, summing to zero, along the
                   patterns (2, -1, -1) / sqrt 6 and (0, 1, -1) / sqrt 2

so that the moves that carry the pen are large and the ones that load its grip against itself
are small. Each finger's in-plane motion (dx closing, dz up; its frame, `writing_rl.sim.model`)
becomes its (mcp, pip) increment through the inverse of its planar Jacobian at the current
commands: pad centre x = L1 sin q1 + L2 sin(q1 + q2), z = -(L1 cos q1 + L2 cos(q1 + q2)).
"""

from __future__ import annotations

import numpy as np

GRASP_SCALES = (1.0e-3, 1.0e-3, 2.5e-4, 2.5e-4, 1.0e-4, 1.0e-4)
"""m per policy step at |a| = 1: move x, move y, squeeze, lift, shear a, shear b. A move of 1 mm
a step (50 mm/s) is about what 0.02 rad a step on the mcp joint gives (`delta_scale`)."""

_SHEAR = np.array([[2.0, -1.0, -1.0], [0.0, 1.0, -1.0]])
_SHEAR /= np.linalg.norm(_SHEAR, axis=1, keepdims=True)


def closing_directions(spread: np.ndarray) -> np.ndarray:
    """[N, 3, 2] world-horizontal unit vectors along which fingers 1-3 close, from the spread
    joints' angles [N, 2] (rad; f2, f3): finger 1 closes along +x; fingers 2 and 3, at
    azimuths +-spread, along (-cos q, -sin q) and (-cos q, +sin q)."""
    spread = np.asarray(spread, dtype=np.float64)
    n = len(spread)
    c = np.zeros((n, 3, 2))
    c[:, 0, 0] = 1.0
    c[:, 1, 0], c[:, 1, 1] = -np.cos(spread[:, 0]), -np.sin(spread[:, 0])
    c[:, 2, 0], c[:, 2, 1] = -np.cos(spread[:, 1]), np.sin(spread[:, 1])
    return c


def finger_jacobians(flexion: np.ndarray, proximal: float, distal: float) -> np.ndarray:
    """[N, 3, 2, 2]: d(x closing, z up) / d(q_mcp, q_pip) of each pad centre (m/rad), from the
    flexion angles [N, 6] (f1_mcp, f1_pip, f2_mcp, ...)."""
    q = np.asarray(flexion, dtype=np.float64).reshape(-1, 3, 2)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    j = np.empty(q.shape[:2] + (2, 2))
    j[..., 0, 0] = proximal * np.cos(q1) + distal * np.cos(q12)
    j[..., 0, 1] = distal * np.cos(q12)
    j[..., 1, 0] = proximal * np.sin(q1) + distal * np.sin(q12)
    j[..., 1, 1] = distal * np.sin(q12)
    return j


def pad_motion(action: np.ndarray, spread: np.ndarray, scales=GRASP_SCALES) -> np.ndarray:
    """[N, 3, 2]: each pad's requested in-plane motion (m: closing, up) for channels [N, 6]."""
    a = np.asarray(action, dtype=np.float64) * np.asarray(scales, dtype=np.float64)
    c = closing_directions(spread)
    dx = np.einsum("nfk,nk->nf", c, a[:, 0:2]) + a[:, 2:3]
    dz = a[:, 3:4] + a[:, 4:6] @ _SHEAR
    return np.stack([dx, dz], axis=-1)


DAMPING_SIGMA = 2.0e-3
"""m/rad: a finger whose smaller singular value falls below this (nearly straight, q_pip near 0,
where its pad cannot move along the finger) gets its increment damped (least squares with
damping lambda^2 = DAMPING_SIGMA^2 (1 - (sigma / DAMPING_SIGMA)^2), zero above it), so the
step stays bounded (at most |motion| / (2 DAMPING_SIGMA) rad); in the grasp the smaller one is
~4.5e-3, so there the inverse is exact."""


def grasp_step(
    action: np.ndarray,
    flexion: np.ndarray,
    spread: np.ndarray,
    proximal: float,
    distal: float,
    scales=GRASP_SCALES,
) -> np.ndarray:
    """[N, 6] flexion increments (rad) that move the pads as channels `action` [N, 6] ask, at
    the flexion commands [N, 6] and spread angles [N, 2] (rad), for links of `proximal` and
    `distal` length (m); near-straight fingers damped (`DAMPING_SIGMA`)."""
    j = finger_jacobians(flexion, proximal, distal)
    u, sigma, vt = np.linalg.svd(j)  # [N, 3, 2, 2], [N, 3, 2], [N, 3, 2, 2]
    low = np.minimum(sigma[..., -1:], DAMPING_SIGMA)
    damping = DAMPING_SIGMA**2 - low**2  # 0 unless the finger is near straight
    gain = sigma / (sigma**2 + damping)
    motion = pad_motion(action, spread, scales)  # [N, 3, 2]
    along = np.einsum("nfij,nfi->nfj", u, motion) * gain
    dq = np.einsum("nfji,nfj->nfi", vt, along)
    return dq.reshape(len(dq), 6)
