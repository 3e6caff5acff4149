"""`inhand bench gap-cost`: the taxel gap workflow's wall time against its recordings' length.

Timing thresholds have no place in a test; these check the bookkeeping (frames, presses, the
per-frame cost, the slope) on a tiny run, the slope's arithmetic on known power laws, and that
bad settings are refused by name before any work.
"""

from __future__ import annotations

import math

import pytest

from calibration.errors import CalibrationError
from calibration.gap.cost import (
    bench_gap_cost,
    gap_cost_recordings,
    loglog_slope,
    presses_in,
)
from writing_rl.apps.cli import main
from writing_rl.sim.params import SimParams


@pytest.mark.parametrize("power", [0.5, 1.0, 1.5, 2.0])
def test_the_slope_reads_the_power_of_a_power_law(power):
    frames = [1000, 2000, 4000, 6001]
    seconds = [3.0 * f**power for f in frames]
    assert loglog_slope(frames, seconds) == pytest.approx(power, abs=1e-9)


def test_the_slope_needs_two_lengths_and_positive_times():
    with pytest.raises(CalibrationError, match="two different"):
        loglog_slope([100, 100], [1.0, 2.0])
    with pytest.raises(CalibrationError, match="positive"):
        loglog_slope([100, 200], [0.0, 2.0])


def test_recordings_grow_with_the_duration_at_the_issues_press_density():
    p = SimParams()
    short = gap_cost_recordings(p, 4.0, {}, recordings=2)
    long = gap_cost_recordings(p, 8.0, {}, recordings=2)
    assert len(short) == len(long) == 2
    assert len(short[0].t) == 401 and len(long[0].t) == 801  # 100 Hz, both ends
    # the issue's minute holds 27 presses; shorter recordings keep the density (at least 2)
    assert [presses_in(d) for d in (60.0, 30.0, 8.0, 2.0)] == [27, 14, 4, 2]
    # the recordings differ (their own noise), the profile is the gap pattern's
    assert (short[0].voltage != short[1].voltage).any()


def test_a_tiny_run_reports_each_length_and_its_slope():
    out = bench_gap_cost(
        SimParams(), durations_s=(2.0, 4.0), recordings=2, cases={"control": {}}, repeats=2
    )
    case = out["cases"]["control"]
    rows = case["rows"]
    assert [r["frames"] for r in rows] == [201, 401]
    assert [r["presses"] for r in rows] == [2, 2]
    for r in rows:
        assert len(r["run_gap_s_all"]) == 2
        assert r["run_gap_s"] == pytest.approx(sum(r["run_gap_s_all"]) / 2)  # the median of 2
        assert r["s_per_kframe"] == pytest.approx(1000 * r["run_gap_s"] / (2 * r["frames"]))
        assert r["named"] == []  # a control: nothing hidden, nothing named
        # the fits ran the model over the recordings many times (every candidate, every start)
        assert r["passes"] > 10
        simulated = r["passes"] * 2 * r["frames"]
        assert r["us_per_simulated_frame"] == pytest.approx(1e6 * r["run_gap_s"] / simulated)
    work = math.log(rows[1]["passes"] * 401 / (rows[0]["passes"] * 201)) / math.log(401 / 201)
    assert case["work_slope"] == pytest.approx(work)
    want = math.log(rows[1]["run_gap_s"] / rows[0]["run_gap_s"]) / math.log(401 / 201)
    assert case["slope"] == pytest.approx(want)
    assert case["linear_or_better"] == (case["slope"] <= 1.05)
    assert "within_5_min_at_60s" not in case  # only where 60 s was measured


@pytest.mark.parametrize(
    "durations, recordings, match",
    [((4.0, 2.0), 4, "increasing"), ((4.0,), 4, "two or more"), ((1.0, 4.0), 4, ">= 2 s"),
     ((2.0, 4.0), 1, "last one out")],
)  # fmt: skip
def test_bad_settings_are_refused_before_any_work(durations, recordings, match):
    with pytest.raises(CalibrationError, match=match):
        bench_gap_cost(SimParams(), durations_s=durations, recordings=recordings)


def test_no_repeats_is_refused():
    with pytest.raises(CalibrationError, match="repeats = 0"):
        bench_gap_cost(SimParams(), durations_s=(2.0, 4.0), repeats=0)


def test_the_command_refuses_a_single_duration(capsys):
    assert main(["bench", "gap-cost", "--durations", "30"]) == 2
    assert "two or more" in capsys.readouterr().err
