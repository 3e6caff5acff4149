"""Watching it learn: the writing itself, in TensorBoard, every few minutes of training.

`TrainingPictures` runs the current policy (mean action, nominal simulator) on two shapes and
the ten digits in one small batch of its own and gives the evaluation picture (targets red,
the pen tip blue, `evaluate.figure_runs`) as an image and the legibility figures as scalars:
`legibility/digits_recognized` (how many of the 10 digits `writing_rl.task.legibility`
recognizes), `legibility/digit_rmse_share_median` (the digits' tracking RMSE over their
height), `legibility/circle_small_rmse_mm`, `legibility/heart_rmse_mm`. The trainer logs them
under the same global step (frames) as everything else.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from writing_rl.learn.evaluate import figure_runs, metrics, run_episodes
from writing_rl.sim.params import SimParams
from writing_rl.task.strokes import DIGITS
from writing_rl.task.writing_task import WritingTask

PICTURE_STROKES = ("circle_small", "heart", *DIGITS)
MAX_STEPS = 3000
"""At most 60 s of writing per picture (the longest picture stroke at the training's pace is
drawn whole below it: a digit at 5 mm/s is about 500 steps)."""


class TrainingPictures:
    """A small writing batch for pictures during training (built once, reset each time)."""

    def __init__(self, params: SimParams, config, strokes: tuple[str, ...] = PICTURE_STROKES):
        cfg = dataclasses.replace(config.task(), strokes=strokes, randomize=0.0, pool_size=1)
        self.task = WritingTask(params, cfg, len(strokes), seed=0)

    def __call__(self, actor) -> tuple[np.ndarray, dict[str, float]]:
        """The picture [H, W, 3] uint8 and the legibility scalars of `actor` now."""
        import matplotlib.pyplot as plt

        run = run_episodes(self.task, actor, max_steps=MAX_STEPS)
        report = {"strokes": metrics(run)}
        digits = [m for name, m in report["strokes"].items() if name in DIGITS]
        scalars = {
            "legibility/digits_recognized": float(sum(m["recognized"] for m in digits)),
            "legibility/digit_rmse_share_median": float(
                np.nanmedian([m["rmse_share"] for m in digits])
            ),
        }
        for name in ("circle_small", "heart"):
            if name in report["strokes"]:
                scalars[f"legibility/{name}_rmse_mm"] = report["strokes"][name]["rmse_mm"]
        fig = figure_runs({"strokes": run}, columns=6, report=report)
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return image, scalars
