from __future__ import annotations

import numpy as np
import pytest

from writing_rl.sim.grasp import run_grasp
from writing_rl.sim.params import SimParams
from writing_rl.sim.simulator import HandSim


@pytest.fixture(scope="module")
def params() -> SimParams:
    return SimParams()


@pytest.fixture()
def grasped(params: SimParams) -> HandSim:
    """One simulation right after the scripted grasp (pen hanging in the hand)."""
    sim = HandSim(params, 1, seed=0)
    result = run_grasp(sim)
    assert result.closed.all() and not result.unstable.any()
    return sim


def first_row(a: np.ndarray) -> np.ndarray:
    return np.asarray(a)[0]


TINY_TRAIN = dict(
    num_envs=4,
    frames_per_batch=64,
    minibatch=32,
    epochs=1,
    pool_size=2,
    evaluate=False,
    checkpoint_minutes=60.0,
    picture_minutes=0.0,
)
"""A training configuration small enough for tests (two iterations are 128 frames)."""
