"""`inhand average`: the mean of fine-tunes' actor weights, written as a shipped policy."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torchrl.checkpoint import Checkpoint

from writing_rl.errors import InhandError
from writing_rl.learn.average import average_actors, mixing_weights, save_average
from writing_rl.learn.evaluate import SHIPPED, load_policy, run_config_path
from writing_rl.learn.networks import make_networks
from writing_rl.task.writing_task import OBS_DIM

SHIPPED_CONFIG = json.loads(run_config_path(SHIPPED).read_text())


def _policy(folder: Path, seed: int, config: dict | None = None) -> Path:
    """A policy folder like the shipped one: an actor of the shipped network shape with its
    own random weights and observation statistics, and the shipped run's config.json."""
    config = config or SHIPPED_CONFIG
    train = config["train"]
    torch.manual_seed(seed)
    actor, _, norm = make_networks(train["hidden"], train["layers"], train["init_scale"])
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
        norm.update(torch.randn(64 * (1 + seed), OBS_DIM) * (1 + seed) + seed)
    folder.mkdir(parents=True)
    Checkpoint(format="archive", actor=actor).save(folder / "policy.torchrl")
    (folder / "config.json").write_text(json.dumps(config))
    return folder / "policy.torchrl"


def test_the_average_is_the_mean_of_every_weight_and_statistic(tmp_path):
    paths = [_policy(tmp_path / f"p{i}", seed=i) for i in range(3)]
    states = [load_policy(p)[0].state_dict() for p in paths]
    out = save_average(paths, tmp_path / "avg", history="three random policies")
    averaged = load_policy(out)[0].state_dict()
    assert set(averaged) == set(states[0])
    norm_keys = [k for k in averaged if k.endswith(("mean", "var", "count"))]
    assert norm_keys, "the observation normalization is part of the actor"
    for k, v in averaged.items():
        by_hand = sum(s[k].double() for s in states) / 3  # each source alike
        assert torch.allclose(v.double(), by_hand, rtol=1e-6, atol=1e-7), k
        assert not torch.equal(v, states[0][k]), f"{k} was copied, not averaged"
    saved = json.loads((tmp_path / "avg" / "config.json").read_text())
    assert saved["shipped_from"]["checkpoint"] == [str(p) for p in paths]
    assert saved["shipped_from"]["history"] == "three random policies"
    assert saved["train"] == SHIPPED_CONFIG["train"]


def test_averaging_copies_of_one_policy_gives_its_actions(tmp_path):
    a = _policy(tmp_path / "a", seed=5)
    b = tmp_path / "b" / "policy.torchrl"
    b.parent.mkdir()
    b.write_bytes(a.read_bytes())
    (b.parent / "config.json").write_text((a.parent / "config.json").read_text())
    actor, _, _ = average_actors([a, b])
    original = load_policy(a)[0]
    obs = torch.randn(16, OBS_DIM)
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        got = actor(TensorDict({"observation": obs.clone()}, [16]))["action"]
        want = original(TensorDict({"observation": obs.clone()}, [16]))["action"]
    assert torch.allclose(got, want, atol=1e-6)


def test_policies_of_different_tasks_or_too_few_are_refused(tmp_path):
    a = _policy(tmp_path / "a", seed=1)
    other = json.loads(json.dumps(SHIPPED_CONFIG))
    other["train"]["pose_source"] = "privileged"
    b = _policy(tmp_path / "b", seed=2, config=other)
    with pytest.raises(InhandError, match="pose_source"):
        average_actors([a, b])
    with pytest.raises(InhandError, match="at least two"):
        average_actors([a])
    with pytest.raises(InhandError, match="twice"):
        average_actors([a, a])


def test_the_command_writes_a_policy_that_loads(tmp_path, capsys):
    from writing_rl.apps.cli import main

    paths = [str(_policy(tmp_path / f"p{i}", seed=i)) for i in range(2)]
    assert main(["average", *paths, "--out", str(tmp_path / "avg")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["averaged"] == paths
    load_policy(printed["policy"])
    assert main(["average", paths[0], "--out", str(tmp_path / "one")]) == 2
    assert "at least two" in capsys.readouterr().err


def test_weights_mix_the_sources_in_their_proportions(tmp_path):
    paths = [_policy(tmp_path / f"p{i}", seed=i) for i in range(2)]
    states = [load_policy(p)[0].state_dict() for p in paths]
    out = save_average(paths, tmp_path / "avg", weights=[3, 1])
    mixed = load_policy(out)[0].state_dict()
    for k, v in mixed.items():
        if torch.is_floating_point(v):
            by_hand = 0.75 * states[0][k].double() + 0.25 * states[1][k].double()
            assert torch.allclose(v.double(), by_hand, rtol=1e-6, atol=1e-7), k
    saved = json.loads((tmp_path / "avg" / "config.json").read_text())
    assert saved["shipped_from"]["weights"] == [0.75, 0.25]
    # a weight of 0 leaves the other source as it was
    only_first = average_actors(paths, weights=[1, 0])[0].state_dict()
    for k, v in only_first.items():
        if torch.is_floating_point(v):
            assert torch.allclose(v.double(), states[0][k].double(), atol=1e-7), k
    assert mixing_weights(None, 4) == [0.25] * 4


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        ([1], "1 weights for 2"),
        ([1, -1], "non-negative"),
        ([0, 0], "sum to 0"),
        ([1, float("nan")], "finite"),
    ],
)
def test_bad_weights_are_refused_by_name(tmp_path, weights, message):
    paths = [_policy(tmp_path / f"p{i}", seed=i) for i in range(2)]
    with pytest.raises(InhandError, match=message):
        average_actors(paths, weights=weights)


def test_the_command_takes_weights(tmp_path, capsys):
    from writing_rl.apps.cli import main

    paths = [str(_policy(tmp_path / f"p{i}", seed=i)) for i in range(2)]
    assert main(["average", *paths, "--out", str(tmp_path / "avg"), "--weights", "1", "3"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["weights"] == [0.25, 0.75]
    assert main(["average", *paths, "--out", str(tmp_path / "bad"), "--weights", "1"]) == 2
    assert "give one each" in capsys.readouterr().err
