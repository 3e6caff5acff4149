"""The paper's formulation, the factors as written (Sec. IV-A, eqs. 1-2), for reproduction.

Variables per step, x [B, 25]: p_obj (3, the pen's "pose", a direction not constrained to unit
length), x_int (3 x 3), f_int (3 x 3), x_ext (3), f_ext (1). Factors (whitened by the sigmas of
`estimation.factors`; the paper gives no values):

    object_prior           p_obj - p_prior                       (at every step, as printed)
    object_pose            p_obj - (x2 - x1) x (x3 - x1) / (|x2 - x1| |x3 - x1|)
    int_consistency        x_int,t - x_int,t-1, f_int,t - f_int,t-1
    int_position           g_i (x_int,i - sum_j w_j x_j / sum_j w_j)   (gated on contact loss:
    int_force              g_i (f_int,i - sum_j f_j)                    "the contact remains")
    ext_position           x_ext - (x_cm + p_obj Delta),  Delta = x_cm,z - h (vertical distance)
    ext_force_balance      f_ext - (m g - sum_i (f_int,i)_z)
    ext_force_consistency  f_ext,t - f_ext,t-1

The cross product's sign depends on the order of the fingers; the estimator orients it once
per episode, at its first step, so that it points from the grasp down to the tip (as
`x_cm + p_obj Delta` needs), as a fixed finger numbering would.
Solved per step (the paper's iSAM adds one step at a time) by the batched LM, warm-started from
the previous step, with analytic Jacobians (`jacobian`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from estimation.factors import sigma
from estimation.lm import LMConfig, LMResult, solve

STATE = 25
GRAVITY = 9.81


@dataclass(frozen=True, kw_only=True)
class PaperSigmas:
    object_prior: float = sigma("object_prior")
    object_pose: float = sigma("object_pose")
    int_consistency: float = sigma("int_consistency")
    int_force_consistency: float = sigma("int_force_consistency")
    int_position: float = sigma("int_position")
    int_force: float = sigma("int_force")
    ext_position: float = sigma("ext_position")
    ext_force_balance: float = sigma("ext_force_balance")
    ext_force_consistency: float = sigma("ext_force_consistency")


@dataclass(frozen=True)
class PaperStep:
    """Measured contact positions c [B, 3, 3] (m), force sums F [B, 3, 3] (N), gates g [B, 3],
    the prior p_prior [B, 3], plane height h (m), pen mass (kg), and the triangle's
    orientation sign [B] (+-1: the contact order, chosen once per episode)."""

    c: torch.Tensor
    f: torch.Tensor
    g: torch.Tensor
    p_prior: torch.Tensor
    h: float
    mass: float
    sign: torch.Tensor | None = None


def unpack(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    b = x.shape[0]
    return (
        x[:, 0:3],
        x[:, 3:12].reshape(b, 3, 3),
        x[:, 12:21].reshape(b, 3, 3),
        x[:, 21:24],
        x[:, 24],
    )


def residual(x: torch.Tensor, x_prev: torch.Tensor, m: PaperStep, s: PaperSigmas) -> torch.Tensor:
    """Whitened residuals [B, 47]: object_prior 3, object_pose 3, int_consistency 9 + 9,
    int_position 9, int_force 9, ext_position 3, ext_force_balance 1, ext_force_consistency 1."""
    p, xi, fi, xe, fe = unpack(x)
    _, xi0, fi0, _, fe0 = unpack(x_prev)
    d2, d3 = xi[:, 1] - xi[:, 0], xi[:, 2] - xi[:, 0]
    scale = (d2.norm(dim=-1) * d3.norm(dim=-1)).clamp_min(1e-9)
    if m.sign is not None:
        scale = scale * m.sign
    normal = torch.linalg.cross(d2, d3) / scale[:, None]
    cm = xi.mean(1)
    delta = cm[:, 2] - m.h
    fz = fi[..., 2].sum(1)
    g = m.g[..., None]
    return torch.cat(
        [
            (p - m.p_prior) / s.object_prior,
            (p - normal) / s.object_pose,
            ((xi - xi0) / s.int_consistency).flatten(1),
            ((fi - fi0) / s.int_force_consistency).flatten(1),
            (g * (xi - m.c) / s.int_position).flatten(1),
            (g * (fi - m.f) / s.int_force).flatten(1),
            (xe - (cm + p * delta[:, None])) / s.ext_position,
            ((fe - (m.mass * GRAVITY - fz)) / s.ext_force_balance)[:, None],
            ((fe - fe0) / s.ext_force_consistency)[:, None],
        ],
        dim=1,
    )


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2
    )


def jacobian(x: torch.Tensor, m: PaperStep, s: PaperSigmas) -> torch.Tensor:
    """d residual / d x [B, 47, 25], analytic (the previous step's values are constants)."""
    b = x.shape[0]
    p, xi, _, _, _ = unpack(x)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    j = x.new_zeros(b, 47, STATE)
    j[:, 0:3, 0:3] = eye / s.object_prior
    j[:, 3:6, 0:3] = eye / s.object_pose
    d2, d3 = xi[:, 1] - xi[:, 0], xi[:, 2] - xi[:, 0]
    n2, n3 = d2.norm(dim=-1).clamp_min(1e-9), d3.norm(dim=-1).clamp_min(1e-9)
    sign = torch.ones(b, dtype=x.dtype) if m.sign is None else m.sign
    k = (sign / (n2 * n3))[:, None, None]
    cross = torch.linalg.cross(d2, d3)
    dn_d2 = k * (-_skew(d3) - cross[:, :, None] * d2[:, None, :] / (n2**2)[:, None, None])
    dn_d3 = k * (_skew(d2) - cross[:, :, None] * d3[:, None, :] / (n3**2)[:, None, None])
    j[:, 3:6, 3:6] = (dn_d2 + dn_d3) / s.object_pose  # x1 enters both with a minus sign
    j[:, 3:6, 6:9] = -dn_d2 / s.object_pose
    j[:, 3:6, 9:12] = -dn_d3 / s.object_pose
    j[:, 6:15, 3:12] = torch.eye(9, dtype=x.dtype) / s.int_consistency
    j[:, 15:24, 12:21] = torch.eye(9, dtype=x.dtype) / s.int_force_consistency
    g = m.g.repeat_interleave(3, dim=1)  # [B, 9]
    j[:, 24:33, 3:12] = torch.diag_embed(g) / s.int_position
    j[:, 33:42, 12:21] = torch.diag_embed(g) / s.int_force
    delta = xi.mean(1)[:, 2] - m.h
    j[:, 42:45, 21:24] = eye / s.ext_position
    j[:, 42:45, 0:3] = -delta[:, None, None] * eye / s.ext_position
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype)
    block = -(eye + p[:, :, None] * ez[None, None, :]) / 3.0 / s.ext_position  # [B, 3, 3]
    for f in range(3):
        j[:, 42:45, 3 + 3 * f : 6 + 3 * f] = block
    j[:, 45, 24] = 1.0 / s.ext_force_balance
    j[:, 45, [14, 17, 20]] = 1.0 / s.ext_force_balance
    j[:, 46, 24] = 1.0 / s.ext_force_consistency
    return j


def solve_step(
    x0: torch.Tensor,
    x_prev: torch.Tensor,
    m: PaperStep,
    s: PaperSigmas,
    config: LMConfig,
    check_jacobian: bool = False,
    log: bool = False,
) -> LMResult:
    return solve(
        lambda x: residual(x, x_prev, m, s),
        x0,
        lambda x: jacobian(x, m, s),
        config,
        log=log,
        check_jacobian=check_jacobian,
    )
