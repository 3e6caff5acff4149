"""The footprint model (`estimation.footprint`, issue 19): each pad's contact normal from the
shape of its pressure pattern, checked against MuJoCo's own pen and pads (the taxel depths
come from MuJoCo's tactile sensor, the truth from the simulator's body poses), against a
footprint cut off by the patch's edge, and in the estimator it feeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimation.footprint import MIN_ACTIVE, footprint_directions
from writing_rl.sense.estimator import TactileEstimator
from writing_rl.sense.kinematics import HandKinematics
from writing_rl.sim.params import SimParams
from writing_rl.sim.simulator import HandSim
from writing_rl.sim.tactile import dead_taxel_mask


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _fit(kin: HandKinematics, params: SimParams, force, start, hint):
    t = params.tactile
    return footprint_directions(
        force,
        kin.layout_normal,
        ~dead_taxel_mask(t),
        t.cols,
        start,
        hint,
        shell_radius=kin.shell_radius,
        pen_radius=params.pen.radius,
        taxel_threshold=t.taxel_threshold,
        zero_level=t.curve_c + t.deadband,
    )


def _mean_normals(kin, params, force):
    active = np.where(force > params.tactile.taxel_threshold, force, 0.0)
    v = np.einsum("npt,ptk->npk", active, kin.layout_normal)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _true_normals(sim: HandSim, kin: HandKinematics) -> tuple[np.ndarray, np.ndarray]:
    """Per pad, in its link frame: the unit direction from the pad's centre to the pen axis
    (perpendicular to it) and the axis, from the simulator's body poses."""
    tip, axis = sim.pen_pose()
    link_pos, link_rot = sim.distal_pose()
    rt = np.swapaxes(link_rot, -1, -2)
    tip_l = (rt @ (tip[:, None, :] - link_pos)[..., None])[..., 0]
    axis_l = (rt @ np.broadcast_to(axis[:, None, :], tip_l.shape)[..., None])[..., 0]
    v = tip_l - kin.pad_centre
    v = v - (v * axis_l).sum(-1, keepdims=True) * axis_l
    return v / np.linalg.norm(v, axis=-1, keepdims=True), axis_l


@pytest.fixture(scope="module")
def writing_frames():
    """MuJoCo's taxel forces and the truth along the shipped policy's own strokes (the big
    circle, the heart, the digits 2 and 8: the pen tilts and slides in the grasp), every 4th
    step from the 10th of 90."""
    import dataclasses

    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from writing_rl.learn.evaluate import SHIPPED, load_policy
    from writing_rl.task.writing_task import WritingTask

    actor, config, _ = load_policy(SHIPPED)
    params = SimParams()
    strokes = ("circle_big", "heart", "2", "8")
    n = len(strokes)
    cfg = dataclasses.replace(config.task(), strokes=strokes, randomize=0.0, pool_size=1)
    task = WritingTask(params, cfg, n, seed=0)
    r = task.reset(np.arange(n), strokes=np.arange(n))
    kin = task.kin
    frames = []
    for k in range(90):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            obs = TensorDict({"observation": torch.from_numpy(r.observation)}, [n])
            r = task.step(actor(obs)["action"].numpy())
        if k >= 10 and k % 4 == 0:
            e_true, axis_l = _true_normals(task.sim, kin)
            _, axis = task.sim.pen_pose()
            frames.append((task.sim.taxel_forces().copy(), e_true, axis_l, axis.copy()))
    return params, kin, frames


