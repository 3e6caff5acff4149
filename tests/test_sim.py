from __future__ import annotations

import numpy as np

from writing_rl.sim.grasp import descend, run_grasp
from writing_rl.sim.params import SimParams
from writing_rl.sim.simulator import HandSim
from writing_rl.sim.wrist import CompliantWrist, WristMode


def test_grasp_holds_the_pen_for_two_seconds(grasped):
    sim = grasped
    assert np.allclose(sim.pad_forces()[0], sim.params.grasp.grasp_force, rtol=0.15)
    start = sim.pen_in_hand()[0]
    tip_start, _ = sim.pen_pose()
    for _ in range(int(2.0 / sim.control_dt)):
        assert not sim.control_step(wrist=False).any()
        assert (sim.pad_forces()[0] > 0.5).all()  # every finger keeps touching
    slip = np.linalg.norm(sim.pen_in_hand()[0] - start)
    assert slip < 1e-3
    tip, axis = sim.pen_pose()
    assert tip[0, 2] > 0.5 * sim.params.wrist.start_clearance  # still above the paper
    assert axis[0, 2] > np.cos(np.radians(2.0))  # and upright


def test_wrist_reaches_and_holds_half_a_newton(grasped):
    sim = grasped
    forces, modes = [], []
    for _ in range(int(3.0 / sim.control_dt)):
        assert not sim.control_step().any()
        forces.append(sim.tip_force()[0])
        modes.append(sim.wrist.mode[0])
    forces, modes = np.array(forces), np.array(modes)
    assert modes[-1] == WristMode.FORCE
    # the switch follows the paper: POSITION, then TRANSITION for N cycles, then FORCE
    changes = np.flatnonzero(np.diff(modes)) + 1
    assert [modes[i] for i in changes] == [WristMode.TRANSITION, WristMode.FORCE]
    assert changes[1] - changes[0] == sim.params.wrist.transition_cycles  # blends i/N, i = 1..N
    # holding: the last second's mean within 5% of 0.5 N, its spread under 0.02 N (tolerance:
    # the integral force loop leaves a small lag from the grasp's creep under load, measured
    # 0.2% here; 5% is half the demo's 10% goal)
    hold = forces[-int(1.0 / sim.control_dt) :]
    assert abs(hold.mean() - 0.5) < 0.025 and hold.std() < 0.02
    # smooth transition: no spike above 2x the target (measured peak 0.63 N), no bounce off
    assert forces.max() < 2 * sim.params.wrist.f_desired
    touched = np.argmax(forces > 0)
    assert (forces[touched + 5 :] > 0.1).all()


def test_wrist_state_machine_blends_over_n_cycles():
    p = SimParams().wrist
    wrist = CompliantWrist(p, 1, 0.004)
    wrist.reset(slice(None), 0.0, -0.01)
    force = np.array([p.f_threshold * 5 / p.force_filter])  # exceeds f_th once filtered
    z = np.zeros(1)
    modes = []
    for _ in range(3 * p.transition_cycles + 5):
        wrist.update(z, z, force)
        modes.append(int(wrist.mode[0]))
    n = p.transition_cycles
    assert WristMode.TRANSITION in modes
    first_t = modes.index(WristMode.TRANSITION)
    first_f = modes.index(WristMode.FORCE)
    assert first_f - first_t == n and first_t >= n - 1  # N cycles blending i/N, i = 1..N
    # in force mode with too much force the command rises (lifts the pen)
    before = wrist.z_cmd.copy()
    wrist.update(z, z, force)
    assert wrist.z_cmd[0] > before[0]


def _trajectory(seed: int, num_envs: int = 1, nthread: int = 1) -> np.ndarray:
    sim = HandSim(SimParams(), num_envs, seed=seed, nthread=nthread)
    run_grasp(sim)
    descend(sim, settle_time=0.1)
    states = []
    for _ in range(50):
        sim.control_step()
        states.append(sim.qpos.copy())
    return np.stack(states)


def test_same_seed_same_trajectory_bit_for_bit():
    a, b = _trajectory(0), _trajectory(0)
    assert np.array_equal(a, b)


def test_a_batch_equals_single_simulations():
    batch = _trajectory(0, num_envs=3)
    single = _trajectory(0, num_envs=1)
    for i in range(3):
        assert np.array_equal(batch[:, i], single[:, 0])
    # MuJoCo's threads (training uses 2) change nothing
    assert np.array_equal(_trajectory(0, num_envs=3, nthread=2), batch)


def test_instability_is_reported_not_absorbed(grasped):
    sim = grasped
    assert not sim.control_step(wrist=False).any()
    sim.qvel[0, sim.index.pen_qvel] = 1e12  # a blown-up state
    assert sim.control_step(wrist=False)[0]
    assert sum(sim.warning_counts().values()) > 0
    assert sim.unstable_total >= 1


# --- calibrated servo effects in the simulator ----------------------------------------------


