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
    contact_line  l_i = g_i (p_i - x_tip) . (u x n_i) / s_l    the axis meets contact i's
                  normal line
    footprint_axis  g_i (b_i . u) / s_b                        the axis lies along footprint
                  i's elongation: b_i = w_i n_i x a_i, a_i the axis the footprint model
                  fitted to pad i's pressure pattern, w_i in [0, 1] its confidence (zero
                  where the pad had no fit: the factor is then off)
    unit_axis     (u . u - 1) / s_unit
    axis_motion   (u_t - u^_t) / s_um,  tip_motion (t_t - t^_t) / s_tm,
                  x^_t = x_t-1 + beta m_t (x_t-1 - x_t-2): a damped-velocity motion model
                  (beta 0.5)
    axis_prior    first step only: (u - u_prior) / s_prior, weak, and the motion factors
                  are off on that step (and the velocity on the second): the first estimate
                  comes from the contacts, and a prior that is off by the grasp's real tilt
                  does not bias what follows

The contact measurement model (`contact_line`). Each pad is a sphere (centre c_i, radius rho)
and its taxels a shell patch on it, so every taxel's outward normal is (p_j - c_i) / rho and the
pressure-weighted centroid p_i = sum w_j p_j / W = c_i + rho sum w_j n_j / W lies on the line
through c_i along the measured normal n_i. A sphere touching a cylinder does so along the
line from its centre perpendicular to the axis: that line meets the axis. So the axis line
meets the line {p_i + s n_i}, and the distance between the two lines, (p_i - x_tip) . (u x n_i)
/ |u x n_i| (|u x n_i| = 1 when n_i . u = 0), is zero. The centroid's depth along n_i is left
free: it is where the model the project used before (a_i = p_i + (R - d) n_i on the axis) went
wrong on the policy's motion, because the pads sink 0.3-4 mm into the pen (median 1.3 mm) and a
footprint cut off by the patch's edge at large tilt moves the centroid inwards, so R - d is not
the centroid's distance from the axis. The normals n_i come best from the footprint model
(`estimation.footprint`, which the hand's sense layer runs before this solver: the taxels'
pressure pattern fitted with the pen's penetration of the pad's shell): measured along the
shipped policy's trajectories, the pressure-weighted mean normal is 1.2-1.4 deg (median) from
the true contact normal at every tilt, 4.1-4.6 deg at p95, its part along the axis growing with
the tilt as the patch cuts the long footprint off; the footprint's normal is 0.12-0.20 deg
(median) off. Where a pad's footprint is a few taxels wide both stay off by degrees: the robust
loss is on these measurement factors.

The motion model (`axis_motion`, `tip_motion`). The zero-motion prior u_t - u_t-1 pulls every
step back by the pen's motion, and the policy moves the pen ~0.6 deg and ~0.65 mm per step:
the estimate then trails the truth by ~14 steps, and a robust loss over the prior and the
measurements together rejects the measurements once it trails. Predicting x_t from the last
two estimates instead (beta m_t, m_t = 0 on an episode's first two steps) follows the motion
without a lag. The velocity gain beta is 0.5, not 1 (constant velocity), for two reasons, both
measured along the shipped policy's trajectories (the 16 Table I shapes and digits, 1,705
pen-down steps): the policy's motion is jerky, so the velocity does not persist from one step
to the next and half of it predicts the truth better (one-step prediction error on the true
pose, median: 0.43 deg / 0.43 mm at beta 0.5, 0.48 / 0.47 at 1, 0.55 / 0.64 at 0); and the
prediction is made from the estimates, whose own noise it carries with the gain (1 + beta)^2 +
beta^2 in variance (5 at beta 1, 2.5 at 0.5). Replayed through the estimator on the recorded
inputs of those episodes, beta 1 -> 0.5 took the 20-30 deg tilt bin from 0.79 deg / 1.10 mm
(p95 2.81 / 3.21) to 0.61 / 0.83 (p95 1.79 / 2.15), and every other bin's p95 down too;
tightening `axis_motion` instead made every bin worse (the prediction's noise then pulls the
estimate). With the damped model the normals carry more weight: `axis_normal`'s sigma is 0.015
(was 0.03), which on the recorded inputs of the policy shipped next (a fine-tune that tilts
more) took the 20-30 deg bin from 0.90 deg / 1.20 mm to 0.64 / 0.86 (p95 2.27 / 2.91 -> 2.13 /
2.73) and on the first recording to 0.50 / 0.72; looser (0.02) was between the two. The
fingertip kinematics predict the motion worse on this simulator (the pen rolls and slips on the
soft pads: carrying the contacts with the links' motion is off by 3 deg per step; the pad-centre
triangle's rigid motion by 0.46 deg, barely better than zero motion, on an earlier policy's
trajectories). The motion factors take a squared loss: the outliers are in the taxels, not in
the motion, so the estimate cannot fall behind and discard its measurements. A taxel spike is
rejected before the features (`estimation.measurements.reject_spikes`: a taxel far above all
its neighbours).

