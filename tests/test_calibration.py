"""Calibration: recordings validated, known curves and gains recovered from simulated data, and
the calibration file changes the simulator the way it says."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.commands import calibrate_joints, calibrate_tactile
from calibration.joint_sim import JointReplay
from calibration.record_sim import record_joint_response, record_tactile_press
from calibration.recordings import RecordingError, load_recording, save_recording
from calibration.tactile_fit import fit_tactile
from writing_rl.sim.params import SimParams, load_params

TRUE_KP = (36.0, 31.0, 30.0, 36.0, 31.0, 30.0, 36.0, 31.0)  # mcp, pip, spread groups
TRUE_KD = (2.9, 2.4, 2.5, 2.9, 2.4, 2.5, 2.9, 2.4)


def test_the_tactile_curve_is_recovered_per_taxel_and_bad_taxels_are_flagged():
    rec = record_tactile_press(SimParams(), dead=(3, 40), stuck=(7,), seed=1)
    fit = fit_tactile([rec])
    assert fit["flags"][3] == fit["flags"][40] == "dead" and fit["flags"][7] == "stuck"
    ok = np.array([f == "ok" for f in fit["flags"]])
    assert ok.sum() == 125 and np.isnan(fit["a"][3])  # left out, not fitted
    assert fit["mean_fit_error"] < 0.02
    for key in ("a", "b", "c"):
        true = np.array(rec.meta[f"curve_{key}"])
        rel = np.abs(fit[key][ok] - true[ok]) / true[ok]
        assert rel.max() < 0.02, key


@pytest.fixture(scope="module")
def joint_recordings(tmp_path_factory):
    true = SimParams().replace(hand={"kp": TRUE_KP, "kd": TRUE_KD})
    folder = tmp_path_factory.mktemp("rec")
    return [
        str(
            save_recording(
                record_joint_response(true, s, duration=2.0, seed=i), folder / f"{s}.npz"
            )
        )
        for i, s in enumerate(("step", "sine"))
    ]


def test_known_gains_are_recovered_and_the_file_changes_the_simulator(joint_recordings, tmp_path):
    out = tmp_path / "cal.json"
    result = calibrate_joints(
        joint_recordings,
        str(out),
        SimParams(),
        "per_group",
        150,
        str(tmp_path / "fit.png"),
        progress=False,
    )
    np.testing.assert_allclose(result["kp"], TRUE_KP, rtol=0.01)
    np.testing.assert_allclose(result["kd"], TRUE_KD, rtol=0.01)
    assert result["fit_error"] < result["rmse_before_rad"] / 2
    assert (tmp_path / "fit.png").read_bytes()[:4] == b"\x89PNG"
    # the file is what the simulator loads, and it makes the simulated response match
    calibrated = load_params(out)
    np.testing.assert_allclose(calibrated.hand.kp, result["kp"])
    rec = load_recording(joint_recordings[0])
    replay = JointReplay(calibrated, 1)
    q_cal, _ = replay.replay(
        rec.q_cmd, rec.q[0], np.asarray(calibrated.hand.kp), np.asarray(calibrated.hand.kd)
    )
    q_def, _ = replay.replay(
        rec.q_cmd, rec.q[0], np.asarray(SimParams().hand.kp), np.asarray(SimParams().hand.kd)
    )
    rmse = lambda q: float(np.sqrt(((q[0] - rec.q) ** 2).mean()))  # noqa: E731
    assert rmse(q_cal) < 0.0035 < rmse(q_def)  # at the noise floor (2 mrad + rounding)
    # a tactile fit merges into the same file, keeping the gains
    press = tmp_path / "press.npz"
    save_recording(record_tactile_press(SimParams(), dead=(5,)), press)
    tactile = calibrate_tactile([str(press)], str(out), SimParams())
    merged = json.loads(out.read_text())
    assert "joint_fit" in merged and "tactile_fit" in merged
    assert 5 in load_params(out).tactile.dead_taxels and tactile["fit_error"] < 0.02
    assert load_params(out).hand.kp == calibrated.hand.kp


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def _good_press(n=50):
    t = np.arange(n) / 100.0
    return dict(
        kind="tactile_press",
        t=t,
        force=np.ones((n, 128)),
        voltage=np.ones((n, 128)),
        rate_hz=100.0,
        finger="f1",
    )


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("voltage"), "key 'voltage': expected a tactile_press key"),
        (lambda d: d.update(force=np.ones((50, 64))), "key 'force': expected shape (50, 128)"),
        (lambda d: d["voltage"].__setitem__((3, 4), np.nan), "1 NaN or infinite of 6400"),
        (lambda d: d["t"].__setitem__(10, 0.0), "strictly increasing"),
        (lambda d: d.update(rate_hz=250.0), "key 'rate_hz': expected the rate of t"),
        (lambda d: d.update(kind="joint_angles"), "key 'kind'"),
        (lambda d: d.update(meta="{not json"), "key 'meta': expected a JSON string"),
    ],
)
def test_every_invalid_recording_gets_its_specific_error(tmp_path, change, message):
    data = _good_press()
    change(data)
    path = _write(tmp_path / "bad.npz", **data)
    with pytest.raises(RecordingError) as err:
        load_recording(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        load_recording(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(RecordingError, match="not a readable"):
        load_recording(junk)
    assert load_recording(_write(tmp_path / "ok.npz", **_good_press())).finger == "f1"
