"""Per-step traces of a writing episode: what evaluation, the writer and the replay record.

`new_trace` starts one, `trace_step` appends a step of a `WritingTask` result; stacked, they are
what `writing_rl.learn.evaluate.metrics` reads (the true tip, the observed tip, the target, the
pen state, the tip force, which environments are running) and, given the task, the grasp's
state (how far it slid on the pen, how far the pen tilted, why an episode ended).
"""

from __future__ import annotations

import numpy as np

from writing_rl.task.writing_task import TARGET, observation_slices

OBS = observation_slices()


def new_trace() -> dict[str, list]:
    """An empty per-step trace for `trace_step` (`metrics` reads it, stacked)."""
    return {k: [] for k in (*STEP_KEYS, *GRASP_KEYS)}


STEP_KEYS = ("tip", "estimate", "target", "pen_down", "force", "active")
GRASP_KEYS = ("slide", "tilt_deg", "end_cause", "cone_use")
"""The grasp's state per step, from the task (`WritingTask.slide`, `.tilt_deg`, `.end_cause`)
and its simulator (`HandSim.pad_cone_use`: how much of its friction cone each pad uses)."""


def trace_step(rec: dict[str, list], r, now: np.ndarray, active: np.ndarray, task=None) -> None:
    """Append one step of a `WritingTask` result `r`: the true tip, the tip the policy observes
    (its pose source's estimate, stroke frame), the target now (`now` [n, 6]), the pen state,
    the tip force and which environments are still running; with the `WritingTask` `task`,
    also the grasp's slide (m) and the pen's tilt (deg) since the start, the end cause and
    each pad's friction-cone use ([n, 3], 1 = sliding on the pen)."""
    rec["tip"].append(r.truth["tip_pos"].copy())
    estimate = r.observation[:, OBS["ext_pos"]].copy()
    if task is not None and not task.config.observe_extrinsic:
        estimate[:] = np.nan  # the policy sees no estimate: there is none to measure
    rec["estimate"].append(estimate)
    rec["target"].append(now[:, TARGET["pos"]].copy())
    rec["pen_down"].append(now[:, TARGET["pen_down"]][:, 0] > 0.5)
    rec["force"].append(r.truth["tip_force"][:, 0].copy())
    rec["active"].append(active)
    if task is not None:
        rec["slide"].append(task.slide.copy())
        rec["tilt_deg"].append(task.tilt_deg.copy())
        rec["end_cause"].append(task.end_cause.copy())
        rec["cone_use"].append(task.sim.pad_cone_use())
