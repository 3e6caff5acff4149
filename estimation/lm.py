"""A batched Levenberg-Marquardt solver for many small least-squares problems at once.

Minimizes, for every batch element b independently,

    C_b(x) = 1/2 sum_i rho(r_bi(x))       x_b in R^P, r_b in R^M (whitened residuals)

with rho a robust loss (`squared`, `huber`, `cauchy`; scale in whitened units) handled by
iteratively reweighted least squares: each iteration solves

    (J^T W J + lambda_b diag(J^T W J)) dx = -J^T W r,     W = diag(rho'(r_i) / r_i)

per element (rows outside the `robust` mask, where given, take the squared loss whatever the
loss: a prior or a motion model is not where outliers come from), accepts the step where the
cost fell (lambda_b /= `down`) and rejects it otherwise (lambda_b *= `up`). Every element
keeps its own damping and its own status:

- CONVERGED: the relative cost decrease or the step fell below `tol`;
- MAX_ITER: `max_iter` iterations without converging;
- NO_IMPROVEMENT: `max_rejects` consecutive rejected steps (a local minimum or a bad model);
- NON_FINITE: the residual or Jacobian was NaN or infinite at the start or during the solve;
  that element stops iterating and keeps its last finite x (a non-finite x0's entries are
  zeroed): the output is never NaN, the status says what happened;
- HELD (the estimator's, not the solver's): nothing to estimate from, the last estimate held.

Jacobians are the caller's (`jac`, [B, M, P]) or come from forward-mode automatic
differentiation (`torch.func.jacfwd`). `check_jacobian` compares them with central finite
differences at x0 and reports the worst relative error. `log=True` records every iteration.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import torch

from estimation.errors import EstimationError

Residual = Callable[[torch.Tensor], torch.Tensor]
Jacobian = Callable[[torch.Tensor], torch.Tensor]


class Status(IntEnum):
    RUNNING = 0
    CONVERGED = 1
    MAX_ITER = 2
    NO_IMPROVEMENT = 3
    NON_FINITE = 4
    HELD = 5
    """Not solved: no fingertip in contact, the estimate holds its last value (set by the
    estimator, never by the LM)."""


@dataclass(frozen=True, kw_only=True)
class LMConfig:
    max_iter: int = 20
    tol: float = 1e-10  # relative cost decrease, and step norm relative to |x| + tol
    lambda0: float = 1e-3
    up: float = 10.0
    down: float = 10.0
    lambda_max: float = 1e10
    max_rejects: int = 8
    loss: str = "squared"  # squared | huber | cauchy
    loss_scale: float = 1.0  # in whitened units (sigmas)

    def __post_init__(self) -> None:
        if self.loss not in ("squared", "huber", "cauchy"):
            raise EstimationError(f"loss = {self.loss!r}: expected squared, huber or cauchy")
        if not self.loss_scale > 0:
            raise EstimationError(f"loss_scale = {self.loss_scale!r} must be > 0")


@dataclass
class LMResult:
    x: torch.Tensor  # [B, P]
    cost: torch.Tensor  # [B]
    status: torch.Tensor  # [B] int64, `Status` values
    iterations: torch.Tensor  # [B]
    damping: torch.Tensor  # [B] final lambda
    log: list[dict] = field(default_factory=list)
    jacobian_error: float | None = None


def robust_cost(
    r: torch.Tensor, loss: str, scale: float, robust: torch.Tensor | None = None
) -> torch.Tensor:
    """sum_i rho(r_i) / 2 over the last axis, [B]; rows outside `robust` [M] (bool) squared."""
    if robust is not None and loss != "squared":
        rho = torch.where(robust, 2.0 * robust_cost_terms(r, loss, scale), r * r)
        return 0.5 * rho.sum(-1)
    return robust_cost_terms(r, loss, scale).sum(-1)


def robust_cost_terms(r: torch.Tensor, loss: str, scale: float) -> torch.Tensor:
    """rho(r_i) / 2 per residual, [B, M]."""
    if loss == "squared":
        rho = r * r
    elif loss == "huber":
        a = r.abs()
        rho = torch.where(a <= scale, r * r, 2 * scale * a - scale * scale)
    else:  # cauchy
        rho = scale * scale * torch.log1p((r / scale) ** 2)
    return 0.5 * rho


def robust_weights(
    r: torch.Tensor, loss: str, scale: float, robust: torch.Tensor | None = None
) -> torch.Tensor:
    """IRLS weights rho'(r) / (2 r), [B, M] (1 for squared, and outside `robust` [M])."""
    if robust is not None and loss != "squared":
        return torch.where(robust, robust_weights(r, loss, scale), torch.ones_like(r))
    if loss == "squared":
        return torch.ones_like(r)
    if loss == "huber":
        a = r.abs()
        return torch.where(a <= scale, torch.ones_like(r), scale / a.clamp_min(1e-300))
    return 1.0 / (1.0 + (r / scale) ** 2)


def autodiff_jacobian(fun: Residual) -> Jacobian:
    """J(x) [B, M, P] of a row-wise residual (row b depends on x_b only) by forward-mode
    automatic differentiation: one Jacobian-vector product per parameter column."""

    def jac(x: torch.Tensor) -> torch.Tensor:
        cols = []
        for p in range(x.shape[1]):
            tangent = torch.zeros_like(x)
            tangent[:, p] = 1.0
            cols.append(torch.func.jvp(fun, (x,), (tangent,))[1])
        return torch.stack(cols, dim=-1)

    return jac


