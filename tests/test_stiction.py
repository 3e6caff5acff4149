"""Stiction (issue 22): the library's static friction (`calibration.static_friction`, Karnopp's
switch on MuJoCo's frictionloss), checked against a LuGre model stepped by another route
(`calibration.gap.outside`), its breakaway detector and the protocol's bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.effects import load_library, not_in_simulator, params_update
from calibration.gap.benchmark import (
    JOINT_PROTOCOL,
    JOINT_PROTOCOL_SLOW,
    _truth_as_named,
    run_case,
    scenario_row,
    scenarios,
)
from calibration.gap.diagnostics import joint_diagnostics, slow_motion_seconds
from calibration.gap.joints import SLOW_MOTION_MIN_S
from calibration.gap.outside import library_truth, record_outside
from calibration.gap.report import calibration_update
from calibration.joint_sim import JointReplay
from calibration.record_sim import joint_commands
from calibration.recordings import JointResponse
from calibration.static_friction import StaticFriction
from writing_rl.sim.params import FINGER_JOINTS, SimParams

P = SimParams()
KP, KD = np.asarray(P.hand.kp), np.asarray(P.hand.kd)


def test_static_friction_holds_below_the_breakaway_and_shares_the_crossing_step():
    f = StaticFriction(np.array([0.1]), np.array([0.05]), joints=2)
    held = f.torque(np.array([[0.12, -0.149]]), np.zeros((1, 2)))
    np.testing.assert_allclose(held, [[0.12, -0.149]])  # the friction takes the whole drive
    assert f.stuck.all()
    # joint 0 crosses the 0.15 level just after the step's start, joint 1 just before its end
    crossed = f.torque(np.array([[0.1799, -0.1501]]), np.zeros((1, 2)))
    assert not f.stuck.any()
    # held for the share before the crossing, then the breakaway level less the kinetic part
    # (MuJoCo's frictionloss gives that): joint 1 barely crossed, so it got nearly its drive
    share0 = (0.1799 - 0.15) / (0.1799 - 0.12)
    np.testing.assert_allclose(crossed[0, 0], 0.1799 - share0 * 0.0299 - 0.05, rtol=1e-9)
    assert crossed[0, 1] == pytest.approx(-0.1501 + 0.05, abs=1e-3)
    # sliding: dF exp(-|v| / vs) against the motion, falling with speed
    slow = f.torque(np.array([[0.2, 0.2]]), np.array([[0.01, 0.2]]))
    assert 0 < slow[0, 1] < slow[0, 0] < 0.1
    with pytest.raises(ValueError, match=">= 0"):
        StaticFriction(np.array([-0.1]), np.array([0.0]))
    # the curve's velocity scale: at |v| = vs a sliding joint keeps 1/e of the excess
    for vs in (0.01, 0.2):
        g = StaticFriction(np.array([0.1]), np.array([0.0]), joints=1, stribeck_velocity=vs)
        g.torque(np.array([[0.2]]), np.zeros((1, 1)))  # breaks away
        assert g.torque(np.array([[0.2]]), np.array([[vs]]))[0, 0] == pytest.approx(0.1 / np.e)
    with pytest.raises(ValueError, match="Stribeck velocity"):
        StaticFriction(np.array([0.1]), np.array([0.0]), stribeck_velocity=0.0)


def _hold(hooks: dict, offset: float = 0.004) -> np.ndarray:
    """Joint 0's travel (rad) 0.8 s after its command steps by `offset` (drive 0.136 N m)."""
    _, q_open, _ = joint_commands(P, "step", 0.1, 0.0, 0.0)
    cmd = np.repeat(q_open[None], 200, 0)
    cmd[1:, 0] += offset
    n = len(next(iter(hooks.values())))
    q, unstable = JointReplay(P, n).replay(cmd, q_open, KP, KD, hooks)
    assert not unstable.any()
    return q[:, -1, 0] - q_open[0]


def test_a_stuck_joint_holds_where_mujocos_friction_creeps_and_breaks_away_above_its_level():
    travel = _hold(
        {"frictionloss": np.array([0.05, 0.15, 0.05]), "static_friction": np.array([0.1, 0, 0.05])}
    )
    assert abs(travel[0]) < 0.2e-3  # 0.136 N m under 0.05 + 0.1: held
    assert travel[1] > 5 * abs(travel[0])  # MuJoCo's frictionloss alone at 0.15: it creeps
    assert travel[2] > 2e-3  # under 0.05 + 0.05 it breaks away and slides most of the 4 mrad


