"""The grasp-frame action (`writing_rl.task.grasp_action`), with MuJoCo's kinematics as the oracle:
the joint increments it gives must move the pad spheres of the real model as each channel says."""

import json
import math

import mujoco
import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.sim.model import ModelIndex, grasp_pose, make_model
from writing_rl.sim.params import SimParams
from writing_rl.task.grasp_action import (
    DAMPING_SIGMA,
    GRASP_SCALES,
    closing_directions,
    finger_jacobians,
    grasp_step,
    pad_motion,
)
from writing_rl.task.writing_task import TaskConfig, WritingTask


@pytest.fixture(scope="module")
def hand():
    p = SimParams()
    model = make_model(p)
    idx = ModelIndex.of(model)
    g = grasp_pose(p.hand, p.pen)
    q = np.empty(8)
    q[idx.spread] = math.radians(p.hand.grasp_spread_deg)
    q[idx.flexion] = np.tile([g.q_mcp + 0.05, g.q_pip - 0.03], 3)  # near, not at, the grasp
    return p, model, idx, q


def _pads(model, idx, q):
    """[3, 3] world positions of the pad spheres' centres with the finger joints at q [8]."""
    data = mujoco.MjData(model)
    data.qpos[idx.finger_qpos] = q
    mujoco.mj_kinematics(model, data)
    return data.geom_xpos[idx.pad_geom].copy()


def _moved(hand, channel, amount=0.05):
    """The pads' world displacement [3, 3] (m) for one channel at `amount` of its scale, to
    first order."""
    p, model, idx, q = hand
    a = np.zeros((1, 6))
    a[0, channel] = amount
    dq = grasp_step(a, q[idx.flexion][None], q[idx.spread][None], p.hand.proximal_length,
                    p.hand.distal_length)[0]  # fmt: skip
    up, down = q.copy(), q.copy()
    up[idx.flexion] += dq
    down[idx.flexion] -= dq  # central: the second-order motion cancels, the first stays
    return (_pads(model, idx, up) - _pads(model, idx, down)) / 2, amount * GRASP_SCALES[channel]


def test_closing_directions_point_from_each_finger_at_the_pen(hand):
    p, model, idx, q = hand
    pads = _pads(model, idx, q)
    c = closing_directions(q[idx.spread][None])[0]
    towards_axis = -pads[:, :2] / np.linalg.norm(pads[:, :2], axis=1, keepdims=True)
    np.testing.assert_allclose(c, towards_axis, atol=1e-9)


@pytest.mark.parametrize("channel", [0, 1])
def test_a_move_carries_every_pad_its_share_along_its_closing_direction(hand, channel):
    p, model, idx, q = hand
    d, s = _moved(hand, channel)
    want = np.zeros(2)
    want[channel] = s
    c = closing_directions(q[idx.spread][None])[0]
    np.testing.assert_allclose(np.einsum("fk,fk->f", d[:, :2], c), c @ want, atol=2e-3 * s)
    np.testing.assert_allclose(d[:, 2], 0.0, atol=2e-3 * s)  # no pad rises or sinks
    if channel == 0:  # finger 1 closes along x: it moves by the whole move
        np.testing.assert_allclose(d[0], [s, 0.0, 0.0], atol=2e-3 * s)


def test_squeeze_closes_every_pad_alike_and_lift_raises_them(hand):
    p, model, idx, q = hand
    c = closing_directions(q[idx.spread][None])[0]
    d, s = _moved(hand, 2)
    np.testing.assert_allclose(np.einsum("fk,fk->f", d[:, :2], c), s, rtol=2e-3)
    np.testing.assert_allclose(d[:, 2], 0.0, atol=2e-3 * s)
    d, s = _moved(hand, 3)
    np.testing.assert_allclose(d[:, 2], s, rtol=2e-3)
    np.testing.assert_allclose(d[:, :2], 0.0, atol=2e-3 * s)


@pytest.mark.parametrize("channel", [4, 5])
def test_shear_moves_the_pads_against_each_other(hand, channel):
    d, s = _moved(hand, channel)
    assert abs(d[:, 2].sum()) < 1e-2 * s  # no net lift
    assert np.linalg.norm(d[:, 2]) == pytest.approx(s, rel=5e-3)  # the pattern is unit length
    np.testing.assert_allclose(d[:, :2], 0.0, atol=2e-3 * s)


