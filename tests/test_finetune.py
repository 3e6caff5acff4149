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


def _largest_step(before: list[torch.Tensor], module: torch.nn.Module) -> float:
    moved = zip(before, module.parameters(), strict=True)
    return max(float((a - b.detach()).abs().max()) for a, b in moved)


def test_the_critic_learns_at_its_own_rate_and_the_actor_at_lr(tmp_path):
    # Adam's first steps move each weight by about its group's rate (the update is m / sqrt(v),
    # bias-corrected: +-1 per step for a steady gradient sign), so after one batch of
    # `epochs * frames_per_batch / minibatch` = 2 steps no weight moved by more than 2 rates,
    # and the largest move is of the order of one.
    cfg = make_config(total_frames=64, lr=1e-6, critic_lr=1e-3, **TINY_TRAIN)
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "run")
    assert [g["lr"] for g in trainer.optim.param_groups] == [1e-6, 1e-3]
    group_of = {id(p): k for k, g in enumerate(trainer.optim.param_groups) for p in g["params"]}
    assert {group_of[id(p)] for p in trainer.critic.parameters()} == {1}
    assert {group_of[id(p)] for p in trainer.actor.parameters()} == {0}
    actor0, critic0 = _params(trainer.actor), _params(trainer.critic)
    trainer.train(progress=False, max_iterations=1)
    assert 0.3e-3 < _largest_step(critic0, trainer.critic) <= 2.01e-3
    assert 0.0 < _largest_step(actor0, trainer.actor) <= 2.01e-6
    trainer.close()
    same = Trainer.create(make_config(lr=2e-4, **TINY_TRAIN), SimParams(), tmp_path / "same")
    assert [g["lr"] for g in same.optim.param_groups] == [2e-4, 2e-4]  # critic_lr 0: lr
    same.close()


def test_a_run_saved_with_one_optimizer_group_resumes_with_each_weight_its_own_state(tmp_path):
    # Runs from before `critic_lr` saved Adam with one group over the loss's parameters; a
    # resume must give every weight its own moments back, not another weight's.
    cfg = make_config(total_frames=128, **TINY_TRAIN)
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "a")
    params = list(trainer.loss.parameters())
    old = torch.optim.Adam(params, lr=3e-4)
    for k, p in enumerate(params):  # one step with a gradient of its own for each weight
        p.grad = torch.full_like(p, float(k + 1))
    old.step()
    saved = old.state_dict()
    assert len(saved["param_groups"]) == 1
    trainer.components["optim"].load_state_dict(saved)
    for k, p in enumerate(params):
        state = trainer.optim.state[p]
        assert torch.allclose(state["exp_avg"], torch.full_like(p, 0.1 * (k + 1)))
        assert int(state["step"]) == 1
    assert [g["lr"] for g in trainer.optim.param_groups] == [3e-4, 3e-4]
    trainer.train(progress=False, max_iterations=1)  # and it trains on from there
    assert int(trainer.optim.state[params[0]]["step"]) > 1
    trainer.close()