def test_the_motion_is_smooth_in_the_static_excess():
    """A finite-difference Jacobian needs it: equal steps of dF move the joints by similar
    amounts (a breakaway snapped to whole physics steps would jump)."""
    t, q_open, q_cmd = joint_commands(P, "slow", 2.0, 0.15, 0.0)
    ex = 0.1 + 0.0005 * np.arange(4)
    q, _ = JointReplay(P, 4).replay(q_cmd, q_open, KP, KD, {"frictionloss": 0.05,
                                                            "static_friction": ex})  # fmt: skip
    steps = np.abs(np.diff(q, axis=0)).max(axis=(1, 2))
    assert steps.min() > 0
    assert steps.max() < 1.5 * steps.min()


def test_lugre_by_another_route_is_nearer_the_librarys_stiction_than_any_coulomb_friction():
    """Two models of one physics, written apart: LuGre bristles with a Gaussian Stribeck curve
    stepped in `gap.outside` (0.15 N m static, 0.05 kinetic) and the library's switch (0.05
    + 0.1 excess) agree on slow triangles better than Coulomb friction at either level."""
    rec = record_outside(P, "lugre_stiction", 0.15, "slow", 2.0, 0.0, measured=False)
    _, q_open, q_cmd = joint_commands(P, "slow", 2.0, 0.15, 0.0)
    hooks = {"frictionloss": np.array([0.05, 0.05, 0.15]), "static_friction": np.array([0.1, 0, 0])}
    q, _ = JointReplay(P, 3).replay(q_cmd, q_open, KP, KD, hooks)
    rms = np.sqrt(((q - rec.q[None]) ** 2).mean(axis=(1, 2)))
    assert rms[0] < 0.5 * min(rms[1], rms[2])
    assert library_truth("lugre_stiction", 0.15) == pytest.approx(
        {"coulomb_friction": 0.05, "stiction": 0.1}
    )
    assert library_truth("asymmetric_kp", 0.15) == {}


def test_the_stribeck_velocity_is_seen_in_lugre_friction_stepped_by_another_route():
    """The gap workflow profiles stiction's curve (`joints.STRIBECK_BANK`): on slow triangles
    of the LuGre model (0.15 / 0.05 N m) the library's switch at the same levels matches
    several times better at a wide curve than at a narrow one, so the recordings show it."""
    rec = record_outside(P, "lugre_stiction", 0.15, "slow", 2.0, 0.0, measured=False)
    _, q_open, q_cmd = joint_commands(P, "slow", 2.0, 0.15, 0.0)
    rms = {}
    for vs in (0.01, 0.2):
        hooks = {"frictionloss": 0.05, "static_friction": np.array([0.1]), "stribeck_velocity": vs}
        q, _ = JointReplay(P, 1).replay(q_cmd, q_open, KP, KD, hooks)
        rms[vs] = float(np.sqrt(((q[0] - rec.q) ** 2).mean()))
    assert rms[0.2] < 0.5 * rms[0.01]


def test_the_breakaway_detector_sees_a_joint_that_sets_off_late():
    _, q_open, q_cmd = joint_commands(P, "slow", 2.0, 0.15, 0.0)
    hooks = {"frictionloss": np.array([0.05, 0.05]), "static_friction": np.array([0.1, 0])}
    q, _ = JointReplay(P, 2).replay(q_cmd, q_open, KP, KD, hooks)
    t = np.arange(len(q_cmd)) / P.physics.control_hz
    rec = JointResponse(t, q_cmd, q[0], FINGER_JOINTS, P.physics.control_hz, "slow", {})
    late = joint_diagnostics([rec], [q[1]])["breakaway_residual_rad"]
    noise = 1e-4 * np.random.default_rng(0).standard_normal(q[0].shape)
    matched = joint_diagnostics([rec], [q[0] + noise])["breakaway_residual_rad"]
    assert late > 0.5e-3  # the Coulomb model sets off before the stuck joint does
    assert abs(matched) < 0.05e-3


def _ramp(speed: float, seconds: float) -> JointResponse:
    """One second held, then joint 3 ramping at `speed` rad/s for `seconds`, then held."""
    rate = P.physics.control_hz
    t = np.arange(int(rate * (seconds + 2)) + 1) / rate
    q_cmd = np.zeros((len(t), 8))
    q_cmd[:, 3] = speed * np.clip(t - 1.0, 0.0, seconds)
    return JointResponse(t, q_cmd, q_cmd.copy(), FINGER_JOINTS, rate, "ramp", {})


