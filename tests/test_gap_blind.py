"""The blind protocol of `inhand gap-benchmark` (its default; `--told` runs the told one): each
seed draws its noise and gain error, the workflow is told only a user's prior, and it still
finds the noise it was not told (the hold floor) and names the effect."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.gap.benchmark import (
    BLIND_AR1,
    BLIND_GAIN_PERTURBATION,
    BLIND_NOISE,
    STRONG,
    USER_GAIN_PRIOR_SD,
    blind_measurement,
    merge,
    run_case,
)


def test_each_seed_draws_its_noise_colour_and_gain_error_within_the_ranges():
    draws = [blind_measurement(s) for s in range(40)]
    assert draws[3] == blind_measurement(3)  # a seed's draws are fixed
    noise = np.array([d["noise"] for d in draws])
    assert np.all((BLIND_NOISE[0] <= noise) & (noise <= BLIND_NOISE[1])) and np.ptp(noise) > 0.002
    ar1 = np.array([d["ar1"] for d in draws])
    coloured = ar1 > 0
    assert 10 <= coloured.sum() <= 30  # about half
    assert np.all((BLIND_AR1[0] <= ar1[coloured]) & (ar1[coloured] <= BLIND_AR1[1]))
    errors = np.array([[abs(v - 1) for v in d["gain_scale"].values()] for d in draws])
    lo, hi = BLIND_GAIN_PERTURBATION
    assert np.all((lo - 1e-12 <= errors) & (errors <= hi + 1e-12))
    signs = np.sign([[v - 1 for v in d["gain_scale"].values()] for d in draws])
    assert (signs > 0).any() and (signs < 0).any()
    # a control keeps its own colour
    assert blind_measurement(5, 0.9)["ar1"] == 0.9 and blind_measurement(5, 0.0)["ar1"] == 0.0


def test_told_and_blind_runs_do_not_merge():
    row = {"per_seed": [{"seed": 0, "named": {}, "truth": {}, "shrink_median": 1.0,
                         "after_over_floor_median": 1.0, "unexplained": False}]}  # fmt: skip
    told = {"scenarios": {"control_white": row}, "protocol": "told"}
    blind = {"scenarios": {"control_white": row}, "protocol": "blind"}
    with pytest.raises(CalibrationError, match="mix the told and the blind"):
        merge([told, blind])


def test_the_blind_workflow_finds_the_noise_it_was_not_told_and_names_the_effect():
    seed = 2
    drawn = blind_measurement(seed)
    rep = run_case({"coulomb_friction": STRONG["coulomb_friction"]}, 0.0, seed, blind=True)
    assert rep["_measurement"] == drawn
    joints = rep["unexplained"]["subsystems"]["joints"]
    assert rep["fitted"]["joints"]["gain_prior_sd"] == USER_GAIN_PRIOR_SD
    floor = joints["noise_floor"]
    if floor["source"] == "hold segments" and drawn["ar1"] == 0.0:
        # white noise plus the 1 mrad rounding: what the hold segments show
        want = math.sqrt(drawn["noise"] ** 2 + 0.001**2 / 12)
        assert floor["noise_floor_rad"] == pytest.approx(want, rel=0.15)
    named = {e["name"]: e for e in rep["effects"]}
    assert "coulomb_friction" in named
    value = next(iter(named["coulomb_friction"]["params"].values()))["value"]
    assert value == pytest.approx(STRONG["coulomb_friction"], rel=0.1)


def test_a_delay_with_a_lag_is_named_as_both_not_as_damping():
    """Blind seed 5 (gains 13-16% stiff): a 30 ms delay with a 40 ms lag, fitted alone, wants
    a delay longer than 50 ms. With the delay bounded there, both single fits ended at their
    bounds, nothing passed, and the refitted Kd was named viscous friction (sessions 21-22,
    3 of 6 seeds); bounded as the simulator bounds it (0.1 s) the delay was accepted at 54 ms
    and the lag then ranked out (added on top of that delay it only made things worse). A
    confound of an accepted effect is now always fitted, and the joint fit gives the delay's
    borrowed part back to the lag."""
    seed = 5
    rep = run_case({"command_delay": 0.03, "servo_lag": 0.04}, 0.0, seed, blind=True)
    named = {e["name"]: next(iter(e["params"].values()))["value"] for e in rep["effects"]}
    assert set(named) == {"command_delay", "servo_lag"}
    assert named["command_delay"] == pytest.approx(0.03, rel=0.05)
    assert named["servo_lag"] == pytest.approx(0.04, rel=0.05)
    assert not rep["unexplained"]["structure_remains"]


def test_the_benchmark_command_runs_the_blind_protocol_unless_told_otherwise():
    from writing_rl.apps.cli import make_parser

    parser = make_parser()
    assert parser.parse_args(["gap-benchmark"]).told is False  # blind is the default
    assert parser.parse_args(["gap-benchmark", "--blind"]).told is False
    assert parser.parse_args(["gap-benchmark", "--told"]).told is True
    with pytest.raises(SystemExit):
        parser.parse_args(["gap-benchmark", "--told", "--blind"])


def _rows(n: int, truth: dict, named: dict, unexplained_seeds: set) -> list[dict]:
    return [
        {"seed": s, "named": named, "truth": truth, "shrink_median": 1.0,
         "after_over_floor_median": 1.0, "unexplained": s in unexplained_seeds}
        for s in range(n)
    ]  # fmt: skip


def test_the_goals_are_read_off_the_table_and_need_ten_seeds():
    from calibration.gap.benchmark import goals, markdown, scenario_row, scenarios

    cases = scenarios()
    table = {
        "outside_asymmetric_kp": scenario_row(
            cases["outside_asymmetric_kp"],
            _rows(10, {"asymmetric_kp": 0.15}, {}, set(range(9))),  # marked in 9 of 10
        ),
        "out_of_library": scenario_row(
            cases["out_of_library"], _rows(10, {"command_gain": 0.8}, {}, set(range(10)))
        ),
        "control_white": scenario_row(cases["control_white"], _rows(10, {}, {}, {3})),
    }
    g = goals({"scenarios": table})
    assert g["out_of_library_marked"]["met"]
    assert g["out_of_library_marked"]["scenarios"] == ["out_of_library", "outside_asymmetric_kp"]
    assert not g["controls_clean"]["met"] and g["controls_clean"]["failing"] == ["control_white"]
    assert not g["creep_time"]["met"]  # no such scenario in the table: nothing to meet
    table["outside_asymmetric_kp"] = scenario_row(
        cases["outside_asymmetric_kp"], _rows(10, {"asymmetric_kp": 0.15}, {}, set(range(8)))
    )
    assert not goals({"scenarios": table})["out_of_library_marked"]["met"]  # 8 of 10
    few = {"out_of_library": scenario_row(
        cases["out_of_library"], _rows(4, {"command_gain": 0.8}, {}, set(range(4))))}  # fmt: skip
    g = goals({"scenarios": few})["out_of_library_marked"]
    assert not g["met"] and not g["failing"] and g["seeds_min"] == 4  # all marked, too few seeds
    assert "- controls_clean: not met" in markdown({"scenarios": table})
