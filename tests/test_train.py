"""PPO training: a tiny run writes its config, TensorBoard tags and a loadable checkpoint;
resume continues the step counter; bad checkpoints are refused without running code."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from writing_rl.errors import InhandError
from writing_rl.learn.config import make_config
from writing_rl.learn.evaluate import load_policy, metrics, rollout
from writing_rl.learn.train import Trainer
from writing_rl.sim.params import SimParams


def _scalars(run: Path) -> dict[str, list]:
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("train") / "run"
    trainer = Trainer.create(make_config(total_frames=128, **TINY_TRAIN), SimParams(), run)
    trainer.train(progress=False)
    trainer.close()  # the run folder's lock: later tests resume it
    assert trainer.frames == 128 and trainer.iteration == 2
    return run


def test_a_two_iteration_run_writes_config_events_and_a_checkpoint(tiny_run):
    saved = json.loads((tiny_run / "config.json").read_text())
    assert saved["train"]["num_envs"] == 4 and saved["git_revision"]
    assert saved["params"]["hand"]["kp"][0] == 33.9
    tags = _scalars(tiny_run)
    for tag in (
        "train/loss_objective",
        "train/loss_critic",
        "train/entropy",
        "train/kl_approx",
        "train/lr",
        "train/critic_lr",
        "train/explained_variance",
        "reward/r_pos",
        "reward/r_ext",
        "track/x_err_mm",
        "track/y_err_mm",
        "contact/true_tip_force_mean",
        "contact/true_tip_force_std",
        "contact/f_ext_estimate_mean",
        "contact/f_ext_estimate_std",
        "perf/frames_per_s",
        "sim/unstable_count",
    ):
        assert tag in tags, tag
    assert [s for s, _ in tags["track/x_err_mm"]] == [64, 128]  # global step = frames
    checkpoints = sorted((tiny_run / "checkpoints").iterdir())
    assert checkpoints
    actor, config, params = load_policy(checkpoints[-1])
    assert config.num_envs == 4
    # the normalizer's statistics travel with the policy
    assert float(actor.module[0].module[0].count) == 128


def test_resume_continues_the_step_counter_and_restores_state(tiny_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"]["total_frames"] = 256
    (run / "config.json").write_text(json.dumps(cfg))
    trainer = Trainer.resume(run)
    assert trainer.frames == 128 and trainer.iteration == 2
    before = [p.clone() for p in trainer.actor.parameters()]
    trainer.train(progress=False)
    assert trainer.frames == 256
    assert any(
        not torch.equal(a, b) for a, b in zip(before, trainer.actor.parameters(), strict=True)
    )
    steps = [s for s, _ in _scalars(run)["track/x_err_mm"]]
    assert steps == [64, 128, 192, 256]  # continuous across the resume
    with pytest.raises(InhandError, match="already holds a run"):
        Trainer.create(make_config(total_frames=128, **TINY_TRAIN), SimParams(), run)


def test_a_resume_extends_the_budget_and_a_new_run_starts_from_a_checkpoint(tiny_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    with pytest.raises(InhandError, match="can only extend"):
        Trainer.resume(run, total_frames=64)
    trainer = Trainer.resume(run, total_frames=192)
    assert trainer.config.total_frames == 192
    saved = json.loads((run / "config.json").read_text())
    assert saved["extended"] == [{"from": 128, "to": 192}]
    # fine-tuning: new settings (other strokes), the networks of the checkpoint
    ckpt = sorted((tiny_run / "checkpoints").iterdir())[-1]
    cfg = make_config(total_frames=64, strokes=("plus", "dashes"), **TINY_TRAIN)
    tuned = Trainer.create(cfg, SimParams(), tmp_path / "tuned", init_from=ckpt)
    donor = Trainer.resume(tiny_run)
    for a, b in zip(donor.actor.state_dict().values(), tuned.actor.state_dict().values(),
                    strict=True):  # fmt: skip
        assert torch.equal(a, b)
    assert json.loads((tmp_path / "tuned" / "config.json").read_text())["init_from"] == str(ckpt)
    tuned.train(progress=False)
    assert tuned.frames == 64
    with pytest.raises(InhandError, match="cannot initialize"):
        Trainer.create(cfg, SimParams(), tmp_path / "bad", init_from=tmp_path / "missing")


def test_truncated_and_tampered_checkpoints_are_refused(tiny_run, tmp_path):
    good = sorted((tiny_run / "checkpoints").iterdir())[-1]
    (tmp_path / "config.json").write_text((tiny_run / "config.json").read_text())
    truncated = tmp_path / "truncated.torchrl"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InhandError, match="truncated.torchrl"):
        load_policy(truncated)
    with pytest.raises(InhandError, match="does not exist"):
        load_policy(tmp_path / "missing.torchrl")


class _Exploit:
    """Unpickling this would create a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_pickled_object_is_never_executed(tiny_run, tmp_path):
    (tmp_path / "config.json").write_text((tiny_run / "config.json").read_text())
    marker = tmp_path / "pwned"
    # 1. a pickle passed off as a checkpoint
    evil = tmp_path / "evil.torchrl"
    torch.save({"actor": _Exploit(marker)}, evil)
    with pytest.raises(InhandError):
        load_policy(evil)
    # 2. a pickle smuggled into a real archive in place of a tensor payload
    good = sorted((tiny_run / "checkpoints").iterdir())[-1]
    smuggled = tmp_path / "smuggled.torchrl"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(smuggled, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename.endswith("tensor_00000000.memmap"):
                data = pickle.dumps(_Exploit(marker))
            dst.writestr(item, data)
    try:
        load_policy(smuggled)
    except InhandError:
        pass
    assert not marker.exists()


def test_the_trained_policy_writes_a_stroke_deterministically(tiny_run):
    actor, config, params = load_policy(sorted((tiny_run / "checkpoints").iterdir())[-1])
    a = rollout(actor, params, config, ("line",))
    b = rollout(actor, params, config, ("line",))
    assert (a["tip"] == b["tip"]).all()  # mean action, seeded
    m = metrics(a)["line"]
    assert set(m) >= {
        "x_err_mm",
        "y_err_mm",
        "rmse_mm",
        "perimeter_m",
        "f_ext_mean_N",
        "f_ext_std_N",
        "contact_fraction",
        "estimate_x_err_mm",
        "estimate_y_err_mm",
    }
    # the policy's own view of the tip (the pose source's estimate) against the truth
    assert 0 <= m["estimate_x_err_mm"] < 1e3 and np.isfinite(m["estimate_y_err_mm"])


def test_a_short_run_on_a_trivial_target_improves_the_return(tmp_path):
    # hold the tip still (a 0.1 mm/s target); offset actions make early exploration shake the
    # pen loose, so the return per episode (reward per step / episodes ending per step) is low
    cfg = make_config(
        num_envs=16,
        frames_per_batch=1024,
        minibatch=256,
        epochs=4,
        pool_size=2,
        evaluate=False,
        total_frames=10 * 1024,
        strokes=("line",),
        speed=1e-4,
        pose_source="privileged",
        randomize=0.0,
        lr=3e-3,
        action_mode="offset",
        checkpoint_minutes=60.0,
        picture_minutes=0.0,
    )
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "run")
    trainer.train(progress=False)
    tags = _scalars(tmp_path / "run")
    reward = [v for _, v in tags["reward/total"]]
    done = [v for _, v in tags["episode/done_fraction"]]
    ret = [r / max(d, 1e-6) for r, d in zip(reward, done, strict=True)]
    assert sum(ret[-3:]) / 3 > 1.5 * sum(ret[:2]) / 2


