"""The simulated hand and the writing task, learning and deployment, in rooms with one job each.

Rooms (each `__init__.py` says what lives there and what it may import); imports point one way,
sim <- sense <- task <- learn <- deploy, with `apps` (the CLI, benchmarks, demos) seeing all:

- `writing_rl.sim`: the simulated hand, pen, paper, touch, servos and wrist, the batched
  simulator, the randomization table and the grasped-state pool;
- `writing_rl.sense`: fingertip kinematics and the tactile estimator on raw inputs;
- `writing_rl.task`: strokes, reward, the numpy task, pose sources, TorchRL and Gymnasium envs;
- `writing_rl.learn`: training settings, networks, PPO training, evaluation;
- `writing_rl.deploy`: export and the real-time controller;
- `writing_rl.apps`: the `inhand` command line, benchmarks and demos.

`writing_rl.errors` (the project's error types) sits at the root. Importing the package
registers the Gymnasium environment `InHandWriting-v0` (`writing_rl.task.gym_env`);
`gymnasium.make("writing_rl:InHandWriting-v0")` works without importing it first.
"""

import gymnasium as _gym

if "InHandWriting-v0" not in _gym.registry:
    _gym.register(id="InHandWriting-v0", entry_point="writing_rl.task.gym_env:InHandWritingEnv")
