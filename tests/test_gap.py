"""The gap workflow on simulated recordings with hidden effects (fixed seeds)."""

from __future__ import annotations

import copy
import functools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from calibration.effects import LIBRARY_DATA, LibraryError, load_library
from calibration.gap import run_gap, write_report
from calibration.gap.benchmark import GAIN_PERTURBATION, _summary, run_case, scenarios
from calibration.gap.selection import split_trials, trial_counts
from calibration.gap.workflow import held_out_verdict
from calibration.record_sim import excitation, record_joint_response, record_tactile_press
from calibration.recordings import RecordingError, held_frames, save_recording
from writing_rl.apps.cli import main
from writing_rl.sim.params import SimParams, load_params, params_to_dict
from writing_rl.sim.rng import EnvRandom
from writing_rl.sim.tactile import TactileSignalModel

GOLDEN = Path(__file__).parent / "data" / "gap_golden"
"""The gap benchmark's per-seed reports, kept from before the workflow was split into
`calibration/gap/` (issue 18): one JSON file per scenario and seed (`_golden_text`)."""
GOLDEN_CASES = (
    ("control_white", 1),
    ("command_delay_strong", 0),
    ("viscous_friction_strong", 0),
    ("taxel_crosstalk_strong", 0),
    ("taxel_out_of_library", 2),
)
"""Scenario and seed of each golden report: the joints with nothing to name, with an accepted
effect and with the Kd alias; the taxels with an accepted effect and with structure left. Each
is a run that a test below makes anyway (`_run_case` keeps it), so they cost no extra time."""


GOLDEN_THREADS = 1
"""torch's intra-op threads for every case here: the fits' reductions (LM in torch) round
differently on 1 and 2 threads, and earlier tests of a suite leave torch on 1 (`Trainer` sets
it), so a golden written on the default 2 failed in the full suite in its last digits."""


@functools.cache
def _cached_case(effects: tuple, ar1: float, seed: int, subsystem: str, prior: float) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(GOLDEN_THREADS)
    try:
        return run_case(dict(effects), ar1, seed, subsystem, prior)
    finally:
        torch.set_num_threads(threads)


def _run_case(
    effects: dict,
    ar1: float,
    seed: int,
    subsystem: str = "joints",
    gain_prior_sd: float = GAIN_PERTURBATION,
) -> dict:
    """`run_case`, run once per argument set in this module (a deep copy: tests may edit it)."""
    key = (tuple(sorted(effects.items())), float(ar1), seed, subsystem, float(gain_prior_sd))
    return copy.deepcopy(_cached_case(*key))


GOLDEN_RTOL = 1e-5
"""How close a float must stay to its golden value (relative; 1e-12 absolute below). The same
code on another CPU rounds MuJoCo's and numpy's vectorized reductions differently in the last
digits: on an AMD EPYC machine (22 December) the goldens written the day before on this kind
of machine came back up to 7e-8 off (viscous_friction_strong's Kd in the full suite; 2.2e-10
with the case alone), so byte-identical reports failed where nothing had changed. A change
of what the workflow computes moves its figures by far more (a named effect, a gate, an
interval: 1e-4 and up)."""
_REJECTED_VALUE = re.compile(r"\.report\.rejected\[\d+\]\.value")
"""The path of a rejected candidate's fitted value, checked to be a finite float and not
against its golden figure. A candidate the workflow rejects explains little, so its value sits
on a flat optimum that the CPU's last digits move along: on 22 December, with nothing
changed and a fresh environment, taxel_out_of_library seed 2's rejected `taxel_saturation`
came back at 2.367 V for the golden's 2.466 (4%); on 25 December on an AMD EPYC machine,
taxel_crosstalk_strong seed 0's came back at 2.787 V for 2.367 (18%; the same with mujoco
4.0.1, 4.1.0 and 4.2.0), each time with its delta_bic and held-out RMSE agreeing to 1e-5 (the
SSE did not move: its delta_bic is the one parameter's BIC penalty). What decides the rejection
(its delta_bic, held-out RMSE, reason) and everything the report concludes (the accepted
effects, every gate's figure) keeps `GOLDEN_RTOL`."""
WORK_RTOL = 0.25
"""How close the taxel fits' work (`.report.taxel_work`: frames simulated, passes) must stay:
it counts every residual the search evaluated, so one more LM step or line-search point on
another CPU's digits moves it while every figure of the fit agrees."""
_WORK = re.compile(r"\.report\.taxel_work\.(simulated_frames|passes)")