def test_the_shipped_policy_loads_and_writes(tmp_path):
    from writing_rl.apps.cli import main
    from writing_rl.learn.evaluate import SHIPPED

    actor, config, params = load_policy(SHIPPED)
    assert config.num_envs >= 1
    out = tmp_path / "one.png"
    assert main(["write", "1", "--out", str(out), "--quiet"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_save_actor_writes_the_shipped_form_with_the_same_actions(tiny_run, tmp_path):
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from writing_rl.learn.evaluate import save_actor
    from writing_rl.task.writing_task import OBS_DIM

    checkpoint = sorted((tiny_run / "checkpoints").iterdir())[-1]
    out = save_actor(checkpoint, tmp_path / "shipped", history="two tiny batches")
    assert out.is_file() and out.stat().st_size < checkpoint.stat().st_size  # actor alone
    run_config = json.loads((tiny_run / "config.json").read_text())
    shipped_config = json.loads((tmp_path / "shipped" / "config.json").read_text())
    assert shipped_config.pop("shipped_from") == {
        "checkpoint": str(checkpoint),
        "history": "two tiny batches",
    }
    assert shipped_config == run_config
    original, config, _ = load_policy(checkpoint)
    shipped, shipped_config, _ = load_policy(out)
    assert shipped_config == config
    obs = TensorDict({"observation": torch.randn(16, OBS_DIM)}, [16])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a, b = original(obs.clone())["action"], shipped(obs.clone())["action"]
    assert torch.equal(a, b) and a.abs().max() > 0
