"""Glyph chaining in training (`TaskConfig.chain_glyphs`): a completed glyph is followed by
another in the same grasp, as `inhand write` writes a line, never after a shape, a dropped
pen or an unstable step, and never when evaluating or writing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.learn.config import make_config
from writing_rl.task.writing_task import MAX_CHAIN, TaskConfig, WritingTask


def _task(chain: float, strokes=("1", "line"), n: int = 2) -> WritingTask:
    cfg = TaskConfig(strokes=strokes, randomize=0.0, pool_size=1, chain_glyphs=chain)
    return WritingTask(None, cfg, n, seed=3)


def _write_out(task: WritingTask, stroke: int) -> None:
    """Every environment writes stroke index `stroke` to its end with the hand held still."""
    task.reset(strokes=np.full(task.num_envs, stroke, np.int64))
    for _ in range(int(task.stroke_len[stroke]) - 1):
        r = task.step(np.zeros((task.num_envs, 6)))
    assert r.truncated.all() and not r.terminated.any()  # completed, as the writer's glyphs


def test_a_completed_glyph_goes_on_in_the_same_grasp():
    task = _task(chain=0.999)
    _write_out(task, 0)  # the digit 1
    in_hand0, axis0, origin = task.in_hand0.copy(), task.axis0.copy(), task.origin.copy()
    tip_before = task.sim.pen_pose()[0].copy()
    episodes = task.episodes
    r = task.reset(np.ones(task.num_envs, bool))
    assert (task.chain == 1).all() and task.episodes == episodes + task.num_envs
    assert (task.stroke == 0).all() and (task.t == 0).all()  # the one glyph of the two strokes
    # no reset of the simulation or the grasp's references: the pen is where the glyph left it
    np.testing.assert_array_equal(task.sim.pen_pose()[0], tip_before)
    np.testing.assert_array_equal(task.in_hand0, in_hand0)
    np.testing.assert_array_equal(task.axis0, axis0)
    np.testing.assert_array_equal(task.origin, origin)
    assert not (r.terminated.any() or r.truncated.any())


def test_without_chaining_every_episode_starts_from_the_fresh_grasp():
    fresh = _task(chain=0.0)
    fresh.reset(strokes=np.zeros(2, np.int64))
    start = fresh.sim.pen_pose()[0].copy()
    _write_out(fresh, 0)
    assert not np.allclose(fresh.sim.pen_pose()[0], start)  # the glyph moved the pen
    fresh.reset(np.ones(2, bool))
    assert (fresh.chain == 0).all()
    np.testing.assert_allclose(fresh.sim.pen_pose()[0], start)  # back in the pool's grasp


def test_a_shape_a_named_stroke_or_an_unfinished_glyph_is_never_chained():
    task = _task(chain=0.999)
    _write_out(task, 1)  # the line: a shape
    task.reset(np.ones(2, bool))
    assert (task.chain == 0).all()
    _write_out(task, 0)
    task.reset(np.ones(2, bool), strokes=np.zeros(2, np.int64))  # the caller names the stroke
    assert (task.chain == 0).all()
    task.reset(strokes=np.zeros(2, np.int64))
    task.step(np.zeros((2, 6)))
    task.reset(np.array([True, False]))  # mid-glyph: a fresh grasp
    assert task.chain[0] == 0


def test_chains_are_capped_and_about_p_of_the_completed_glyphs_go_on():
    task = _task(chain=0.999, strokes=("1",), n=1)
    task.chain[:] = MAX_CHAIN - 1
    task.t[:] = task.stroke_len[0] - 1  # as if the glyph had just ended complete
    task.end_cause[:] = 0
    task.reset(np.ones(1, bool))
    assert task.chain[0] == 0  # the grasp is renewed after MAX_CHAIN glyphs
    # about p of the completed glyphs go on (stream draws, 200 environments at p = 0.5)
    many = _task(chain=0.5, strokes=("1",), n=200)
    many.t[:] = many.stroke_len[0] - 1
    many.reset(np.ones(200, bool))
    assert 0.35 < (many.chain == 1).mean() < 0.65


def test_chaining_is_training_only_and_a_bad_probability_is_refused():
    cfg = make_config(chain_glyphs=0.5)
    assert cfg.training_task().chain_glyphs == 0.5
    assert cfg.task().chain_glyphs == 0.0  # evaluation, the writer and export
    for bad in (-0.1, 1.0, math.nan):
        with pytest.raises(ParameterError, match="chain_glyphs"):
            TaskConfig(chain_glyphs=bad)
        with pytest.raises(ParameterError, match="chain_glyphs"):
            make_config(chain_glyphs=bad)


def test_a_tiny_training_run_chains_glyphs_and_logs_the_share(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from writing_rl.learn.train import Trainer
    from writing_rl.sim.params import SimParams

    config = make_config(
        strokes=("1",), num_envs=4, frames_per_batch=4 * 150, total_frames=4 * 150 * 3,
        minibatch=200, epochs=1, pool_size=1, randomize=0.0, chain_glyphs=0.9,
        track_termination_mm=0.0, picture_minutes=0.0, checkpoint_minutes=60.0,
        evaluate=False, physics_threads=1,
    )  # fmt: skip
    trainer = Trainer.create(config, SimParams(), tmp_path / "run")
    trainer.train(progress=False)
    trainer.close()
    events = EventAccumulator(str(tmp_path / "run" / "tb")).Reload()
    share = [e.value for e in events.Scalars("episode/chained_share")]
    assert len(share) == 3 and max(share) > 0.2  # the digit takes ~2 s: later batches chain
