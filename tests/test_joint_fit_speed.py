"""Joint-gain calibration at the speed of least squares: one batched rollout per CMA-ES
generation (checked against one replay per candidate and recording), CMA-ES's own population,
the noise-level stop and the least-squares polish, each recovering gains it was not told."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.joint_fit import JointCost, default_popsize, fit_joints, full_commands
from calibration.joint_sim import JointReplay
from calibration.record_sim import record_joint_response
from writing_rl.sim.params import SimParams

TRUE = {"kp": 30.0, "kd": 3.0}


@pytest.fixture(scope="module")
def recordings():
    true = SimParams().replace(hand={"kp": [TRUE["kp"]] * 8, "kd": [TRUE["kd"]] * 8})
    return [
        record_joint_response(true, "step", duration=1.2, seed=0),
        record_joint_response(true, "sine", duration=1.0, seed=1),  # shorter: padded
    ]


def test_one_rollout_per_generation_equals_one_replay_per_candidate(recordings):
    params = SimParams()
    all_joints = list(range(8))
    cost = JointCost(recordings, params, [all_joints], all_joints, batch=3, threads=2)
    x = np.log([[33.0, 2.6], [30.0, 3.0], [25.0, 3.5], [40.0, 2.0]])  # 4 > batch: two chunks
    got = cost.residuals(x)
    single = JointReplay(params, 1)
    for k, (kp, kd) in enumerate(np.exp(x)):
        want = []
        for r in recordings:
            q_cmd, q0, cols = full_commands(r, params)
            q, _ = single.replay(q_cmd, q0, np.full(8, kp), np.full(8, kd))
            want.append((q[0][:, cols] - r.q).ravel())
        np.testing.assert_allclose(got[k], np.concatenate(want), rtol=0, atol=1e-12)
    assert cost.rollouts == 2


def test_cma_es_stops_at_the_noise_level_with_the_truth(recordings):
    fit = fit_joints(recordings, SimParams(), grouping="shared", progress=False)
    assert fit["popsize"] == default_popsize(2) == 6
    assert fit["stopped_by"] == "noise level" and fit["generations"] < 150
    g = fit["groups"]["all"]
    assert abs(g["kp"] / TRUE["kp"] - 1) < 0.01 and abs(g["kd"] / TRUE["kd"] - 1) < 0.01
    # at the noise level: the recordings' 2 mrad of noise (and 1 mrad rounding) is what is left
    assert 0.0018 < fit["fit_error"] < 0.0024


def test_the_least_squares_polish_reaches_the_optimum_in_fewer_generations(recordings):
    params = SimParams()
    long = fit_joints(recordings, params, grouping="shared", progress=False, noise_stop=0.0)
    polished = fit_joints(recordings, params, grouping="shared", progress=False, polish="lm")
    polish = polished["polish"]
    assert polish["kept"] and polish["sse_after"] < polish["sse_before"]  # it did improve
    assert polish["iterations"] >= 1 and polish["rollouts"] > 2
    assert polished["generations"] < long["generations"]
    assert polished["stopped_by"].startswith("search spread")
    for key in ("kp", "kd"):  # the same optimum: well inside the gains' statistical error
        a, b = long["groups"]["all"][key], polished["groups"]["all"][key]
        assert abs(a / b - 1) < 2e-4
    assert polished["fit_error"] <= long["fit_error"] * (1 + 1e-6)


def test_an_unknown_polish_is_refused(recordings):
    with pytest.raises(CalibrationError, match="polish"):
        fit_joints(recordings, SimParams(), polish="newton", progress=False)
    with pytest.raises(CalibrationError, match="threads"):
        fit_joints(recordings, SimParams(), threads=0, progress=False)
