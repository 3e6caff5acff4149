"""`inhand grasp-probe`: how far the pen tip follows the fingers, direction by direction.

The policy moves the pen with the six flexion joints alone (the spread joints hold the grasp).
This probe measures the simulated hand's authority over the tip without any policy: from the
settled grasp with the pen on the paper (a `WritingTask` reset, nominal simulator), the flexion
commands ramp over `ramp_steps` policy steps to the offsets that move every pad by `amplitude`
(m), then hold for `hold_steps`; the tip's displacement (stroke frame, mm), the pen's tilt, the
pad forces and whether the episode's drop tests fired are recorded. Two families of moves:

- `translate +x` ... `translate -y`: the grasp point moved sideways (each pad radially by
  d . u_i at constant height, `writing_rl.sim.scripted.flexion_offsets`);
- `tilt ...`: pads moved vertically (the pen rotated about the others' contacts).

A hand that writes any glyph needs the tip to follow in every direction; the JSON says where
it does not.
"""

from __future__ import annotations

import math

import numpy as np

from writing_rl.sim.params import SimParams
from writing_rl.sim.scripted import closing_directions, pad_jacobian
from writing_rl.task.writing_task import TaskConfig, WritingTask

MOVES = {  # name -> ("x" | "y", sign) for a translation, ("z", per-finger shares [3]) a tilt
    "translate +x": ("x", +1.0),
    "translate -x": ("x", -1.0),
    "translate +y": ("y", +1.0),
    "translate -y": ("y", -1.0),
    "tilt f1 down, f2 f3 up": ("z", np.array([-1.0, 0.5, 0.5])),
    "tilt f1 up, f2 f3 down": ("z", np.array([1.0, -0.5, -0.5])),
    "tilt f2 up, f3 down": ("z", np.array([0.0, 1.0, -1.0])),
    "tilt f2 down, f3 up": ("z", np.array([0.0, -1.0, 1.0])),
}


def _pad_inverses(params: SimParams) -> tuple[np.ndarray, np.ndarray]:
    """(d q_mcp, d q_pip) per metre of pad motion, radial and vertical, at the grasp [2] each
    (the finger's planar Jacobian, `writing_rl.sim.scripted.pad_jacobian`)."""
    jac = pad_jacobian(params)
    return np.linalg.solve(jac, [1.0, 0.0]), np.linalg.solve(jac, [0.0, 1.0])


def _offsets(params: SimParams, move, amount: float) -> np.ndarray:
    """Flexion command offsets [6] (rad) of `move` scaled to `amount` m of pad motion."""
    radial_inv, vertical_inv = _pad_inverses(params)
    axis, share = move
    radial, vertical = np.zeros(3), np.zeros(3)
    if axis == "z":
        vertical = share * amount
    else:
        d = np.array([share, 0.0] if axis == "x" else [0.0, share]) * amount
        radial = closing_directions(params) @ d
    return (radial[:, None] * radial_inv + vertical[:, None] * vertical_inv).reshape(6)


def probe_task(params: SimParams) -> WritingTask:
    """One nominal hand (no randomization) whose every reset starts from the same settled grasp."""
    cfg = TaskConfig(strokes=("circle_small",), randomize=0.0, pool_size=1)
    return WritingTask(params, cfg, 1, seed=0)


def probe_move(
    task: WritingTask, move, amplitude: float = 0.003, ramp_steps: int = 20, hold_steps: int = 20
) -> dict:
    """One move of `task`'s hand from its settled grasp (a reset): the tip's displacement at
    the end (mm, stroke frame), the pen's tilt from its start (deg), the pad normal forces (N)
    and whether the pen dropped (the episode's termination tests), with the step it happened
    at."""
    params, cfg = task.params, task.config
    flex = task.sim.index.flexion
    r = task.reset(strokes=np.zeros(1, np.int64))
    tip0, axis0 = r.truth["tip_pos"][0].copy(), r.truth["pen_axis"][0].copy()
    dropped_at = None
    for k in range(ramp_steps + hold_steps):
        amount = amplitude * min(1.0, (k + 1) / ramp_steps)
        want = task.q_grasp[0, flex] + _offsets(params, move, amount)
        a = (want - task.sim.finger_targets()[0, flex]) / cfg.delta_scale
        r = task.step(np.clip(a, -1.0, 1.0)[None])
        if r.terminated[0]:
            dropped_at = k
            break
    cos = float(np.clip(r.truth["pen_axis"][0] @ axis0, -1.0, 1.0))
    return {
        "tip_mm": _rounded((r.truth["tip_pos"][0] - tip0) * 1000),
        "tilt_deg": round(math.degrees(math.acos(cos)), 2),
        "pad_force_N": _rounded(r.truth["pad_force"][0]),
        "dropped": dropped_at is not None,
        "dropped_at_step": dropped_at,
    }


def _rounded(x: np.ndarray) -> list[float]:
    return [round(float(v), 3) for v in x]


def grasp_probe(params: SimParams | None = None, amplitude: float = 0.003) -> dict:
    """Every move of `MOVES` at `amplitude` m of pad motion; per move `probe_move`'s result,
    and `gain_x` / `gain_y`: tip displacement over grasp displacement for the four
    translations (1 is a tip that follows the grasp point)."""
    task = probe_task(params or SimParams())
    results = {name: probe_move(task, move, amplitude) for name, move in MOVES.items()}
    mm = 1000 * amplitude
    gains = {}
    for name, (axis, sign) in MOVES.items():
        if axis != "z":  # along the move: + when the tip follows the grasp point
            gains[name.split()[1]] = sign * results[name]["tip_mm"]["xy".index(axis)] / mm
    return {"amplitude_mm": mm, "moves": results, "translation_gain": gains}


__all__ = ["MOVES", "grasp_probe", "probe_move", "probe_task"]
