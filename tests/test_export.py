"""Export: ONNX Runtime, TorchScript and eager torch agree; the manifest guards the inputs;
the controller in closed loop reproduces `evaluate`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_TRAIN

from writing_rl.deploy.controller import Controller, replay
from writing_rl.deploy.export import BACKENDS, PolicyRunner, export
from writing_rl.errors import InhandError
from writing_rl.learn.config import make_config
from writing_rl.learn.evaluate import load_policy, metrics, rollout
from writing_rl.learn.train import Trainer
from writing_rl.sim.params import SimParams
from writing_rl.task.writing_task import OBS_DIM, TaskConfig, WritingTask, observation_slices


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("export")
    cfg = make_config(**{**TINY_TRAIN, "total_frames": 64, "glyph_speed_mm_s": 20.0})
    trainer = Trainer.create(cfg, SimParams(), root / "run")
    trainer.train(progress=False)
    trainer.close()
    ckpt = sorted((root / "run" / "checkpoints").iterdir())[-1]
    export(ckpt, root / "export")
    return ckpt, root / "export"


def _observations() -> np.ndarray:
    """Recorded observations from an episode, plus edge cases."""
    task = WritingTask(config=TaskConfig(pool_size=2, strokes=("heart",)), num_envs=2, seed=0)
    obs = [task.reset().observation]
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs.append(task.step(rng.uniform(-0.3, 0.3, (2, 6))).observation)
    obs = np.concatenate(obs)
    s = observation_slices()
    no_contact = obs[:1].copy()
    for k in ("contact_pos", "contact_force", "in_contact"):
        no_contact[:, s[k]] = 0.0
    saturated = obs[:1].copy()
    saturated[:, s["contact_force"]] = 50.0
    return np.concatenate([obs, no_contact, saturated]).astype(np.float32)


def test_backends_agree_within_1e5(exported):
    _, folder = exported
    obs = _observations()
    out = {b: PolicyRunner(folder, b)(obs) for b in BACKENDS}
    assert out["onnx"].shape == (len(obs), 6)
    for b in ("onnx", "torchscript"):
        assert np.abs(out[b] - out["eager"]).max() < 1e-5, b
    assert np.abs(out["eager"]).max() <= 1.0


def test_non_finite_input_is_rejected_before_inference(exported):
    runner = PolicyRunner(exported[1], "onnx")
    obs = np.zeros((1, OBS_DIM), dtype=np.float32)
    obs[0, observation_slices()["ext_force"]] = np.nan
    with pytest.raises(InhandError, match=r"not finite in \['ext_force'\]"):
        runner(obs)
    with pytest.raises(InhandError, match="entries, expected 49"):
        runner(np.zeros((1, 48)))


def test_the_manifest_matches_and_mismatches_are_refused(exported, tmp_path):
    ckpt, folder = exported
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["observation"]["dim"] == OBS_DIM
    assert manifest["action"]["mode"] == make_config().action_mode
    assert manifest["observation"]["layout"]["prev_action"] == [43, 49]
    shapes = pytest.approx(1000.0 * make_config().speed)  # the paces the run trained at
    assert manifest["target_speed_mm_s"] == {"shapes": shapes, "glyphs": 20.0}
    # a different calibration file than the one the policy was trained with
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"hand": {"kp": 30.0}}))
    with pytest.raises(InhandError, match="not the parameter / calibration file"):
        PolicyRunner(folder, "onnx", params_file=other)
    PolicyRunner(folder, "onnx", params_file=folder / "params.json")  # the right one
    # a different observation layout
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["observation"]["layout"]["prev_action"] = [42, 48]
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InhandError, match="observation layout"):
        PolicyRunner(bad, "onnx")
    # a tampered model file
    shutil.copytree(folder, tmp_path / "tampered")
    (tmp_path / "tampered" / "policy.onnx").write_bytes(b"not onnx")
    with pytest.raises(InhandError, match="SHA-256"):
        PolicyRunner(tmp_path / "tampered", "onnx")


def test_closed_loop_replay_equals_evaluate(exported):
    ckpt, folder = exported
    actor, config, params = load_policy(ckpt)
    want = metrics(rollout(actor, params, config, ("line",)))["line"]
    # eager and TorchScript compute the policy as evaluate does: the same episode, bit for bit
    for backend in ("eager", "torchscript"):
        result = replay(folder, "line", backend, seed=0)
        assert result["metrics"] == want, backend
        # its observation is the environment's (which is float32)
        assert result["max_observation_difference"] < 1e-5
    # ONNX Runtime's kernels round differently (1e-7) and a closed loop with contact carries
    # that on: the same metrics to 1% or 1 um (1 mN)
    got = replay(folder, "line", "onnx", seed=0)["metrics"]
    for key in ("x_err_mm", "y_err_mm", "rmse_mm", "f_ext_mean_N"):
        assert got[key] == pytest.approx(want[key], rel=1e-2, abs=1e-3), key
    assert got["perimeter_m"] == pytest.approx(want["perimeter_m"], rel=1e-2, abs=1e-6)
    assert got["completed"] == want["completed"]


def test_the_controller_accepts_voltages(exported):
    ctrl = Controller(exported[1], "torchscript")
    ctrl.reset(np.zeros(8) + 0.5, np.zeros(3), np.array([0, 0, 1.0]))
    out = ctrl.step(
        np.zeros((3, 128)), np.full(8, 0.5), np.zeros(3), 0.0, np.zeros(5), voltages=True
    )
    assert out.finger_targets.shape == (8,) and np.isfinite(out.finger_targets).all()


def test_a_moved_checkpoint_or_a_privileged_policy_is_refused_clearly(exported, tmp_path):
    _, folder = exported
    moved = tmp_path / "moved"
    shutil.copytree(folder, moved)
    m = json.loads((moved / "manifest.json").read_text())
    m["checkpoint"] = str(tmp_path / "gone" / "checkpoint.pt")
    (moved / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InhandError, match="needs the training run's config.json"):
        replay(moved, "circle_small", "onnx")
    with pytest.raises(InhandError, match="eager backend reloads the exported checkpoint"):
        PolicyRunner(moved, "eager")
    m["pose_source"] = "privileged"
    (moved / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InhandError, match="privileged pose"):
        Controller(moved, "onnx")
    m["pose_source"] = "estimator:paper"
    (moved / "manifest.json").write_text(json.dumps(m))
    assert Controller(moved, "onnx").source.name == "estimator:paper"
