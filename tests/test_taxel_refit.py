"""The taxel refit's Levenberg-Marquardt against another solver (`calibration.gap.taxel_refit`)."""

import math

import numpy as np
import pytest

from calibration.effects import load_library
from calibration.gap.cost import gap_cost_recordings
from calibration.gap.taxel_refit import CurvePrior, PressData, TaxelFit, usable_taxels
from writing_rl.sim.params import SimParams


@pytest.fixture(scope="module")
def misfit():
    """A creep-only model of presses that hide creep and hysteresis: the curve's best fit runs
    into its prior's bounds (the missing hysteresis pulls it), so the optimum has active
    bounds."""
    p = SimParams()
    recs = gap_cost_recordings(p, 6.0, {"taxel_creep": 0.2, "taxel_hysteresis": 0.04}, 2)
    use, _ = usable_taxels(recs)
    t = p.tactile
    data = PressData(recs, use, (t.rows, t.cols))
    x_given = np.array([math.log(t.curve_a), math.log(t.curve_b), t.curve_c])
    f = TaxelFit(data, p, ["taxel_creep"], load_library(), False, CurvePrior(x_given, 0.005))
    return f, np.append(x_given, 0.1)


def test_the_fit_reaches_the_bounded_optimum_another_solver_finds(misfit):
    from scipy.optimize import least_squares

    f, x0 = misfit
    x, info = f.fit(x0)
    # the oracle: scipy's trust-region reflective solver with the same bounds on the same
    # residual (its own finite differences, its own handling of the bounds)
    ref = least_squares(f.residual, x0, bounds=(f.lo, f.hi), method="trf", x_scale="jac",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12)  # fmt: skip
    at_bound = (np.isclose(ref.x, f.lo, rtol=0, atol=1e-9)) | np.isclose(
        ref.x, f.hi, rtol=0, atol=1e-9
    )
    assert at_bound.any(), "the case must have an active bound to test what it claims"
    assert info["objective"] <= 2 * ref.cost * (1 + 1e-6)  # scipy's cost is half the SSE
    np.testing.assert_allclose(x, ref.x, atol=1e-3)


def test_an_entry_held_at_its_bound_stays_there(misfit):
    f, x0 = misfit
    x, _ = f.fit(x0)
    pinned = np.flatnonzero((x <= f.lo) | (x >= f.hi))
    assert len(pinned), "the fit should end on a bound here"
    again, _ = f.fit(x)  # from the optimum: nothing to gain, nothing moves off its bound
    np.testing.assert_array_equal(again[pinned], x[pinned])
    np.testing.assert_allclose(again, x, atol=1e-6)


def test_the_fit_counts_the_frames_it_simulates(misfit):
    f, x0 = misfit
    frames = sum(len(r.force) for r in f.data.recs)
    before = f.simulated_frames
    f.residual(x0)
    assert f.simulated_frames - before == frames  # one residual: every fit recording once
    f.simulate(x0, f.data.recs[:1])
    assert f.simulated_frames - before == frames + len(f.data.recs[0].force)


def test_the_workflow_reports_every_frame_its_fits_simulated(monkeypatch):
    """Counted by another route: every call of the simulation's three entry points (the
    stage-by-stage model, the fused residual, the fused normal equations with its models
    side by side) wrapped and its frames summed."""
    import calibration.gap.taxel_refit as refit
    from calibration.gap.taxels import run_tactile_gap

    frames = []
    real_voltage, real_rows, real_normal = (
        refit.press_voltage, refit.residual_rows, refit.accumulate_normal)  # fmt: skip

    def voltage(force, *args, **kwargs):
        frames.append(len(force))
        return real_voltage(force, *args, **kwargs)

    def rows(force, *args):
        frames.append(len(force))
        return real_rows(force, *args)

    def normal(force, models, *args):
        frames.append(len(force) * len(models))
        return real_normal(force, models, *args)

    monkeypatch.setattr(refit, "press_voltage", voltage)
    monkeypatch.setattr(refit, "residual_rows", rows)
    monkeypatch.setattr(refit, "accumulate_normal", normal)
    p = SimParams()
    recs = gap_cost_recordings(p, 3.0, {}, 2)
    report = run_tactile_gap(recs, p, load_library(), max_effects=1, progress=False)
    work = report["work"]
    assert work["simulated_frames"] == sum(frames) > 0  # every simulation, counted by another route
    assert work["recording_frames"] == sum(len(r.force) for r in recs)
    assert work["passes"] == pytest.approx(sum(frames) / work["recording_frames"])
