"""The writing environment: TorchRL and Gymnasium contracts, determinism, batch = singles,
rewards, episodes, randomization, partial resets."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

from writing_rl.task.env import WritingEnv
from writing_rl.task.reward import TERMS, RewardConfig, reward_terms
from writing_rl.task.sources import PoseEstimate
from writing_rl.task.writing_task import (
    OBS_SOURCE_KEYS,
    OBSERVATION_LAYOUT,
    TARGET,
    TaskConfig,
    WritingTask,
    observation_slices,
)

SMALL = TaskConfig(pool_size=4)  # a small pool of grasped variants: fast to build


def _actions(seed: int, steps: int, n: int, scale: float = 0.3) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, (steps, n, 6))


def _run(task: WritingTask, actions: np.ndarray) -> list:
    """Step through `actions` [S, N, 6], resetting finished environments; the results."""
    out = [task.reset()]
    for a in actions:
        r = task.step(a)
        out.append(r)
        done = r.terminated | r.truncated
        if done.any():
            task.reset(done)
    return out


def test_torchrl_specs():
    check_env_specs(WritingEnv(3, config=SMALL, seed=0))


def test_gymnasium_registration_passes_check_env():
    import writing_rl  # noqa: F401  (registers the id)

    env = gym.make("InHandWriting-v0", config=SMALL)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=5)
    assert obs.shape == (sum(OBSERVATION_LAYOUT.values()),)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert np.isfinite(obs).all() and np.isfinite(reward)
    assert "truth/tip_pos" in info and "reward_terms/r_pos" in info


def test_a_batch_gives_exactly_what_single_environments_give():
    n, steps = 3, 40
    actions = _actions(1, steps, n, scale=0.8)  # large: episodes end and restart
    batch = _run(WritingTask(config=SMALL, num_envs=n, seed=10), actions)
    assert sum(int((r.terminated | r.truncated).sum()) for r in batch) > 0
    for i in range(n):
        single = _run(WritingTask(config=SMALL, num_envs=1, seed=10 + i), actions[:, i : i + 1])
        for b, s in zip(batch, single, strict=True):
            assert np.array_equal(b.observation[i], s.observation[0])
            assert b.reward[i] == s.reward[0]
            assert b.terminated[i] == s.terminated[0] and b.truncated[i] == s.truncated[0]


def test_same_seed_same_rollout_different_seed_different_start():
    actions = _actions(2, 20, 2)
    a = _run(WritingTask(config=SMALL, num_envs=2, seed=3), actions)
    b = _run(WritingTask(config=SMALL, num_envs=2, seed=3), actions)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.observation, y.observation)
        assert np.array_equal(x.reward, y.reward)
    c = WritingTask(config=SMALL, num_envs=2, seed=4).reset()
    assert not np.array_equal(a[0].observation, c.observation)
    # and through TorchRL's seeding
    env = WritingEnv(2, config=SMALL)
    env.set_seed(7)
    first = env.reset()["observation"].clone()
    env.set_seed(7)
    assert torch.equal(env.reset()["observation"], first)


def test_no_nan_in_1000_random_steps_and_reward_is_the_sum_of_its_terms():
    env = WritingEnv(4, config=SMALL, seed=0)
    td = env.rollout(250, break_when_any_done=False)  # 4 x 250 = 1000 steps, auto-reset
    for key in ("observation", "reward"):
        assert torch.isfinite(td["next", key]).all(), key
    assert all(torch.isfinite(v).all() for v in td["next", "truth"].values())
    total = torch.zeros_like(td["next", "reward"])
    for name in TERMS:
        total = total + td["next", "reward_terms", name]
    assert torch.equal(total, td["next", "reward"])  # exactly, not approximately
    assert td["next", "done"].any()  # random actions do end episodes
    assert env.unstable_count == 0


def test_reward_terms_ranges_and_thresholds():
    cfg = RewardConfig()
    zero = np.zeros(2)

    def terms(**kw):
        base = dict(
            tip_err_xy=np.zeros((2, 2)),
            tip_height_err=zero,
            action=np.zeros((2, 6)),
            prev_action=np.zeros((2, 6)),
            pad_force=np.full((2, 3), 1.5),
            grasp_force=1.5,
            tip_force_err=zero,
        )
        base.update(kw)
        return reward_terms(cfg, **base)

    best = terms()
    for name, value in (
        ("r_pos", 1),
        ("r_height", 1),
        ("r_time", 1),
        ("r_smooth", 0),
        ("r_con", 1),
        ("r_ext", 0),
        ("r_grip", 0),
        ("r_slide", 0),
    ):
        np.testing.assert_allclose(best[name], value)
    err = np.array([[cfg.sigma_pos, 0.0], [0.0, 10 * cfg.sigma_pos]])
    np.testing.assert_allclose(terms(tip_err_xy=err)["r_pos"], [np.exp(-1), np.exp(-10)])
    np.testing.assert_allclose(
        terms(tip_height_err=np.array([cfg.sigma_height, -cfg.sigma_height]))["r_height"],
        np.exp(-1),
    )
    flip = terms(action=np.ones((2, 6)), prev_action=-np.ones((2, 6)))["r_smooth"]
    np.testing.assert_allclose(flip, -4.0)  # the worst case
    np.testing.assert_allclose(
        terms(pad_force=np.zeros((2, 3)))["r_con"], np.exp(-1.5 / cfg.sigma_con)
    )
    # r_ext: quadratic inside sigma_ext, saturated at -1 beyond it
    f = np.array([0.5 * cfg.sigma_ext, 3 * cfg.sigma_ext])
    np.testing.assert_allclose(terms(tip_force_err=f)["r_ext"], [-0.25, -1.0])
    # r_grip: 0 without the cones, the pads' mean squared use, -1 with every pad on its cone
    np.testing.assert_allclose(best["r_grip"], 0.0)
    use = np.array([[0.0, 0.5, 1.0], [1.0, 1.2, 1.0]])  # above 1 (soft contacts): counts as 1
    np.testing.assert_allclose(terms(pad_cone_use=use)["r_grip"], [-1.25 / 3, -1.0])
    assert RewardConfig().r_grip == 0.0  # off by default: the paper's six terms
    # r_slide: quadratic in the slide's share of the drop distance, saturated at -1
    np.testing.assert_allclose(terms(slide_share=np.array([0.5, 1.5]))["r_slide"], [-0.25, -1.0])
    assert RewardConfig().r_slide == 0.0


def test_observation_takes_pose_from_the_source_and_truth_stays_apart():
    class Wrong:
        """A source that reports the pen straight, at the origin, with 9 N."""

        name = "wrong"

        def reset(self, sim, ids):
            pass

        def estimate(self, sim, measured, ids, touch=None):
            n = len(ids)
            return PoseEstimate(np.tile([0, 0, 1.0], (n, 1)), np.zeros((n, 3)), np.full(n, 9.0))

    task = WritingTask(config=SMALL, num_envs=2, seed=0, source=Wrong())
    r = task.step(np.zeros((2, 6)))
    sl = observation_slices()
    np.testing.assert_allclose(r.observation[:, sl["ext_force"]], 9.0)
    ext = r.observation[:, sl["ext_pos"]]
    np.testing.assert_allclose(ext, -task.origin, atol=1e-6)  # the source's origin, shifted
    assert np.all(r.truth["tip_force"] < 2.0)  # the truth is the simulator's, not the source's
    assert not np.allclose(r.truth["tip_pos"], ext)
    assert set(OBS_SOURCE_KEYS) <= set(OBSERVATION_LAYOUT)


def test_termination_off_paper_and_dropped_pen_and_truncation_at_the_end():
    cfg = TaskConfig(pool_size=4, strokes=("line",), max_off_paper_time=0.1)
    task = WritingTask(config=cfg, num_envs=2, seed=0)
    task.reset()
    # env 0: the wrist lifts the pen off the paper; env 1: the fingers open and drop it
    task.sim.wrist.move_to(np.array([0]), task.sim.wrist.z_cmd[0] + 0.01)
    action = np.zeros((2, 6))
    action[1] = -1.0  # every flexion joint 0.5 rad open of the grasp
    ended = np.full(2, -1)
    for k in range(40):  # the line takes 60 steps
        r = task.step(action)
        ended = np.where((ended < 0) & r.terminated, k, ended)
        assert not r.truncated.any()
    # off the paper for more than 0.1 s = 5 steps (after the lift itself); dropped at once
    assert ended[0] > 5 and ended[1] >= 0, ended
    # truncation exactly at the stroke's last sample, with zero actions
    task = WritingTask(config=TaskConfig(pool_size=4, strokes=("line",)), num_envs=1, seed=0)
    task.reset()
    n = task.stroke_len[0]
    for k in range(1, n):
        r = task.step(np.zeros((1, 6)))
        assert r.truncated[0] == (k == n - 1), k
        assert not r.terminated[0]


def test_instability_truncates_marks_and_counts_and_a_reset_recovers():
    task = WritingTask(config=SMALL, num_envs=2, seed=0)
    task.reset()
    task.sim.qvel[1, task.sim.index.pen_qvel] = 1e12  # a blown-up state in env 1
    r = task.step(np.zeros((2, 6)))
    assert r.unstable.tolist() == [False, True]
    assert r.truncated[1] and not r.terminated[1] and r.reward[1] == 0.0
    assert task.unstable_count == 1
    task.reset(np.array([1]))
    r = task.step(np.zeros((2, 6)))
    assert not r.unstable.any() and np.isfinite(r.observation).all()


def test_a_partial_reset_leaves_the_other_environments_untouched():
    actions = _actions(4, 12, 3, scale=0.2)
    a = WritingTask(config=SMALL, num_envs=3, seed=0)
    b = WritingTask(config=SMALL, num_envs=3, seed=0)
    ra, rb = a.reset(), b.reset()
    for act in actions[:6]:
        ra, rb = a.step(act), b.step(act)
    qpos_before = b.sim.qpos[[0, 2]].copy()
    rb = b.reset(np.array([1]))
    assert np.array_equal(b.sim.qpos[[0, 2]], qpos_before)
    assert np.array_equal(rb.observation[[0, 2]], ra.observation[[0, 2]])
    for act in actions[6:]:
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra.observation[[0, 2]], rb.observation[[0, 2]])
        assert np.array_equal(ra.reward[[0, 2]], rb.reward[[0, 2]])
    # and through TorchRL's `_reset` mask
    env = WritingEnv(3, config=SMALL, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(3, 6)
    td = env.step(td)["next"]
    before = td["observation"].clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td)
    assert torch.equal(out["observation"][[0, 2]], before[[0, 2]])


def test_the_pen_lifts_between_paths_and_writes_again():
    cfg = TaskConfig(pool_size=4, strokes=("text:=",))
    task = WritingTask(config=cfg, num_envs=1, seed=0)
    task.reset()
    n = task.stroke_len[0]
    pen_down = task.stroke_targets[0, :n, TARGET["pen_down"]][:, 0] > 0.5
    z, f = [], []
    for _ in range(n - 1):
        r = task.step(np.zeros((1, 6)))
        assert not r.terminated[0]
        z.append(r.truth["tip_pos"][0, 2])
        f.append(r.truth["tip_force"][0, 0])
    z, f, down = np.array(z), np.array(f), pen_down[1:]
    assert z[~down].max() > 0.5 * cfg.lift_height  # lifted during the pen-up moves
    assert np.median(f[down]) > 0.3  # and writing again, near the 0.5 N set point


def _shear(reward: RewardConfig, steps: int):
    """Two hands `steps` policy steps on `SMALL` with `reward`: hand 0 shears the pen (its
    fingers' flexion alternating in sign), hand 1 holds still. Returns the task, the last
    result, and the last result of the same steps with the default reward."""
    import dataclasses

    task = WritingTask(config=dataclasses.replace(SMALL, reward=reward), num_envs=2, seed=0)
    task.reset()
    action = np.zeros((2, 6))
    action[0] = 0.3 * np.where(np.arange(6) % 2, 1.0, -1.0)
    for _ in range(steps):
        r = task.step(action)
    plain = WritingTask(config=SMALL, num_envs=2, seed=0)  # off by default: nothing paid
    plain.reset()
    return task, r, plain.step(action)


def test_the_grip_term_weighs_the_pads_cone_use_after_the_step():
    # (two steps: more, and the shearing hand's fingers let go: no contact, no cone to use)
    task, r, plain = _shear(RewardConfig(r_grip=0.5), 2)
    use = np.minimum(task.sim.pad_cone_use(), 1.0)
    want = (0.5 * -np.mean(use**2, axis=1)).astype(np.float32)
    np.testing.assert_allclose(r.terms["r_grip"], want, rtol=1e-6)
    assert r.terms["r_grip"][0] < r.terms["r_grip"][1] <= 0  # the shearing hand pays more
    assert (plain.terms["r_grip"] == 0).all()


def test_the_slide_term_weighs_the_grasps_slide_on_the_pen():
    task, r, plain = _shear(RewardConfig(r_slide=2.0), 3)
    slid = np.linalg.norm(task.sim.pen_in_hand() - task.in_hand0, axis=1)  # the termination's
    want = (2.0 * -np.minimum((slid / task.config.drop_distance) ** 2, 1.0)).astype(np.float32)
    np.testing.assert_allclose(r.terms["r_slide"], want, rtol=1e-5)
    assert r.terms["r_slide"][0] < r.terms["r_slide"][1] <= 0  # the shearing hand slid more
    np.testing.assert_allclose(task.slide, slid)
    assert (plain.terms["r_slide"] == 0).all()
