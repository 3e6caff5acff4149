from __future__ import annotations

import numpy as np
import pytest

from writing_rl.grasp import run_grasp
from writing_rl.params import SimParams
from writing_rl.sim import HandSim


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