def _digest(a: np.ndarray) -> dict:
    """dtype, shape and summary statistics of a trace array (floats: compared to
    `GOLDEN_RTOL`, where the bytes would differ in the last digits across CPUs)."""
    x = np.asarray(a, dtype=float)
    return {
        "dtype": a.dtype.str,
        "shape": list(a.shape),
        "mean": float(x.mean()),
        "rms": float(np.sqrt((x**2).mean())),
        "min": float(x.min()),
        "max": float(x.max()),
        "first": float(x.flat[0]),
        "last": float(x.flat[-1]),
    }


def _close(new, old, path: str = "") -> list[str]:
    """Where two golden bodies differ: structure, strings, integers and booleans exactly,
    floats to `GOLDEN_RTOL` (a rejected candidate's value only finite, `_REJECTED_VALUE`; the taxel
    fits' work to `WORK_RTOL`); [] if they agree."""
    if isinstance(old, dict):
        if not isinstance(new, dict) or list(new) != list(old):
            return [f"{path}: keys {list(new) if isinstance(new, dict) else new!r} != {list(old)}"]
        return [d for k in old for d in _close(new[k], old[k], f"{path}.{k}")]
    if isinstance(old, list):
        if not isinstance(new, list) or len(new) != len(old):
            return [f"{path}: {new!r} != {old!r}"]
        pairs = enumerate(zip(new, old, strict=True))
        return [d for i, (a, b) in pairs for d in _close(a, b, f"{path}[{i}]")]
    if _WORK.fullmatch(path) and all(isinstance(v, (int, float)) for v in (new, old)):
        return [] if math.isclose(new, old, rel_tol=WORK_RTOL) else [f"{path}: {new!r} != {old!r}"]
    if isinstance(old, float) and isinstance(new, float):
        if _REJECTED_VALUE.fullmatch(path):
            return [] if math.isfinite(new) else [f"{path}: {new!r} is not finite"]
        return (
            []
            if math.isclose(new, old, rel_tol=GOLDEN_RTOL, abs_tol=1e-12)
            else [f"{path}: {new!r} != {old!r}"]
        )
    return [] if (type(new) is type(old) and new == old) else [f"{path}: {new!r} != {old!r}"]


def _golden_text(name: str, seed: int) -> str:
    """One seed of a benchmark scenario as the golden file holds it: the benchmark's per-seed
    row (`per_seed`), the whole report as `report.json` holds it (key order kept) and a sha256
    summary of every test-trial trace array (the plots' input; `_digest`)."""
    case = scenarios()[name]
    report = _run_case(case["effects"], case["ar1"], seed, case["subsystem"])
    traces = report.pop("_traces")
    digests = {sub: {k: _digest(a) for k, a in tr.items()} for sub, tr in traces.items()}
    body = {
        "scenario": name,
        "seed": seed,
        "per_seed": _summary(report, seed),
        "traces": digests,
        "report": report,
    }
    return json.dumps(body, indent=2) + "\n"


def write_golden() -> None:
    """Rewrite the golden files (only where the workflow is meant to compute something new:
    `.venv/bin/python tests/test_gap.py --write-golden`)."""
    GOLDEN.mkdir(parents=True, exist_ok=True)
    for name, seed in GOLDEN_CASES:
        (GOLDEN / f"{name}_seed{seed}.json").write_text(_golden_text(name, seed))


