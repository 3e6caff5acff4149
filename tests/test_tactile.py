from __future__ import annotations

import mujoco
import numpy as np
import pytest

from writing_rl.sim.model import grasp_pose
from writing_rl.sim.params import TactileParams
from writing_rl.sim.rng import EnvRandom
from writing_rl.sim.simulator import HandSim
from writing_rl.sim.tactile import (
    CreepHysteresis,
    TactileSignalModel,
    contact_features,
    creep_play_series,
    curve_force,
    curve_voltage,
    dead_taxel_mask,
    taxel_forces,
)


def _press(sim: HandSim, squeeze: float) -> None:
    """A scripted press: the pen is held by the weld; the three fingers close past the contact
    pose by `squeeze` rad on both flexion joints (all three, so that the pushes balance and the
    held pen stays put); 1 s lets the torque-limited servos arrive."""
    sim.reset()
    g = grasp_pose(sim.params.hand, sim.params.pen)
    q = sim.finger_targets()
    q[:, sim.index.flexion[0::2]] = g.q_mcp + squeeze
    q[:, sim.index.flexion[1::2]] = g.q_pip + squeeze
    sim.set_finger_targets(q)
    for _ in range(250):
        sim.control_step(wrist=False)


def _mujoco_pad_normal_force(sim: HandSim, finger: int) -> float:
    """Independent oracle: sum of mj_contactForce normals of contacts touching the pad."""
    model = sim.batch.get_model(0)
    data = sim.batch.get_data(0)
    mujoco.mj_forward(model, data)
    pad = sim.index.pad_geom[finger]
    total = 0.0
    wrench = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if pad in (c.geom[0], c.geom[1]):
            mujoco.mj_contactForce(model, data, i, wrench)
            total += wrench[0]
    return total


def test_press_lights_taxels_near_the_press_point(params):
    sim = HandSim(params, 1)
    _press(sim, squeeze=0.004)
    forces = sim.taxel_forces()[0]
    assert (sim.pad_forces()[0] > 0.3).all()
    pos_w, _ = sim.taxel_frames_w()
    pen_tip, pen_axis = sim.pen_pose()
    for f in range(3):
        lit = forces[f] > 0
        assert 3 <= lit.sum() <= 60  # a footprint: not one taxel, not the whole array
        # the press point: on the pad sphere, towards the nearest point of the pen's axis
        centre = sim.geom_xpos[0, sim.index.pad_geom[f]]
        rel = centre - pen_tip[0]
        towards = -(rel - (rel @ pen_axis[0]) * pen_axis[0])
        press = centre + params.hand.pad_radius * towards / np.linalg.norm(towards)
        centroid = (forces[f][:, None] * pos_w[0, f]).sum(0) / forces[f].sum()
        assert np.linalg.norm(centroid - press) < 1.0e-3
        strongest = pos_w[0, f, np.argmax(forces[f])]
        assert np.linalg.norm(strongest - press) < 2.0e-3
        far = np.linalg.norm(pos_w[0, f] - press, axis=1) > 6e-3
        assert not forces[f][far].any()  # nothing lights far from the press


def test_taxel_sum_matches_contact_normal_force(params):
    sim = HandSim(params, 1)
    for squeeze in (0.003, 0.008):  # about 0.25 N and 1 N per pad
        _press(sim, squeeze)
        totals = sim.taxel_forces()[0].sum(axis=-1)
        for f in range(3):
            oracle = _mujoco_pad_normal_force(sim, f)
            assert oracle > 0.2
            assert abs(totals[f] - oracle) <= 0.02 * oracle


def test_nothing_lights_without_contact(params):
    sim = HandSim(params, 1)
    sim.reset()  # open hand around the held pen
    for _ in range(50):
        sim.control_step(wrist=False)
    assert not sim.taxel_depth().any()
    assert not sim.taxel_forces().any()
    assert not sim.pad_forces().any()


