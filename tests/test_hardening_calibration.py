"""Calibration inputs that gave silently wrong results (issue 21): joint names are matched to
the model's joints, what cannot be fitted is refused with the reason, and a calibration file
is always standard JSON."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from calibration.commands import calibrate_joints, calibrate_tactile
from calibration.errors import CalibrationError
from calibration.joint_fit import fit_joints
from calibration.record_sim import record_joint_response, record_tactile_press
from calibration.recordings import RecordingError, load_recording, save_recording
from writing_rl.apps.cli import main
from writing_rl.sim.params import FINGER_JOINTS, SimParams

FAST = dict(max_generations=2, popsize=8, progress=False)


@pytest.fixture(scope="module")
def step():
    return record_joint_response(SimParams(), "step", duration=1.0, seed=0)


def _strict_json(path) -> dict:
    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_columns_in_another_order_give_the_same_fit(step):
    order = np.arange(8)[::-1]
    shuffled = dataclasses.replace(
        step,
        q_cmd=step.q_cmd[:, order],
        q=step.q[:, order],
        joint_names=tuple(FINGER_JOINTS[j] for j in order),
    )
    a = fit_joints([step], SimParams(), **FAST)
    b = fit_joints([shuffled], SimParams(), **FAST)
    assert a["kp"] == b["kp"] and a["kd"] == b["kd"] and a["fit_error"] == b["fit_error"]
    # the same columns named in reverse are other joints' responses: another fit
    wrong = dataclasses.replace(step, joint_names=shuffled.joint_names)
    assert fit_joints([wrong], SimParams(), **FAST)["fit_error"] != a["fit_error"]


def test_a_subset_of_joints_calibrates_those_joints(step):
    cols = [FINGER_JOINTS.index("f1_mcp"), FINGER_JOINTS.index("f1_pip")]
    subset = dataclasses.replace(
        step, q_cmd=step.q_cmd[:, cols], q=step.q[:, cols], joint_names=("f1_mcp", "f1_pip")
    )
    params = SimParams()
    fit = fit_joints([subset], params, grouping="per_joint", **FAST)
    assert fit["joints"] == ["f1_mcp", "f1_pip"] and set(fit["groups"]) == {"f1_mcp", "f1_pip"}
    rest = [j for j in range(8) if j not in cols]
    assert [fit["kp"][j] for j in rest] == [params.hand.kp[j] for j in rest]
    assert np.isfinite(fit["fit_error"])


@pytest.mark.parametrize(
    ("names", "message"),
    [
        (("f1_mcp",) * 2 + FINGER_JOINTS[2:], r"each joint once, got \['f1_mcp'\] repeated"),
        (("garbage",) + FINGER_JOINTS[1:], r"names of the hand's joints .* \['garbage'\]"),
    ],
)
def test_unknown_or_repeated_joint_names_are_refused(step, tmp_path, names, message):
    path = save_recording(dataclasses.replace(step, joint_names=names), tmp_path / "r.npz")
    with pytest.raises(RecordingError, match=message) as err:
        load_recording(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: dataclasses.replace(r, q=r.q * 1e6), "not radians"),
        (
            lambda r: dataclasses.replace(r, t=r.t[:2], q=r.q[:2], q_cmd=r.q_cmd[:2]),
            "2 samples .* too short",
        ),
        (
            lambda r: dataclasses.replace(r, t=r.t * 5, rate_hz=50.0),
            "rate_hz 50 is not the servo model's control rate 250 Hz",
        ),
        (
            lambda r: dataclasses.replace(r, q_cmd=np.repeat(r.q_cmd[:1], len(r.t), 0)),
            "never changes",
        ),
    ],
)
def test_what_cannot_be_fitted_is_refused_before_fitting(step, tmp_path, change, message):
    path = save_recording(change(step), tmp_path / "bad.npz")
    out = tmp_path / "cal.json"
    with pytest.raises(CalibrationError, match=message) as err:
        calibrate_joints([str(path)], str(out), SimParams(), "per_group", 2, None, False)
    assert str(path) in str(err.value)
    assert not out.exists()


def test_a_calibration_file_is_standard_json(step, tmp_path, capsys):
    path = save_recording(step, tmp_path / "ok.npz")
    out = tmp_path / "cal.json"
    assert main(["calibrate", "joints", str(path), "--out", str(out), "--generations", "0"]) == 2
    assert "--generations 0" in capsys.readouterr().err
    calibrate_joints([str(path)], str(out), SimParams(), "per_group", 2, None, False)
    assert _strict_json(out)["joint_fit"]["fit_error"] > 0
    (tmp_path / "notcal.json").write_text("{}")
    with pytest.raises(CalibrationError, match="not a calibration file"):
        calibrate_joints([str(path)], str(tmp_path / "notcal.json"), SimParams(), "shared", 2,
                         None, False)  # fmt: skip


def test_a_press_from_an_unknown_finger_or_without_readings_is_refused(tmp_path):
    press = record_tactile_press(SimParams(), duration=1.0, seed=0)
    f9 = save_recording(dataclasses.replace(press, finger="f9"), tmp_path / "f9.npz")
    with pytest.raises(RecordingError, match=r"key 'finger': expected one of \('f1', 'f2'"):
        load_recording(f9)
    dark = save_recording(
        dataclasses.replace(press, voltage=np.zeros_like(press.voltage)), tmp_path / "dark.npz"
    )
    with pytest.raises(RecordingError, match=r"dark\.npz.*no taxel reads a voltage"):
        calibrate_tactile([str(dark)], str(tmp_path / "cal.json"), SimParams())
    assert not (tmp_path / "cal.json").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--effect", "backlash=100"], r"backlash=100.* allowed \[0.0, 0.1\] rad"),
        (["--effect", "backlash=nan"], "expected a finite number"),
        (["--ar1", "1.5"], r"ar1 = 1.5: the AR\(1\) coefficient is allowed \[0, 1\)"),
    ],
)
def test_record_sim_refuses_settings_out_of_range(tmp_path, capsys, argv, message):
    out = tmp_path / "r.npz"
    assert main(["record-sim", "joint", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert __import__("re").search(message, err[0]), err[0]
    assert not out.exists()


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "not a readable .npz"),
        (b"PK\x03\x04truncated", "not a readable .npz"),
    ],
)
def test_an_empty_or_truncated_recording_gets_one_line(tmp_path, capsys, payload, message):
    path = tmp_path / "r.npz"
    path.write_bytes(payload)
    assert main(["calibrate", "joints", str(path), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(path) in err[0]


def test_a_truncated_recording_is_refused(step, tmp_path):
    good = save_recording(step, tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(RecordingError, match="not a readable .npz"):
        load_recording(cut)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("rate_hz", np.array([250.0, 250.0]), "key 'rate_hz': expected one number"),
        ("rate_hz", "fast", "key 'rate_hz': expected one number"),
        ("signal", np.zeros(3), "key 'signal': expected one string"),
    ],
)
def test_a_recording_entry_of_the_wrong_kind_is_refused(step, tmp_path, key, value, message):
    path = save_recording(step, tmp_path / "r.npz")
    data = dict(np.load(path))
    data[key] = value
    np.savez(path, **data)
    with pytest.raises(RecordingError, match=message):
        load_recording(path)