def test_the_library_loader_validates_entries():
    lib = load_library()
    assert {
        "coulomb_friction",
        "command_delay",
        "servo_lag",
        "backlash",
        "torque_saturation",
        "encoder_bias",
        "gravity_load",
        "viscous_friction",
    } <= set(lib)
    broken = [dict(e) for e in LIBRARY_DATA]
    broken.append(dict(broken[0]))
    with pytest.raises(LibraryError, match="duplicate"):
        load_library(broken)
    bad_null = [dict(e) for e in LIBRARY_DATA]
    bad_null[0] = {**bad_null[0], "param": {**bad_null[0]["param"], "null": 9.0}}
    with pytest.raises(LibraryError, match="null 9.0 must lie"):
        load_library(bad_null)
    bad_hook = [{**LIBRARY_DATA[0], "hook": "magic"}]
    with pytest.raises(LibraryError, match="unknown hook"):
        load_library(bad_hook)
    bad_confound = [{**LIBRARY_DATA[0], "confounds": ["gremlins"]}]
    with pytest.raises(LibraryError, match="confounds unknown"):
        load_library(bad_confound)


def test_a_hidden_delay_is_named_and_its_value_recovered(tmp_path):
    report = _run_case({"command_delay": 0.03}, 0.0, seed=0)
    names = [e["name"] for e in report["effects"]]
    assert names == ["command_delay"]
    (tau,) = report["effects"][0]["params"].values()
    assert tau["value"] == pytest.approx(0.03, rel=0.1)
    assert tau["ci95"][0] < 0.03 < tau["ci95"][1] or abs(tau["value"] - 0.03) < 0.003
    assert not report["unexplained"]["structure_remains"]
    assert report["effects"][0]["residual_structure_remains"] is False
    shrink = [g["shrink"] for g in report["gap"].values()]
    assert min(shrink) > 3.0
    # five recordings: three fit, one validates (the gates), the last is the untouched test
    assert report["recordings"]["joints"] == {
        "fit": 3,
        "validation": 1,
        "test": 1,
        "test_untouched": True,
    }
    write_report(report, tmp_path / "gap", SimParams())
    saved = json.loads((tmp_path / "gap" / "report.json").read_text())
    assert {"effects", "rejected", "gap", "unexplained"} <= set(saved)
    assert (tmp_path / "gap" / "residuals_joints.png").read_bytes()[:4] == b"\x89PNG"
    cal = json.loads((tmp_path / "gap" / "calibration.json").read_text())
    assert cal["kind"] == "inhand-calibration" and "gap_effects" in cal
    assert report["calibration"]["joints"]["written"]  # better on the test trial: written
    assert cal["params"]["hand"]["kp"] == report["fitted"]["joints"]["kp"]
    # the same refit, had it made the held-out trial worse, is reported and not written
    worse = copy.deepcopy({k: v for k, v in report.items() if k != "_traces"})
    for g in worse["gap"].values():
        g["held_out_rmse_after_rad"] = 2.0 * g["held_out_rmse_before_rad"]
    verdict = held_out_verdict("joints", worse["gap"])
    assert (
        not verdict["written"] and verdict["test_rmse_after_rad"] > verdict["test_rmse_before_rad"]
    )
    worse["calibration"] = {"joints": verdict}
    worse["_traces"] = report["_traces"]
    write_report(worse, tmp_path / "worse", SimParams())
    kept = json.loads((tmp_path / "worse" / "calibration.json").read_text())
    given = params_to_dict(SimParams())["hand"]["kp"]
    assert kept["params"]["hand"]["kp"] == given  # the given model, not the refit
    assert kept["gap_effects"]["withheld"] == ["joints"]
    assert "refit NOT written" in (tmp_path / "worse" / "report.md").read_text()
    # the named effect enters the simulator's servo model from the file
    assert load_params(tmp_path / "gap" / "calibration.json").hand.command_delay == (
        pytest.approx(0.03, rel=0.1)
    )


def test_a_control_names_nothing_and_an_unknown_effect_is_unexplained():
    control = _run_case({}, 0.0, seed=1)
    assert control["effects"] == []
    assert not control["unexplained"]["structure_remains"]
    (untried,) = [r for r in control["rejected"] if r["name"] == "stiction"]
    assert untried["reason"].startswith("not tried") and "slow triangles" in untried["reason"]
    unknown = _run_case({"command_gain": 0.8}, 0.0, seed=2)
    assert unknown["unexplained"]["structure_remains"]
    assert unknown["unexplained"]["residual_variance_share"] > 0.5


