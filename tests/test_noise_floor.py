"""The joints' noise floor from hold segments (`calibration.gap.noise_floor`), on noise and
model error drawn here with numpy (not the recording simulator's measurement model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.gap.noise_floor import hold_noise_floor, hold_segments
from calibration.record_sim import excitation

RATE = 250.0


def _commands(signal: str, seconds: float = 2.0, joints: int = 8) -> np.ndarray:
    t = np.arange(int(seconds * RATE) + 1) / RATE
    return np.stack([0.15 * excitation(signal, t + 0.11 * j) for j in range(joints)], axis=1)


def _ar1_noise(rng, shape, sigma: float, rho: float) -> np.ndarray:
    w = rng.standard_normal(shape)
    out = np.empty_like(w)
    out[0] = w[0]
    for k in range(1, len(w)):
        out[k] = rho * out[k - 1] + math.sqrt(1 - rho**2) * w[k]
    return sigma * out


def _floor(residuals, commands):
    observed = [np.r_[False, np.ones(len(r) - 1, dtype=bool)] for r in residuals]
    return hold_noise_floor(residuals, commands, observed, RATE)


@pytest.mark.parametrize("rho", [0.0, 0.8])
def test_the_hold_floor_recovers_white_and_coloured_noise(rho):
    rng = np.random.default_rng(3)
    cmds = [_commands("step") for _ in range(4)] + [_commands("staircase", 1.5)]
    res = [_ar1_noise(rng, c.shape, 0.002, rho) for c in cmds]
    out = _floor(res, cmds)
    assert out["source"] == "hold segments"
    assert out["noise_floor_rad"] == pytest.approx(0.002, rel=0.12)
    assert np.allclose(out["per_joint_rad"], 0.002, rtol=0.25)
    assert out["ar1"] == pytest.approx(rho, abs=0.15)


def test_the_hold_floor_ignores_model_error_that_the_residual_carries():
    """A model error large in motion and constant or smooth on a hold (a bias, a friction
    offset, a settling tail) leaves the hold floor at the noise, while the residual's RMS
    is several times it."""
    rng = np.random.default_rng(4)
    cmds = [_commands("step") for _ in range(4)]
    res = []
    for cmd in cmds:
        c = np.vstack([cmd[:1], cmd[:-1]])  # frame k follows command k - 1
        t = np.arange(len(c))[:, None] / RATE
        since = np.zeros_like(c)  # seconds since the command last changed, per joint
        for k in range(1, len(c)):
            since[k] = np.where(c[k] == c[k - 1], since[k - 1] + 1 / RATE, 0.0)
        tail = 0.02 * np.exp(-since / 0.05) * np.sign(c)  # a transient the model misses
        offset = 0.004 * np.sign(c) + 0.001 * np.sin(2 * t)  # a hold offset and a slow drift
        res.append(tail + offset + _ar1_noise(rng, c.shape, 0.002, 0.0))
    out = _floor(res, cmds)
    rms = math.sqrt(np.mean(np.concatenate(res) ** 2))
    assert rms > 2.5 * 0.002
    assert out["noise_floor_rad"] == pytest.approx(0.002, rel=0.15)


def test_recordings_that_never_hold_give_no_floor_and_segments_respect_the_settle():
    cmds = [_commands("sine"), _commands("chirp")]
    assert _floor([np.zeros_like(c) for c in cmds], cmds) is None
    cmd = _commands("step", 1.0, 1)  # holds of 0.5 s, the first starts at frame 0
    observed = np.ones(len(cmd), dtype=bool)
    observed[[0, 100]] = False
    (segs,) = hold_segments(cmd, observed, RATE)
    # the settle (0.12 s = 30 frames) is skipped, a dropout cuts a segment in two
    assert segs[0].start == 31 and segs[0].stop == 100 and segs[1].start == 101
    assert all(np.ptp(cmd[s.start - 31 : s.stop - 1]) == 0 for s in segs)


def test_the_outside_route_reproduces_the_library_replay_without_an_effect():
    """`calibration.gap.outside` writes the servo torque itself; with no effect its angles are
    the batched replay's (the route differs, the physics does not)."""
    from calibration.gap.outside import record_outside
    from calibration.record_sim import record_joint_response
    from writing_rl.sim.params import SimParams

    params = SimParams()
    ours = record_outside(params, "asymmetric_kp", 0.0, "mixed", 1.0, measured=False)
    lib = record_joint_response(params, "mixed", 1.0, noise_std=0.0, quantization=0.0,
                                dropout=0.0)  # fmt: skip
    assert np.abs(ours.q - lib.q).max() < 1e-9
    strong = record_outside(params, "asymmetric_kp", 0.15, "mixed", 1.0, measured=False)
    assert np.abs(strong.q - lib.q).max() > 0.002  # the effect moves them by ~the noise


def test_an_asymmetric_servo_gain_from_outside_the_library_is_not_a_clean_fit():
    """The issue's blind spot: Kp 15% stronger for positive errors, simulated by the stepped
    route, once came back as a clean `encoder_bias`. The residual now stands above the hold
    floor (which stays at the noise), so structure remains and every named effect says so."""
    from calibration.gap.benchmark import OUTSIDE, run_case

    rep = run_case({}, 0.0, 0, outside={"asymmetric_kp": OUTSIDE["asymmetric_kp"]})
    joints = rep["unexplained"]["subsystems"]["joints"]
    floor = joints["noise_floor"]
    assert floor["source"] == "hold segments"
    assert floor["noise_floor_rad"] == pytest.approx(math.sqrt(0.002**2 + 0.001**2 / 12), rel=0.1)
    assert joints["structure_remains"]
    assert all(e["residual_structure_remains"] for e in rep["effects"])