def test_the_footprint_finds_mujocos_contact_normal(writing_frames):
    """On MuJoCo's own taxel depths (noise-free forces), the fitted normal is within a tenth
    of a degree of the true one where the mean normal is off by about a degree, and on the
    measured signal (noise, dead zone, quantization, dropout) it still beats the mean."""
    params, kin, frames = writing_frames
    fit_err, mean_err, tilts = [], [], []
    for force, e_true, axis_l, axis in frames:
        start = _mean_normals(kin, params, force)
        e, ok, info, _ = _fit(kin, params, force, start, axis_l)
        touching = (force > params.tactile.taxel_threshold).sum(-1) >= MIN_ACTIVE
        assert ok[touching].mean() > 0.9
        assert np.isfinite(info[ok]).all()
        fit_err.append(_angle_deg(e, e_true)[touching])
        mean_err.append(_angle_deg(start, e_true)[touching])
        tilts.append(np.degrees(np.arccos(np.abs(axis[:, 2]))))
    fit_err, mean_err = np.concatenate(fit_err), np.concatenate(mean_err)
    assert np.concatenate(tilts).max() > 5.0  # the stroke tilts the pen
    assert np.median(mean_err) > 0.5, np.median(mean_err)
    assert np.median(fit_err) < 0.1, np.median(fit_err)
    assert np.percentile(fit_err, 90) < np.percentile(mean_err, 90)

    # the pen axis from the footprint's elongation, starting from a hint ~3 deg off
    rng = np.random.default_rng(0)
    axis_err = []
    for force, _, axis_l, _ in frames:
        start = _mean_normals(kin, params, force)
        hint = axis_l + 0.05 * rng.standard_normal(axis_l.shape)
        _, ok, _, axis = _fit(kin, params, force, start, hint)
        cos = np.abs((axis * axis_l).sum(-1))[ok]
        axis_err.append(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))
    assert np.median(np.concatenate(axis_err)) < 0.1  # measured 3e-6 deg (the hint: 3 deg)

    # the measured signal: the sensor model's noise, dead zone, quantization and dropout
    from writing_rl.sim.rng import EnvRandom
    from writing_rl.sim.tactile import TactileSignalModel

    n = frames[0][0].shape[0]
    sensor = TactileSignalModel(params.tactile, n, EnvRandom.from_seed(3, n))
    fit_err, mean_err = [], []
    for force, e_true, axis_l, _ in frames:
        measured = sensor.measure(force)
        start = _mean_normals(kin, params, measured)
        e, _, _, _ = _fit(kin, params, measured, start, axis_l)
        touching = (measured > params.tactile.taxel_threshold).sum(-1) >= 10
        fit_err.append(_angle_deg(e, e_true)[touching])
        mean_err.append(_angle_deg(start, e_true)[touching])
    fit_err, mean_err = np.concatenate(fit_err), np.concatenate(mean_err)
    assert np.median(fit_err) < 0.5 * np.median(mean_err), (np.median(fit_err), np.median(mean_err))


def test_a_footprint_cut_off_by_the_patch_edge_is_recovered():
    """A pen placed so its footprint runs off the patch's end: the taxels that see it (the
    exact sphere-cylinder depths of the docstring, through the sensor's dead zone and
    quantization) give back the true normal within the few visible taxels' resolution; the
    mean normal is pulled inwards by degrees."""
    params = SimParams()
    kin = HandKinematics(params)
    t = params.tactile
    m = kin.layout_normal[0]  # [T, 3], pad 0's taxel directions
    centre_dir = m.mean(0) / np.linalg.norm(m.mean(0))
    # the taxel grid's long direction: from the first to the last column of the middle row
    row = t.rows // 2
    along = m[row * t.cols + t.cols - 1] - m[row * t.cols]
    along -= (along @ centre_dir) * centre_dir
    along /= np.linalg.norm(along)
    across = np.cross(centre_dir, along)
    rho, radius = kin.shell_radius, params.pen.radius
    last = m[row * t.cols + t.cols - 1]
    edge = math.acos(last @ centre_dir)  # the last column's angle from the patch's centre
    tilt = edge - math.radians(4.0)  # the contact 4 deg inside the last column
    e = math.cos(tilt) * centre_dir + math.sin(tilt) * along
    a = np.cross(e, across)  # the pen runs along the patch's long direction, off its end
    dist_d = rho + radius - 1.5e-3
    q = rho**2 * (1 - (m @ a) ** 2) - 2 * rho * dist_d * (m @ e) + dist_d**2
    depth = np.maximum(radius - np.sqrt(q), 0.0)
    force = 250.0 * depth
    zero = t.curve_c + t.deadband
    force = np.round(np.where(force > zero, force, 0.0) / t.quantization) * t.quantization
    force[dead_taxel_mask(t)] = 0.0
    forces = np.zeros((1, 3, t.num_taxels))
    forces[0, 0] = force
    start = _mean_normals(kin, params, forces)
    hint = np.broadcast_to(a, (1, 3, 3)).copy()
    fitted, ok, _, _ = _fit(kin, params, forces, start, hint)
    assert ok[0, 0]
    mean_err, fit_err = _angle_deg(start[0, 0], e), _angle_deg(fitted[0, 0], e)
    assert mean_err > 3.0, mean_err  # measured 5.8 deg
    assert fit_err < 1.0 and fit_err < mean_err / 5, (fit_err, mean_err)  # measured 0.5
    # the untouched pads keep their (zero) mean normals
    assert not ok[0, 1:].any() and np.array_equal(fitted[0, 1:], start[0, 1:])


