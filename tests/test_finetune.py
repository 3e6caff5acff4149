"""Fine-tuning an actor-only checkpoint: the critic warms up before the policy moves."""

from __future__ import annotations

import torch
from conftest import TINY_TRAIN

from writing_rl.learn.config import make_config
from writing_rl.learn.train import Trainer
from writing_rl.sim.params import SimParams


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _moved(before: list[torch.Tensor], module: torch.nn.Module) -> bool:
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


def test_during_the_critic_warmup_only_the_critic_learns(tmp_path):
    cfg = make_config(total_frames=192, critic_warmup_frames=128, **TINY_TRAIN)
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "run")
    actor0, critic0 = _params(trainer.actor), _params(trainer.critic)
    trainer.train(progress=False, max_iterations=2)  # 128 frames: the warmup
    assert not _moved(actor0, trainer.actor)
    assert _moved(critic0, trainer.critic)
    trainer.train(progress=False, max_iterations=3)  # the third batch: PPO proper
    assert _moved(actor0, trainer.actor)
    trainer.close()