def test_the_floors_upper_bound_covers_the_noise_and_narrows_with_more_holds():
    """`noise_floor_upper_rad` (the 99.5% bound of a bootstrap over the hold segments) stands
    above the true noise, white or coloured, in nearly every seed (measured: 97-100% of 30
    seeds at rho 0, 0.6, 0.9), always above the floor itself, and its margin over the floor
    shrinks as the holds grow in number (about as 1 / sqrt(segments))."""
    margins, covered = {}, {}
    for n_recs in (2, 8):
        margins[n_recs], covered[n_recs] = [], 0
        for seed in range(16):
            rng = np.random.default_rng(100 + seed)
            rho = 0.0 if seed % 2 == 0 else 0.6
            cmds = [_commands("step") for _ in range(n_recs)]
            res = [_ar1_noise(rng, c.shape, 0.002, rho) for c in cmds]
            out = _floor(res, cmds)
            covered[n_recs] += out["noise_floor_upper_rad"] > 0.002
            assert out["noise_floor_upper_rad"] > out["noise_floor_rad"]
            margins[n_recs].append(out["noise_floor_upper_rad"] / out["noise_floor_rad"] - 1)
    assert covered[2] >= 14 and covered[8] >= 14
    assert np.median(margins[8]) < 0.7 * np.median(margins[2])


def _motion_misfit_case(misfit: float, seed: int = 5):
    """Step recordings whose residual is AR(1) noise (rho 0.6, 2 mrad) plus, where `misfit`,
    an error while the joints move that vanishes once they settle (a mimicked effect's
    leftover): the recordings, the simulated angles and the structure test's result with a p
    value too weak for `EXCESS_ALPHA` (what coloured noise gives)."""
    from calibration.recordings import JointResponse

    rng = np.random.default_rng(seed)
    recs, sims = [], []
    for _ in range(6):
        cmd = _commands("step")
        c = np.vstack([cmd[:1], cmd[:-1]])
        since = np.zeros_like(c)
        for k in range(1, len(c)):
            since[k] = np.where(c[k] == c[k - 1], since[k - 1] + 1 / RATE, 0.0)
        moving = misfit * np.sin(40 * since) * np.exp(-since / 0.04)
        q = 0.01 * rng.standard_normal(c.shape)  # the angles themselves do not matter here
        residual = _ar1_noise(rng, c.shape, 0.002, 0.6) + moving
        t = np.arange(len(c)) / RATE
        recs.append(JointResponse(t, cmd, q, tuple(f"j{i}" for i in range(8)), RATE, "step"))
        sims.append(q + residual)
    structure = {"noise_rms": [0.002] * 8, "p_value": 1e-3}
    return recs, sims, structure


def test_a_residual_above_the_floors_upper_bound_counts_as_structure_under_coloured_noise():
    """The blind protocol's last open case: under AR(1) noise the motion regression's p
    stays above `EXCESS_ALPHA`, yet a mimicked effect's leftover keeps the residual 10-20%
    above the hold floor. Judged against the floor's own bootstrap bound it counts; noise
    alone does not."""
    from calibration.gap.joints import _noise_floor

    recs, sims, structure = _motion_misfit_case(0.008)
    out = _noise_floor(recs, sims, structure, RATE)
    assert out["source"] == "hold segments"
    assert 1.1 < out["residual_over_floor"] < 1.5
    assert out["exceeded"]
    recs, sims, structure = _motion_misfit_case(0.0)
    out = _noise_floor(recs, sims, structure, RATE)
    assert out["residual_over_floor"] < 1.1
    assert not out["exceeded"]


def test_the_floors_bound_counts_only_where_the_noise_is_not_too_coloured(monkeypatch):
    """Above `BOOTSTRAP_RHO_MAX` the moments read low on short holds (a bias the bootstrap
    does not see), so there a residual over the bound counts only with p < `EXCESS_ALPHA`."""
    from calibration.gap import joints
    from calibration.gap.noise_floor import BOOTSTRAP_RHO_MAX

    recs, sims, structure = _motion_misfit_case(0.008)
    real = joints.hold_noise_floor

    def floor_with(rho):
        def fake(*args, **kwargs):
            out = real(*args, **kwargs)
            return {**out, "ar1": rho}

        return fake

    for rho, counts in ((BOOTSTRAP_RHO_MAX, True), (BOOTSTRAP_RHO_MAX + 0.05, False)):
        monkeypatch.setattr(joints, "hold_noise_floor", floor_with(rho))
        out = joints._noise_floor(recs, sims, structure, RATE)
        assert out["residual_over_floor"] > 1.1 and out["residual_over_floor_upper"] > 1.0
        assert out["exceeded"] is counts
    structure = {**structure, "p_value": 1e-9}  # overwhelming: counts whatever the colour
    assert joints._noise_floor(recs, sims, structure, RATE)["exceeded"]
