"""The simulated system: the hand, pen, paper and touch, and nothing of the task.

Typed parameters (`params`), the MjSpec model (`model`), the touch signal model (`tactile`),
the finger servos (`servo`), the compliant wrist (`wrist`), the scripted grasp (`grasp`), the
batched simulator `HandSim` (`simulator`), the domain-randomization table (`randomization`),
the grasped-state pool (`pool`), seeded random streams (`rng`) and scripted finger motion
(`scripted`). Knows no rewards, strokes or policies: it may import `writing_rl.errors` and
third-party packages only (never `kinematics`, `estimation`, or another room).
"""
