"""An export under tampering, and the controller under bad frames (issue 21): every file the
controller reads is checked against the manifest, and a refused frame changes no state."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from writing_rl.deploy.controller import Controller
from writing_rl.deploy.export import REQUIRED_FILES, PolicyRunner, export
from writing_rl.errors import InhandError
from writing_rl.learn.evaluate import SHIPPED


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export")
    shutil.copy(SHIPPED, root / "policy.torchrl")
    shutil.copy(SHIPPED.parent / "config.json", root / "config.json")
    export(root / "policy.torchrl", root / "export")
    return root / "export"


def _copy(exported: Path, tmp_path: Path, edit=None) -> Path:
    folder = tmp_path / "copy"
    shutil.copytree(exported, folder)
    if edit is not None:
        m = json.loads((folder / "manifest.json").read_text())
        edit(m)
        (folder / "manifest.json").write_text(json.dumps(m))
    return folder


def test_the_manifest_lists_every_file_the_controller_reads(exported):
    m = json.loads((exported / "manifest.json").read_text())
    assert set(REQUIRED_FILES) <= set(m["files"]) and m["params_file"] in m["files"]
    assert len(m["checkpoint_sha256"]) == 64


def test_an_edited_parameter_file_is_refused(exported, tmp_path):
    folder = _copy(exported, tmp_path)
    params = json.loads((folder / "params.json").read_text())
    params["hand"]["kp"] = [30.0] * 8
    (folder / "params.json").write_text(json.dumps(params))
    with pytest.raises(InhandError, match=r"params\.json: does not match the manifest's SHA-256"):
        Controller(folder, "onnx")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.update(files={}), "key 'files': expected every file the controller reads"),
        (lambda m: m.pop("files"), "key 'files': expected an object"),
        (lambda m: m["files"].pop("params.json"), r"lacks \['params.json'"),
        (lambda m: m["files"].update({"../x": "0" * 64}), "plain file names"),
        (lambda m: m.pop("checkpoint_sha256"), "key 'checkpoint_sha256'"),
        (lambda m: m["action"].update(scale_rad=float("nan")), r"action.scale_rad"),
    ],
)
def test_a_manifest_that_turns_checks_off_is_refused(exported, tmp_path, edit, message):
    with pytest.raises(InhandError, match=message):
        PolicyRunner(_copy(exported, tmp_path, edit), "onnx")


def test_a_manifest_that_is_not_json_or_a_missing_model_is_refused(exported, tmp_path):
    folder = _copy(exported, tmp_path)
    (folder / "policy.onnx").unlink()
    with pytest.raises(InhandError, match=r"policy\.onnx: the export's policy.onnx is missing"):
        PolicyRunner(folder, "onnx")
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(InhandError, match="manifest.json: not valid JSON"):
        PolicyRunner(folder, "onnx")


def test_the_eager_backend_refuses_another_checkpoint(exported, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(SHIPPED.parent / "config.json", other / "config.json")
    from torchrl.checkpoint import Checkpoint

    from writing_rl.learn.evaluate import load_policy

    actor, _, _ = load_policy(SHIPPED)
    Checkpoint(format="archive", actor=actor).save(other / "policy.torchrl")  # same weights
    folder = _copy(exported, tmp_path, lambda m: m.update(checkpoint=str(other / "policy.torchrl")))
    with pytest.raises(InhandError, match="does not match the manifest's SHA-256"):
        PolicyRunner(folder, "eager")
    PolicyRunner(exported, "eager")  # the exported one loads


# --- the controller's frames ---------------------------------------------------------------


def _frame(k: int) -> dict:
    """A plausible frame k: light touch on a few taxels, the hand half closed."""
    taxels = np.zeros((3, 128))
    taxels[:, 40 + k] = 0.2
    return {
        "taxels": taxels,
        "q": np.full(8, 0.5) + 0.01 * k,
        "wrist_q": np.array([0.0, 0.0, 0.01]),
        "zdot": 0.0,
        "target": np.array([0.001 * k, 0.0, 0.01, 0.0, 1.0]),
    }


def _controller(exported: Path) -> Controller:
    ctrl = Controller(exported, "onnx")
    ctrl.reset(np.full(8, 0.5), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    return ctrl


@pytest.mark.parametrize(
    ("key", "bad", "message"),
    [
        ("taxels", lambda f: f["taxels"].__setitem__((1, 7), np.nan), r"taxels: 1 NaN"),
        ("zdot", lambda f: f.update(zdot=float("nan")), r"zdot: 1 NaN"),
        ("q", lambda f: f["q"].__setitem__(3, np.inf), r"q: 1 NaN"),
        ("wrist_q", lambda f: f.update(wrist_q=np.zeros(2)), r"wrist_q: expected 3 values"),
        ("target", lambda f: f["target"].__setitem__(0, -np.inf), r"target: 1 NaN"),
    ],
)
def test_a_non_finite_frame_is_refused_and_changes_no_state(exported, key, bad, message):
    """Frames 0, bad, 1 give the same outputs as frames 0, 1: the refused frame left the
    estimator, the wrist and the previous action as they were."""
    want = _controller(exported)
    want.step(**_frame(0))
    expected = want.step(**_frame(1))
    ctrl = _controller(exported)
    ctrl.step(**_frame(0))
    frame = _frame(5)
    bad(frame)
    with pytest.raises(InhandError, match=message):
        ctrl.step(**frame)
    got = ctrl.step(**_frame(1))
    np.testing.assert_array_equal(got.finger_targets, expected.finger_targets)
    np.testing.assert_array_equal(got.observation, expected.observation)
    assert got.f_ext == expected.f_ext and got.wrist_command == expected.wrist_command


def test_the_wrist_cycle_refuses_a_non_finite_velocity(exported):
    ctrl = _controller(exported)
    with pytest.raises(InhandError, match="zdot: 1 NaN"):
        ctrl.wrist_command(0.01, float("nan"))
    assert np.isfinite(ctrl.wrist_command(0.01, 0.0))
