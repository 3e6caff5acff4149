"""`inhand average`: one policy from the mean of the weights of several fine-tunes of one parent.

Fine-tunes that start from the same checkpoint tend to stay in one basin of the loss, where the
mean of their weights is itself a good policy and often better than each ("model soups",
Wortsman et al., ICML 2022). `average_actors` averages every floating-point parameter and
buffer of the actors (the observation normalization's running mean, variance and count
included), with equal weights or with the `weights` given (normalized to sum to 1: weights
3 and 1 are 3/4 of the first and 1/4 of the second); `save_average` writes the result as a
shipped policy is written (`writing_rl.learn.evaluate.write_policy`, as `save_actor` does: the
actor alone, weights only, the first checkpoint's run `config.json` beside it with
`shipped_from` naming every source and its weight).

The checkpoints must be the same network (the same hidden sizes and layers) reading the same
observation with the same action interface: the run configurations' task and network fields
must agree, or the mean of their weights is not a policy of either task. Training fields
(learning rate, strokes, budget, seed) may differ: that is what the fine-tunes are for.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from writing_rl.errors import InhandError

AGREEING_FIELDS = ("hidden", "layers", "action_mode", "pose_source", "wrist", "observe_extrinsic")
"""`TrainConfig` fields every averaged checkpoint's run must share: the network's shape, what
the observation holds and what an action means."""

AGREEING_TASK_FIELDS = ("action_scale", "delta_scale", "max_offset")
"""... and of the task they make (`TrainConfig.task()`): the action's scale and clip."""


def _agree(configs: list, paths: list[Path]) -> None:
    tasks = [c.task() for c in configs]
    for name, objs in [(n, configs) for n in AGREEING_FIELDS] + [
        (n, tasks) for n in AGREEING_TASK_FIELDS
    ]:
        values = [getattr(o, name) for o in objs]
        if any(v != values[0] for v in values[1:]):
            listed = ", ".join(f"{p}: {v!r}" for p, v in zip(paths, values, strict=True))
            raise InhandError(
                f"the checkpoints' runs differ in {name} ({listed}): the mean of their weights "
                "is not a policy of either; average fine-tunes of one network and task only"
            )


def mixing_weights(weights, count: int) -> list[float]:
    """`weights` (one per checkpoint, finite, >= 0, not all 0) normalized to sum to 1; None:
    `count` equal ones."""
    if weights is None:
        return [1.0 / count] * count
    w = [float(x) for x in weights]
    if len(w) != count:
        raise InhandError(f"average: {len(w)} weights for {count} checkpoints: give one each")
    bad = [x for x in w if not math.isfinite(x) or x < 0]
    if bad:
        raise InhandError(f"average: weights must be finite and non-negative (got {bad})")
    if sum(w) <= 0:
        raise InhandError("average: the weights sum to 0: give at least one positive weight")
    return [x / sum(w) for x in w]


def average_actors(checkpoints: list[str | Path], weights=None):
    """The actor whose every floating-point parameter and buffer is the mean over the
    `checkpoints`' actors (loaded by `load_policy`: nothing is unpickled), weighted by
    `weights` (`mixing_weights`; None: equal), with the first checkpoint's run configuration
    and simulator parameters: (actor, config, params)."""
    from writing_rl.learn.evaluate import load_policy

    paths = [Path(c) for c in checkpoints]
    if len(paths) < 2:
        raise InhandError(f"average: give at least two checkpoints (got {len(paths)})")
    if len(set(p.resolve() for p in paths)) < len(paths):
        raise InhandError(
            "average: a checkpoint is given twice (it would weigh double; --weights weighs one)"
        )
    w = mixing_weights(weights, len(paths))
    loaded = [load_policy(p) for p in paths]
    _agree([cfg for _, cfg, _ in loaded], paths)
    states = [actor.state_dict() for actor, _, _ in loaded]
    keys = list(states[0])
    for p, s in zip(paths[1:], states[1:], strict=True):
        if list(s) != keys or any(s[k].shape != states[0][k].shape for k in keys):
            raise InhandError(f"average: {p}'s actor is not the same network as {paths[0]}'s")
    mean = {}
    for k in keys:
        v = states[0][k]
        if torch.is_floating_point(v):
            total = sum(wi * s[k].double() for wi, s in zip(w, states, strict=True))
            mean[k] = total.to(v.dtype)
        else:
            mean[k] = v
    actor, config, params = loaded[0]
    actor.load_state_dict(mean)
    return actor, config, params


def save_average(
    checkpoints: list[str | Path], folder: str | Path, history: str = "", weights=None
) -> Path:
    """`average_actors(checkpoints, weights)` written to `folder/policy.torchrl` (actor only,
    weights only) with the first checkpoint's run `config.json` beside it, its `shipped_from`
    naming the sources, their normalized weights and `history`; `load_policy(folder /
    "policy.torchrl")` reads it back."""
    from writing_rl.learn.evaluate import write_policy

    w = mixing_weights(weights, len(checkpoints))
    actor, _, _ = average_actors(checkpoints, w)
    shipped_from = {
        "checkpoint": [str(c) for c in checkpoints],
        "average": "the mean of the checkpoints' actor weights (inhand average)",
        "weights": w,
        "history": history,
    }
    return write_policy(actor, checkpoints[0], folder, shipped_from)
