"""The taxels' noise floor from the presses' holds (`taxel_hold_noise_floor`), which a misfit
each taxel has on its own cannot raise, and the gap workflow judging the residual against it:
per-taxel curves under a shared-curve model are structure, not noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.gap.noise_floor import taxel_hold_noise_floor
from calibration.gap.report import _unexplained_lines
from calibration.gap.workflow import run_gap
from calibration.record_sim import press_profile, record_tactile_press
from writing_rl.sim.params import SimParams

RATE = 50.0


def _presses(seconds: float = 17.6) -> np.ndarray:
    t = np.arange(int(seconds * RATE) + 1) / RATE
    return press_profile("gap", t, 0.6, 8)


@pytest.mark.parametrize("ar1", [0.0, 0.9])
def test_the_hold_floor_is_the_noise_whatever_misfit_each_taxel_has(ar1):
    """Residuals = a per-taxel, per-press offset (a curve misfit: constant on a hold, different
    on every taxel and press) + a smooth drift + noise of 3 mV; unloaded frames 0."""
    force = _presses()
    rng = np.random.default_rng(1)
    noise = rng.standard_normal(force.shape)
    for k in range(1, len(noise)) if ar1 else ():
        noise[k] = ar1 * noise[k - 1] + math.sqrt(1 - ar1 * ar1) * noise[k]
    misfit = 0.02 * rng.standard_normal(force.shape[1]) * force / 0.6  # grows with the load
    drift = 0.004 * np.sin(np.arange(len(force)) / RATE)[:, None]
    res = np.where(force > 0, misfit + drift + 0.003 * noise, 0.0)
    floor = taxel_hold_noise_floor([res], [force], RATE)
    assert floor["source"] == "hold segments"
    assert floor["noise_floor_V"] == pytest.approx(0.003, rel=0.1)
    loaded_rms = float(np.sqrt(np.mean(res[force > 0] ** 2)))
    assert loaded_rms > 3 * floor["noise_floor_V"]  # what a residual-based floor would report


def test_a_recording_without_holds_has_no_hold_floor():
    t = np.arange(300) / RATE
    force = np.repeat((0.3 + 0.2 * np.sin(t))[:, None], 4, axis=1)  # always moving
    assert taxel_hold_noise_floor([np.zeros_like(force)], [force], RATE) is None


def test_per_taxel_curves_under_the_shared_curve_are_structure_not_the_floor():
    """The issue's case: each taxel its own curve (5% apart), 5 mV of noise. The residual once
    stood at 16 mV and was called the floor; the holds say 5 mV, so structure remains, the
    named effects say so, and the report says the shared curve does not fit."""
    params = SimParams()
    recs = [
        record_tactile_press(params, seed=i, pattern="gap", presses=4, duration=8.8,
                             rate_hz=RATE, curve_spread=0.05, noise_std=0.005, sensor_seed=0)
        for i in range(4)
    ]  # fmt: skip
    report = run_gap(recs, params, max_effects=2, progress=False)
    u = report["unexplained"]["subsystems"]["taxels"]
    floor = u["noise_floor"]
    assert floor["source"] == "hold segments"
    assert u["noise_floor_V"] == pytest.approx(math.sqrt(0.005**2 + 0.0005**2 / 12), rel=0.1)
    assert floor["residual_over_floor"] > 2 and floor["exceeded"]
    assert u["structure_remains"] and not floor["shared_curve_fits"]
    assert all(e["residual_structure_remains"] for e in report["effects"])
    (gap,) = report["gap"].values()
    assert gap["noise_floor_V"] == u["noise_floor_V"]
    (line,) = [x for x in _unexplained_lines(report) if x.startswith("taxels")]
    assert "the shared curve does not fit them" in line
