"""The gap workflow on simulated recordings with hidden effects (fixed seeds)."""

from __future__ import annotations

import json

import pytest

from calibration.effects import LIBRARY_DATA, LibraryError, load_library
from calibration.gap import run_gap, write_report
from calibration.gap_benchmark import run_case
from calibration.record_sim import record_joint_response
from calibration.recordings import RecordingError
from writing_rl.cli import main
from writing_rl.params import SimParams


def test_the_library_loader_validates_entries():
    lib = load_library()
    assert {
        "coulomb_friction",
        "command_delay",
        "servo_lag",
        "backlash",
        "torque_saturation",
        "encoder_bias",
        "gravity_load",
        "viscous_friction",
    } <= set(lib)
    broken = [dict(e) for e in LIBRARY_DATA]
    broken.append(dict(broken[0]))
    with pytest.raises(LibraryError, match="duplicate"):
        load_library(broken)
    bad_null = [dict(e) for e in LIBRARY_DATA]
    bad_null[0] = {**bad_null[0], "param": {**bad_null[0]["param"], "null": 9.0}}
    with pytest.raises(LibraryError, match="null 9.0 must lie"):
        load_library(bad_null)
    bad_hook = [{**LIBRARY_DATA[0], "hook": "magic"}]
    with pytest.raises(LibraryError, match="unknown hook"):
        load_library(bad_hook)
    bad_confound = [{**LIBRARY_DATA[0], "confounds": ["gremlins"]}]
    with pytest.raises(LibraryError, match="confounds unknown"):
        load_library(bad_confound)


def test_a_hidden_delay_is_named_and_its_value_recovered(tmp_path):
    report = run_case({"command_delay": 0.03}, 0.0, seed=0)
    names = [e["name"] for e in report["effects"]]
    assert names == ["command_delay"]
    (tau,) = report["effects"][0]["params"].values()
    assert tau["value"] == pytest.approx(0.03, rel=0.1)
    assert tau["ci95"][0] < 0.03 < tau["ci95"][1] or abs(tau["value"] - 0.03) < 0.003
    assert not report["unexplained"]["structure_remains"]
    shrink = [g["shrink"] for g in report["gap"].values()]
    assert min(shrink) > 3.0
    write_report(report, tmp_path / "gap", SimParams())
    saved = json.loads((tmp_path / "gap" / "report.json").read_text())
    assert {"effects", "rejected", "gap", "unexplained"} <= set(saved)
    assert (tmp_path / "gap" / "residuals.png").read_bytes()[:4] == b"\x89PNG"
    cal = json.loads((tmp_path / "gap" / "calibration.json").read_text())
    assert cal["kind"] == "inhand-calibration" and "gap_effects" in cal


def test_a_control_names_nothing_and_an_unknown_effect_is_unexplained():
    control = run_case({}, 0.0, seed=1)
    assert control["effects"] == []
    assert not control["unexplained"]["structure_remains"]
    unknown = run_case({"command_gain": 0.8}, 0.0, seed=2)
    assert unknown["unexplained"]["structure_remains"]
    assert unknown["unexplained"]["residual_variance_share"] > 0.5


def test_bad_inputs_are_refused(tmp_path):
    rec = record_joint_response(SimParams(), "step", duration=0.5)
    with pytest.raises(ValueError, match="at least two recordings"):
        run_gap([rec], SimParams(), progress=False)
    with pytest.raises(ValueError, match="unknown effect 'gremlins'"):
        record_joint_response(SimParams(), "step", duration=0.5, effects={"gremlins": 1.0})
    press = tmp_path / "press.npz"
    assert main(["record-sim", "tactile", "--out", str(press)]) == 0
    assert main(["gap", str(press), str(press), "--out", str(tmp_path / "g"), "--quiet"]) == 2
    with pytest.raises(RecordingError):
        from calibration.commands import _load_all
        from calibration.recordings import JointResponse

        _load_all([str(press)], JointResponse)
