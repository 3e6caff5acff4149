"""The tactile estimator: per step, from taxel forces, kinematic taxel frames and the wrist's
load, estimate the pen axis, the extrinsic contact (tip) position and force, and the in-hand
contacts, for B environments at once; incremental, warm-started from the previous step.

`Estimator(config, num_envs)`; `reset(ids, ...)` at each episode's start; `step(...)` every
policy step (optionally for a subset of environments). Formulations by name: `default`
(`estimation.default`, documented there) and `paper` (`estimation.paper`, as written).

When every fingertip has lost contact the estimate holds its last value and `held` says so. A
fingertip whose inputs are not finite counts as out of contact, and that environment's status
is NON_FINITE: NaN never reaches the estimate.
Shapes: B environments, F = 3 fingertips, T taxels; world frame, m, N.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numba
import numpy as np
import torch

from estimation import compiled, paper
from estimation import default as dflt
from estimation.errors import EstimationError
from estimation.lm import LMConfig, LMResult, Status
from estimation.measurements import ContactMeasurement, contact_measurement

FORMULATIONS = ("default", "paper")
BACKENDS = ("auto", "torch", "compiled")
PARALLEL_MIN_ENVS = 64  # fewer environments than this: one thread (a launch costs more)


@dataclass(frozen=True, kw_only=True)
class EstimatorConfig:
    formulation: str = "default"
    pen_radius: float = 0.004  # m (nominal: the estimator does not know a randomized pen)
    pen_mass: float = 0.012  # kg (paper formulation's f_g)
    contact_offset: float = 0.0001  # m: pressure centroid to pen surface (see estimator_source)
    plane_height: float = 0.0  # m: the writing surface z = h
    taxel_threshold: float = 0.01  # N
    contact_threshold: float = 0.05  # N
    window: int = 1  # steps solved jointly (default formulation); the state before is held
    motion_beta: float = 0.5
    """The default formulation's motion model: x^_t = x_t-1 + beta (x_t-1 - x_t-2) (1:
    constant velocity, 0: the zero-motion prior; 0.5, damped, is what the policy's jerky
    motion is best predicted by: see `estimation.default`)."""
    backend: str = "auto"
    """`torch` (the reference), `compiled` (`estimation.compiled`: the default formulation with
    a window of 1, float64, the same results to 1e-9, ~100x less overhead) or `auto` (compiled
    where it applies). Steps with `check_jacobian` always take the torch path."""
    threads: int = 1  # the compiled path's threads (numba), from PARALLEL_MIN_ENVS environments
    lm: LMConfig = field(
        default_factory=lambda: LMConfig(max_iter=4, loss="cauchy", loss_scale=3.0, tol=1e-8)
    )
    sigmas_default: dflt.DefaultSigmas = field(default_factory=dflt.DefaultSigmas)
    sigmas_paper: paper.PaperSigmas = field(default_factory=paper.PaperSigmas)

    def __post_init__(self) -> None:
        if self.formulation not in FORMULATIONS:
            raise EstimationError(
                f"formulation = {self.formulation!r}: expected one of {FORMULATIONS}"
            )
        if self.window < 1:
            raise EstimationError(f"window = {self.window} must be >= 1")
        if self.formulation == "paper" and self.window != 1:
            raise EstimationError("the paper formulation is solved one step at a time (window = 1)")
        if not 0.0 <= self.motion_beta <= 1.0:
            raise EstimationError(f"motion_beta = {self.motion_beta} must be in [0, 1]")
        if self.threads < 1:
            raise EstimationError(f"threads = {self.threads} must be >= 1")
        if self.backend not in BACKENDS:
            raise EstimationError(f"backend = {self.backend!r}: expected one of {BACKENDS}")
        if self.backend == "compiled" and not self.compiled_applies:
            raise EstimationError(
                "backend = 'compiled' runs the default formulation with window = 1 only "
                f"(got formulation {self.formulation!r}, window {self.window})"
            )

    @property
    def compiled_applies(self) -> bool:
        return self.formulation == "default" and self.window == 1


@dataclass(frozen=True)
class Estimate:
    """[B, ...] tensors: pen axis (unit, from the tip up), tip position (m) and normal force f_ext
    (N), in-hand contact positions [B, 3, 3] (m) and forces [B, 3, 3] (N, on the pen), the
    contact gates [B, 3], LM status and iterations [B], and `held` [B] (no contact: the
    previous estimate, unchanged)."""

    axis: torch.Tensor
    tip: torch.Tensor
    tip_force: torch.Tensor
    contact_pos: torch.Tensor
    contact_force: torch.Tensor
    in_contact: torch.Tensor
    status: torch.Tensor
    iterations: torch.Tensor
    held: torch.Tensor


class Estimator:
    def __init__(self, config: EstimatorConfig, num_envs: int, dtype: torch.dtype = torch.float64):
        self.config = config
        self.num_envs = num_envs
        self.dtype = dtype
        b, k = num_envs, config.window
        z = lambda *s: torch.zeros(*s, dtype=dtype)  # noqa: E731
        self.axis = z(b, 3)
        self.axis[:, 2] = 1.0
        self.tip = z(b, 3)
        self.tip_force = z(b)
        self.contact_pos = z(b, 3, 3)
        self.contact_force = z(b, 3, 3)
        self.first = torch.ones(b, dtype=torch.bool)
        self.axis_prior = self.axis.clone()
        self.sign = torch.ones(b, dtype=dtype)  # paper: orientation of the contact triangle
        # default formulation's window: per step inputs and solutions, oldest first
        self.win_a, self.win_n, self.win_b = z(b, k, 3, 3), z(b, k, 3, 3), z(b, k, 3, 3)
        self.win_g, self.win_first, self.win_moving = z(b, k, 3), z(b, k), z(b, k)
        self.win_x = z(b, k, dflt.STATE)
        self.x_before = z(b, dflt.STATE)
        self.x_before2 = z(b, dflt.STATE)  # the motion model's second state back
        self.age = torch.zeros(b, dtype=torch.int64)  # steps since the episode's start
        self.paper_x = z(b, paper.STATE)
        self._last_result: LMResult | None = None
        self._last_lm: tuple | None = None  # the compiled path's LM outputs (numpy)
        self.compiled = (
            config.backend != "torch" and config.compiled_applies and dtype == torch.float64
        )
        if config.backend == "compiled" and not self.compiled:
            raise EstimationError("backend = 'compiled' needs dtype float64")
        if self.compiled:  # numpy views of the state (shared memory, updated in place)
            names = ("contact_pos", "contact_force", "tip_force", "first", "axis_prior",
                     "x_before", "win_x", "win_a", "win_n", "win_b", "win_g", "win_first",
                     "axis", "tip", "x_before2", "age")  # fmt: skip
            self._sigmas = compiled.sigma_vector(config.sigmas_default)
            lm = config.lm
            # the kernel's state and constant arguments, gathered once (the config is frozen;
            # the state tensors are only ever updated in place, so these numpy views of them
            # stay theirs): at B = 1 building them per step was a tenth of the step
            self._kernel_state = tuple(getattr(self, name).numpy() for name in names)
            self._kernel_constants = (
                self._sigmas, config.pen_radius, config.contact_offset, config.plane_height,
                config.pen_mass, paper.GRAVITY, config.motion_beta, compiled.LOSSES[lm.loss],
                lm.loss_scale, lm.max_iter, lm.tol, lm.lambda0, lm.up, lm.down, lm.lambda_max,
                lm.max_rejects,
            )  # fmt: skip
            self._all_ids = np.arange(b, dtype=np.int64)

    @property
    def last_result(self) -> LMResult | None:
        """The last step's LM result (`LMResult`: x, cost, status, iterations, damping [n])."""
        if self._last_result is None and self._last_lm is not None:
            x, cost, status, iterations, damping = self._last_lm
            t = torch.from_numpy
            self._last_result = LMResult(
                x=t(x), cost=t(cost), status=t(status), iterations=iterations, damping=t(damping)
            )
        return self._last_result

    @last_result.setter
    def last_result(self, result: LMResult | None) -> None:
        self._last_result, self._last_lm = result, None

    def reset(
        self,
        ids: torch.Tensor,
        axis_prior: torch.Tensor,
        tip_prior: torch.Tensor,
        tip_force: torch.Tensor | float = 0.0,
    ) -> None:
        """Start episodes `ids` from the known initial pose: axis [n, 3], tip [n, 3] (m)."""
        ids = torch.as_tensor(ids, dtype=torch.long)
        axis_prior = axis_prior.to(self.dtype)
        axis_prior = axis_prior / axis_prior.norm(dim=-1, keepdim=True)
        self.axis[ids] = axis_prior
        self.axis_prior[ids] = axis_prior
        self.tip[ids] = tip_prior.to(self.dtype)
        self.tip_force[ids] = torch.as_tensor(tip_force, dtype=self.dtype)
        self.contact_pos[ids] = 0.0
        self.contact_force[ids] = 0.0
        self.first[ids] = True
        x = torch.cat([axis_prior, tip_prior.to(self.dtype)[:, :2]], dim=1)
        self.x_before[ids] = x
        self.x_before2[ids] = x
        self.age[ids] = 0
        self.win_x[ids] = x[:, None, :]
        self.win_g[ids] = 0.0
        self.win_first[ids] = 0.0
        self.win_moving[ids] = 0.0

    def step(
        self,
        taxel_force: torch.Tensor,
        taxel_pos: torch.Tensor,
        taxel_normal: torch.Tensor,
        ext_force_measured: torch.Tensor | None = None,
        ids: torch.Tensor | None = None,
        *,
        check_jacobian: bool = False,
    ) -> Estimate:
        """One step for environments `ids` (default all): taxel forces [n, 3, T] (N), their
        world positions and outward normals [n, 3, T, 3] (from kinematics), and for the default
        formulation the wrist-load force measurement [n] (N; None: the paper's balance)."""
        c = self.config
        if self.compiled and not check_jacobian:
            return self._step_compiled_taxels(taxel_force, taxel_pos, taxel_normal,
                                              ext_force_measured, ids)  # fmt: skip
        ids = torch.arange(self.num_envs) if ids is None else torch.as_tensor(ids, dtype=torch.long)
        cast = lambda t: t.to(self.dtype)  # noqa: E731
        taxel_force, taxel_pos, taxel_normal = map(cast, (taxel_force, taxel_pos, taxel_normal))
        # a fingertip with any non-finite input reads as no contact; the step is flagged
        bad = ~(
            torch.isfinite(taxel_force).all(-1)
            & torch.isfinite(taxel_pos).flatten(2).all(-1)
            & torch.isfinite(taxel_normal).flatten(2).all(-1)
        )
        if bool(bad.any()):
            taxel_force = torch.where(bad[..., None], 0.0, torch.nan_to_num(taxel_force))
            taxel_pos = torch.nan_to_num(taxel_pos)
            taxel_normal = torch.nan_to_num(taxel_normal)
        if ext_force_measured is not None:
            ext_force_measured = cast(ext_force_measured)
            bad_force = ~torch.isfinite(ext_force_measured)
            ext_force_measured = torch.where(bad_force, self.tip_force[ids], ext_force_measured)
            bad = bad | bad_force[:, None]
        meas = contact_measurement(
            taxel_force, taxel_pos, taxel_normal, c.taxel_threshold, c.contact_threshold
        )
        return self.step_contacts(
            meas, ext_force_measured, ids, bad=bad, check_jacobian=check_jacobian
        )

    def step_contacts(
        self,
        meas: ContactMeasurement,
        ext_force_measured: torch.Tensor | None = None,
        ids: torch.Tensor | None = None,
        *,
        bad: torch.Tensor | None = None,
        check_jacobian: bool = False,
    ) -> Estimate:
        """`step` from per-fingertip contact measurements already reduced from the taxels
        (e.g. in each fingertip's frame, then moved to the world by kinematics: the reduction
        is linear in the taxel frames). `bad` [n, 3]: fingertips whose inputs were not finite."""
        c = self.config
        if self.compiled and not check_jacobian:
            return self._step_compiled(meas, ext_force_measured, ids, bad)
        ids = torch.arange(self.num_envs) if ids is None else torch.as_tensor(ids, dtype=torch.long)
        if bad is None:
            bad = ~(torch.isfinite(meas.position).all(-1) & torch.isfinite(meas.force).all(-1))
            if bool(bad.any()):
                keep = ~bad[..., None]
                zero = torch.zeros_like(meas.position)
                meas = ContactMeasurement(
                    meas.in_contact & ~bad,
                    torch.where(keep, meas.position, zero),
                    torch.where(keep, meas.force, zero),
                    torch.where(keep, torch.nan_to_num(meas.direction), zero),
                    None
                    if meas.axis_binormal is None
                    else torch.where(keep, torch.nan_to_num(meas.axis_binormal), zero),
                )
            if ext_force_measured is not None:
                ext_force_measured = ext_force_measured.to(self.dtype)
                bad_force = ~torch.isfinite(ext_force_measured)
                ext_force_measured = torch.where(bad_force, self.tip_force[ids], ext_force_measured)
                bad = bad | bad_force[:, None]
        g = meas.in_contact
        first = self.first[ids]
        # a first step initializes the in-hand contacts from the measurement (x_0)
        prev_pos = torch.where(
            first[:, None, None] & g[..., None], meas.position, self.contact_pos[ids]
        )
        prev_force = torch.where(
            first[:, None, None] & g[..., None], meas.force, self.contact_force[ids]
        )
        if c.formulation == "default":
            out = self._step_default(
                ids, meas, g, first, prev_pos, prev_force, ext_force_measured, check_jacobian
            )
        else:
            out = self._step_paper(ids, meas, g, first, prev_pos, prev_force, check_jacobian)
        self.first[ids] = False
        if bool(bad.any()):
            status = torch.where(
                bad.any(-1), torch.full_like(out.status, Status.NON_FINITE), out.status
            )
            out = dataclasses.replace(out, status=status)
        return out

    # --- the compiled path (estimation.compiled) ---------------------------------------------

    def _ids(self, ids) -> np.ndarray:
        if ids is None:
            return self._all_ids
        return np.ascontiguousarray(np.asarray(ids), dtype=np.int64)

    def _threads(self, n: int) -> int:
        """Threads for n environments (1 below PARALLEL_MIN_ENVS); sets numba's count."""
        if n < PARALLEL_MIN_ENVS or self.config.threads <= 1:
            return 1
        threads = min(self.config.threads, numba.config.NUMBA_NUM_THREADS)
        if threads <= 1:
            return 1
        numba.set_num_threads(threads)
        return threads

    def _step_compiled_taxels(self, taxel_force, taxel_pos, taxel_normal, f_meas, ids):
        c = self.config
        arrays = [_as_f64(t) for t in (taxel_force, taxel_pos, taxel_normal)]
        n = arrays[0].shape[0]
        in_contact = np.empty((n, 3), dtype=np.bool_)
        bad = np.empty((n, 3), dtype=np.bool_)
        position, force, direction = (np.empty((n, 3, 3)) for _ in range(3))
        outputs = (in_contact, position, force, direction, bad)
        threads = self._threads(n)
        if threads > 1:
            compiled.measure_parallel(threads, *arrays, c.taxel_threshold, c.contact_threshold,
                                      *outputs)  # fmt: skip
        else:
            compiled.measure(*arrays, c.taxel_threshold, c.contact_threshold, *outputs)
        binormal = np.zeros_like(direction)  # world-frame taxels: no footprint fit here
        return self._run_compiled(self._ids(ids), in_contact, position, force, direction,
                                  binormal, bad, f_meas)  # fmt: skip

    def _step_compiled(self, meas: ContactMeasurement, f_meas, ids, bad) -> Estimate:
        ids_np = self._ids(ids)
        n = len(ids_np)
        bad_np = np.zeros((n, 3), dtype=np.bool_) if bad is None else _as_bool(bad)
        direction = _as_f64(meas.direction)
        binormal = (np.zeros_like(direction) if meas.axis_binormal is None
                    else _as_f64(meas.axis_binormal))  # fmt: skip
        return self._run_compiled(ids_np, _as_bool(meas.in_contact), _as_f64(meas.position),
                                  _as_f64(meas.force), direction, binormal, bad_np,
                                  f_meas)  # fmt: skip

    def _run_compiled(self, ids, in_contact, position, force, direction, binormal, bad, f_meas):
        n = len(ids)
        has_f = f_meas is not None
        f_np = _as_f64(f_meas).reshape(n) if has_f else np.zeros(n)
        out_axis, out_tip, out_x = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 5))
        out_force, out_cost, out_lam = np.empty(n), np.empty(n), np.empty(n)
        out_pos, out_fint = np.empty((n, 3, 3)), np.empty((n, 3, 3))
        out_gate = np.empty((n, 3), dtype=np.bool_)
        out_held = np.empty(n, dtype=np.bool_)
        out_status, out_iters, out_lm_status = (np.empty(n, dtype=np.int64) for _ in range(3))
        args = (
            ids, in_contact, position, force, direction, binormal, bad, f_np, has_f,
            *self._kernel_state, *self._kernel_constants,
            out_axis, out_tip, out_force, out_pos, out_fint, out_gate, out_status, out_iters,
            out_held, out_x, out_cost, out_lam, out_lm_status,
        )  # fmt: skip
        threads = self._threads(n)
        if threads > 1:
            compiled.default_step_parallel(threads, *args)
        else:
            compiled.default_step(*args)
        t = torch.from_numpy
        iterations = t(out_iters)
        # the LM's own result becomes tensors only if asked for (`last_result`): at B = 1 the
        # conversions are a tenth of the step
        self._last_lm = (out_x, out_cost, out_lm_status, iterations, out_lam)
        self._last_result = None
        return Estimate(
            axis=t(out_axis),
            tip=t(out_tip),
            tip_force=t(out_force),
            contact_pos=t(out_pos),
            contact_force=t(out_fint),
            in_contact=t(out_gate),
            status=t(out_status),
            iterations=iterations,
            held=t(out_held),
        )

    # --- the torch path ----------------------------------------------------------------------

    def _step_default(self, ids, meas, g, first, prev_pos, prev_force, f_meas, check):
        c, s = self.config, self.config.sigmas_default
        gf = g.to(self.dtype)
        x_int = dflt.blend(meas.position, prev_pos, g, s.int_position, s.int_consistency)
        f_int = dflt.blend(meas.force, prev_force, g, s.int_force, s.int_force_consistency)
        # the contact line's point: the measured centroid itself (its depth is free)
        p = torch.where(g[..., None], meas.position, torch.zeros_like(meas.position))
        # roll the window: the oldest step's solution becomes the held state before it
        win_x = self.win_x[ids]
        x_before = win_x[:, 0] if c.window > 1 else self.x_before[ids]
        x_before2 = self.x_before[ids] if c.window > 1 else self.x_before2[ids]
        shift = lambda t, new: torch.cat([t[:, 1:], new[:, None]], dim=1)  # noqa: E731
        win_a = shift(self.win_a[ids], p)
        win_n = shift(self.win_n[ids], meas.direction)
        binormal = _binormal(meas)
        win_b = shift(self.win_b[ids], torch.where(g[..., None], binormal, 0.0))
        win_g = shift(self.win_g[ids], gf)
        win_first = shift(self.win_first[ids], first.to(self.dtype))
        age = self.age[ids]
        win_moving = shift(self.win_moving[ids], (age >= 2).to(self.dtype))
        win_x = shift(win_x, win_x[:, -1])  # warm start: the previous step's solution
        u_prior = self.axis_prior[ids]
        steps = [
            dflt.GeometryStep(
                win_a[:, i], win_n[:, i], win_g[:, i], c.plane_height, win_first[:, i], u_prior,
                win_moving[:, i], c.motion_beta, win_b[:, i],
            )
            for i in range(c.window)
        ]  # fmt: skip
        result = dflt.solve_window(win_x.flatten(1), x_before, x_before2, steps, s, c.lm, check)
        held = ~g.any(-1)
        x = result.x.reshape(-1, c.window, dflt.STATE)
        x = torch.where(held[:, None, None], win_x, x)  # nothing to estimate from: hold
        self.win_a[ids], self.win_n[ids], self.win_g[ids] = win_a, win_n, win_g
        self.win_b[ids] = win_b
        self.win_first[ids], self.win_moving[ids], self.win_x[ids] = win_first, win_moving, x
        if c.window > 1:  # the state before this window: two before the next one
            self.x_before[ids] = x_before
        else:
            self.x_before2[ids], self.x_before[ids] = x_before, x[:, -1]
        self.age[ids] = age + 1
        u = x[:, -1, :3] / x[:, -1, :3].norm(dim=-1, keepdim=True).clamp_min(1e-12)
        tip = torch.cat([x[:, -1, 3:5], torch.full_like(u[:, :1], c.plane_height)], dim=1)
        if f_meas is None:  # no wrist load: the paper's balance, what the taxels can see
            f_meas = c.pen_mass * paper.GRAVITY - f_int[..., 2].sum(-1)
        f_prev = torch.where(first, f_meas.to(self.dtype), self.tip_force[ids])
        f_ext = dflt.blend(
            f_meas.to(self.dtype),
            f_prev,
            torch.ones_like(held),
            s.wrist_load_balance,
            s.ext_force_consistency,
        )
        return self._store(ids, u, tip, f_ext, x_int, f_int, g, result, held)

    def _step_paper(self, ids, meas, g, first, prev_pos, prev_force, check):
        c, s = self.config, self.config.sigmas_paper
        down = -self.axis_prior[ids]  # the paper's p points from the grasp to the tip
        # orient the contact triangle once per episode (the paper's sign depends on order)
        d2 = meas.position[:, 1] - meas.position[:, 0]
        d3 = meas.position[:, 2] - meas.position[:, 0]
        cross_dir = (torch.linalg.cross(d2, d3) * down).sum(-1)
        sign = torch.where(
            first & g.all(-1), torch.where(cross_dir < 0, -1.0, 1.0).to(self.dtype), self.sign[ids]
        )
        self.sign[ids] = sign
        x_prev = self.paper_x[ids].clone()
        b = len(ids)
        prev_p = torch.where(first[:, None], down, x_prev[:, 0:3])
        x_prev = torch.cat(
            [
                prev_p,
                prev_pos.reshape(b, 9),
                prev_force.reshape(b, 9),
                torch.where(first[:, None], self.tip[ids], x_prev[:, 21:24]),
                torch.where(first, self.tip_force[ids], x_prev[:, 24])[:, None],
            ],
            1,
        )
        step = paper.PaperStep(
            meas.position, meas.force, g.to(self.dtype), down, c.plane_height, c.pen_mass, sign=sign
        )
        result = paper.solve_step(x_prev, x_prev, step, s, c.lm, check)
        held = ~g.any(-1)
        x = torch.where(held[:, None], x_prev, result.x)
        self.paper_x[ids] = x
        p, xi, fi, xe, fe = paper.unpack(x)
        u = -p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return self._store(ids, u, xe, fe, xi, fi, g, result, held)

    def _store(self, ids, u, tip, f_ext, x_int, f_int, g, result, held) -> Estimate:
        self.axis[ids], self.tip[ids], self.tip_force[ids] = u, tip, f_ext
        self.contact_pos[ids], self.contact_force[ids] = x_int, f_int
        self.last_result = result
        status = torch.where(held, torch.full_like(result.status, Status.HELD), result.status)
        return Estimate(
            axis=u,
            tip=tip,
            tip_force=f_ext,
            contact_pos=x_int,
            contact_force=f_int,
            in_contact=g,
            status=status,
            iterations=result.iterations,
            held=held,
        )


def _binormal(meas: ContactMeasurement) -> torch.Tensor:
    """The measurement's footprint axis binormals [n, 3, 3], zeros where none (the
    direction's dtype)."""
    if meas.axis_binormal is None:
        return torch.zeros_like(meas.direction)
    return torch.nan_to_num(meas.axis_binormal.to(meas.direction.dtype))


def _as_f64(t) -> np.ndarray:
    return _as_array(t, np.float64)


def _as_bool(t) -> np.ndarray:
    return _as_array(t, np.bool_)


def _as_array(t, dtype) -> np.ndarray:
    """A C-contiguous numpy array of `dtype` for a tensor or array: the tensor's own memory
    when it already is one (no copy; `detach` only for a tensor that requires grad)."""
    if isinstance(t, torch.Tensor):
        a = t.detach().numpy() if t.requires_grad else t.numpy()
    else:
        a = np.asarray(t)
    if a.dtype == dtype and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, dtype=dtype)