The footprint axis (`footprint_axis`). A footprint on a cylinder is long along the pen and
short around it, so the footprint model (`estimation.footprint`) returns, with each pad's
normal, the axis a_i its elongation shows (0.3-0.6 deg from the true axis, median, along the
shipped policy's trajectories; degrees for footprints under 10 taxels, hence the weight w_i =
min(1, sigma_ref / sigma_a,i) from the fit's own standard deviation). Two normals only fix the
axis when they are not parallel; when a pad loses contact the other two are often nearly
opposite (median 145 deg apart on the policy's two-contact steps) and the axis turns freely
about them: the footprints' axes fix it. Linear in u, like `axis_normal`.

The normals fix the axis direction from contacts at any heights (three normals 120 deg apart,
each perpendicular to u), the contact lines fix the line (three directions u x n_i span the
plane perpendicular to the axis), and the plane fixes the tip: no lever-arm amplification, no
sign ambiguity, no normalization error. The geometric problem (5 unknowns per step, over a
fixed-lag window of K steps, the state before the window held) is solved by the batched LM with
analytic Jacobians and a Cauchy loss on the measurement factors (rows `ROBUST_ROWS`). The
in-hand contacts and forces (int_position, int_force, int_consistency) and the force
(wrist_load_balance: f_ext = W_air - W_now, the wrist's load with the pen in the air minus its
load now, which counts the friction the taxels cannot see; ext_force_consistency) are linear
and decoupled: solved exactly in closed form. A lost contact (g_i = 0) drops out of every factor
and its x_int, f_int hold their last values: no 0/0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from estimation.factors import sigma
from estimation.lm import LMConfig, LMResult, solve

STATE = 5  # u (3), x_tip x, y (2)
ROWS = 18  # residuals per step: axis_normal 3, contact_line 3, footprint_axis 3, unit 1,
# motion 3 + 2, prior 3
ROBUST_ROWS = 9  # the first rows (the measurement factors) take the robust loss


@dataclass(frozen=True, kw_only=True)
class DefaultSigmas:
    axis_normal: float = sigma("axis_normal")
    contact_line: float = sigma("contact_line")
    footprint_axis: float = sigma("footprint_axis")
    unit_axis: float = sigma("unit_axis")
    axis_motion: float = sigma("axis_motion")
    tip_motion: float = sigma("tip_motion")
    axis_prior: float = sigma("axis_prior")
    int_position: float = sigma("int_position")
    int_force: float = sigma("int_force")
    int_consistency: float = sigma("int_consistency")
    int_force_consistency: float = sigma("int_force_consistency")
    wrist_load_balance: float = sigma("wrist_load_balance")
    ext_force_consistency: float = sigma("ext_force_consistency")


@dataclass(frozen=True)
class GeometryStep:
    """One step's inputs to the geometric factors: contact centroids p [B, 3, 3] (m), contact
    normals n [B, 3, 3] (unit), gates g [B, 3] (0 / 1), the plane height h (m), prior weight
    first [B] (1 on an episode's first step), the prior axis [B, 3], `moving` [B] (1 where the
    two previous steps are this episode's estimates: the velocity is known), the motion
    model's velocity gain beta, and the footprints' axis binormals b [B, 3, 3] (w_i n_i x a_i;
    zeros, or None, where none)."""

    p: torch.Tensor
    n: torch.Tensor
    g: torch.Tensor
    h: float
    first: torch.Tensor
    u_prior: torch.Tensor
    moving: torch.Tensor
    beta: float = 0.5
    b: torch.Tensor | None = None

    def binormals(self) -> torch.Tensor:
        """b [B, 3, 3], zeros where not given."""
        return torch.zeros_like(self.n) if self.b is None else self.b


def robust_mask(k: int = 1) -> torch.Tensor:
    """[k * ROWS] bool: the rows of K steps' residuals that take the robust loss."""
    row = torch.zeros(ROWS, dtype=torch.bool)
    row[:ROBUST_ROWS] = True
    return row.repeat(k)


def geometry_residual(
    x: torch.Tensor, x_prev: torch.Tensor, x_prev2: torch.Tensor, m: GeometryStep, s: DefaultSigmas
) -> torch.Tensor:
    """Whitened residuals [B, 18] of one step's geometric factors, in the order
    axis_normal (3), contact_line (3), footprint_axis (3), unit_axis (1), axis_motion (3),
    tip_motion (2), axis_prior (3); x_prev, x_prev2 [B, 5] the two steps before."""
    u, t = x[:, :3], x[:, 3:5]
    tip = torch.cat([t, torch.full_like(t[:, :1], m.h)], dim=1)
    r_n = m.g * (m.n @ u[:, :, None])[..., 0] / s.axis_normal
    w = torch.linalg.cross(u[:, None, :].expand_as(m.n), m.n)  # [B, 3, 3]: u x n_i
    r_l = m.g * ((m.p - tip[:, None, :]) * w).sum(-1) / s.contact_line
    r_b = m.g * (m.binormals() @ u[:, :, None])[..., 0] / s.footprint_axis
    r_unit = ((u * u).sum(-1, keepdim=True) - 1.0) / s.unit_axis
    linked = (1.0 - m.first)[:, None]  # an episode's first step has no previous step
    bm = (m.beta * m.moving)[:, None]
    pred = x_prev + bm * (x_prev - x_prev2)
    r_um = linked * (u - pred[:, :3]) / s.axis_motion
    r_tm = linked * (t - pred[:, 3:5]) / s.tip_motion
    r_p = m.first[:, None] * (u - m.u_prior) / s.axis_prior
    return torch.cat([r_n, r_l, r_b, r_unit, r_um, r_tm, r_p], dim=1)


def geometry_jacobian(
    x: torch.Tensor, x_prev: torch.Tensor, x_prev2: torch.Tensor, m: GeometryStep, s: DefaultSigmas
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """d residual / d x, d x_prev and d x_prev2, [B, 18, 5] each (analytic)."""
    b = x.shape[0]
    u, t = x[:, :3], x[:, 3:5]
    tip = torch.cat([t, torch.full_like(t[:, :1], m.h)], dim=1)
    eye3 = torch.eye(3, dtype=x.dtype, device=x.device)
    j = x.new_zeros(b, ROWS, STATE)
    jp = x.new_zeros(b, ROWS, STATE)
    jpp = x.new_zeros(b, ROWS, STATE)
    j[:, 0:3, 0:3] = m.g[..., None] * m.n / s.axis_normal
    v = m.p - tip[:, None, :]  # [B, 3, 3]
    # l = v . (u x n) = u . (n x v):  dl/du = n x v,  dl/dtip = -(u x n)
    wl = (m.g / s.contact_line)[..., None]
    j[:, 3:6, 0:3] = wl * torch.linalg.cross(m.n, v)
    j[:, 3:6, 3:5] = -wl * torch.linalg.cross(u[:, None, :].expand_as(m.n), m.n)[..., 0:2]
    j[:, 6:9, 0:3] = m.g[..., None] * m.binormals() / s.footprint_axis
    j[:, 9, 0:3] = 2.0 * u / s.unit_axis
    linked = (1.0 - m.first)[:, None, None]
    bm = (m.beta * m.moving)[:, None, None]
    eye2 = torch.eye(2, dtype=x.dtype, device=x.device)
    j[:, 10:13, 0:3] = linked * eye3 / s.axis_motion
    jp[:, 10:13, 0:3] = -linked * (1.0 + bm) * eye3 / s.axis_motion
    jpp[:, 10:13, 0:3] = linked * bm * eye3 / s.axis_motion
    j[:, 13:15, 3:5] = linked * eye2 / s.tip_motion
    jp[:, 13:15, 3:5] = -linked * (1.0 + bm) * eye2 / s.tip_motion
    jpp[:, 13:15, 3:5] = linked * bm * eye2 / s.tip_motion
    j[:, 15:18, 0:3] = m.first[:, None, None] * eye3 / s.axis_prior
    return j, jp, jpp


def solve_window(
    x0: torch.Tensor,
    x_before: torch.Tensor,
    x_before2: torch.Tensor,
    steps: list[GeometryStep],
    s: DefaultSigmas,
    config: LMConfig,
    check_jacobian: bool = False,
    log: bool = False,
) -> LMResult:
    """Solve K = len(steps) consecutive steps' geometry jointly: x0 [B, K * 5] the warm start,
    x_before, x_before2 [B, 5] the (held) states one and two steps before the window."""
    k = len(steps)

    def split(x: torch.Tensor) -> list[torch.Tensor]:
        return [x[:, i * STATE : (i + 1) * STATE] for i in range(k)]

    def fun(x: torch.Tensor) -> torch.Tensor:
        xs = [x_before2, x_before] + split(x)
        return torch.cat(
            [geometry_residual(xs[i + 2], xs[i + 1], xs[i], steps[i], s) for i in range(k)], 1
        )

    def jac(x: torch.Tensor) -> torch.Tensor:
        xs = [x_before2, x_before] + split(x)
        out = x.new_zeros(x.shape[0], ROWS * k, STATE * k)
        for i in range(k):
            blocks = geometry_jacobian(xs[i + 2], xs[i + 1], xs[i], steps[i], s)
            rows = slice(ROWS * i, ROWS * (i + 1))
            for lag, block in enumerate(blocks):  # x_i, x_i-1, x_i-2
                if i - lag >= 0:
                    out[:, rows, STATE * (i - lag) : STATE * (i - lag + 1)] = block
        return out

    robust = robust_mask(k)
    return solve(fun, x0, jac, config, log=log, check_jacobian=check_jacobian, robust=robust)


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
