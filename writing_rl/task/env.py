"""The batched writing environment for TorchRL: `WritingEnv(EnvBase)`, batch_size [N].

One in-process `mujoco.batch` batch steps all N hands
(`writing_rl.task.writing_task.WritingTask` has the logic; this class maps it onto TorchRL's
tensordicts and specs). Keys, all [N, ...]:

- `observation` [N, 49] float32: the policy's input, laid out by `OBSERVATION_LAYOUT`
  (touch, the pose source's pen axis / x_ext / f_ext, joints, target, previous action).
- `action` [N, 6] in [-1, 1]: flexion joint displacements (x `task.action_scale` rad).
- `reward` [N, 1]; `done`, `terminated`, `truncated` [N, 1] bool.
- `reward_terms` / `r_pos` ... `r_ext` [N, 1]: the weighted terms; they sum to `reward`.
- `truth` / `tip_pos`, `pen_axis`, `tip_force`, `pad_force`, `track_err`: simulator ground
  truth for evaluation and logging (stroke frame, m, N); never part of `observation`.
- `unstable` [N, 1] bool: MuJoCo's warning counters rose in this step (then also truncated).
- `stroke_id` [N, 1] int64: which of `task.strokes` the episode writes.
- `chain` [N, 1] int64: glyphs written in this grasp before the episode's one
  (`TaskConfig.chain_glyphs`; 0: a fresh grasp).

Partial resets follow TorchRL's `_reset` mask: only the masked environments restart; the
others are not advanced. Seeding: environment i of a batch seeded s behaves exactly as a
single environment seeded s + i.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from writing_rl.sim.params import SimParams
from writing_rl.task.reward import TERMS
from writing_rl.task.sources import PoseSource
from writing_rl.task.writing_task import (
    NUM_ACTIONS,
    OBS_DIM,
    TRUTH_LAYOUT,
    StepResult,
    TaskConfig,
    WritingTask,
)


class WritingEnv(EnvBase):
    """N in-hand writing environments in one MuJoCo batch (CPU, float32 tensors)."""

    batch_locked = True

    def __init__(
        self,
        num_envs: int = 12,
        params: SimParams | None = None,
        config: TaskConfig | None = None,
        *,
        seed: int = 0,
        source: PoseSource | None = None,
        nthread: int = 1,
    ):
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.task = WritingTask(params, config, num_envs, seed=seed, source=source, nthread=nthread)
        self.num_envs = num_envs
        self._make_specs()

    # --- specs -----------------------------------------------------------------------------

    def _make_specs(self) -> None:
        n = self.num_envs
        flag = lambda: Categorical(2, shape=(n, 1), dtype=torch.bool)  # noqa: E731
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, OBS_DIM), dtype=torch.float32),
            truth=Composite(
                {k: Unbounded(shape=(n, w), dtype=torch.float32) for k, w in TRUTH_LAYOUT.items()},
                shape=(n,),
            ),
            reward_terms=Composite(
                {k: Unbounded(shape=(n, 1), dtype=torch.float32) for k in TERMS}, shape=(n,)
            ),
            unstable=flag(),
            stroke_id=Unbounded(shape=(n, 1), dtype=torch.int64),
            chain=Unbounded(shape=(n, 1), dtype=torch.int64),
            shape=(n,),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, NUM_ACTIONS), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,))

    # --- TorchRL hooks ---------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.task.seed(int(seed))

    def _to_td(self, r: StepResult, with_reward: bool) -> TensorDict:
        n = self.num_envs
        col = lambda a: torch.from_numpy(np.ascontiguousarray(a)).reshape(n, 1)  # noqa: E731
        data = {
            "observation": torch.from_numpy(r.observation),
            "truth": TensorDict({k: torch.from_numpy(v) for k, v in r.truth.items()}, [n]),
            "reward_terms": TensorDict({k: col(v) for k, v in r.terms.items()}, [n]),
            "unstable": col(r.unstable),
            "stroke_id": col(self.task.stroke.copy()),
            "chain": col(self.task.chain.copy()),
            "terminated": col(r.terminated),
            "truncated": col(r.truncated),
            "done": col(r.terminated | r.truncated),
        }
        if with_reward:
            data["reward"] = col(r.reward)
        return TensorDict(data, batch_size=[n])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy()
        return self._to_td(self.task.reset(mask), with_reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        return self._to_td(self.task.step(action), with_reward=True)

    # --- conveniences ----------------------------------------------------------------------

    @property
    def unstable_count(self) -> int:
        """Steps (over all environments) in which the simulation went unstable."""
        return self.task.unstable_count