def test_the_servo_command_path_applies_the_gap_workflows_operators():
    from calibration.effects import effective_command, load_library
    from writing_rl.sim.servo import ServoCommand

    rate = 250.0
    rng = np.random.default_rng(0)
    q_cmd = np.cumsum(rng.normal(0, 0.01, (300, 8)), axis=0)
    effects = {"command_delay": 0.013, "servo_lag": 0.03, "backlash": 0.02}
    want = effective_command(q_cmd, effects, load_library(), rate)
    hand = SimParams().replace(hand={"command_delay": 0.013, "servo_lag": 0.03, "backlash": 0.02})
    servo = ServoCommand(hand.hand, 1, rate)
    servo.settle(np.arange(1), q_cmd[:1])
    got = np.stack([servo(q_cmd[k : k + 1])[0] for k in range(len(q_cmd))])
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_a_calibration_file_puts_servo_effects_into_the_simulator():
    p = SimParams().replace(
        hand={"joint_friction": 0.05, "encoder_bias": 0.01, "command_delay": 0.02}
    )
    sim, plain = HandSim(p, 1), HandSim(SimParams(), 1)
    dof = sim.model.jnt_dofadr[[sim.model.joint(j).id for j in ("f1_mcp", "f2_pip")]]
    assert np.all(sim.model.dof_frictionloss[dof] == 0.05)
    np.testing.assert_allclose(sim.finger_qpos() - sim.qpos[:, sim.index.finger_qpos], 0.01)
    for s in (sim, plain):
        s.reset()
        s.set_finger_targets(s.finger_targets() + 0.1)
    # a 20 ms delay is 5 control cycles at 250 Hz: the actuators see the old command until then
    start = sim.ctrl[0, sim.index.finger_ctrl].copy()
    for k in range(6):
        sim.control_step()
        plain.control_step()
        drive = sim.ctrl[0, sim.index.finger_ctrl]
        if k < 5:
            np.testing.assert_allclose(drive, start)
        else:
            np.testing.assert_allclose(drive, plain.ctrl[0, plain.index.finger_ctrl])


def _cone_use_by_mujoco(sim: HandSim) -> np.ndarray:
    """[3] per pad the most any of its pen contacts uses of its friction cone, by another route:
    MuJoCo's own contact list, `mj_contactForce` and the friction MuJoCo mixed per contact."""
    import mujoco

    model = sim.models_of(0)[0]
    data = sim.batch.get_data(0)
    mujoco.mj_forward(model, data)
    pen = sim.index.pen_body
    out, f6 = np.zeros(3), np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        for k, pad in enumerate(sim.index.pad_geom):
            other = c.geom2 if c.geom1 == pad else c.geom1 if c.geom2 == pad else None
            if other is None or model.geom_bodyid[other] != pen:
                continue
            mujoco.mj_contactForce(model, data, i, f6)
            use = np.linalg.norm(f6[1:] / c.friction) / f6[0]
            out[k] = max(out[k], use)
    return out


def test_the_pads_cone_use_is_mujocos_own(grasped):
    sim = grasped
    q = sim.finger_targets().copy()
    fl = sim.index.flexion
    q[0, fl[0]] += 0.02  # two fingers pushed against each other along the pen: they shear it
    q[0, fl[2]] -= 0.02
    sim.set_finger_targets(q)
    seen = []
    for _ in range(5):
        for _ in range(5):
            sim.policy_step()
        sim.batch.forward(np.array([0]))  # the sensors at the state MuJoCo's route reads
        use = sim.pad_cone_use()[0]
        np.testing.assert_allclose(use, _cone_use_by_mujoco(sim), rtol=1e-6, atol=1e-9)
        seen.append(use)
    assert np.max(seen) > 0.3  # the case loads the cones (not only a grasp at rest)


def test_an_axial_pull_puts_the_pads_on_their_friction_cones(grasped):
    sim = grasped
    pull = sim.batch.bind("xfrc_applied")
    pen = sim.index.pen_body
    weight = sim.params.pen.mass * 9.81
    mu = sim.params.pen.pad_friction
    for force, holds in ((1.0, True), (6.0, False)):  # 6 N > mu x the grasp's 3 x 1.3 N
        row = pull[0]
        row[pen] = 0.0
        row[pen, 2] = -force
        pull[0] = row
        start = sim.pen_in_hand()[0].copy()
        for _ in range(10):
            sim.policy_step()
        use, normal = sim.pad_cone_use()[0], sim.pad_forces()[0]
        slip = np.linalg.norm(sim.pen_in_hand()[0] - start)
        if holds:  # the three pads share the load: about (pull + weight) / (mu x sum of normals)
            np.testing.assert_allclose(use, (force + weight) / (mu * normal.sum()), rtol=0.15)
            assert slip < 1e-4
        else:  # more than friction can hold: every pad on its cone, the pen slides
            assert (use > 0.99).all() and slip > 1e-3