def test_taxel_forces_distribute_pad_force_by_depth():
    depth = np.array([[0.0, 1.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    f = taxel_forces(depth, np.array([2.0, 5.0]))
    np.testing.assert_allclose(f[0], [0.0, 0.5, 1.5, 0.0])  # 2 N shared 1:3
    np.testing.assert_array_equal(f[1], 0.0)  # no depth: nothing, whatever the solver says


def test_voltage_curve_inverts_and_has_a_dead_zone():
    a, b, c = 0.5, 0.25, 0.02
    force = np.linspace(0.03, 2.0, 50)
    np.testing.assert_allclose(curve_force(curve_voltage(force, a, b, c), a, b, c), force)
    assert (curve_voltage(np.array([0.0, 0.01, c]), a, b, c) == 0).all()
    # F(v) at v = 1 V by hand: 0.5 * 0.25 / 0.75 + 0.02 = 0.18667 N
    np.testing.assert_allclose(curve_force(np.array(1.0), a, b, c), 0.5 * 0.25 / 0.75 + 0.02)


def _signal(**kw) -> TactileSignalModel:
    base = dict(noise_std=0.0, dropout_prob=0.0, quantization=0.0, gain_spread=0.0)
    base.update(kw)
    return TactileSignalModel(TactileParams(**base), 2, EnvRandom.from_seed(0, 2))


def test_signal_model_dead_taxels_quantization_and_saturation():
    model = _signal(quantization=0.01, dead_taxels=(5,))
    force = np.full((2, 3, 128), 0.123)
    force[..., 7] = 50.0  # far above the curve's full scale
    out = model.measure(force)
    dead = dead_taxel_mask(model.params)
    assert dead[[0, 15, 112, 127, 5]].all() and dead.sum() == 5
    assert (out[..., dead] == 0).all()
    live = out[..., ~dead & (np.arange(128) != 7)]
    np.testing.assert_allclose(live, 0.12)  # rounded to 0.01 N
    np.testing.assert_allclose(out[..., 7], np.round(model.saturation_force / 0.01) * 0.01)
    below_dead_zone = model.measure(np.full((2, 3, 128), 0.015))  # c = 0.02 N
    assert not below_dead_zone.any()


def test_signal_model_dropout_holds_the_previous_frame():
    model = _signal(dropout_prob=1.0)
    model.held[:] = 0.3
    out = model.measure(np.full((2, 3, 128), 1.0))
    np.testing.assert_array_equal(out, 0.3)


def test_signal_model_is_seeded():
    p = TactileParams(gain_spread=0.1)
    force = np.full((2, 3, 128), 0.5)
    a = TactileSignalModel(p, 2, EnvRandom.from_seed(3, 2)).measure(force)
    b = TactileSignalModel(p, 2, EnvRandom.from_seed(3, 2)).measure(force)
    c = TactileSignalModel(p, 2, EnvRandom.from_seed(4, 2)).measure(force)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_contact_features_weighted_mean_and_vector_sum():
    p = TactileParams()
    force = np.zeros((1, 3, 4))
    force[0, 0, :2] = [0.3, 0.1]  # pad 0: two active taxels
    force[0, 1, 0] = 0.02  # pad 1: below the contact threshold
    pos = np.zeros((1, 3, 4, 3))
    pos[0, 0, 0] = [0.0, 0.0, 0.0]
    pos[0, 0, 1] = [0.004, 0.0, 0.0]
    normal = np.zeros((1, 3, 4, 3))
    normal[..., 2] = 1.0
    in_contact, position, vector = contact_features(force, pos, normal, p)
    assert in_contact.tolist() == [[True, False, False]]
    np.testing.assert_allclose(position[0, 0], [0.001, 0.0, 0.0])  # (0.3*0 + 0.1*4 mm) / 0.4
    np.testing.assert_allclose(vector[0, 0], [0.0, 0.0, 0.4])
    assert not position[0, 1:].any() and not vector[0, 1:].any()


@pytest.mark.parametrize("bad", [{"v_max": 5.0}, {"curve_b": 0.5}])
def test_voltage_full_scale_must_be_below_the_pole(bad):
    from writing_rl.errors import ParameterError

    with pytest.raises(ParameterError, match="v_max"):
        TactileParams(**bad)


@pytest.mark.parametrize(
    "creep, creep_time, hysteresis", [(0.2, 1.0, 0.04), (0.3, 8.0, 0.0), (0.0, 1.0, 0.05)]
)
def test_the_compiled_creep_and_play_equal_the_frame_by_frame_operator(
    creep, creep_time, hysteresis
):
    # a random walk of loads on 7 taxels, with rests at zero: every branch of the play
    rng = np.random.default_rng(3)
    force = np.maximum(np.cumsum(rng.normal(0.0, 0.04, (400, 7)), axis=0), 0.0)
    dyn = CreepHysteresis(creep, creep_time, hysteresis, 0.02)
    frames = np.stack([dyn(force[k : k + 1], shape=(1, 7))[0] for k in range(len(force))])
    series = creep_play_series(force, creep, creep_time, hysteresis, 0.02)
    np.testing.assert_array_equal(series, frames)
    assert np.abs(series - force).max() > 0.01  # the effects act: the test can tell
