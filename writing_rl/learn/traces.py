"""Per-step traces of a writing episode: what evaluation, the writer and the replay record.

`new_trace` starts one, `trace_step` appends a step of a `WritingTask` result; stacked, they are
what `writing_rl.learn.evaluate.metrics` reads (the true tip, the observed tip, the target, the
pen state, the tip force, which environments are running).
"""

from __future__ import annotations

import numpy as np

from writing_rl.task.writing_task import TARGET, observation_slices

OBS = observation_slices()


def new_trace() -> dict[str, list]:
    """An empty per-step trace for `trace_step` (`metrics` reads it, stacked)."""
    return {k: [] for k in ("tip", "estimate", "target", "pen_down", "force", "active")}


def trace_step(rec: dict[str, list], r, now: np.ndarray, active: np.ndarray) -> None:
    """Append one step of a `WritingTask` result `r`: the true tip, the tip the policy observes
    (its pose source's estimate, stroke frame), the target now (`now` [n, 6]), the pen state,
    the tip force and which environments are still running."""
    rec["tip"].append(r.truth["tip_pos"].copy())
    rec["estimate"].append(r.observation[:, OBS["ext_pos"]].copy())
    rec["target"].append(now[:, TARGET["pos"]].copy())
    rec["pen_down"].append(now[:, TARGET["pen_down"]][:, 0] > 0.5)
    rec["force"].append(r.truth["tip_force"][:, 0].copy())
    rec["active"].append(active)
