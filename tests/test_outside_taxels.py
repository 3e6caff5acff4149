"""Taxel effects from outside the library, computed by another route
(`calibration.gap.outside_taxels`): without an effect the route gives the library's voltages,
each effect has the shape it claims, and the gap workflow does not call either a clean fit."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.gap.outside_taxels import record_outside_press
from calibration.record_sim import record_tactile_press
from writing_rl.sim.params import SimParams
from writing_rl.sim.tactile import curve_force

PARAMS = SimParams()


def _library_press() -> np.ndarray:
    """The library's voltages for the protocol's presses, one shared curve, no noise."""
    rec = record_tactile_press(PARAMS, seed=0, pattern="gap", presses=4, duration=4 * 2.2,
                               rate_hz=50.0, curve_spread=0.0, noise_std=0.0)  # fmt: skip
    return rec.voltage


def test_without_an_effect_the_outside_route_gives_the_library_voltages():
    ours = record_outside_press(PARAMS, "rate_term", 0.0, noise_std=0.0)
    np.testing.assert_allclose(ours.voltage, _library_press(), rtol=0, atol=1e-12)


def test_the_rate_term_reads_high_while_loading_and_low_while_unloading():
    base = record_outside_press(PARAMS, "rate_term", 0.0, noise_std=0.0)
    rated = record_outside_press(PARAMS, "rate_term", 0.01, noise_std=0.0)
    rate = np.diff(base.force, axis=0, prepend=base.force[:1]) * base.rate_hz
    loaded = base.voltage > 0.01
    diff = rated.voltage - base.voltage
    assert np.all(diff[loaded & (rate > 0.5)] > 0) and np.all(diff[loaded & (rate < -0.5)] < 0)
    holding = loaded & (rate == 0)
    assert holding.any() and np.all(np.abs(diff[holding]) <= 0.0005)  # the rounding only
    # the size claimed: 10 mV per N/s (to the 0.5 mV rounding)
    sel = loaded & (np.abs(rate) > 0.5)
    assert np.abs(diff[sel] - 0.01 * rate[sel]).max() <= 0.0005 + 1e-12


def test_the_smooth_hysteresis_is_a_loop_with_rounded_corners():
    rec = record_outside_press(PARAMS, "smooth_hysteresis", 0.04, noise_std=0.0)
    f, v = rec.force[:, 0], rec.voltage[:, 0]  # a taxel every press loads
    df = np.diff(f, prepend=f[0])
    first = np.arange(len(f)) < 2.2 * rec.rate_hz  # the first press
    up, down = first & (df > 0), first & (df < 0)
    levels = np.linspace(0.15, 0.9, 6) * f[first].max()
    v_up = np.interp(levels, f[up], v[up])
    v_down = np.interp(levels, f[down][::-1], v[down][::-1])
    assert np.all(v_down > v_up + 0.005)  # at equal force, unloading reads higher: a loop
    # rounded: on the way up the force read (the curve applied to the voltage) falls behind
    # the applied one gradually; a play operator of half-width 0.04 N has its whole offset
    # after a travel of 0.08 N, this one is still growing at twice that
    t = PARAMS.tactile
    sel = up & (v > 0.01)
    lag = f[sel] - curve_force(v[sel], t.curve_a, t.curve_b, t.curve_c)
    travel = f[sel] - f[sel][0]
    at = lambda x: float(np.interp(x, travel, lag))  # noqa: E731
    assert at(0.16) > at(0.08) + 0.004 and at(0.08) > at(0.04) + 0.004
    assert 0.0 < at(0.3) <= 0.04 + 1e-3  # and never beyond its half-height


def test_outside_taxel_effects_refuse_what_they_are_not():
    with pytest.raises(CalibrationError, match="unknown outside taxel effect"):
        record_outside_press(PARAMS, "taxel_creep", 0.1)
    with pytest.raises(CalibrationError, match="expected a value >= 0"):
        record_outside_press(PARAMS, "rate_term", -0.01)


@pytest.mark.parametrize("name", ["rate_term", "smooth_hysteresis"])
def test_an_outside_taxel_effect_is_not_a_clean_fit(name):
    """A rate term (nothing in the library reads high while loading) and a hysteresis with
    rounded corners (the library's play operator mimics part of it): structure remains, and
    every effect named beside it says so."""
    from calibration.gap.benchmark import OUTSIDE_TAXELS, run_case

    rep = run_case({}, 0.0, 0, "taxels", outside={name: OUTSIDE_TAXELS[name]})
    assert rep["unexplained"]["structure_remains"]
    assert all(e["residual_structure_remains"] for e in rep["effects"])
    if name == "rate_term":
        assert rep["effects"] == []
