from __future__ import annotations

import math

import mujoco
import numpy as np

from writing_rl.sim.model import FINGERS, ModelIndex, grasp_pose, make_model, taxel_frames_body
from writing_rl.sim.params import FINGER_JOINTS, SPREAD_JOINTS, WRIST_JOINTS, SimParams


def test_actuators_joints_and_taxels(params):
    model = make_model(params)
    names = [model.actuator(i).name for i in range(model.nu)]
    assert names[:8] == list(FINGER_JOINTS)  # eight actuated finger joints
    assert names[8:] == list(WRIST_JOINTS)
    for f in FINGERS:
        sensor = model.sensor(f"{f}_tactile")
        assert sensor.dim[0] == 3 * 128  # depth + two sliding speeds per taxel
    index = ModelIndex.of(model)
    assert index.num_taxels == 128
    for j in SPREAD_JOINTS:
        np.testing.assert_allclose(model.joint(j).range, [0.0, math.pi / 2])
    for i, j in enumerate(FINGER_JOINTS):
        assert model.actuator(j).gainprm[0] == params.hand.kp[i]
        assert model.dof_damping[model.jnt_dofadr[model.joint(j).id]] == params.hand.kd[i]
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_spread_joints_reach_90_degrees(params):
    model = make_model(params)
    data = mujoco.MjData(model)
    data.eq_active[:] = 1  # pen held where it is
    for j in SPREAD_JOINTS:
        data.ctrl[model.actuator(j).id] = math.pi / 2
    # 3 s: the servo's speed is bounded by torque limit / damping (2 N m / 2.63 N m s = 0.76 rad/s)
    for _ in range(1500):
        mujoco.mj_step(model, data)
    for j in SPREAD_JOINTS:
        assert math.degrees(data.joint(j).qpos[0]) > 89.0


def test_taxels_lie_on_the_pad_sphere_facing_the_pen(params):
    model = make_model(params)
    index = ModelIndex.of(model)
    pos, normal = taxel_frames_body(model, index)
    grasp = grasp_pose(params.hand, params.pen)
    for f in range(3):
        centre = model.geom_pos[index.pad_geom[f]]
        r = np.linalg.norm(pos[f] - centre, axis=1)
        shell = params.hand.pad_radius + params.tactile.shell_offset
        np.testing.assert_allclose(r, shell, rtol=1e-5)
        # the array's mean normal is the nominal contact direction (cos p, 0, -sin p)
        mean = normal[f].mean(axis=0)
        mean /= np.linalg.norm(mean)
        p = grasp.distal_pitch
        np.testing.assert_allclose(mean, [math.cos(p), 0.0, -math.sin(p)], atol=1e-6)


def test_pen_geometry_follows_parameters():
    p = SimParams().replace(pen={"radius": 0.006, "length": 0.16, "mass": 0.03})
    model = make_model(p)
    assert model.geom("pen_barrel").size[0] == 0.006
    assert math.isclose(model.body("pen").mass[0], 0.03)
