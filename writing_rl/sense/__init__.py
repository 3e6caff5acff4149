"""Sensing: what the hand knows of the pen from touch and proprioception alone.

`kinematics` (the fused fingertip and taxel FK from the simulator's MJCF) and `estimator` (the
tactile estimator on raw inputs). Serves every pose source and the deployed controller, so it
needs no simulator: it may import `kinematics`, `estimation` and `writing_rl.sim`'s model,
parameters and touch reductions, never `HandSim`, the task, learning or deployment.
"""
