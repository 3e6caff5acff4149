"""The writing reward (eq. 3, and two terms beyond it): eight named terms, each unscaled,
weighted from config.

    r = w_pos r_pos + w_height r_height + w_time r_time + w_smooth r_smooth
        + w_con r_con + w_ext r_ext + w_grip r_grip + w_slide r_slide

Every term is computed from the state after the step, from simulator ground truth (the reward
is privileged; only the policy's observation must come from touch). Unscaled ranges:

- r_pos    = exp(-|x_tip - x_tg| / sigma_pos), (0, 1]: the pen tip near the target (paper plane).
- r_height = exp(-|z_tip - z_tg| / sigma_height), (0, 1]: on the paper while writing (z_tg = 0),
  at the lift height between paths.
- r_time   = 1 per step survived (task persistence; termination forfeits the rest).
- r_smooth = -mean_j (a_j - a_prev_j)^2, [-4, 0]: abrupt action changes cost.
- r_con    = mean_f exp(-|f_pad,f - f_grasp| / sigma_con), (0, 1]: each fingertip keeps its
  grasp force.
- r_ext    = -min(((f_tip - f_tg) / sigma_ext)^2, 1), [-1, 0]: the tip force stays at the
  wrist's set point while writing (f_tg = wrist.f_desired) and at 0 while lifted.
- r_grip   = -mean_f min(u_f, 1)^2, [-1, 0]: each pad's use of its friction cone
  (`HandSim.pad_cone_use`, 1 = sliding on the pen) stays low, so the fingers carry the pen
  rather than push against each other along it (not in the paper; off by default, w_grip 0).
  The shipped writer keeps some pad on its cone in 99% of its steps (issue 20's "slid" ends:
  2-5 N of opposing shear per pad, summing to the pen's < 1 N of load), while the grasp held
  still uses 9% of it.
- r_slide  = -min((s / s_drop)^2, 1), [-1, 0]: how far the grasp has slid on the pen since the
  grasp began (s, m, as the "slid" termination measures it) against that termination's
  `drop_distance` s_drop (not in the paper; off by default, w_slide 0). A line's glyphs share
  one grasp (`TaskConfig.chain_glyphs`), and its slide adds up glyph by glyph until the pen
  drops: 1.5-2 mm a glyph along the pen in "i can write" (README, "The shipped policy").

The weighted terms are float32 and the reward is their sum in this order, so a log of the terms
adds up to the reward exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from writing_rl.errors import ParameterError

TERMS = ("r_pos", "r_height", "r_time", "r_smooth", "r_con", "r_ext", "r_grip", "r_slide")


@dataclass(frozen=True, kw_only=True)
class RewardConfig:
    """Weights (by term name) and the scales (physical units) inside the terms."""

    r_pos: float = 1.0
    r_height: float = 0.3
    r_time: float = 0.1
    r_smooth: float = 0.05
    r_con: float = 0.2
    r_ext: float = 0.2
    r_grip: float = 0.0
    r_slide: float = 0.0
    sigma_pos: float = 0.005  # m
    sigma_height: float = 0.001  # m
    sigma_con: float = 0.5  # N
    sigma_ext: float = 0.25  # N

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            positive = f.name.startswith("sigma")
            if not math.isfinite(v) or v < 0 or (positive and v == 0):
                need = "> 0" if positive else ">= 0"
                raise ParameterError(f"reward.{f.name} = {v!r} must be finite and {need}")

    def weights(self) -> dict[str, float]:
        return {t: getattr(self, t) for t in TERMS}


def reward_terms(
    config: RewardConfig,
    *,
    tip_err_xy: np.ndarray,
    tip_height_err: np.ndarray,
    action: np.ndarray,
    prev_action: np.ndarray,
    pad_force: np.ndarray,
    grasp_force: float,
    tip_force_err: np.ndarray,
    pad_cone_use: np.ndarray | None = None,
    slide_share: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The eight unscaled terms, [N] float64 each.

    Args:
        tip_err_xy: [N, 2] tip minus target in the paper plane (m).
        tip_height_err: [N] tip height minus target height (m).
        action, prev_action: [N, A] normalized actions in [-1, 1].
        pad_force: [N, 3] fingertip normal forces (N).
        grasp_force: the grasp's force per fingertip (N).
        tip_force_err: [N] tip force minus its target (N).
        pad_cone_use: [N, 3] each pad's use of its friction cone (None: 0, r_grip 0).
        slide_share: [N] the grasp's slide on the pen over the termination's drop distance
            (None: 0, r_slide 0).
    """
    c = config
    n = len(tip_height_err)
    return {
        "r_pos": np.exp(-np.linalg.norm(tip_err_xy, axis=1) / c.sigma_pos),
        "r_height": np.exp(-np.abs(tip_height_err) / c.sigma_height),
        "r_time": np.ones(n),
        "r_smooth": -np.mean((action - prev_action) ** 2, axis=1),
        "r_con": np.mean(np.exp(-np.abs(pad_force - grasp_force) / c.sigma_con), axis=1),
        "r_ext": -np.minimum((tip_force_err / c.sigma_ext) ** 2, 1.0),
        "r_grip": (
            np.zeros(n)
            if pad_cone_use is None
            else -np.mean(np.minimum(pad_cone_use, 1.0) ** 2, axis=1)
        ),
        "r_slide": np.zeros(n) if slide_share is None else -np.minimum(slide_share**2, 1.0),
    }


def weigh(config: RewardConfig, terms: dict[str, np.ndarray]) -> tuple[dict, np.ndarray]:
    """Weighted float32 terms and their sum (the reward), [N] each; summed in `TERMS` order."""
    weighted = {t: (config.weights()[t] * terms[t]).astype(np.float32) for t in TERMS}
    total = np.zeros_like(weighted[TERMS[0]])
    for t in TERMS:
        total = total + weighted[t]
    return weighted, total
