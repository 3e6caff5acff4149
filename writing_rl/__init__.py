"""The simulated hand, pen, paper and touch; the writing environment; PPO; evaluation; export.

Importing the package registers the Gymnasium environment `InHandWriting-v0`
(`writing_rl.gym_env.InHandWritingEnv`); `gymnasium.make("writing_rl:InHandWriting-v0")` works
without importing it first.
"""

import gymnasium as _gym

if "InHandWriting-v0" not in _gym.registry:
    _gym.register(id="InHandWriting-v0", entry_point="writing_rl.gym_env:InHandWritingEnv")
