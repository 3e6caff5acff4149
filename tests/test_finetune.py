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


def test_the_anchor_kl_is_the_normals_kl_and_zero_for_the_same_policy():
    from torch.distributions import Normal, kl_divergence

    from writing_rl.learn.networks import make_networks
    from writing_rl.learn.train import anchor_kl
    from writing_rl.task.writing_task import OBS_DIM

    torch.manual_seed(3)
    a, _, _ = make_networks(hidden=16)
    b, _, _ = make_networks(hidden=16)
    with torch.no_grad():
        for p in b.parameters():  # heads of scale 1: far enough apart to differ
            p.add_(0.3 * torch.randn_like(p))
    obs = torch.randn(50, OBS_DIM)
    loc_a, scale_a = a.module[0].module(obs)
    loc_b, scale_b = b.module[0].module(obs)
    oracle = kl_divergence(Normal(loc_a, scale_a), Normal(loc_b, scale_b)).sum(-1).mean()
    got = anchor_kl(a, b, obs)
    assert float(got.detach()) > 0.01
    assert torch.allclose(got, oracle, rtol=1e-5)
    assert float(anchor_kl(a, a, obs).detach()) == 0.0
    got.backward()  # the gradient reaches the actor, never the anchor
    assert all(p.grad is None for p in a.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in b.parameters())


def _donor(tmp_path):
    donor = Trainer.create(make_config(total_frames=64, **TINY_TRAIN), SimParams(), tmp_path / "d")
    donor.train(progress=False, max_iterations=1)
    path = tmp_path / "donor.torchrl"
    donor.checkpoint.save(path)
    donor.close()
    return path


def test_the_kl_anchor_holds_a_fine_tune_near_the_policy_it_started_from(tmp_path):
    from writing_rl.learn.train import anchor_kl

    donor = _donor(tmp_path)
    drift = {}
    for weight in (0.0, 100.0):
        cfg = make_config(total_frames=256, lr=1e-3, anchor_kl=weight, **TINY_TRAIN)
        tuned = Trainer.create(cfg, SimParams(), tmp_path / f"a{weight}", init_from=donor)
        assert (tuned.anchor is None) == (weight == 0)
        stats = tuned.train(progress=False)
        start = Trainer.create(make_config(**TINY_TRAIN), SimParams(), tmp_path / f"s{weight}",
                               init_from=donor)  # fmt: skip
        obs = tuned.buffer.sample()["observation"]
        drift[weight] = float(anchor_kl(start.actor, tuned.actor, obs))
        if weight:
            assert stats["train/anchor_kl"] >= 0
        tuned.close()
        start.close()
    # the same batches' PPO steps (Adam: each step about lr per weight) with and without it
    assert drift[100.0] < 0.5 * drift[0.0], drift


def test_the_kl_anchor_needs_its_policy_and_a_resume_reloads_it(tmp_path):
    import json

    import pytest

    from writing_rl.errors import InhandError

    cfg = make_config(total_frames=128, anchor_kl=1.0, **TINY_TRAIN)
    with pytest.raises(InhandError, match="--init-from"):
        Trainer.create(cfg, SimParams(), tmp_path / "none")
    assert not (tmp_path / "none").exists()
    donor = _donor(tmp_path)
    tuned = Trainer.create(cfg, SimParams(), tmp_path / "run", init_from=donor)
    tuned.train(progress=False, max_iterations=1)
    tuned.save()
    tuned.close()
    resumed = Trainer.resume(tmp_path / "run")
    reference = Trainer.create(make_config(**TINY_TRAIN), SimParams(), tmp_path / "ref",
                               init_from=donor)  # fmt: skip
    for a, b in zip(resumed.anchor.state_dict().values(), reference.actor.state_dict().values(),
                    strict=True):  # fmt: skip
        assert torch.equal(a, b)  # the donor's actor, not the resumed one
    resumed.close()
    reference.close()
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    del saved["init_from"]
    (tmp_path / "run" / "config.json").write_text(json.dumps(saved))
    with pytest.raises(InhandError, match="no init_from"):
        Trainer.resume(tmp_path / "run")
