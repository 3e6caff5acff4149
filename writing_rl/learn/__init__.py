"""Learning: networks, PPO training and the evaluation of a policy.

Training settings (`config`: `TrainConfig`, presets, `git_revision`), the actor and critic
(`networks`), the PPO trainer (`train`) and evaluation on Table I's shapes, the digits and text
(`evaluate`). May import `writing_rl.sim`, `writing_rl.sense` and `writing_rl.task`; `evaluate`
never imports `train` (both read `config`).
"""