def test_a_torque_limit_is_found_at_plausible_gains_and_viscous_friction_is_aliased_with_kd():
    # the servo is overdamped: scaling kp, kd and the limit together leaves the motion alike,
    # so without the gains' prior the limit hides in gains ~7x too stiff (and with it, the
    # limit's absolute scale is known only as well as the gains are: the interval says so)
    # seed 1: replayed from its noisy first sample, the limit came back 0.397 (gains 20-35% too
    # stiff, viscous friction named besides): each replay now fits its start
    sat = _run_case({"torque_saturation": 0.3}, 0.0, seed=1)
    assert [e["name"] for e in sat["effects"]] == ["torque_saturation"]
    (tau,) = sat["effects"][0]["params"].values()
    assert tau["ci95"][0] < 0.3 < tau["ci95"][1] and tau["value"] == pytest.approx(0.3, rel=0.05)
    assert sat["fitted"]["joints"]["gains_at_bound"] == []
    # extra damping enters exactly as the servo's Kd does: named, ambiguous with it, and held
    # once by the calibration: in the effect (the gains known to 10%: Kd cannot stray far) or
    # in the refitted Kd (known to 25%: Kd took it)
    for prior_sd, in_effects in ((0.1, True), (0.25, False)):
        visc = _run_case({"viscous_friction": 1.0}, 0.0, seed=0, gain_prior_sd=prior_sd)
        (entry,) = visc["effects"]
        assert entry["name"] == "viscous_friction" and entry["status"] == "ambiguous"
        assert "Kd" in entry["competing"] and entry["experiment"]
        (b,) = entry["params"].values()
        assert b["value"] == pytest.approx(1.0, rel=0.2)
        joints = visc["fitted"]["joints"]
        assert ("viscous_friction" in joints["effects"]) is in_effects
        damping = np.mean(joints["kd"]) + joints["effects"].get("viscous_friction", 0.0)
        assert damping == pytest.approx(np.mean(SimParams().hand.kd) + 1.0, rel=0.05)


def test_the_structure_test_ignores_coloured_noise_and_sees_a_missing_gain():
    from calibration.gap.structure import joint_features, residual_structure

    rng = np.random.default_rng(0)
    t = np.arange(1001) / 250.0
    q_cmd = 0.15 * np.sign(np.sin(2 * np.pi * t))[:, None] * np.ones((1, 8))
    q_sim = np.zeros_like(q_cmd)
    for k in range(1, len(t)):  # a first-order response
        q_sim[k] = q_sim[k - 1] + 0.1 * (q_cmd[k - 1] - q_sim[k - 1])
    feats = [joint_features(q_cmd, q_sim, 250.0)]
    white = rng.standard_normal((1000, 8))
    coloured = np.empty_like(white)
    coloured[0] = white[0]
    for k in range(1, len(white)):
        coloured[k] = 0.9 * coloured[k - 1] + np.sqrt(1 - 0.81) * white[k]
    for noise in (white, coloured):
        result = residual_structure([0.002 * noise], feats)
        assert not result["structure_remains"], result
    # a residual that follows the excursion (a command gain of 0.9) is structure
    missing = 0.1 * (q_sim[1:] - q_sim[0]) + 0.002 * coloured
    result = residual_structure([missing], feats)
    assert result["structure_remains"] and result["explained_share"] > 0.5


def test_the_mixed_excitation_alternates_a_step_and_a_sine_period():
    t = np.linspace(0.0, 3.999, 4000)
    mixed = excitation("mixed", t, period=1.0)
    first, second = t < 1.0, (t >= 1.0) & (t < 2.0)
    np.testing.assert_array_equal(mixed[first], excitation("step", t, 1.0)[first])
    np.testing.assert_array_equal(mixed[second], excitation("sine", t, 1.0)[second])
    np.testing.assert_array_equal(mixed[t >= 2.0][:1000], mixed[:1000])  # period 2: repeats
    with pytest.raises(ValueError, match="unknown signal"):
        excitation("sawtooth", t)


def test_frames_the_logger_held_are_found_on_every_channel_only():
    q = np.array([[0.1, 0.2], [0.1, 0.2], [0.1, 0.3], [0.1, 0.3], [0.1, 0.3]])
    np.testing.assert_array_equal(held_frames(q), [False, True, False, True, True])
    rec = record_joint_response(SimParams(), "sine", duration=2.0, dropout=0.05, seed=4)
    held = held_frames(rec.q)
    assert 0.02 < held.mean() < 0.09  # the 5% dropouts, and no frame more than chance allows


