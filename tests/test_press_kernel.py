"""The taxel refit's fused kernels against the stage-by-stage model (`calibration.gap.press_kernel`
against `calibration.taxel_model.press_voltage`, gathered and differenced in numpy)."""

import math

import numpy as np
import pytest

from calibration.effects import load_library
from calibration.gap.cost import gap_cost_recordings
from calibration.gap.press_kernel import neighbour_lists
from calibration.gap.taxel_refit import CurvePrior, PressData, TaxelFit, usable_taxels
from writing_rl.sim.params import SimParams
from writing_rl.sim.tactile import neighbour_matrix

CASES = {
    "dynamics and crosstalk": (["taxel_creep", "taxel_hysteresis", "taxel_crosstalk"], False,
                               [0.2, 0.04, 0.05]),
    "thresholds and gains": (["taxel_dead_zone", "taxel_saturation", "taxel_gain_spread"], True,
                             [0.03, 2.5, 0.0]),
    "creep alone": (["taxel_creep"], False, [0.3]),
}  # fmt: skip


@pytest.fixture(scope="module")
def presses():
    """Two 4 s presses hiding creep and hysteresis, one taxel left out (so the rows' taxels
    and the recordings' columns differ), and the given curve."""
    p = SimParams()
    recs = gap_cost_recordings(p, 4.0, {"taxel_creep": 0.2, "taxel_hysteresis": 0.04}, 2)
    use, _ = usable_taxels(recs)
    use[5] = False
    t = p.tactile
    data = PressData(recs, use, (t.rows, t.cols))
    x_given = np.array([math.log(t.curve_a), math.log(t.curve_b), t.curve_c])
    return p, data, x_given


def _fit_and_x(presses, case):
    p, data, x_given = presses
    names, gains, values = CASES[case]
    f = TaxelFit(data, p, names, load_library(), gains, CurvePrior(x_given, 0.005))
    x = np.concatenate([x_given, values])
    if gains:
        x = np.concatenate([x, np.random.default_rng(0).normal(0.0, 0.1, f.k)])
    return f, x


def test_neighbour_lists_are_the_neighbour_matrix():
    idx, n = neighbour_lists(8, 16)
    m = neighbour_matrix(8, 16)
    for k in range(128):
        assert sorted(idx[k, : n[k]]) == list(np.flatnonzero(m[k]))
        assert np.all(idx[k, n[k] :] == -1)
        np.testing.assert_allclose(m[k, idx[k, : n[k]]], 1.0 / n[k])


@pytest.mark.parametrize("case", list(CASES))
def test_the_fused_residual_is_the_stage_by_stage_one(presses, case):
    f, x = _fit_and_x(presses, case)
    data = f.data
    fused = data.model_residual(f.model(x), f.v_max)
    staged = data.residual(f.simulate(x))  # press_voltage over whole arrays, gathered
    assert fused.shape == staged.shape
    assert np.abs(staged).max() > 0.05  # the presses read volts: a real comparison
    np.testing.assert_allclose(fused, staged, rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", list(CASES))
def test_the_fused_normal_equations_are_the_dense_jacobians(presses, case):
    """J^T J and J^T r against a dense Jacobian built column by column from whole-array
    simulations (the gain column one simultaneous perturbation, zero on unloaded rows)."""
    f, x = _fit_and_x(presses, case)
    data = f.data
    r = f.residual(x)
    jtj, jtr = f._normal_equations(x, r)
    nd = len(f.rows_taxel)
    base = data.residual(f.simulate(x))
    g = 3 + len(f.names)
    jac = np.zeros((nd, len(x)))
    for i in f.free_globals:
        step = f.steps[i] if x[i] + f.steps[i] <= f.hi[i] else -f.steps[i]
        xp = x.copy()
        xp[i] += step
        jac[:, i] = (data.residual(f.simulate(xp)) - base) / step
    want_jtj = np.zeros((len(x), len(x)))
    want_jtr = np.zeros(len(x))
    want_jtj[:g, :g] = jac[:, :g].T @ jac[:, :g]
    want_jtr[:g] = jac[:, :g].T @ r[:nd]
    if f.gains:
        xp = x.copy()
        xp[g:] += 1e-4
        d = np.where(data.row_loaded, (data.residual(f.simulate(xp)) - base) / 1e-4, 0.0)
        onehot = np.zeros((nd, f.k))
        onehot[np.arange(nd), f.rows_taxel] = d
        want_jtj[g:, g:] = np.diag((onehot**2).sum(axis=0))
        want_jtr[g:] = onehot.T @ r[:nd]
        want_jtj[:g, g:] = jac[:, :g].T @ onehot
        want_jtj[g:, :g] = want_jtj[:g, g:].T
        w = f._pin(nd) / f.k
        want_jtj[g:, g:] += w * w
        want_jtr[g:] += w * r[nd]
    want_jtj[:3, :3] += np.diag(f.prior.w**2)
    want_jtr[:3] += f.prior.w * r[len(r) - 3 :]
    assert np.abs(want_jtj).max() > 0
    np.testing.assert_allclose(jtj, want_jtj, rtol=1e-7, atol=1e-9 * np.abs(want_jtj).max())
    np.testing.assert_allclose(jtr, want_jtr, rtol=1e-7, atol=1e-9 * np.abs(want_jtr).max())


def test_the_normal_equations_count_every_perturbed_simulation(presses):
    f, x = _fit_and_x(presses, "thresholds and gains")
    r = f.residual(x)
    before = f.simulated_frames
    f._normal_equations(x, r)
    columns = len(f.free_globals) + 1  # the free globals and the gains' simultaneous one
    assert f.simulated_frames - before == columns * f.data.frames()
