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


@pytest.mark.parametrize("name", ["rate_term", "smooth_hysteresis", "voltage_crosstalk"])
def test_an_outside_taxel_effect_is_not_a_clean_fit(name):
    """A rate term (nothing in the library reads high while loading), a hysteresis with
    rounded corners (the library's play operator mimics part of it) and a crosstalk of the
    voltages through a point indenter (the library's, of the forces, mimics the full presses
    and not the pins' neighbours): structure remains, and every effect named beside it says
    so."""
    from calibration.gap.benchmark import OUTSIDE_TAXELS, POINT_SCENARIOS, run_case

    protocol = "point" if f"taxel_outside_{name}" in POINT_SCENARIOS else "default"
    rep = run_case({}, 0.0, 0, "taxels", outside={name: OUTSIDE_TAXELS[name]}, protocol=protocol)
    assert rep["unexplained"]["structure_remains"]
    assert all(e["residual_structure_remains"] for e in rep["effects"])
    if name == "rate_term":
        assert rep["effects"] == []


def test_a_point_press_loads_one_taxel_in_every_three_by_three_cell():
    """The `point` pattern: every other press through a pin array, each pin's eight
    neighbours unloaded, the pins shifted from one pin press to the next."""
    from calibration.record_sim import press_profile

    t = np.arange(0, 4 * 2.2, 0.02)
    force = press_profile("point", t, 0.6, 4)
    gap = press_profile("gap", t, 0.6, 4)
    pins = []
    for i in range(4):
        frame = force[int(round((i * 2.2 + 1.0) / 0.02))]  # mid-hold of press i
        if i % 2 == 0:
            np.testing.assert_array_equal(frame, gap[int(round((i * 2.2 + 1.0) / 0.02))])
            continue
        grid = (frame > 0).reshape(8, 16)
        rows, cols = np.nonzero(grid)
        assert len(rows) >= 15
        for r, c in zip(rows, cols, strict=True):
            cell = grid[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
            assert cell.sum() == 1  # the pin alone in its 3 x 3 neighbourhood
        pins.append(set(zip(rows, cols, strict=True)))
    assert not pins[0] & pins[1]  # shifted
    places = []  # over nine pin presses the pins take each of the cell's nine places
    t9 = np.arange(0, 18 * 2.2, 0.02)
    force9 = press_profile("point", t9, 0.6, 18)
    for i in range(1, 18, 2):
        frame = force9[int(round((i * 2.2 + 1.0) / 0.02))].reshape(8, 16)
        places.append(tuple(np.argwhere(frame[:3, :3] > 0)[0]))
    assert sorted(places) == [(r, c) for r in range(3) for c in range(3)]


def test_voltage_crosstalk_lights_a_pressed_taxels_neighbours():
    """Through a point indenter a pressed taxel reads as without the crosstalk and its
    unloaded 4-neighbours read value x their neighbours' mean voltage (value / 4 of the pin's
    inside the grid); in a full press every inside taxel reads (1 + value) x its voltage."""
    base = record_outside_press(PARAMS, "voltage_crosstalk", 0.0, noise_std=0.0, pattern="point")
    xt = record_outside_press(PARAMS, "voltage_crosstalk", 0.08, noise_std=0.0, pattern="point")
    k = int(round((2.2 + 1.0) * base.rate_hz))  # mid-hold of the first pin press
    v0, v1 = base.voltage[k].reshape(8, 16), xt.voltage[k].reshape(8, 16)
    pin = (base.force[k] > 0).reshape(8, 16)
    r, c = next((r, c) for r, c in zip(*np.nonzero(pin), strict=True) if 0 < r < 7 and 0 < c < 15)
    assert v0[r, c] > 0.5 and abs(v1[r, c] - v0[r, c]) <= 0.0005
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        inside = 0 < r + dr < 7 and 0 < c + dc < 15
        expected = 0.08 * v0[r, c] / 4 if inside else None
        assert v0[r + dr, c + dc] == 0.0
        if expected is not None:
            assert abs(v1[r + dr, c + dc] - expected) <= 0.0005 + 1e-12
    full = int(round(1.0 * base.rate_hz))  # mid-hold of the first (full) press
    inside = base.voltage[full].reshape(8, 16)[1:7, 1:15]
    lifted = xt.voltage[full].reshape(8, 16)[1:7, 1:15]
    np.testing.assert_allclose(lifted, 1.08 * inside, atol=0.0005 + 1e-12)


def test_the_neighbour_mean_is_the_simulators_over_the_grid_edges_included():
    from calibration.gap.outside_taxels import _neighbour_mean
    from writing_rl.sim.tactile import neighbour_matrix

    v = np.random.default_rng(0).random((5, 128))
    np.testing.assert_allclose(_neighbour_mean(v, 8, 16), v @ neighbour_matrix(8, 16).T)


def test_the_workflow_counts_a_pressed_taxels_lit_neighbours_whole():
    """The samples a taxel model is judged on: the loaded ones, and the stretches beside a
    press in which the unloaded taxel reads (counted whole, their 0 V frames too); not a
    stretch that stays dark or reads once by chance, nor a taxel away from the load; on the
    usable taxels only."""
    from calibration.gap.taxel_refit import PressData, counted_samples

    use = np.ones(128, bool)
    base = record_outside_press(PARAMS, "voltage_crosstalk", 0.0, noise_std=0.0, pattern="point")
    xt = record_outside_press(PARAMS, "voltage_crosstalk", 0.08, noise_std=0.0, pattern="point")
    loaded = base.force > 0
    np.testing.assert_array_equal(counted_samples(base, use, (8, 16)), loaded)
    counted = counted_samples(xt, use, (8, 16))
    extra = counted & ~loaded
    k = int(round((2.2 + 1.0) * base.rate_hz))
    nb = set()
    for p in np.flatnonzero(loaded[k]):
        r, c = divmod(int(p), 16)
        nb |= {(r + dr) * 16 + c + dc for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
               if 0 <= r + dr < 8 and 0 <= c + dc < 16}  # fmt: skip
    assert set(np.flatnonzero(extra[k])) == nb  # each neighbour counts, no other taxel
    first = (base.t >= 2.2) & (base.t < 4.4)  # the first pin press
    pressed = np.flatnonzero(first & loaded.any(axis=1))
    j = min(nb)
    np.testing.assert_array_equal(extra[pressed, j], True)  # the whole press, 0 V frames too
    assert (xt.voltage[pressed, j] == 0).any()
    # a stray reading beside a press does not bring the press in
    stray = record_outside_press(PARAMS, "voltage_crosstalk", 0.0, noise_std=0.0, pattern="point")
    stray.voltage[pressed[len(pressed) // 2], j] = 0.01
    np.testing.assert_array_equal(counted_samples(stray, use, (8, 16)), loaded)
    # on the usable taxels: the columns follow `use`, and the data's rows with them
    use = np.arange(128) != j
    sub = counted_samples(xt, use, (8, 16))
    np.testing.assert_array_equal(sub, counted[:, use])
    data = PressData([xt], use, (8, 16))
    assert len(data.residual([xt.voltage])) == sub.sum() and not data.residual([xt.voltage]).any()
    assert len(data.row_loaded) == len(data.residual([xt.voltage]))
    np.testing.assert_array_equal(data.row_loaded, loaded[:, use][sub])  # rows in the same order
    np.testing.assert_array_equal(data.taxel_of_rows(), np.nonzero(sub)[1])