def test_trials_split_into_fit_validation_and_an_untouched_test():
    fit, val, test = split_trials(["a", "b", "c", "d"], "joint")
    assert (fit, val, test) == (["a", "b"], ["c"], ["d"])
    fit, val, test = split_trials(["a", "b"], "joint")  # two: the second does both jobs
    assert (fit, val, test) == (["a"], ["b"], ["b"])
    assert not trial_counts(fit, val, test)["test_untouched"]
    with pytest.raises(ValueError, match="at least two tactile recordings"):
        split_trials(["a"], "tactile")


def test_bad_inputs_are_refused(tmp_path, capsys):
    rec = record_joint_response(SimParams(), "step", duration=0.5)
    with pytest.raises(ValueError, match="at least two joint recordings"):
        run_gap([rec], SimParams(), progress=False)
    with pytest.raises(ValueError, match="gain_prior_sd must be > 0"):
        run_gap([rec, rec], SimParams(), progress=False, gain_prior_sd=0.0)
    with pytest.raises(ValueError, match="unknown effect 'gremlins'"):
        record_joint_response(SimParams(), "step", duration=0.5, effects={"gremlins": 1.0})
    with pytest.raises(ValueError, match="acts on the joints, not on the taxels"):
        record_tactile_press(SimParams(), effects={"backlash": 0.01})
    press = tmp_path / "press.npz"
    assert main(["record-sim", "tactile", "--out", str(press)]) == 0
    # one tactile recording: nothing to hold out
    assert main(["gap", str(press), "--out", str(tmp_path / "g"), "--quiet"]) == 2
    other = tmp_path / "other.npz"
    rec = record_tactile_press(SimParams(), finger="f2")
    save_recording(rec, other)
    code = main(["gap", str(press), str(press), str(other), "--out", str(tmp_path / "g")])
    assert code == 2 and "several fingertips" in capsys.readouterr().err
    with pytest.raises(RecordingError):
        from calibration.commands import _load_all
        from calibration.recordings import JointResponse

        _load_all([str(press)], JointResponse)


# --- taxels ---------------------------------------------------------------------------------


def test_a_hidden_taxel_effect_is_named_and_the_simulator_loads_it(tmp_path):
    report = _run_case({"taxel_crosstalk": 0.1}, 0.0, seed=0, subsystem="taxels")
    assert [e["name"] for e in report["effects"]] == ["taxel_crosstalk"]
    (chi,) = report["effects"][0]["params"].values()
    assert chi["value"] == pytest.approx(0.1, rel=0.05)
    assert chi["ci95"][0] < 0.1 < chi["ci95"][1] or abs(chi["value"] - 0.1) < 0.002
    assert not report["unexplained"]["structure_remains"]
    (gap,) = report["gap"].values()
    assert gap["shrink"] > 3.0
    assert gap["held_out_rmse_after_V"] < 1.2 * gap["noise_floor_V"]
    # an earlier run's file in the folder must not leak into this run's model
    (tmp_path / "gap").mkdir()
    stale = {"kind": "inhand-calibration", "version": 1, "params": {"hand": {"backlash": 0.03}}}
    (tmp_path / "gap" / "calibration.json").write_text(json.dumps(stale))
    started_from = SimParams().replace(pen={"pad_friction": 0.8})
    write_report(report, tmp_path / "gap", started_from)
    assert (tmp_path / "gap" / "residuals_taxels.png").read_bytes()[:4] == b"\x89PNG"
    # the calibration file puts the effect into the simulator's tactile model, on top of the
    # model the workflow started from
    params = load_params(tmp_path / "gap" / "calibration.json")
    assert params.tactile.crosstalk == pytest.approx(0.1, rel=0.05)
    assert params.pen.pad_friction == 0.8 and params.hand.backlash == 0.0
    assert "| taxels | taxel_crosstalk | accepted |" in (tmp_path / "gap" / "report.md").read_text()


