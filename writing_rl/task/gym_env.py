"""One writing environment for Gymnasium: `gymnasium.make("InHandWriting-v0")`.

The same task as the batched TorchRL environment
(`writing_rl.task.writing_task.WritingTask` with N = 1):
Box observation [49] float32 laid out by `OBSERVATION_LAYOUT`, Box action [6] in [-1, 1].
`info` carries the ground truth (`truth/<key>`), the weighted reward terms (`reward_terms/<name>`),
`unstable` and the stroke's name; none of it is in the observation.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from writing_rl.sim.params import SimParams
from writing_rl.task.sources import PoseSource
from writing_rl.task.writing_task import NUM_ACTIONS, OBS_DIM, StepResult, TaskConfig, WritingTask


class InHandWritingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        params: SimParams | None = None,
        config: TaskConfig | None = None,
        source: PoseSource | None = None,
        seed: int = 0,
    ):
        self.task = WritingTask(params, config, 1, seed=seed, source=source)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (NUM_ACTIONS,), np.float32)

    def _info(self, r: StepResult) -> dict[str, Any]:
        info: dict[str, Any] = {f"truth/{k}": v[0] for k, v in r.truth.items()}
        info.update({f"reward_terms/{k}": float(v[0]) for k, v in r.terms.items()})
        info["unstable"] = bool(r.unstable[0])
        info["stroke"] = self.task.stroke_names[self.task.stroke[0]]
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.task.seed(seed)
        r = self.task.reset()
        return r.observation[0], self._info(r)

    def step(self, action):
        r = self.task.step(np.asarray(action, dtype=np.float64)[None])
        return (
            r.observation[0],
            float(r.reward[0]),
            bool(r.terminated[0]),
            bool(r.truncated[0]),
            self._info(r),
        )
