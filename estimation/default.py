"""The project's default formulation: well posed, in the paper's spirit (Sec. IV-A).

Variables per step: the pen axis u (unit, world, pointing from the tip up the pen), the tip
x_tip = (x, y, h) on the known writing plane z = h (so the tip is on the plane by construction,
two unknowns), the three in-hand contacts x_int,i and forces f_int,i, and the tip's normal force
f_ext. Measurements: per fingertip i the pressure-weighted taxel position c_i, the vector sum
of taxel forces F_i with unit direction n_i = F_i / |F_i| (taxels measure normal force, so n_i
is the pad's contact normal: it points into the pen, towards its axis), a contact gate g_i, and
the wrist's vertical load (the wrist servo's effort, proprioception).

Why not the paper's factors (DESIGN.md lists the measured problems): the three contact points
form a ~9 mm triangle whose normal is the pen axis only if they sit at one height (they do
not), it is not a unit vector (|.| ~ 0.87), its sign depends on finger order, and a ~70 mm lever
to the tip amplifies its noise ~8x; normal-force taxels cannot see the friction that carries the
pen's axial load, so f_ext = m g - sum f_int,z is wrong; a prior at every step biases the axis.
Instead (all residuals whitened by the sigmas of `estimation.factors`):

    axis_normal   r_i = g_i (n_i . u) / s_n                    the contact normal is radial
    axis_line     e_i = g_i (I - u u^T)(a_i - x_tip) / s_l     a_i = x_int,i + (R - d) n_i
    unit_axis     (u . u - 1) / s_unit
    axis_smooth   (u_t - u_t-1) / s_u,   tip_smooth (x_tip,t - x_tip,t-1) / s_t
    axis_prior    first step only: (u - u_prior) / s_prior, weak, and the smoothing factors
                  are off on that step: the first estimate comes from the contacts, and a
                  prior that is off by the grasp's real tilt does not bias what follows

R is the pen radius and d the taxel shell's offset outside the pad (a_i is then the point of the
pen axis behind contact i). The normals fix the axis direction from contacts at any heights
(three normals 120 deg apart, each perpendicular to u), the axis points fix the line, and the
plane fixes the tip: no lever-arm amplification, no sign ambiguity, no normalization error.
The geometric problem (5 unknowns per step, over a fixed-lag window of K steps, the state
before the window held) is solved by the batched LM with analytic Jacobians and a Cauchy loss
(taxel spikes). The in-hand contacts and forces (int_position, int_force, int_consistency) and
the force (wrist_load_balance: f_ext = W_air - W_now, the wrist's load with the pen in the air
minus its load now, which counts the friction the taxels cannot see; ext_force_consistency)
are linear and decoupled: solved exactly in closed form. A lost contact (g_i = 0) drops out of
every factor and its x_int, f_int hold their last values: no 0/0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from estimation.factors import sigma
from estimation.lm import LMConfig, LMResult, solve

STATE = 5  # u (3), x_tip x, y (2)


@dataclass(frozen=True, kw_only=True)
class DefaultSigmas:
    axis_normal: float = sigma("axis_normal")
    axis_line: float = sigma("axis_line")
    unit_axis: float = sigma("unit_axis")
    axis_smooth: float = sigma("axis_smooth")
    tip_smooth: float = sigma("tip_smooth")
    axis_prior: float = sigma("axis_prior")
    int_position: float = sigma("int_position")
    int_force: float = sigma("int_force")
    int_consistency: float = sigma("int_consistency")
    int_force_consistency: float = sigma("int_force_consistency")
    wrist_load_balance: float = sigma("wrist_load_balance")
    ext_force_consistency: float = sigma("ext_force_consistency")


@dataclass(frozen=True)
class GeometryStep:
    """One step's inputs to the geometric factors: axis points a [B, 3, 3] (m), contact
    normals n [B, 3, 3] (unit), gates g [B, 3] (0 / 1), the plane height h (m), prior weight
    first [B] (1 on an episode's first step) and the prior axis [B, 3]."""

    a: torch.Tensor
    n: torch.Tensor
    g: torch.Tensor
    h: float
    first: torch.Tensor
    u_prior: torch.Tensor


def geometry_residual(
    x: torch.Tensor, x_prev: torch.Tensor, m: GeometryStep, s: DefaultSigmas
) -> torch.Tensor:
    """Whitened residuals [B, 21] of one step's geometric factors, in the order
    axis_normal (3), axis_line (9), unit_axis (1), axis_smooth (3), tip_smooth (2),
    axis_prior (3)."""
    u, t = x[:, :3], x[:, 3:5]
    tip = torch.cat([t, torch.full_like(t[:, :1], m.h)], dim=1)
    r_n = m.g * (m.n @ u[:, :, None])[..., 0] / s.axis_normal
    v = m.a - tip[:, None, :]  # [B, 3, 3]
    along = v @ u[:, :, None]  # [B, 3, 1]
    e = (v - along * u[:, None, :]) * m.g[..., None] / s.axis_line
    r_unit = ((u * u).sum(-1, keepdim=True) - 1.0) / s.unit_axis
    linked = (1.0 - m.first)[:, None]  # an episode's first step has no previous step
    r_us = linked * (u - x_prev[:, :3]) / s.axis_smooth
    r_ts = linked * (t - x_prev[:, 3:5]) / s.tip_smooth
    r_p = m.first[:, None] * (u - m.u_prior) / s.axis_prior
    return torch.cat([r_n, e.flatten(1), r_unit, r_us, r_ts, r_p], dim=1)


def geometry_jacobian(
    x: torch.Tensor, x_prev: torch.Tensor, m: GeometryStep, s: DefaultSigmas
) -> tuple[torch.Tensor, torch.Tensor]:
    """d residual / d x and d residual / d x_prev, [B, 21, 5] each (analytic)."""
    b = x.shape[0]
    u, t = x[:, :3], x[:, 3:5]
    tip = torch.cat([t, torch.full_like(t[:, :1], m.h)], dim=1)
    eye3 = torch.eye(3, dtype=x.dtype, device=x.device)
    j = x.new_zeros(b, 21, STATE)
    jp = x.new_zeros(b, 21, STATE)
    j[:, 0:3, 0:3] = m.g[..., None] * m.n / s.axis_normal
    v = m.a - tip[:, None, :]  # [B, 3, 3]
    along = (v @ u[:, :, None])[..., 0]  # [B, 3]
    # e = v - u (u . v):  de/du = -(u . v) I - u v^T,  de/dtip = -(I - u u^T)
    de_du = -along[..., None, None] * eye3 - u[:, None, :, None] * v[:, :, None, :]
    de_dtip = -(eye3 - u[:, :, None] * u[:, None, :])  # [B, 3, 3]
    w = (m.g / s.axis_line)[..., None, None]  # [B, 3, 1, 1]
    j[:, 3:12, 0:3] = (w * de_du).reshape(b, 9, 3)
    j[:, 3:12, 3:5] = (w * de_dtip[:, None, :, 0:2]).reshape(b, 9, 2)
    j[:, 12, 0:3] = 2.0 * u / s.unit_axis
    linked = (1.0 - m.first)[:, None, None]
    j[:, 13:16, 0:3] = linked * eye3 / s.axis_smooth
    jp[:, 13:16, 0:3] = -linked * eye3 / s.axis_smooth
    eye2 = torch.eye(2, dtype=x.dtype)
    j[:, 16:18, 3:5] = linked * eye2 / s.tip_smooth
    jp[:, 16:18, 3:5] = -linked * eye2 / s.tip_smooth
    j[:, 18:21, 0:3] = m.first[:, None, None] * eye3 / s.axis_prior
    return j, jp


def solve_window(
    x0: torch.Tensor,
    x_before: torch.Tensor,
    steps: list[GeometryStep],
    s: DefaultSigmas,
    config: LMConfig,
    check_jacobian: bool = False,
    log: bool = False,
) -> LMResult:
    """Solve K = len(steps) consecutive steps' geometry jointly: x0 [B, K * 5] the warm start,
    x_before [B, 5] the (held) state before the window."""
    k = len(steps)

    def split(x: torch.Tensor) -> list[torch.Tensor]:
        return [x[:, i * STATE : (i + 1) * STATE] for i in range(k)]

    def fun(x: torch.Tensor) -> torch.Tensor:
        xs = split(x)
        prev = [x_before] + xs[:-1]
        return torch.cat([geometry_residual(xs[i], prev[i], steps[i], s) for i in range(k)], 1)

    def jac(x: torch.Tensor) -> torch.Tensor:
        xs = split(x)
        prev = [x_before] + xs[:-1]
        out = x.new_zeros(x.shape[0], 21 * k, STATE * k)
        for i in range(k):
            j, jp = geometry_jacobian(xs[i], prev[i], steps[i], s)
            out[:, 21 * i : 21 * (i + 1), STATE * i : STATE * (i + 1)] = j
            if i > 0:
                out[:, 21 * i : 21 * (i + 1), STATE * (i - 1) : STATE * i] = jp
        return out

    return solve(fun, x0, jac, config, log=log, check_jacobian=check_jacobian)


def blend(
    measured: torch.Tensor, previous: torch.Tensor, gate: torch.Tensor, s_meas: float, s_prev: float
) -> torch.Tensor:
    """The exact minimizer of |x - measured|^2 / s_meas^2 (where gated in) + |x - previous|^2
    / s_prev^2: a precision-weighted mean, or `previous` where the gate is off."""
    wm = gate.to(measured.dtype) / s_meas**2
    wp = 1.0 / s_prev**2
    while wm.dim() < measured.dim():
        wm = wm[..., None]
    return (wm * measured + wp * previous) / (wm + wp)