def test_creep_is_named_with_its_own_time_constant_and_the_simulator_loads_it(tmp_path):
    # a creep 3x slower than the simulator's default (1 s), seen through 5 s holds: before,
    # the library fixed the time constant at 1 s and fitted the share alone
    case = scenarios()["taxel_creep_time_3s"]
    assert case["creep_time"] == 3.0 and case["hold_s"] == 5.0
    report = run_case(case["effects"], 0.0, 0, "taxels", creep_time=3.0, hold_s=5.0)
    assert [e["name"] for e in report["effects"]] == ["taxel_creep"]
    (kappa,) = report["effects"][0]["params"].values()
    assert kappa["value"] == pytest.approx(0.2, rel=0.05)
    tau = report["effects"][0]["time_constant_s"]
    assert tau["value"] == pytest.approx(3.0, rel=0.05)
    assert tau["searched_s"] == [0.1, 15.0] and not tau["at_range_end"]  # 3 x the 5 s holds
    assert tau["ci95"][0] < tau["value"] < tau["ci95"][1]
    assert not report["unexplained"]["structure_remains"]
    summary = _summary(report, 0)
    assert summary["creep_time_s"]["value"] == tau["value"]
    write_report(report, tmp_path / "gap", SimParams())
    params = load_params(tmp_path / "gap" / "calibration.json")
    assert params.tactile.creep == pytest.approx(0.2, rel=0.05)
    assert params.tactile.creep_time == pytest.approx(3.0, rel=0.05)
    assert (
        "| taxels | taxel_creep | time constant | tau (s) |"
        in (tmp_path / "gap" / "report.md").read_text()
    )


def test_a_taxel_control_names_nothing_and_a_drift_is_unexplained(tmp_path):
    control = _run_case({}, 0.9, seed=1, subsystem="taxels")  # coloured noise
    assert control["effects"] == []
    assert not control["unexplained"]["structure_remains"]
    drift = _run_case({"taxel_drift": 0.005}, 0.0, seed=2, subsystem="taxels")
    taxels = drift["unexplained"]["subsystems"]["taxels"]
    assert taxels["structure_remains"] and taxels["common_mode_ratio"] > 10
    # what it names in its place (creep, the nearest) is flagged as no clean fit
    assert all(e["residual_structure_remains"] for e in drift["effects"])
    write_report(drift, tmp_path / "drift", SimParams())
    md = (tmp_path / "drift" / "report.md").read_text()
    assert md.count("structure remains after it") == len(drift["effects"])


def test_the_tactile_signal_model_applies_the_calibrated_effects():
    def model(**kw):
        p = SimParams().replace(tactile={"noise_std": 0.0, "quantization": 0.0,
                                         "dropout_prob": 0.0, "dead_corner_taxels": False,
                                         **kw}).tactile  # fmt: skip
        return TactileSignalModel(p, 1, EnvRandom.from_seed(0, 1), dt=0.02)

    t = 128
    even = np.full((1, 3, t), 0.3)
    # crosstalk: an even load reads unchanged, a single loaded taxel lights its neighbours
    m = model(crosstalk=0.2)
    np.testing.assert_allclose(m.measure(even), even)
    one = np.zeros((1, 3, t))
    one[0, :, 40] = 1.0
    out = model(crosstalk=0.2).measure(one)
    assert out[0, 0, 40] == pytest.approx(0.8) and out[0, 0, 41] == pytest.approx(0.05)
    # creep: a step reads (1 - kappa) at once and creeps up towards the load
    m = model(creep=0.3)
    m.measure(np.zeros((1, 3, t)))
    first = m.measure(even)[0, 0, 0]
    for _ in range(500):  # 10 s: ten time constants
        last = m.measure(even)[0, 0, 0]
    assert first == pytest.approx(0.3 * 0.7 + 0.3 * 0.3 * (1 - np.exp(-0.02)), rel=1e-6)
    assert last == pytest.approx(0.3, rel=1e-3)
    # hysteresis: the same load reads lower on the way up than on the way down
    m = model(hysteresis=0.05)
    up = [m.measure(np.full((1, 3, t), f))[0, 0, 0] for f in (0.0, 0.2, 0.4)]
    down = [m.measure(np.full((1, 3, t), f))[0, 0, 0] for f in (0.3, 0.2)]
    assert up[1] == pytest.approx(0.15) and down[1] == pytest.approx(0.25)
    # a wider dead zone
    m = model(deadband=0.1)
    assert m.measure(np.full((1, 3, t), 0.1))[0, 0, 0] == 0.0
    assert m.measure(np.full((1, 3, t), 0.2))[0, 0, 0] == pytest.approx(0.2)