def test_a_straight_finger_gets_a_bounded_step_and_a_bent_one_the_exact_inverse(hand):
    p, model, idx, q = hand
    h = p.hand
    a = np.ones((1, 6))
    spread = q[idx.spread][None]
    flex = q[idx.flexion].copy()
    exact = np.linalg.solve(
        finger_jacobians(flex[None], h.proximal_length, h.distal_length),
        pad_motion(a, spread)[..., None],
    )[..., 0].reshape(1, 6)
    np.testing.assert_allclose(grasp_step(a, flex[None], spread, h.proximal_length,
                                          h.distal_length), exact, rtol=1e-12)  # fmt: skip
    for pip in (0.0, 1e-4, -0.002):  # f2 straight or nearly: the exact inverse blows up
        flex[3] = pip
        dq = grasp_step(a, flex[None], spread, h.proximal_length, h.distal_length)
        motion = np.linalg.norm(pad_motion(a, spread)[0, 1])
        assert np.all(np.isfinite(dq))
        assert np.linalg.norm(dq[0, 2:4]) <= motion / (2 * DAMPING_SIGMA) * (1 + 1e-9)


def test_bad_scales_are_refused_by_name():
    with pytest.raises(ParameterError, match="grasp_scales"):
        TaskConfig(grasp_scales=(1e-3,) * 5)
    with pytest.raises(ParameterError, match="grasp_scales"):
        TaskConfig(grasp_scales=(1e-3, 1e-3, 0.0, 1e-3, 1e-3, 1e-3))
    for bad in (1e-3, ("1e-3",) * 6, (True,) * 6, (float("nan"),) * 6):
        with pytest.raises(ParameterError, match="grasp_scales"):
            TaskConfig(grasp_scales=bad)


def test_the_task_moves_its_finger_commands_by_the_grasp_step():
    task = WritingTask(config=TaskConfig(action_mode="grasp", pool_size=1), num_envs=2, seed=0)
    task.reset()
    sim = task.sim
    before = sim.finger_targets().copy()
    a = np.array([[0.5, -0.3, 0.1, 0.2, -0.4, 0.3], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    task.step(a)
    after = sim.finger_targets()
    h = task.params.hand
    want = grasp_step(a, before[:, idx_flex(sim)], before[:, sim.index.spread],
                      h.proximal_length, h.distal_length)  # fmt: skip
    np.testing.assert_allclose(after[:, idx_flex(sim)] - before[:, idx_flex(sim)], want, atol=1e-12)
    np.testing.assert_array_equal(after[:, sim.index.spread], before[:, sim.index.spread])
    assert np.abs(want[0]).max() > 1e-3 and np.all(want[1] == 0.0)


def idx_flex(sim):
    return sim.index.flexion


def test_a_grasp_action_run_trains_and_export_refuses_it_by_name(tmp_path):
    from conftest import TINY_TRAIN

    from writing_rl.deploy.export import export
    from writing_rl.errors import InhandError
    from writing_rl.learn.config import make_config
    from writing_rl.learn.train import Trainer
    from writing_rl.sim.params import SimParams

    run = tmp_path / "grasp"
    cfg = make_config(total_frames=64, action_mode="grasp", **TINY_TRAIN)
    with Trainer.create(cfg, SimParams(), run) as trainer:
        trainer.train(progress=False)
        trainer.checkpoint.save(run / "policy.torchrl")
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["action_mode"] == "grasp"
    with pytest.raises(InhandError, match="action mode 'grasp'"):
        export(run / "policy.torchrl", tmp_path / "out")


def test_the_grasp_scales_are_a_training_setting_kept_in_the_run_config():
    from writing_rl.learn.config import config_from_dict, config_to_dict, make_config

    cfg = make_config(action_mode="grasp", grasp_scales_mm=(0.2, 0.2, 0.1, 0.25, 0.5, 0.5))
    np.testing.assert_allclose(cfg.task().grasp_scales, [2e-4, 2e-4, 1e-4, 2.5e-4, 5e-4, 5e-4])
    saved = json.loads(json.dumps(config_to_dict(cfg)))  # as config.json holds it
    assert saved["grasp_scales_mm"] == [0.2, 0.2, 0.1, 0.25, 0.5, 0.5]
    assert config_from_dict(saved) == cfg
    # a run from before the setting existed ran with the defaults
    del saved["grasp_scales_mm"]
    np.testing.assert_allclose(config_from_dict(saved).task().grasp_scales, GRASP_SCALES)


@pytest.mark.parametrize(
    "values", [["1", "2"], ["0.2", "0.2", "0", "0.25", "0.5", "0.5"], ["nan"] * 6]
)
def test_bad_grasp_scales_on_the_command_line_are_refused_before_the_run_folder(
    tmp_path, capsys, values
):
    from writing_rl.apps.cli import main

    run = tmp_path / "run"
    argv = ["train", "--run", str(run), "--quiet", "--action-mode", "grasp"]
    assert main([*argv, "--grasp-scales-mm", *values]) == 2
    err = capsys.readouterr().err
    assert "grasp_scales" in err and "Traceback" not in err
    assert not run.exists()
