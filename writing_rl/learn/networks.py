"""The policy and value networks (Sec. IV-B.1) and the observation normalizer they share.

Separate MLPs, two hidden layers of 256 units with ReLU. The actor outputs the location and
scale of a TanhNormal over the six actions in [-1, 1] (`ProbabilisticActor`); its mean action
is the deterministic policy. `RunningNorm` standardizes the observation with running
statistics that the training loop updates from each collected batch (never inside forward), so
the normalization is part of the saved policy and of any export.

The critic sees either the observation (the paper's setup) or, asymmetric actor-critic
(`critic_inputs="observation+truth"`), the observation and the simulator's ground truth of the
same step (`TRUTH_LAYOUT`: true tip, pen axis, forces, tracking error; `TruthCritic`). The
critic only trains the actor; the policy and every export still see touch alone.
"""

from __future__ import annotations

from typing import Literal, get_args

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator

from writing_rl.errors import ParameterError
from writing_rl.task.writing_task import NUM_ACTIONS, OBS_DIM, TRUTH_LAYOUT

CriticInputs = Literal["observation", "observation+truth"]
"""What the value network sees (`TrainConfig.critic_inputs`)."""
CRITIC_INPUTS: tuple[str, ...] = get_args(CriticInputs)
TRUTH_KEYS = tuple(("truth", k) for k in TRUTH_LAYOUT)
"""The environment's ground-truth keys a `TruthCritic` reads, in `TRUTH_LAYOUT` order."""
TRUTH_DIM = sum(TRUTH_LAYOUT.values())


class RunningNorm(nn.Module):
    """(x - mean) / sqrt(var + eps), clipped to +-`clip`; statistics as buffers [D]."""

    def __init__(self, dim: int, eps: float = 1e-6, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.eps, self.clip = eps, clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge a batch [..., D] into the running statistics (parallel Welford)."""
        x = x.reshape(-1, x.shape[-1]).to(torch.float64)
        n = x.shape[0]
        if n == 0:
            return
        mean, var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean.double()
        new_mean = self.mean.double() + delta * n / total
        m2 = self.var.double() * self.count + var * n + delta**2 * self.count * n / total
        self.mean.copy_(new_mean.float())
        self.var.copy_((m2 / total).float())
        self.count.fill_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean) / torch.sqrt(self.var + self.eps)
        return z.clamp(-self.clip, self.clip)


class TruthCritic(nn.Module):
    """V(observation, truth): the shared observation normalization, its own `truth_norm` over
    the ground truth [.., TRUTH_DIM] (updated by the trainer like the observation's), an MLP."""

    def __init__(self, norm: RunningNorm, cells: list[int]):
        super().__init__()
        self.norm = norm
        self.truth_norm = RunningNorm(TRUTH_DIM)
        self.mlp = MLP(
            in_features=OBS_DIM + TRUTH_DIM,
            out_features=1,
            num_cells=cells,
            activation_class=nn.ReLU,
        )

    def forward(self, observation: torch.Tensor, *truth: torch.Tensor) -> torch.Tensor:
        t = self.truth_norm(torch.cat(truth, dim=-1))
        return self.mlp(torch.cat([self.norm(observation), t], dim=-1))


def truth_vector(td) -> torch.Tensor:
    """The ground truth of a tensordict's steps [..., TRUTH_DIM] in `TRUTH_KEYS` order."""
    return torch.cat([td.get(k) for k in TRUTH_KEYS], dim=-1)


def make_networks(
    hidden: int = 256,
    layers: int = 2,
    init_scale: float = 0.3,
    critic_inputs: str = "observation",
):
    """(actor, critic, norm): a ProbabilisticActor (TanhNormal in [-1, 1]; its head starts
    near zero, so the first policy holds the grasp (mean action ~0) and explores with a scale
    near `init_scale` instead of shaking the pen out of the hand), a ValueOperator on
    `critic_inputs` (`CRITIC_INPUTS`), and the RunningNorm both start with."""
    if critic_inputs not in CRITIC_INPUTS:
        raise ParameterError(f"critic_inputs = {critic_inputs!r}: expected one of {CRITIC_INPUTS}")
    norm = RunningNorm(OBS_DIM)
    cells = [hidden] * layers
    actor_net = nn.Sequential(
        norm,
        MLP(
            in_features=OBS_DIM,
            out_features=2 * NUM_ACTIONS,
            num_cells=cells,
            activation_class=nn.ReLU,
        ),
        NormalParamExtractor(scale_mapping=f"biased_softplus_{init_scale}"),
    )
    head = actor_net[1][-1]  # the policy head starts near zero: mean action ~0, scale ~init
    with torch.no_grad():
        head.weight.mul_(0.01)
        head.bias.zero_()
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )
    if critic_inputs == "observation+truth":
        critic = ValueOperator(TruthCritic(norm, cells), in_keys=["observation", *TRUTH_KEYS])
    else:
        critic_net = nn.Sequential(
            norm,
            MLP(in_features=OBS_DIM, out_features=1, num_cells=cells, activation_class=nn.ReLU),
        )
        critic = ValueOperator(critic_net, in_keys=["observation"])
    return actor, critic, norm


def mean_action(actor: ProbabilisticActor, observation: torch.Tensor) -> torch.Tensor:
    """The deterministic action [B, 6] for observations [B, 49]: tanh of the location."""
    net = actor.module[0].module  # the TensorDictModule's Sequential
    loc, _ = net(observation)
    return torch.tanh(loc)
