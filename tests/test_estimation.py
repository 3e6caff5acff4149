"""The batched LM solver, the factors' Jacobians, and the estimator on synthetic pen data."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from estimation import default as dflt
from estimation import paper, synthetic
from estimation.estimator import PARALLEL_MIN_ENVS, Estimator, EstimatorConfig
from estimation.lm import LMConfig, Status, jacobian_error, robust_weights, solve
from estimation.measurements import contact_measurement

D = torch.float64


def rosenbrock(x: torch.Tensor) -> torch.Tensor:
    return torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], -1)


def test_lm_reaches_known_minima_with_statuses_and_log():
    x0 = torch.tensor([[-1.2, 1.0], [0.5, 0.5], [2.0, -1.0]], dtype=D)
    r = solve(rosenbrock, x0, config=LMConfig(max_iter=200), log=True, check_jacobian=True)
    assert (r.x - 1.0).abs().max() < 1e-6
    assert r.status.tolist() == [Status.CONVERGED] * 3
    assert r.jacobian_error < 1e-6  # autodiff Jacobian against finite differences
    assert len(r.log) == int(r.iterations.max()) and "damping" in r.log[0]
    # too few iterations: MAX_ITER, per element
    short = solve(rosenbrock, x0, config=LMConfig(max_iter=3))
    assert (short.status == Status.MAX_ITER).all()


def test_a_batch_equals_a_loop_of_single_solves():
    x0 = torch.tensor([[-1.2, 1.0], [0.5, 0.5], [2.0, -1.0], [0.0, 3.0]], dtype=D)
    batch = solve(rosenbrock, x0, config=LMConfig(max_iter=50))
    for i in range(4):
        single = solve(rosenbrock, x0[i : i + 1], config=LMConfig(max_iter=50))
        assert torch.equal(single.x[0], batch.x[i])
        assert single.status[0] == batch.status[i]


def test_non_finite_input_gives_the_status_not_nan():
    x0 = torch.tensor([[0.5, 0.5], [math.nan, 0.0], [math.inf, 1.0]], dtype=D)
    r = solve(rosenbrock, x0)
    assert r.status.tolist()[1:] == [Status.NON_FINITE, Status.NON_FINITE]
    assert r.status[0] == Status.CONVERGED
    assert torch.isfinite(r.x).all()


def test_a_wrong_jacobian_is_caught():
    wrong = lambda x: 2.0 * torch.func.vmap(torch.func.jacfwd(lambda v: rosenbrock(v[None])[0]))(x)  # noqa: E731
    assert jacobian_error(rosenbrock, wrong, torch.tensor([[0.3, 0.2]], dtype=D)) > 0.5


def test_robust_losses_down_weight_outliers():
    r = torch.tensor([[0.5, 3.0, 30.0]], dtype=D)
    assert torch.equal(robust_weights(r, "squared", 1.0), torch.ones_like(r))
    h = robust_weights(r, "huber", 1.0)
    assert h[0, 0] == 1.0 and h[0, 2] == pytest.approx(1 / 30)
    c = robust_weights(r, "cauchy", 1.0)
    assert c[0, 2] < 0.002 < c[0, 1] < c[0, 0] < 1.0


# --- the factors --------------------------------------------------------------------------


def _geometry(b: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, 5, generator=g, dtype=D)
    x_prev = torch.randn(b, 5, generator=g, dtype=D)
    x_prev2 = torch.randn(b, 5, generator=g, dtype=D)
    step = dflt.GeometryStep(
        p=0.01 * torch.randn(b, 3, 3, generator=g, dtype=D),
        n=torch.randn(b, 3, 3, generator=g, dtype=D),
        g=torch.tensor([[1.0, 0.0, 1.0]] * b, dtype=D),
        h=0.001,
        first=torch.tensor([1.0, 0.0] * (b // 2), dtype=D),
        u_prior=torch.randn(b, 3, generator=g, dtype=D),
        moving=torch.tensor([0.0, 1.0, 1.0, 1.0][:b], dtype=D),
        beta=0.8,
        b=0.7 * torch.randn(b, 3, 3, generator=g, dtype=D),  # the footprint axes' binormals
    )
    return x, x_prev, x_prev2, step


def test_default_factor_jacobians_match_finite_differences():
    x, x_prev, x_prev2, step = _geometry()
    s = dflt.DefaultSigmas()
    args = [x, x_prev, x_prev2]
    for k in range(3):  # d / d x, d x_prev, d x_prev2

        def fun(z, k=k):
            return dflt.geometry_residual(*(args[:k] + [z] + args[k + 1 :]), step, s)

        def jac(z, k=k):
            return dflt.geometry_jacobian(*(args[:k] + [z] + args[k + 1 :]), step, s)[k]

        assert jacobian_error(fun, jac, args[k]) < 1e-6


def test_paper_factor_jacobians_match_finite_differences():
    g = torch.Generator().manual_seed(1)
    b = 4
    x = 0.05 * torch.randn(b, paper.STATE, generator=g, dtype=D)
    x_prev = 0.05 * torch.randn(b, paper.STATE, generator=g, dtype=D)
    step = paper.PaperStep(
        0.01 * torch.randn(b, 3, 3, generator=g, dtype=D),
        torch.randn(b, 3, 3, generator=g, dtype=D),
        torch.tensor([[1.0, 1.0, 0.0]] * b, dtype=D),
        torch.tensor([[0.0, 0.0, -1.0]] * b, dtype=D),
        0.0,
        0.012,
        sign=torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=D),
    )
    s = paper.PaperSigmas()
    fun = lambda z: paper.residual(z, x_prev, step, s)  # noqa: E731
    assert jacobian_error(fun, lambda z: paper.jacobian(z, step, s), x) < 1e-6


# --- the estimator on a synthetic pen -------------------------------------------------------

RADIUS = synthetic.RADIUS
synthetic_pen = synthetic.synthetic_pen


def _estimator(formulation="default", b=2, window=1, **kw):
    sig = dflt.DefaultSigmas(axis_prior=1e3)  # the prior off: noiseless data decide
    cfg = EstimatorConfig(
        formulation=formulation,
        pen_radius=RADIUS,
        contact_offset=0.0,
        window=window,
        sigmas_default=sig,
        lm=LMConfig(max_iter=50, loss="squared", tol=1e-14),
        **kw,
    )
    est = Estimator(cfg, b)
    est.reset(
        torch.arange(b), torch.tensor([[0.0, 0.0, 1.0]] * b, dtype=D), torch.zeros(b, 3, dtype=D)
    )
    return est


@pytest.mark.parametrize("window", [1, 3])
def test_default_recovers_a_tilted_pen_from_noiseless_contacts(window):
    axis = torch.tensor([[0.10, -0.05, 1.0], [-0.2, 0.1, 1.0]], dtype=D)
    tip = torch.tensor([[0.002, -0.001], [-0.003, 0.004]], dtype=D)
    est = _estimator(window=window)
    for _ in range(4):
        out = est.step(*synthetic_pen(axis, tip), torch.tensor([0.5, 0.4], dtype=D))
    u = axis / axis.norm(dim=-1, keepdim=True)
    assert (out.axis - u).abs().max() < 1e-6
    assert (out.tip[:, :2] - tip).abs().max() < 1e-6
    assert out.status.tolist() == [Status.CONVERGED] * 2
    assert out.tip_force.tolist() == pytest.approx([0.5, 0.4])


def test_contact_loss_is_gated_and_total_loss_holds_the_estimate():
    axis = torch.tensor([[0.1, 0.0, 1.0], [0.0, 0.1, 1.0]], dtype=D)
    tip = torch.zeros(2, 2, dtype=D)
    est = _estimator()
    force, pos, normal = synthetic_pen(axis, tip)
    before = est.step(force, pos, normal, torch.full((2,), 0.5, dtype=D))
    lost = force.clone()
    lost[0, 1] = 0.0  # env 0: one finger loses contact
    lost[1] = 0.0  # env 1: every finger does
    after = est.step(lost, pos, normal, torch.full((2,), 0.5, dtype=D))
    for t in (after.axis, after.tip, after.contact_pos, after.contact_force):
        assert torch.isfinite(t).all()  # no 0/0
    assert after.in_contact[0].tolist() == [True, False, True]
    assert torch.equal(after.contact_pos[0, 1], before.contact_pos[0, 1])  # held
    assert (after.axis[0] - before.axis[0]).abs().max() < 1e-6  # two contacts still suffice
    assert after.held.tolist() == [False, True]
    assert after.status[1] == Status.HELD and after.status[0] != Status.HELD
    assert torch.equal(after.axis[1], before.axis[1]) and torch.equal(after.tip[1], before.tip[1])


def test_non_finite_taxels_flag_the_step_and_never_reach_the_estimate():
    axis = torch.tensor([[0.1, 0.0, 1.0]], dtype=D)
    est = _estimator(b=1)
    force, pos, normal = synthetic_pen(axis, torch.zeros(1, 2, dtype=D))
    est.step(force, pos, normal, torch.tensor([0.5], dtype=D))
    force[0, 2, 0] = math.nan
    out = est.step(force, pos, normal, torch.tensor([0.5], dtype=D))
    assert out.status.tolist() == [Status.NON_FINITE]
    assert torch.isfinite(out.axis).all() and torch.isfinite(out.tip_force).all()


def test_estimator_batch_equals_single_environments():
    axis = torch.tensor([[0.1, 0.0, 1.0], [0.0, -0.1, 1.0], [0.05, 0.05, 1.0]], dtype=D)
    tip = torch.tensor([[0.001, 0.0], [0.0, 0.002], [-0.001, -0.001]], dtype=D)
    force, pos, normal = synthetic_pen(axis, tip)
    f_ext = torch.tensor([0.5, 0.6, 0.4], dtype=D)
    for formulation in ("default", "paper"):
        batch = _estimator(formulation, b=3).step(force, pos, normal, f_ext)
        for i in range(3):
            one = _estimator(formulation, b=1).step(
                force[i : i + 1], pos[i : i + 1], normal[i : i + 1], f_ext[i : i + 1]
            )
            torch.testing.assert_close(one.axis[0], batch.axis[i], rtol=0, atol=1e-12)
            torch.testing.assert_close(one.tip[0], batch.tip[i], rtol=0, atol=1e-12)


def test_the_paper_formulation_runs_as_written_and_shows_its_known_bias():
    # staggered contacts: the triangle's normal is not the pen axis (DESIGN.md problem 1)
    axis = torch.tensor([[0.0, 0.0, 1.0]], dtype=D)
    est = _estimator("paper", b=1)
    force, pos, normal = synthetic_pen(
        axis, torch.zeros(1, 2, dtype=D), heights=(0.055, 0.060, 0.068)
    )
    out = est.step(force, pos, normal)
    tilt = math.degrees(math.acos(min(1.0, out.axis[0, 2].item())))
    assert torch.isfinite(out.axis).all()
    assert tilt > 5.0  # tens of degrees of triangle tilt, pulled part-way by the prior
    assert torch.isfinite(out.tip_force).all()


# --- the compiled backend against the torch reference ---------------------------------------


def _sequence(b: int, steps: int):
    """A tilting pen with noise, contact losses, a taxel spike, NaN and inf inputs, a bad
    force measurement and steps for a subset of environments: (ids, force, pos, normal, f)."""
    gen = torch.Generator().manual_seed(3)
    phase = torch.rand(b, generator=gen, dtype=D) * 6.28
    for k in range(steps):
        ang = 0.05 * math.sin(0.1 * k)
        axis = torch.stack(
            [ang * torch.cos(phase), ang * torch.sin(phase), torch.ones(b, dtype=D)], -1
        )
        force, pos, normal = synthetic_pen(axis, 0.001 * torch.ones(b, 2, dtype=D))
        force = force + 0.01 * torch.randn(force.shape, generator=gen, dtype=D)
        f = torch.full((b,), 0.5, dtype=D) + 0.02 * torch.randn(b, generator=gen, dtype=D)
        if 4 <= k < 8:
            force[:2, 1] = 0.0  # one finger off
        if k in (10, 11):
            force[3] = 0.0  # every finger off: the estimate holds
        if k == 12:
            force[4, 0, 0] += 30.0  # a spike (the robust loss)
        if k == 13:
            force[5, 0, 1] = math.nan
            pos[6, 2, 0, 1] = math.inf
            f[7] = math.nan
        ids = torch.arange(b) if k % 5 else torch.tensor([0, 2, 5])
        yield ids, force[ids], pos[ids], normal[ids], f[ids]


@pytest.mark.parametrize("loss", ["cauchy", "huber", "squared"])
@pytest.mark.parametrize("with_force", [True, False])
def test_the_compiled_backend_equals_the_torch_reference(loss, with_force):
    b = PARALLEL_MIN_ENVS + 6  # two threads split the full steps
    lm = LMConfig(max_iter=4, loss=loss, loss_scale=3.0, tol=1e-8)
    beta = {"cauchy": 1.0, "huber": 0.7, "squared": 0.0}[loss]  # the motion model's gain
    est = {}
    for backend, threads in (("torch", 1), ("compiled", 1), ("compiled", 2)):
        cfg = EstimatorConfig(backend=backend, threads=threads, lm=lm, motion_beta=beta)
        e = Estimator(cfg, b)
        e.reset(torch.arange(b), torch.tensor([[0.0, 0.0, 1.0]] * b, dtype=D), torch.zeros(b, 3))
        assert e.compiled == (backend == "compiled")
        est[(backend, threads)] = e
    statuses = set()
    for ids, force, pos, normal, f in _sequence(b, 20):
        outs = [e.step(force, pos, normal, f if with_force else None, ids) for e in est.values()]
        ref = outs[0]
        statuses |= set(ref.status.tolist())
        for out in outs[1:]:
            for name in ("axis", "tip", "tip_force", "contact_pos", "contact_force"):
                torch.testing.assert_close(
                    getattr(out, name), getattr(ref, name), rtol=0, atol=1e-9, msg=name
                )
            for name in ("in_contact", "status", "iterations", "held"):
                assert torch.equal(getattr(out, name), getattr(ref, name)), name
    assert {Status.NON_FINITE, Status.HELD} <= statuses  # the edge cases happened


def test_the_compiled_backend_equals_the_torch_reference_with_footprint_axes():
    """`step_contacts` with the footprint model's axis binormals (the default formulation's
    `footprint_axis` factor): both backends agree to 1e-9, NaN binormals read as none, and
    the factor moves the estimate."""
    b = PARALLEL_MIN_ENVS + 6
    gen = torch.Generator().manual_seed(5)
    lm = LMConfig(max_iter=4, loss="cauchy", loss_scale=3.0, tol=1e-8)
    est = {}
    for backend, threads in (("torch", 1), ("compiled", 1), ("compiled", 2), ("none", 1)):
        cfg = EstimatorConfig(backend="torch" if backend == "none" else backend, threads=threads,
                              lm=lm)  # fmt: skip
        e = Estimator(cfg, b)
        e.reset(torch.arange(b), torch.tensor([[0.0, 0.0, 1.0]] * b, dtype=D), torch.zeros(b, 3))
        est[(backend, threads)] = e
    moved = 0.0
    for k, (ids, force, pos, normal, f) in enumerate(_sequence(b, 16)):
        meas = contact_measurement(force, pos, normal, 0.01, 0.05)
        phase = torch.rand(len(ids), 1, generator=gen, dtype=D)
        axis = torch.cat([0.05 * torch.cos(6.28 * phase), 0.05 * torch.sin(6.28 * phase),
                          torch.ones_like(phase)], 1)  # fmt: skip
        axis = axis / axis.norm(dim=-1, keepdim=True)
        binormal = torch.linalg.cross(meas.direction, axis[:, None, :].expand_as(meas.direction))
        binormal = binormal * torch.rand(len(ids), 3, 1, generator=gen, dtype=D)  # weights
        if k == 3:
            binormal[1, 0, 2] = math.nan
        with_axes = dataclasses.replace(meas, axis_binormal=binormal)
        outs = {key: e.step_contacts(meas if key[0] == "none" else with_axes, f, ids)
                for key, e in est.items()}  # fmt: skip
        ref = outs[("torch", 1)]
        for key in (("compiled", 1), ("compiled", 2)):
            for name in ("axis", "tip", "tip_force", "contact_pos", "contact_force"):
                torch.testing.assert_close(getattr(outs[key], name), getattr(ref, name), rtol=0,
                                           atol=1e-9, msg=name)  # fmt: skip
            assert torch.equal(outs[key].status, ref.status)
        moved = max(moved, float((outs[("none", 1)].axis - ref.axis).abs().max()))
    assert moved > 1e-4  # the binormals are not ignored


def test_the_compiled_backend_is_refused_where_it_does_not_apply():
    with pytest.raises(ValueError, match="window = 1 only"):
        EstimatorConfig(backend="compiled", window=3)
    with pytest.raises(ValueError, match="window = 1 only"):
        EstimatorConfig(backend="compiled", formulation="paper")
    with pytest.raises(ValueError, match="backend"):
        EstimatorConfig(backend="gpu")
    assert not Estimator(EstimatorConfig(window=3), 2).compiled  # auto: the torch path
