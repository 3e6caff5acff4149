"""The paper's ablation variants (Raw SP, Compliant SP) and the pen sweep's bookkeeping.

The presets are checked on the task itself: a Raw SP wrist does not move whatever the fingers
do, a Compliant SP observation carries no estimate (its source entries are zero while the
default's are not), and the episode's end cause names what ended it. The ablation and the tool
sweep run end to end on tiny trained runs; their figures are checked against what the traces
say, not against themselves.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN

from writing_rl.errors import InhandError
from writing_rl.learn import ablation, tool_sweep
from writing_rl.learn.config import make_config
from writing_rl.sim.params import SimParams
from writing_rl.task.writing_task import (
    END_CAUSES,
    OBS_SOURCE_KEYS,
    WritingTask,
    observation_slices,
)

OBS = observation_slices()


def _task(preset: str, n: int = 2, **task) -> WritingTask:
    cfg = make_config(preset, strokes=("circle_small",), pool_size=1).task()
    return WritingTask(SimParams(), dataclasses.replace(cfg, **task), n, seed=0)


def _wrist_heights(task: WritingTask, steps: int, amplitude: float) -> tuple:
    """The wrist's command and height over `steps` steps of a finger action that presses the
    pen (every flexion joint driven the same way: the tip force changes)."""
    r = task.reset(strokes=np.zeros(task.num_envs, np.int64))
    z = task.sim.index.wrist_qpos[2]
    cmd, height, force = [], [], []
    for k in range(steps):
        sign = 1.0 if (k // 10) % 2 == 0 else -1.0
        r = task.step(np.full((task.num_envs, 6), sign * amplitude))
        cmd.append(task.sim.wrist.z_cmd.copy())
        height.append(task.sim.qpos[:, z].copy())
        force.append(r.truth["tip_force"][:, 0].copy())
    return np.array(cmd), np.array(height), np.array(force)


def test_raw_sp_wrist_holds_its_command_while_the_compliant_wrist_answers_the_force():
    """The small circle is pen-down from its first step (no lift): what moves the compliant
    wrist is the force the pressing fingers make (measured: 2.4 mm of command under the press
    against 0.04 mm at rest, its increments correlated 0.83 with the force's excess)."""
    fixed_cmd, _, fixed_force = _wrist_heights(_task("raw_sp"), 40, 0.8)
    moving_cmd, _, moving_force = _wrist_heights(_task("compliant_sp"), 40, 0.8)
    rest_cmd, _, _ = _wrist_heights(_task("compliant_sp"), 40, 0.0)
    assert np.ptp(fixed_cmd, axis=0).max() == 0.0  # not a micrometre
    assert np.ptp(fixed_force, axis=0).min() > 0.5  # and the fixed one had force to answer
    assert (np.ptp(moving_cmd, axis=0) > 10 * np.ptp(rest_cmd, axis=0)).all()
    rises = np.diff(moving_cmd[:, 0])  # too much force: the command goes up
    assert np.corrcoef(rises, moving_force[1:, 0] - 0.5)[0, 1] > 0.5


def test_sp_observations_carry_no_estimate_and_the_default_does():
    default = _task("default").reset().observation
    sp = _task("compliant_sp").reset().observation
    for key in OBS_SOURCE_KEYS:
        assert np.all(sp[:, OBS[key]] == 0.0), key
    assert np.abs(default[:, OBS["ext_force"]]).min() > 0.1  # the pen is on the paper at 0.5 N
    touch = [k for k in OBS if k not in OBS_SOURCE_KEYS]
    for key in touch:  # the rest is the same observation
        np.testing.assert_array_equal(sp[:, OBS[key]], default[:, OBS[key]], err_msg=key)


def test_the_presets_differ_only_in_wrist_and_observation():
    base = dataclasses.asdict(make_config("default"))
    for preset, changed in (
        ("raw_sp", {"wrist": "fixed", "observe_extrinsic": False}),
        ("compliant_sp", {"observe_extrinsic": False}),
    ):
        cfg = dataclasses.asdict(make_config(preset))
        diff = {k: v for k, v in cfg.items() if v != base[k] and k != "preset"}
        assert diff == changed, preset


def test_an_end_cause_names_the_termination():
    task = _task("default", n=2, drop_distance=1e-4)  # any slide at all ends the episode
    task.reset(strokes=np.zeros(2, np.int64))
    for _ in range(30):
        r = task.step(np.ones((2, 6)))
        if r.terminated.all():
            break
    assert r.terminated.all()
    assert {END_CAUSES[c] for c in task.end_cause} == {"slid"}
    assert (task.slide > 1e-4).all()


def test_export_refuses_an_ablation_variant(tmp_path):
    from writing_rl.deploy.export import export
    from writing_rl.learn.train import Trainer

    run = tmp_path / "raw"
    cfg = make_config("raw_sp", total_frames=64, **TINY_TRAIN)
    with Trainer.create(cfg, SimParams(), run) as trainer:
        trainer.train(progress=False)
        trainer.checkpoint.save(run / "policy.torchrl")
    with pytest.raises(InhandError, match="ablation variant"):
        export(run / "policy.torchrl", tmp_path / "out")


@pytest.fixture(scope="module")
def ablation_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablation")
    ablation.train_all(
        root,
        [0],
        64,
        strokes=("circle_small",),
        progress=False,
        **{k: v for k, v in TINY_TRAIN.items() if k != "evaluate"},
    )
    return root


def test_ablation_trains_three_variants_alike_and_measures_them(ablation_root, tmp_path):
    for preset in ablation.VARIANTS:
        saved = json.loads(
            (ablation.run_folder(ablation_root, preset, 0) / "config.json").read_text()
        )
        assert saved["train"]["strokes"] == ["circle_small"]
        assert saved["train"]["total_frames"] == 64 and saved["train"]["seed"] == 0
    report = ablation.evaluate_all(ablation_root, [0], strokes=("circle_small",), progress=False)
    assert set(report["variants"]) == set(ablation.VARIANTS)
    for preset, runs in report["variants"].items():
        (run,) = runs
        trace = run["traces"]["circle_small"]
        force = np.array(trace["force"])
        m = run["strokes"]["circle_small"]
        # the figures are the traces' own: contact fraction and force mean from the force
        assert m["contact_fraction"] == pytest.approx((force > 0.02).mean())
        assert m["f_ext_mean_N"] == pytest.approx(force.mean(), rel=1e-6)
        lost = np.flatnonzero(np.diff(np.r_[0, force <= 0.02, 0]))  # the runs' edges
        runs = lost[1::2] - lost[::2]
        assert m["longest_loss_s"] == pytest.approx((runs.max() if len(runs) else 0) / 50.0)
        assert 0 < len(force) <= trace["pen_down_steps"]
        if preset == "raw_sp":  # the fixed wrist's command never moved
            assert np.ptp(trace["wrist_cmd"]) == 0.0
    (one,) = report["variants"]["default"]
    assert (
        report["summary"]["default"]["circle_small"]["contact_fraction"]["mean"]
        == (one["strokes"]["circle_small"]["contact_fraction"])
    )
    written = ablation.write_ablation(report, tmp_path / "abl.json")
    assert all(p.exists() and p.stat().st_size > 0 for p in written)
    assert "Compliant SP" in (tmp_path / "abl.md").read_text()


def test_ablation_lists_a_missing_run_and_refuses_an_empty_root(ablation_root, tmp_path):
    report = ablation.evaluate_all(
        ablation_root, [0, 1, 0], strokes=("circle_small",), progress=False
    )
    assert len(report["missing"]) == 3  # seed 1 of every variant; seed 0 measured once
    assert all(len(runs) == 1 for runs in report["variants"].values())
    for checks in report["ordering"].values():  # one seed a variant separates nothing
        assert not any(c["separated"] for c in checks.values())
    with pytest.raises(InhandError, match="no ablation runs"):
        ablation.evaluate_all(tmp_path, [0], progress=False)


def test_longest_loss_counts_the_longest_run_of_lost_steps():
    force = np.array([0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.5])
    assert ablation.longest_loss_s(force, 0.02, 50.0) == pytest.approx(3 / 50)
    assert ablation.longest_loss_s(np.full(4, 0.5), 0.02, 50.0) == 0.0
    assert ablation.longest_loss_s(np.zeros(5), 0.02, 50.0) == pytest.approx(5 / 50)


def test_tool_settings_sit_where_their_steps_say():
    params = SimParams()
    rows = tool_sweep.settings(params, scale=1.0)
    names = [r.name for r in rows]
    assert names[0] == "nominal" and len(names) == len(set(names))
    assert len(rows) == 1 + len(tool_sweep.PROPERTIES) * 6 + len(tool_sweep.COMBINATIONS)
    mass = {r.steps["mass"]: r.values["mass"] for r in rows if list(r.steps) == ["mass"]}
    # mass is randomized +-40%: one half-width is 0.4 x 12 g
    assert mass[1.0] == pytest.approx(0.012 * 1.4)
    assert mass[-1.5] == pytest.approx(0.012 * 0.4)
    assert {r.name: r.inside for r in rows}["mass+1"] and not {r.name: r.inside for r in rows}[
        "mass+1.5"
    ]
    short = tool_sweep.pen_params(params, next(r for r in rows if r.name == "short_heavy"))
    assert short.pen.length == pytest.approx(0.14 * (1 - 1.5 * 0.15))
    assert short.pen.grasp_height <= short.pen.length - 0.01


def test_tool_summary_reads_its_rows():
    def row(name, steps, err, completed=1.0, inside=True):
        s = {"err_mm": err, "completed": completed, "held": completed, "end_causes": {}}
        return {"name": name, "steps": steps, "inside_range": inside,
                "strokes": {"circle_small": s, "heart": dict(s)}}  # fmt: skip

    rows = [
        row("nominal", {}, 2.0),
        row("mass-1", {"mass": -1.0}, 2.5),
        row("mass+1", {"mass": 1.0}, 3.2),  # 1.6x: over the goal
        row("mass+1.5", {"mass": 1.5}, 2.2, inside=False),
        row("mass-1.5", {"mass": -1.5}, 2.0, completed=0.5, inside=False),
    ]
    s = tool_sweep.summarize(rows)
    assert s["within_range_max_ratio"] == pytest.approx(1.6)
    assert not s["within_range_goal_met"]
    assert s["within_range_ended_early"] == {}
    # low side: -1 writes, -1.5 completes only half; high side: +1 is over 1.5x already
    assert s["still_writes_steps"]["mass"] == {"low": -1.0, "high": 0.0}
    rows[1]["strokes"]["heart"]["completed"] = 2 / 3  # one episode of three ended early
    s = tool_sweep.summarize(rows)
    assert list(s["within_range_ended_early"]) == ["mass-1"]
    assert s["still_writes_steps"]["mass"]["low"] == -1.0  # most episodes still completed
    assert s["worst"]["name"] == "mass-1.5"  # the fewest episodes completed
    assert s["ratio_intervals"]["mass+1"] is None  # no per-episode errors: no interval
    assert s["within_range_over_beyond_noise"] == s["within_range_over_within_noise"] == []


def test_tool_ratio_intervals_say_whether_a_setting_is_over_the_goal_beyond_the_noise():
    def row(name, steps, episodes):
        s = {
            "err_mm": float(np.mean(episodes)),
            "err_mm_episodes": episodes,
            "completed": 1.0,
            "held": 1.0,
            "end_causes": {},
        }
        return {"name": name, "steps": steps, "inside_range": True,
                "strokes": {"circle_small": s, "heart": dict(s)}}  # fmt: skip

    nominal = [0.45, 0.5, 0.55] * 3  # mean 0.5 mm
    clear = [1.15, 1.2, 1.25] * 3  # 2.4x, far beyond the noise
    marginal = [0.3, 1.3, 0.5, 1.1, 0.4]  # mean 0.72: 1.44x ... over 1.5x in some resamples
    spread = [0.2, 1.6, 0.4, 1.4, 0.3]  # mean 0.78: 1.56x, its interval reaching below 1.5x
    s = tool_sweep.summarize([row("nominal", {}, nominal), row("mass+1", {"mass": 1.0}, clear),
                              row("mass-1", {"mass": -1.0}, marginal),
                              row("radius+1", {"radius": 1.0}, spread)])  # fmt: skip
    lo, hi = s["ratio_intervals"]["mass+1"]
    assert lo < 1.2 / np.mean(nominal) < hi and lo > 1.5
    assert s["within_range_over_beyond_noise"] == ["mass+1"]
    assert s["within_range_over_within_noise"] == ["radius+1"]
    lo, hi = s["ratio_intervals"]["radius+1"]
    assert lo < 1.5 < hi and hi - lo > 1.0  # five scattered episodes: a wide interval
    # the interval narrows with more episodes of the same spread, and is reproducible
    wide = tool_sweep.ratio_interval(spread, nominal)
    narrow = tool_sweep.ratio_interval(spread * 8, nominal * 8)
    assert narrow[1] - narrow[0] < (wide[1] - wide[0]) / 2
    assert tool_sweep.ratio_interval(spread, nominal) == wide
    assert tool_sweep.ratio_interval([0.7, 0.7, 0.7], [0.5, 0.5]) == pytest.approx([1.4, 1.4])
    assert tool_sweep.ratio_interval([0.7], nominal) is None  # one episode: no interval
    assert tool_sweep.ratio_interval([0.7, float("nan"), 0.8], nominal) is not None
    lo, hi = tool_sweep.mean_interval(spread)
    assert lo < np.mean(spread) < hi and tool_sweep.mean_interval([0.4]) is None
    assert tool_sweep.mean_interval([0.4, 0.4, 0.4]) == pytest.approx([0.4, 0.4])


def test_tool_sweep_runs_on_a_tiny_policy(ablation_root, tmp_path):
    ckpt = ablation.run_checkpoint(ablation.run_folder(ablation_root, "default", 0))
    report = tool_sweep.sweep(
        ckpt, episodes=2, properties=("mass",), steps=(1.0,), combinations={}, progress=False
    )
    assert [r["name"] for r in report["settings"]] == ["nominal", "mass+1"]
    assert report["randomization"]["mass"] == pytest.approx([0.012 * 0.6, 0.012 * 1.4])
    for r in report["settings"]:
        for stroke in tool_sweep.STROKES:
            m = r["strokes"][stroke]
            ends = m["end_causes"]
            assert sum(ends.values()) == 2  # one end per episode, its kind from the episode
            assert ends.get("completed", 0) == round(2 * m["completed"])
            failed = sum(ends.get(c, 0) for c in tool_sweep.GRASP_FAILURES)
            assert m["held"] == pytest.approx(1 - failed / 2)
    written = tool_sweep.write_sweep(report, tmp_path / "tools.json")
    assert [p.name for p in written] == ["tools.json", "tools.md", "tools_mass.png"]
    with pytest.raises(InhandError, match="unknown pen properties"):
        tool_sweep.sweep(ckpt, properties=("colour",), progress=False)
    with pytest.raises(InhandError, match="mass"):  # a negative mass, refused before any work
        tool_sweep.sweep(ckpt, properties=("mass",), steps=(1.0, -3.0), progress=False)


def test_an_episode_that_ended_early_is_not_completed_while_another_runs_on():
    from tensordict import TensorDict

    from writing_rl.learn.evaluate import metrics, run_episodes

    def actor(td):  # environment 0 shakes the pen out of the grasp, environment 1 holds still
        action = np.zeros((2, 6), np.float32)
        action[0] = np.where(np.arange(6) % 2, 1.0, -1.0)
        return TensorDict({"action": torch.from_numpy(action)}, [2])

    task = _task("default", n=2, drop_distance=1e-3, strokes=("line", "circle_small"))
    run = run_episodes(task, actor)
    shaken, still = run["completed"]
    assert not shaken and still
    m = metrics(run)
    assert m["line"]["end_cause"] in ("slid", "tilted", "grip lost", "off paper")
    assert m["circle_small"]["end_cause"] == ""
    # the fingers shaking the pen slide on it; a grasp held still carries it, under its cones
    assert m["line"]["pad_on_cone_share"] > 0.5
    assert m["circle_small"]["pad_on_cone_share"] == 0.0
    assert m["circle_small"]["pad_cone_use_median"] < 0.5


def test_the_ordering_is_separated_only_by_seeds_whose_spreads_do_not_overlap():
    def stats(contact, spread, sd=0.01, n=3):
        return {
            "contact_fraction": {"mean": contact, "std": sd, "n": n},
            "f_ext_std_N": {"mean": spread, "std": sd, "n": n},
        }

    summary = {
        "default": {"c": stats(0.95, 0.10)},
        "compliant_sp": {"c": stats(0.80, 0.20)},
        "raw_sp": {"c": stats(0.50, 0.40)},
    }
    out = ablation.ordering(summary, strokes=("c",))["c"]
    assert out["contact_fraction"]["holds"] and out["contact_fraction"]["separated"]
    assert out["f_ext_std_N"]["holds"] and out["f_ext_std_N"]["separated"]
    summary["compliant_sp"]["c"] = stats(0.80, 0.20, sd=0.2)  # seeds spread wider than the gap
    out = ablation.ordering(summary, strokes=("c",))["c"]
    assert out["contact_fraction"]["holds"] and not out["contact_fraction"]["separated"]
    summary["raw_sp"]["c"] = stats(0.99, 0.05)  # Raw SP best: the paper's order does not hold
    out = ablation.ordering(summary, strokes=("c",))["c"]
    assert not out["contact_fraction"]["holds"] and not out["f_ext_std_N"]["holds"]


def test_ablation_variants_can_all_start_from_one_checkpoint(ablation_root, tmp_path):
    donor = ablation.run_checkpoint(ablation.run_folder(ablation_root, "default", 0))
    tiny = {k: v for k, v in TINY_TRAIN.items() if k != "evaluate"}
    ablation.train_all(
        tmp_path, [3], 64, strokes=("circle_small",), progress=False, init_from=donor, **tiny
    )
    for preset in ablation.VARIANTS:
        saved = json.loads((ablation.run_folder(tmp_path, preset, 3) / "config.json").read_text())
        assert saved["init_from"] == str(donor), preset
        assert saved["train"]["preset"] == preset and saved["train"]["seed"] == 3


def test_the_grasp_metrics_read_the_pads_cone_use_over_the_running_steps():
    from writing_rl.learn.evaluate import ON_CONE, grasp_metrics

    use = np.array([[[0.2, 0.1, 0.3], [1.0, 0.2, 0.1], [0.4, ON_CONE, 0.1], [1.0, 1.0, 1.0]]])
    run = {
        "active": np.array([[True, True, True, False]]),  # the last step is after the end
        "slide": np.zeros((1, 4)),
        "tilt_deg": np.zeros((1, 4)),
        "end_cause": np.zeros((1, 4), dtype=int),
        "cone_use": use,
    }
    m = grasp_metrics(run, 0)
    assert m["pad_on_cone_share"] == pytest.approx(2 / 3)  # steps 1 and 2 (at the threshold)
    assert m["pad_cone_use_median"] == pytest.approx(ON_CONE)  # of 0.3, 1.0, 0.99
    del run["cone_use"]  # a trace without it (an older one): no such keys
    assert "pad_on_cone_share" not in grasp_metrics(run, 0)