def test_too_few_taxels_keep_the_mean_normal():
    params = SimParams()
    kin = HandKinematics(params)
    t = params.tactile
    force = np.zeros((1, 3, t.num_taxels))
    force[0, 0, [40, 41, 42, 43][: MIN_ACTIVE - 1]] = 0.2
    start = _mean_normals(kin, params, force)
    hint = np.tile(np.array([0.0, 0.0, 1.0]), (1, 3, 1))
    fitted, ok, info, axis = _fit(kin, params, force, start, hint)
    assert not ok.any()
    assert np.array_equal(fitted, start)
    assert np.isnan(info).all() and not axis.any()


def test_the_estimator_reads_the_footprint_and_the_policy_the_means(writing_frames):
    """The default formulation refines its contact normals, the paper's keeps the means, and
    the touch features the policy observes (`last_contacts`) stay the means either way."""
    params, kin, frames = writing_frames
    default = TactileEstimator(params, 1, "default", kin=kin)
    paper = TactileEstimator(params, 1, "paper", kin=kin)
    assert default.footprint and not paper.footprint
    assert not TactileEstimator(params, 1, "default", kin=kin, footprint=False).footprint
    sim = HandSim(params, 1, seed=0)
    force = frames[-1][0][:1]
    q, wrist_q = sim.finger_qpos(), sim.qpos[:, sim.index.wrist_qpos]
    touch = kin.touch(force, q, wrist_q, params.tactile)
    means = touch.world()
    refined = kin.footprint_contacts(touch, params.tactile, np.array([[0, 0, 1.0]]),
                                     params.pen.radius).contacts()  # fmt: skip
    assert np.array_equal(refined[0], means[0])
    # the same total force per pad, along a direction that moved
    np.testing.assert_allclose(np.linalg.norm(refined[2], axis=-1),
                               np.linalg.norm(means[2], axis=-1), rtol=1e-12)  # fmt: skip
    assert np.abs(refined[2] - means[2]).max() > 1e-6
    default.reset_to_grasp(np.arange(1), 0.5)
    default.estimate_from(force, q, wrist_q, np.array([0.5]), np.arange(1), params, touch)
    for seen, mean in zip(default.last_contacts, means, strict=True):
        assert np.array_equal(seen, mean)


def test_the_pen_radius_is_estimated_online():
    """A 4.6 mm pen in the simulated hand, the estimator told the nominal 4 mm: its online
    estimate (the solver's axis distance from each pad centre minus the fitted surface depth)
    finds the pen's radius within 0.1 mm, and a reset returns it to the nominal."""
    import dataclasses

    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from writing_rl.learn.evaluate import SHIPPED, load_policy
    from writing_rl.task.writing_task import WritingTask

    nominal = SimParams()
    big = dataclasses.replace(nominal, pen=dataclasses.replace(nominal.pen, radius=0.0046))
    actor, config, _ = load_policy(SHIPPED)
    strokes = ("circle_big", "heart")
    cfg = dataclasses.replace(config.task(), strokes=strokes, randomize=0.0, pool_size=1)
    task = WritingTask(big, cfg, len(strokes), seed=0)
    r = task.reset(np.arange(2), strokes=np.arange(2))
    sim, ids = task.sim, np.arange(2)
    est = TactileEstimator(nominal, 2, "default")
    est.reset_to_grasp(ids, nominal.wrist.f_desired)
    assert np.all(est.pen_radius == nominal.pen.radius)
    for _ in range(80):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            obs = TensorDict({"observation": torch.from_numpy(r.observation)}, [2])
            r = task.step(actor(obs)["action"].numpy())
        load = sim.wrist.air_load - sim.wrist_load()
        est.estimate_from(task.last_measured, sim.finger_qpos(), sim.qpos[:, sim.index.wrist_qpos],
                          load, ids, nominal)  # fmt: skip
    np.testing.assert_allclose(est.pen_radius, 0.0046, atol=1e-4)
    est.reset_to_grasp(ids[:1], nominal.wrist.f_desired)
    assert est.pen_radius[0] == nominal.pen.radius and abs(est.pen_radius[1] - 0.0046) < 1e-4
