"""Early termination on a lost track: in training, a pen-down step too far from the target ends
the episode; evaluation, the writer and export never apply it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.learn.config import make_config
from writing_rl.task.writing_task import TaskConfig, WritingTask


def _hold_still(cfg: TaskConfig, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The line written by a hand that does not move: per step, the tracking error (m) and
    whether the episode terminated."""
    task = WritingTask(None, cfg, 1, seed=0)
    task.reset(strokes=np.zeros(1, np.int64))
    err, term = [], []
    for _ in range(steps):
        r = task.step(np.zeros((1, 6)))
        err.append(float(np.linalg.norm(r.truth["track_err"][0])))
        term.append(bool(r.terminated[0]))
    return np.array(err), np.array(term)


def test_a_hand_left_behind_by_its_target_is_terminated_once_too_far():
    base = TaskConfig(strokes=("line",), randomize=0.0, pool_size=1)
    err, term = _hold_still(base, 40)
    assert not term.any() and err[-1] > 0.01  # off by default: the line runs away from the pen
    err, term = _hold_still(dataclasses.replace(base, max_track_error=0.005), 40)
    first = int(np.argmax(term))
    assert term.any() and err[first] > 0.005 >= err[first - 1]  # the first step beyond 5 mm


def test_training_terminates_on_a_lost_track_but_evaluation_does_not():
    cfg = make_config(track_termination_mm=8.0)
    assert cfg.training_task().max_track_error == pytest.approx(0.008)
    assert math.isinf(cfg.task().max_track_error)  # what evaluate, write and export build
    assert make_config().training_task().max_track_error == pytest.approx(0.010)  # default
    assert math.isinf(make_config(track_termination_mm=0.0).training_task().max_track_error)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_a_track_bound_that_is_not_positive_is_refused(bad):
    with pytest.raises(ParameterError, match="max_track_error"):
        TaskConfig(max_track_error=bad)
    if not math.isnan(bad) and bad < 0:
        with pytest.raises(ParameterError, match="track_termination_mm"):
            make_config(track_termination_mm=bad)