def test_the_protocol_table_has_the_issue_keys_for_the_seeds_asked():
    from calibration.gap.benchmark import benchmark, markdown, merge

    result = benchmark(1, ["taxel_control_white"], progress=False, first_seed=3)
    assert result["seeds"] == [3]
    row = result["scenarios"]["taxel_control_white"]
    assert {
        "detection_rate",
        "false_positive_rate",
        "param_rel_err_median",
        "ci_coverage",
        "shrink_median",
    } <= set(row)
    assert row["detection_rate"] is None and row["false_positive_rate"] == 0.0
    assert [r["seed"] for r in row["per_seed"]] == [3]
    with pytest.raises(ValueError, match="unknown scenarios"):
        benchmark(1, ["gremlins"], progress=False)
    # runs over other seeds join into one table; one seed twice is refused
    other = json.loads(json.dumps(result))
    other["scenarios"]["taxel_control_white"]["per_seed"][0].update(seed=4, named={"x": {}})
    joined = merge([result, other])
    row = joined["scenarios"]["taxel_control_white"]
    assert joined["seeds"] == [3, 4] and row["seeds"] == 2
    assert row["false_positive_rate"] == 0.5
    assert "| taxel_control_white | 2 | - | 0.50 [0.09, 0.91] |" in markdown(joined)
    with pytest.raises(ValueError, match=r"seeds \[3\] are in more than one run"):
        merge([result, result])


def test_wilson_interval_matches_the_score_formula():
    from calibration.gap.benchmark import wilson95

    assert wilson95(10, 10) == pytest.approx([0.7225, 1.0], abs=1e-4)
    assert wilson95(0, 20) == pytest.approx([0.0, 0.1611], abs=1e-4)
    assert wilson95(5, 10) == pytest.approx([0.2366, 0.7634], abs=1e-4)