def finite_difference_jacobian(fun: Residual, x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Central differences, [B, M, P] (use float64)."""
    cols = []
    for p in range(x.shape[1]):
        dx = torch.zeros_like(x)
        dx[:, p] = eps * (1.0 + x[:, p].abs())
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * dx[:, p : p + 1]))
    return torch.stack(cols, dim=-1)


def jacobian_error(
    fun: Residual, jac: Jacobian, x: torch.Tensor, rows: torch.Tensor | None = None
) -> float:
    """Worst |J - J_fd| / (|J_fd| + 1e-6) at x, over the batch (or its `rows` mask)."""
    j = jac(x).to(torch.float64)
    j_fd = finite_difference_jacobian(fun, x.to(torch.float64))
    err = (j - j_fd).abs() / (j_fd.abs() + 1e-6)
    err = torch.nan_to_num(err, nan=float("inf"))
    return float(err[rows].max() if rows is not None else err.max())


def solve(
    fun: Residual,
    x0: torch.Tensor,
    jac: Jacobian | None = None,
    config: LMConfig | None = None,
    *,
    log: bool = False,
    check_jacobian: bool = False,
    robust: torch.Tensor | None = None,
) -> LMResult:
    """Minimize the robust cost of `fun` from x0 [B, P] for every element of the batch;
    `robust` [M] (bool): the rows that take the robust loss (None: all)."""
    c = LMConfig() if config is None else config
    jac = autodiff_jacobian(fun) if jac is None else jac
    x = x0.clone()
    b, p = x.shape
    eye = torch.eye(p, dtype=x.dtype, device=x.device)
    lam = torch.full((b,), c.lambda0, dtype=x.dtype, device=x.device)
    status = torch.zeros(b, dtype=torch.int64, device=x.device)
    iters = torch.zeros(b, dtype=torch.int64, device=x.device)
    rejects = torch.zeros(b, dtype=torch.int64, device=x.device)
    records: list[dict] = []
    ok0 = torch.isfinite(x0).all(-1)
    jac_err = None
    if check_jacobian and bool(ok0.any()):
        jac_err = jacobian_error(fun, jac, torch.nan_to_num(x0), ok0)

    x = torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
    r = fun(x)
    finite = torch.isfinite(r).all(-1) & torch.isfinite(x0).all(-1)
    status[~finite] = Status.NON_FINITE
    r = torch.where(finite[:, None], r, torch.zeros_like(r))
    cost = robust_cost(r, c.loss, c.loss_scale, robust)
    for it in range(c.max_iter):
        active = status == Status.RUNNING
        if not bool(active.any()):
            break
        j = jac(x)
        good = torch.isfinite(j).flatten(1).all(-1)
        bad = active & ~good
        status[bad] = Status.NON_FINITE
        active = active & good
        j = torch.where(active[:, None, None], j, torch.zeros_like(j))
        w = robust_weights(r, c.loss, c.loss_scale, robust)
        jtw = j.transpose(1, 2) * w[:, None, :]
        h = jtw @ j  # [B, P, P]
        g = (jtw @ r[..., None])[..., 0]  # [B, P]
        diag = torch.diagonal(h, dim1=1, dim2=2).clamp_min(1e-12)
        a = h + lam[:, None, None] * torch.diag_embed(diag) + 1e-15 * eye
        dx = -torch.linalg.solve(a, g[..., None])[..., 0]
        dx = torch.where(active[:, None], dx, torch.zeros_like(dx))
        x_new = x + dx
        r_new = fun(x_new)
        ok_new = torch.isfinite(r_new).all(-1)
        r_new = torch.where(ok_new[:, None], r_new, r)
        cost_new = torch.where(ok_new, robust_cost(r_new, c.loss, c.loss_scale, robust), cost)
        accept = active & ok_new & (cost_new < cost)
        iters += active.to(torch.int64)
        rel_decrease = (cost - cost_new) / cost.clamp_min(1e-300)
        small_step = dx.norm(dim=-1) <= c.tol * (x.norm(dim=-1) + c.tol)
        x = torch.where(accept[:, None], x_new, x)
        r = torch.where(accept[:, None], r_new, r)
        converged = active & ((accept & (rel_decrease < c.tol)) | small_step | (cost_new == 0))
        cost = torch.where(accept, cost_new, cost)
        lam = torch.where(
            accept, lam / c.down, torch.where(active, (lam * c.up).clamp_max(c.lambda_max), lam)
        )
        rejects = torch.where(accept, torch.zeros_like(rejects), rejects + active.to(torch.int64))
        status[converged] = Status.CONVERGED
        status[active & ~converged & (rejects >= c.max_rejects)] = Status.NO_IMPROVEMENT
        if log:
            records.append(
                {
                    "iteration": it,
                    "cost": cost.clone(),
                    "damping": lam.clone(),
                    "accepted": accept.clone(),
                }
            )
    status[status == Status.RUNNING] = Status.MAX_ITER
    return LMResult(
        x=x,
        cost=cost,
        status=status,
        iterations=iters,
        damping=lam,
        log=records,
        jacobian_error=jac_err,
    )
