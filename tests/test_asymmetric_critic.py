"""The asymmetric critic (`critic_inputs="observation+truth"`): the value reads the simulator's
ground truth, the policy does not, the truth normalization learns from the batches, and runs
from before the setting load as they were."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import TINY_TRAIN
from tensordict import TensorDict

from writing_rl.errors import ParameterError
from writing_rl.learn.config import make_config, read_run_config
from writing_rl.learn.networks import TRUTH_DIM, TRUTH_KEYS, make_networks, truth_vector
from writing_rl.learn.train import Trainer
from writing_rl.sim.params import SimParams
from writing_rl.task.writing_task import OBS_DIM, TRUTH_LAYOUT


def _batch(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    truth = {k: torch.randn(n, w, generator=g) for k, w in TRUTH_LAYOUT.items()}
    return TensorDict(
        {"observation": torch.randn(n, OBS_DIM, generator=g), "truth": TensorDict(truth, [n])},
        [n],
    )


def test_the_truth_critic_reads_the_truth_and_the_actor_does_not():
    actor, critic, _ = make_networks(32, 2, 0.3, "observation+truth")
    torch.manual_seed(0)
    a, b = _batch(16, 1), _batch(16, 2)
    b["observation"] = a["observation"].clone()  # same observation, other truth
    with torch.no_grad():
        va, vb = critic(a.clone())["state_value"], critic(b.clone())["state_value"]
        la, lb = actor.module[0](a.clone())["loc"], actor.module[0](b.clone())["loc"]
    assert not torch.allclose(va, vb)  # the value depends on the truth
    assert torch.equal(la, lb)  # the policy does not
    assert truth_vector(a).shape == (16, TRUTH_DIM)
    assert set(critic.in_keys) == {"observation", *TRUTH_KEYS}


def test_the_observation_critic_ignores_the_truth():
    _, critic, _ = make_networks(32, 2, 0.3, "observation")
    a, b = _batch(8, 1), _batch(8, 2)
    b["observation"] = a["observation"].clone()
    with torch.no_grad():
        assert torch.equal(critic(a)["state_value"], critic(b)["state_value"])


def test_an_unknown_critic_input_is_refused_in_one_line():
    with pytest.raises(ParameterError, match="critic_inputs = 'truth'.*observation\\+truth"):
        make_config(critic_inputs="truth")


def test_a_run_trains_the_truth_normalization_and_resumes(tmp_path):
    cfg = make_config(total_frames=128, critic_inputs="observation+truth", **TINY_TRAIN)
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "run")
    assert float(trainer.truth_norm.count) == 0
    trainer.train(progress=False)
    assert float(trainer.truth_norm.count) == 128
    # the pen axis is a unit vector near the vertical: its z mean is close to 1
    axis_z = TRUTH_LAYOUT["tip_pos"] + 2
    assert 0.9 < float(trainer.truth_norm.mean[axis_z]) <= 1.0
    saved_mean = trainer.truth_norm.mean.clone()
    trainer.close()
    resumed = Trainer.resume(tmp_path / "run", total_frames=192)
    assert torch.equal(resumed.truth_norm.mean, saved_mean)  # the checkpoint holds it
    resumed.train(progress=False)
    assert float(resumed.truth_norm.count) == 192
    resumed.close()


def test_a_run_from_before_the_setting_keeps_its_observation_critic(tmp_path):
    cfg = make_config(total_frames=64, **TINY_TRAIN)
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "old")
    trainer.close()
    path = tmp_path / "old" / "config.json"
    saved = json.loads(path.read_text())
    del saved["train"]["critic_inputs"]  # as written before the settings existed
    del saved["train"]["track_termination_mm"]
    path.write_text(json.dumps(saved))
    config, _, _ = read_run_config(path)
    assert config.critic_inputs == "observation" and config.track_termination_mm == 0.0


def test_fine_tuning_from_a_run_with_another_critic_keeps_its_actor(tmp_path, capsys):
    old = Trainer.create(
        make_config(total_frames=64, critic_inputs="observation", **TINY_TRAIN),
        SimParams(),
        tmp_path / "old",
    )
    old.train(progress=False)
    old.checkpoint.save(tmp_path / "old" / "policy.torchrl")
    old.close()
    new = Trainer.create(
        make_config(total_frames=64, **TINY_TRAIN),
        SimParams(),
        tmp_path / "new",
        init_from=tmp_path / "old" / "policy.torchrl",
    )
    assert "the critic starts fresh" in capsys.readouterr().err
    for a, b in zip(old.actor.parameters(), new.actor.parameters(), strict=True):
        assert torch.equal(a, b)  # the actor carried over
    new.close()