def test_gap_benchmark_merge_refuses_a_file_that_is_not_its_json(tmp_path, capsys):
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"scenarios": {"control_white": {"detection_rate": None}}}))
    assert main(["gap-benchmark", "--merge", str(old)]) == 2
    assert "no per_seed rows" in capsys.readouterr().err
    assert main(["gap-benchmark", "--merge", str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_the_same_seed_gives_a_byte_identical_report():
    def report_json(seed: int) -> str:
        rep = run_case({"taxel_creep": 0.2}, 0.0, seed=seed, subsystem="taxels")
        rep.pop("_traces")
        return json.dumps(rep, sort_keys=True)

    first = report_json(5)
    assert '"name": "taxel_creep"' in first  # a report with a fit in it, not an empty one
    assert report_json(5) == first


def test_a_dead_zone_is_found_where_the_grid_start_below_it_scores_best():
    # seed 9: from the best coarse grid point (0.033 N) alone the fit stayed there, 33% low
    report = _run_case({"taxel_dead_zone": 0.05}, 0.0, seed=9, subsystem="taxels")
    assert [e["name"] for e in report["effects"]] == ["taxel_dead_zone"]
    (delta,) = report["effects"][0]["params"].values()
    assert delta["value"] == pytest.approx(0.05, rel=0.05)
    assert not report["unexplained"]["structure_remains"]


def test_a_wide_dead_zone_is_not_absorbed_by_the_curve():
    """The issue's case: a dead zone 0.26 N wider than the curve's own threshold (c = 0.02 N)
    once came back as c refitted to 0.225 N and a dead zone of 0.056. With the curve held near
    the given one (its prior) and each dead-zone value searched with the curve refitted, the
    dead zone and the curve are both the truth's."""
    report = _run_case({"taxel_dead_zone": 0.26}, 0.0, seed=0, subsystem="taxels")
    assert [e["name"] for e in report["effects"]] == ["taxel_dead_zone"]
    (delta,) = report["effects"][0]["params"].values()
    assert delta["value"] == pytest.approx(0.26, rel=0.05)
    rng = np.random.default_rng(0)  # the protocol's curve for seed 0 (`run_taxel_case`)
    truth = {k: v * (1 + rng.uniform(-0.1, 0.1)) for k, v in (("curve_a", 0.5), ("curve_b",
             0.25), ("curve_c", 0.02))}  # fmt: skip
    fitted = report["fitted"]["taxels"]
    for k, v in truth.items():
        assert fitted[k] == pytest.approx(v, rel=0.1), k
    assert not report["unexplained"]["structure_remains"]


def test_the_golden_comparison_tolerates_rounding_and_nothing_else():
    old = {"effects": [{"name": "viscous", "value": 0.0020164264993525, "n": 3}], "ok": True}
    rounded = copy.deepcopy(old)
    rounded["effects"][0]["value"] = 0.0020164263547215  # 7e-8 relative: another CPU's digits
    assert _close(rounded, old) == []
    for change in (
        lambda d: d["effects"][0].update(value=0.00201663),  # 1e-4: the code computes otherwise
        lambda d: d["effects"][0].update(name="coulomb"),
        lambda d: d["effects"][0].update(n=4),
        lambda d: d.update(ok=False),
        lambda d: d["effects"].append({}),
        lambda d: d.pop("ok"),
    ):
        changed = copy.deepcopy(old)
        change(changed)
        assert _close(changed, old), changed
    # a rejected candidate's value on its flat optimum: 4% and 18% pass (two machines' runs),
    # a non-finite value or a string does not; its delta_bic keeps the tight tolerance
    report = {"report": {"rejected": [{"value": 2.465912150925061, "delta_bic": 6.675782255}]}}
    for value in (2.3666666666666663, 2.787):
        moved = copy.deepcopy(report)
        moved["report"]["rejected"][0]["value"] = value
        assert _close(moved, report) == []
    for value in (float("nan"), float("inf"), "2.4"):
        moved = copy.deepcopy(report)
        moved["report"]["rejected"][0]["value"] = value
        assert _close(moved, report), value
    moved = copy.deepcopy(report)
    moved["report"]["rejected"][0]["delta_bic"] = 6.68
    assert _close(moved, report)
    # the fits' work: a few more evaluations pass, twice as many do not
    work = {"report": {"taxel_work": {"simulated_frames": 1000000, "passes": 800.0}}}
    moved = copy.deepcopy(work)
    moved["report"]["taxel_work"].update(simulated_frames=1030000, passes=824.0)
    assert _close(moved, work) == []
    moved["report"]["taxel_work"].update(simulated_frames=2000000)
    assert _close(moved, work)
    moved = copy.deepcopy(report)
    moved["report"]["rejected"][0]["delta_bic"] = 6.6764
    assert _close(moved, report)


@pytest.mark.parametrize("name,seed", GOLDEN_CASES, ids=[f"{n}-{s}" for n, s in GOLDEN_CASES])
def test_the_benchmark_report_matches_the_golden_one(name, seed):
    # moving code must not change what it computes: per-seed row, report and traces, every
    # key, string and count exactly, every float to GOLDEN_RTOL (the last digits move with the
    # CPU's vector unit, not with the code)
    golden = json.loads((GOLDEN / f"{name}_seed{seed}.json").read_text())
    differences = _close(json.loads(_golden_text(name, seed)), golden)
    assert not differences, "\n".join(differences[:20])


def test_the_report_is_standard_json_with_null_for_what_could_not_be_computed():
    from calibration.files import standard_json

    report = {
        "effects": [{"value": float("nan"), "ci": (-math.inf, np.float64(math.inf))}],
        "floor": np.float64("nan"),
        "kept": 0.5,
        "count": 3,
        "name": "taxel_gain_spread",
    }
    text = json.dumps(standard_json(report), allow_nan=False)

    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")

    back = json.loads(text, parse_constant=refuse)
    assert back["effects"][0] == {"value": None, "ci": [None, None]}
    assert back["floor"] is None and back["kept"] == 0.5 and back["count"] == 3


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write-golden"]:
        raise SystemExit("usage: python tests/test_gap.py --write-golden")
    write_golden()