def test_stiction_is_tried_only_where_a_recording_moves_slowly():
    def longest(signal: str, duration: float, offset: float) -> float:
        _, q_open, q_cmd = joint_commands(P, signal, duration, 0.15, offset)
        t = np.arange(len(q_cmd)) / P.physics.control_hz
        rec = JointResponse(t, q_cmd, q_cmd, FINGER_JOINTS, P.physics.control_hz, signal, {})
        return slow_motion_seconds([rec])

    assert all(longest(*trial) < 0.05 for trial in JOINT_PROTOCOL)  # turning points only
    assert min(longest(*trial) for trial in JOINT_PROTOCOL_SLOW[2:]) > 4 * SLOW_MOTION_MIN_S
    assert slow_motion_seconds([_ramp(0.02, 1.2)]) == pytest.approx(1.2, abs=0.02)
    assert slow_motion_seconds([_ramp(0.05, 1.2)]) < 0.01  # too fast to stick (its two ends)
    assert slow_motion_seconds([_ramp(0.0, 1.2)]) == 0.0  # a hold is not slow motion


def test_stiction_is_in_the_library_but_not_carried_into_the_simulator():
    lib = load_library()
    st = lib["stiction"]
    assert st.hook == "static_friction" and not st.field
    assert set(st.confounds) == {"coulomb_friction", "backlash"}
    assert "stiction" in lib["coulomb_friction"].confounds
    assert "stiction" in lib["backlash"].confounds
    effects = {"stiction": 0.1, "coulomb_friction": 0.05}
    assert params_update(effects, lib) == {"hand": {"joint_friction": 0.05}}
    assert not_in_simulator(effects, lib) == ["stiction"]
    fitted = {"joints": {"kp": [30.0] * 8, "kd": [2.6] * 8, "effects": effects,
                         "stribeck_velocity_rad_s": 0.1}}  # fmt: skip
    update, details = calibration_update(fitted)
    assert "stiction" not in str(update)
    assert details["not_in_simulator"] == ["stiction"]
    assert details["stribeck_velocity_rad_s"] == 0.1  # the excess means something only with it


def test_the_stiction_scenarios_use_slow_triangles_and_judge_the_kinetic_level_optional():
    cases = scenarios()
    for name in ("stiction_strong", "stiction_weak", "outside_lugre_stiction", "control_slow",
                 "coulomb_slow"):  # fmt: skip
        assert cases[name]["protocol"] == "slow"
    assert [s for s, _, _ in JOINT_PROTOCOL_SLOW][2:] == ["slow"] * 3
    truth = {"coulomb_friction": 0.05, "stiction": 0.1}
    opt = {"coulomb_friction"}
    assert _truth_as_named(truth, {"stiction": {}}, opt) == pytest.approx({"stiction": 0.15})
    assert _truth_as_named(truth, {"stiction": {}, "coulomb_friction": {}}, opt) == truth

    def seed_row(named: dict) -> dict:
        p = {"value": 0.14, "unit": "N m", "ci95": [0.13, 0.15]}
        return {"seed": 0, "named": {k: p for k in named}, "unexplained": False,
                "truth": {"lugre_stiction": 0.15, **truth}, "shrink_median": 1.5,
                "after_over_floor_median": 1.0}  # fmt: skip

    case = cases["outside_lugre_stiction"]
    alone = scenario_row(case, [seed_row(["stiction"])])
    assert alone["detection_rate"] == 1.0 and alone["false_positive_rate"] == 0.0
    assert alone["param_rel_err_median"] == pytest.approx(0.01 / 0.15)
    coulomb_only = scenario_row(case, [seed_row(["coulomb_friction"])])
    assert coulomb_only["detection_rate"] == 0.0
    backlash = scenario_row(case, [seed_row(["stiction", "backlash"])])
    assert backlash["false_positive_rate"] == 1.0
    with pytest.raises(Exception, match="unknown joint protocol"):
        run_case({}, 0.0, 0, protocol="fast")


def test_the_report_shows_the_profiled_stribeck_velocity():
    from calibration.gap.report import _effect_lines

    entry = {
        "name": "stiction", "subsystem": "joints", "status": "accepted",
        "params": {"dFs": {"value": 0.1, "unit": "N m", "ci95": [0.09, 0.11]}},
        "evidence": {"delta_bic": -50.0, "held_out_rmse_before_rad": 0.004,
                     "held_out_rmse_after_rad": 0.002},
        "stribeck_velocity_rad_s": {"value": 0.5, "ci95": [0.2, None], "unit": "rad/s",
                                    "at_range_end": True},
    }  # fmt: skip
    line = _effect_lines({"effects": [entry]})[-1]
    assert "Stribeck velocity (at the searched range's end" in line
    assert "vs (rad/s) | 0.5 | [0.2, open]" in line


def test_the_report_says_what_the_simulator_cannot_carry():
    from calibration.gap.report import _calibration_lines

    report = {
        "calibration": {"joints": {"written": True, "test_rmse_before_rad": 0.003,
                                   "test_rmse_after_rad": 0.002}},
        "fitted": {"joints": {"effects": {"stiction": 0.1}}},
    }  # fmt: skip
    lines = _calibration_lines(report)
    assert any("no field for stiction" in line for line in lines)
