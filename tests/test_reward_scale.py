"""The tracking reward's scale as a training setting: `--reward-sigma-pos-mm` reaches the
environment's r_pos term (checked against exp(-d / sigma) from the simulator's truth), and old
runs' configs (without the key) keep the 5 mm they trained with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.learn.config import config_from_dict, make_config
from writing_rl.task.writing_task import WritingTask


def _r_pos_and_error(sigma_mm: float, steps: int = 25) -> tuple[np.ndarray, np.ndarray]:
    """A hand that does not move while the line runs away from it: per step the weighted
    r_pos term and the true tracking distance (m)."""
    cfg = make_config(strokes=("line",), randomize=0.0, pool_size=1, reward_sigma_pos_mm=sigma_mm)
    task = WritingTask(None, cfg.task(), 1, seed=0)
    task.reset(strokes=np.zeros(1, np.int64))
    r_pos, err = [], []
    for _ in range(steps):
        r = task.step(np.zeros((1, 6)))
        r_pos.append(float(r.terms["r_pos"][0]))
        err.append(float(np.linalg.norm(r.truth["track_err"][0])))
    return np.array(r_pos), np.array(err)


@pytest.mark.parametrize("sigma_mm", [5.0, 1.5])
def test_the_tracking_term_uses_the_configured_scale(sigma_mm):
    r_pos, err = _r_pos_and_error(sigma_mm)
    weight = make_config().task().reward.r_pos
    moving = err > 1e-4  # the steps where the target has left the pen behind
    assert moving.sum() > 10
    want = weight * np.exp(-err[moving] / (sigma_mm / 1000))
    np.testing.assert_allclose(r_pos[moving], want, rtol=2e-3, atol=2e-6)


def test_a_sharper_scale_pays_less_away_from_the_target():
    sharp, err = _r_pos_and_error(1.5)
    broad, _ = _r_pos_and_error(5.0)
    far = err > 2e-3
    assert far.any() and np.all(sharp[far] < 0.5 * broad[far])


def test_old_configs_keep_five_millimetres_and_bad_scales_are_refused():
    saved = make_config().__dict__ | {}
    saved = {k: (list(v) if isinstance(v, tuple) else v) for k, v in saved.items()}
    del saved["reward_sigma_pos_mm"]
    config = config_from_dict(saved)
    assert math.isclose(config.task().reward.sigma_pos, 0.005)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ParameterError, match="reward_sigma_pos_mm"):
            make_config(reward_sigma_pos_mm=bad)


def test_the_smoothness_weight_reaches_the_reward_and_old_configs_keep_theirs():
    """`--reward-smooth`: the weighted r_smooth term is -weight x mean_j (a_j - a_prev_j)^2 of
    the actions the task was given; configs from before the setting keep 0.05."""
    cfg = make_config(strokes=("line",), randomize=0.0, pool_size=1, reward_smooth=0.5)
    task = WritingTask(None, cfg.task(), 1, seed=0)
    task.reset(strokes=np.zeros(1, np.int64))
    rng = np.random.default_rng(0)
    prev = np.zeros((1, 6))
    for _ in range(5):
        a = rng.uniform(-1, 1, (1, 6))
        r = task.step(a)
        want = -0.5 * np.mean((a - prev) ** 2)
        assert float(r.terms["r_smooth"][0]) == pytest.approx(want, rel=1e-5)
        prev = a
    saved = {k: (list(v) if isinstance(v, tuple) else v) for k, v in make_config().__dict__.items()}
    del saved["reward_smooth"]
    assert config_from_dict(saved).task().reward.r_smooth == 0.05
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ParameterError, match="reward_smooth"):
            make_config(reward_smooth=bad)
