"""The writing task and its environments: what to write, how well it was written.

Strokes and glyphs (`strokes`), the reward terms of eq. 3 (`reward`), the numpy task
`WritingTask` with the observation layout (`writing_task`), pose sources (`sources`, the
estimator adapter `estimator_source`), and the TorchRL and Gymnasium environments (`env`,
`gym_env`). May import `writing_rl.sim` and `writing_rl.sense` (and through them `kinematics`
and `estimation`), never learning or deployment.
"""
