"""Kinematics against MuJoCo, the ground truth: fingertip frames and taxels at random angles."""

from __future__ import annotations

import mujoco
import numpy as np
import pytorch_kinematics.mjcf as pk_mjcf
import torch

from kinematics import FusedHandFK, build_chain
from writing_rl.sim.model import FINGERS, ModelIndex, make_spec, taxel_frames_body
from writing_rl.sim.params import FINGER_JOINTS, SimParams

TIPS = tuple(f"{f}_distal" for f in FINGERS)


def _setup():
    xml = make_spec(SimParams()).to_xml()
    model = mujoco.MjModel.from_xml_string(xml)
    return xml, model, ModelIndex.of(model)


def test_the_mujoco4_joint_type_fix_is_in_one_place_and_idempotent():
    xml, _, _ = _setup()
    chain = build_chain(xml, "hand")
    build_chain(xml, "hand")  # twice: still fine
    assert all(type(k) is int for k in pk_mjcf.JOINT_TYPE_MAP)
    assert chain.get_joint_parameter_names() == list(FINGER_JOINTS)
    assert np.int32(3) in pk_mjcf.JOINT_TYPE_MAP  # what MuJoCo 4 hands out for a hinge


def test_fused_fk_and_taxels_match_mujoco_at_random_angles():
    xml, model, idx = _setup()
    fk = FusedHandFK(build_chain(xml, "hand"), FINGER_JOINTS, TIPS)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    rng_lo_hi = model.jnt_range[model.actuator_trnid[idx.finger_ctrl, 0]]
    distal = [model.body(t).id for t in TIPS]
    stage = model.body("wrist_z_stage").id
    pos_body, normal_body = taxel_frames_body(model, idx)
    qs, bases, want_pos, want_rot, want_taxels = [], [], [], [], []
    for _ in range(16):
        q = rng.uniform(rng_lo_hi[:, 0], rng_lo_hi[:, 1])
        data.qpos[idx.finger_qpos] = q
        data.qpos[idx.wrist_qpos] = rng.uniform(-0.03, 0.03, 3)
        mujoco.mj_kinematics(model, data)
        qs.append(q)
        bases.append(data.xpos[stage].copy())
        want_pos.append(data.xpos[distal].copy())
        rot = data.xmat[distal].reshape(3, 3, 3)
        want_rot.append(rot.copy())
        want_taxels.append(np.einsum("fij,ftj->fti", rot, pos_body) + data.xpos[distal][:, None])
    q = torch.tensor(np.array(qs))
    base = torch.tensor(np.array(bases))
    pos, rot = fk.forward(q, base)
    np.testing.assert_allclose(pos.numpy(), np.array(want_pos), atol=1e-6)
    np.testing.assert_allclose(rot.numpy(), np.array(want_rot), atol=1e-6)
    taxel_pos, taxel_normal = fk.taxels(q, torch.tensor(pos_body), torch.tensor(normal_body), base)
    np.testing.assert_allclose(taxel_pos.numpy(), np.array(want_taxels), atol=1e-6)
    np.testing.assert_allclose(taxel_normal.norm(dim=-1).numpy(), 1.0, atol=1e-9)
    # a batch equals one configuration at a time
    one, _ = fk.forward(q[3:4], base[3:4])
    assert torch.equal(one[0], pos[3])


def test_fused_fk_equals_pytorch_kinematics_generic_path():
    xml, _, _ = _setup()
    chain = build_chain(xml, "hand")
    fk = FusedHandFK(chain, FINGER_JOINTS, TIPS)
    q = torch.rand(64, 8, dtype=torch.float64)
    generic = chain.forward_kinematics(q)
    pos, rot = fk.forward(q)
    for f, tip in enumerate(TIPS):
        m = generic[tip].get_matrix()
        np.testing.assert_allclose(pos[:, f].numpy(), m[:, :3, 3].numpy(), atol=1e-12)
        np.testing.assert_allclose(rot[:, f].numpy(), m[:, :3, :3].numpy(), atol=1e-12)


def test_the_hand_kinematics_place_a_randomized_variants_links_as_mujoco_does():
    """A randomized pen moves the simulated palm's start height (the set-up follows the grasp);
    `HandSim.wrist_stages` reports the stages from the nominal origin, so the nominal model's
    kinematics put every variant's fingertip links where MuJoCo has them (they would be off by
    the palm's offset, several mm, with the slides' positions alone)."""
    import numpy as np

    from writing_rl.sense.kinematics import HandKinematics
    from writing_rl.sim.params import SimParams
    from writing_rl.sim.pool import grasped_pool
    from writing_rl.sim.simulator import HandSim

    params = SimParams()
    n = 6
    pool = grasped_pool(params, n, 0, 1.0)
    sim = HandSim(params, n, seed=0)
    ids = np.arange(n)
    sim.assign_models(ids, pool.models, pool.quiet_models, pool.params)
    sim.restore(ids, pool.states, ids)
    sim.policy_step()
    kin = HandKinematics(params)
    true_pos, true_rot = sim.distal_pose()
    pos, rot = kin.links(sim.finger_qpos(), sim.wrist_stages())
    # (1e-7 m: MuJoCo's body poses are from the step's last forward pass, the angles after it)
    np.testing.assert_allclose(pos, true_pos, atol=1e-6)
    np.testing.assert_allclose(rot, true_rot, atol=1e-6)
    slides_only, _ = kin.links(sim.finger_qpos(), sim.qpos[:, sim.index.wrist_qpos])
    assert np.abs(slides_only - true_pos).max() > 1e-3  # the offset is real
