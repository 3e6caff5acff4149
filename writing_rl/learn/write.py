"""`inhand write`: text of any length, glyph by glyph, the arm carrying the hand along the line.

A person writes a word by moving the wrist along the line while the fingers form each letter;
the fingers alone reach a few centimetres at best (Sec. V-A). The writer does the same with the
simulated hand: the line is laid out in a Hershey single-line font at the glyph size the user
sets (`strokes.glyph_line`), and each glyph is written by the policy as its own stroke, centred
on the first glyph's start (the grasp's neutral tip position: the middle of the fingers'
reach) moved along the line. Between glyphs the arm carries the hand (`WritingTask.carry`):
the wrist lifts the pen, the fingers hold their commands, the wrist stage moves in x and y by
the distance between the glyphs' centres on the line, and the next glyph begins with the pen
still lifted (its stroke starts with a pen-up move to its first point and lowers the pen).

Inside a glyph the arm helps too (`arm_follow`, default `ARM_FOLLOW`): the wrist stage moves
along the line by that share of the target's offset from the glyph's centre (low-passed,
`ARM_FOLLOW_TAU`), so the fingers cover the rest of the glyph's width. The fingers' sideways
reach is what slides the pads on the pen (README, "Which moves make the pads slip"): with the
arm still, a wide glyph such as "w" dropped the pen by the grasp sliding in most sentences.

Text longer than the arm's reach wraps: the wrist stage travels `STAGE_TRAVEL` (15 cm) each way
from where the grasp began, so the words are laid out in lines of at most `LINE_WIDTH`
(`strokes.glyph_lines`; `inhand write --line-mm`), and after a line's last glyph the arm carries
the hand back to the next line's start, one line pitch down the page. (Before 25 December a
sentence ran on in one line past the stage's end: the stage stopped at its limit and the
fingers, left to reach the rest, slid on the pen: "the quick brown fox" dropped in the w of
"brown", "the hand can hold a pen" in the h of "hold", both about 150 mm along the line.)

Everything runs in one simulated episode with the policy's mean action: one grasp, one pen,
the estimator tracking throughout. The traces are in the page's frame (m): the first glyph's
centre where the pen tip stood at the start, x along the lines, y up the page.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from writing_rl.errors import ParameterError
from writing_rl.learn.traces import STEP_KEYS, new_trace, trace_step
from writing_rl.sim.model import STAGE_TRAVEL
from writing_rl.sim.params import SimParams
from writing_rl.task.legibility import legibility
from writing_rl.task.strokes import GLYPH_SIZE, Glyph, glyph_lines
from writing_rl.task.writing_task import END_CAUSES, TARGET, WritingTask

DEFAULT_SIZE_MM = 1000.0 * GLYPH_SIZE
"""The digits' size (15 mm), the size the glyphs are trained and evaluated at."""
CARRY_SPEED = 0.05  # m/s: the arm's speed along the line between glyphs
_XY = ("tip", "estimate", "target")
LIFT_STEPS = 10  # policy steps for the wrist to lift the pen before the arm moves (0.2 s)
SETTLE_STEPS = 5  # policy steps at rest before the next glyph
ARM_FOLLOW = 0.3
"""Default share of a glyph's target offset along the line that the arm carries (0: the
wrist stage stays at the glyph's centre while the fingers write it, as before 24 December)."""
ARM_FOLLOW_TAU = 0.1  # s: the arm's low-pass on the target offset it follows within a glyph
STAGE_MARGIN = 0.005
"""m the writer keeps from the stage's limits: a glyph's own half-width and the arm's follow
(`ARM_FOLLOW` of it) stay inside the travel."""
LINE_WIDTH = STAGE_TRAVEL - STAGE_MARGIN
"""m: the longest line (first glyph's left edge to the last one's right edge) the arm reaches."""
PAGE_DEPTH = STAGE_TRAVEL - STAGE_MARGIN
"""m: how far down the page the last line's baseline may lie below the first's."""
SLIDE_LIMIT = 0.025
"""m the grasp may slide on the pen before the writer stops the text as dropped (training's
bound, `TaskConfig.drop_distance`, is 10 mm: it ends a stroke to teach the policy not to slide).
Measured on 25 December with the shipped policy, the 10 mm bound stopped "the hand can hold a
pen" in 1 of 4 seeds and the pangram in 2 of 2 while the grasp held: over a line of text the
slide wanders up to 15 mm and back, the pads' grip stays at 10.5-16.6 N (median per glyph, at
least 3 N), and the glyphs past 10 mm are as legible as those before. At the default grasp (60
mm from the tip) 25 mm leaves the pads 23 mm off the tip's cone; "grip lost" and the tilt
bound still end the text where the hand really lets go."""


def text_layout(text: str, size_mm: float = DEFAULT_SIZE_MM, line_mm: float | None = None):
    """`text`'s glyphs on the page (`strokes.glyph_lines`) at cap height `size_mm`, in lines of
    at most `line_mm` (mm; None: `LINE_WIDTH`, the arm's reach). Refused (`ParameterError`,
    naming it) for a size or line width that is not a positive number, a line longer than the
    arm reaches, or more lines than fit down the page."""
    if not (math.isfinite(size_mm) and size_mm > 0):
        raise ParameterError(f"write size = {size_mm!r} must be a positive number of mm")
    width = LINE_WIDTH if line_mm is None else line_mm / 1000.0
    if not (math.isfinite(width) and 0 < width <= LINE_WIDTH + 1e-12):
        raise ParameterError(
            f"line width = {line_mm!r} mm: expected a positive number up to "
            f"{1000 * LINE_WIDTH:.0f} mm, what the arm's stage reaches along a line"
        )
    return glyph_lines(text, size=size_mm / 1000.0, width=width, depth=PAGE_DEPTH)


def check_slide_limit(slide_mm: float, params: SimParams) -> float:
    """`slide_mm` (mm) in metres, refused (`ParameterError`, naming it) unless a positive number
    that keeps the pads on the pen's shaft: at most the grasp's height above the tip's cone,
    less 10 mm (`PenParams.grasp_height - tip_length - 0.01`, the grasp's own bound)."""
    pen = params.pen
    most = pen.grasp_height - pen.tip_length - 0.01
    if not (math.isfinite(slide_mm) and 0 < slide_mm / 1000.0 <= most + 1e-12):
        raise ParameterError(
            f"slide limit = {slide_mm!r} mm: expected a positive number up to "
            f"{1000 * most:.0f} mm, where the pads would reach the pen's tip cone"
        )
    return slide_mm / 1000.0


def check_arm_follow(arm_follow: float) -> float:
    """`arm_follow` itself, refused (`ParameterError`, naming it) unless a share in [0, 1]."""
    if not (math.isfinite(arm_follow) and 0.0 <= arm_follow <= 1.0):
        raise ParameterError(f"arm follow = {arm_follow!r}: expected a share from 0 to 1")
    return arm_follow


def _actor_action(actor, observation: np.ndarray) -> np.ndarray:
    obs = torch.from_numpy(observation)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(TensorDict({"observation": obs}, [len(obs)]))["action"].numpy()


def _carry(task: WritingTask, start_xy: np.ndarray, end_xy: np.ndarray, q_hold: np.ndarray):
    """The arm's move between two glyphs, pen lifted: the fingers hold their commands `q_hold`
    [8] (rad) while the wrist lifts the pen (`LIFT_STEPS`), the wrist stage moves from
    `start_xy` to `end_xy` [2] (m) at `CARRY_SPEED`, and a short rest. Returns the last step's
    result. (Returning the fingers to the grasp's commands here made the hand drop the pen
    within a few glyphs, the pen having slid in the grasp since: "hello 42" in the 4th glyph,
    the digits in the 5th, with a policy that writes both through when its fingers stay.)"""
    dt = 1.0 / task.params.physics.policy_hz
    travel = max(1, math.ceil(float(np.linalg.norm(end_xy - start_xy)) / (CARRY_SPEED * dt)))
    hold = q_hold[None]
    r = None
    for _ in range(LIFT_STEPS):
        r = task.carry(start_xy[None], hold, pen_up=True)
    for i in range(travel):
        xy = start_xy + (end_xy - start_xy) * (i + 1) / travel
        r = task.carry(xy[None], hold, pen_up=True)
    for _ in range(SETTLE_STEPS):
        r = task.carry(end_xy[None], hold, pen_up=True)
    return r


def write_text(
    actor,
    params: SimParams,
    config,
    text: str,
    size_mm: float = DEFAULT_SIZE_MM,
    seed: int = 0,
    progress: bool = False,
    speed_mm_s: float | None = None,
    arm_follow: float = ARM_FOLLOW,
    line_mm: float | None = None,
    slide_limit_mm: float = 1000.0 * SLIDE_LIMIT,
) -> dict:
    """Write `text` at cap height `size_mm`, in lines of at most `line_mm` (mm; None: the
    arm's reach, `LINE_WIDTH`; `text_layout`) with the policy `actor` (the run's `TrainConfig`
    `config` sets the task; no randomization), each glyph drawn at `speed_mm_s` (mm/s along
    it; None: the speed the policy trained its glyphs at, `TaskConfig.stroke_speed`), the arm
    carrying `arm_follow` (0 to 1) of each glyph's target offset along the line, the text
    ending where the grasp has slid `slide_limit_mm` on the pen (`SLIDE_LIMIT`). Returns
    the traces, per glyph: `glyphs` (the `Glyph`s), `tip`, `estimate`, `target` [T_k, 2] (m,
    the page's frame), `pen_down`, `active` [T_k] (bool), `force` [T_k] (N, true tip force),
    `slide` [T_k] (m, the grasp's slide on the pen since the text began), `completed` [G]
    (bool), `dropped_at`
    (the glyph in which the pen was dropped or the simulation went unstable, after which
    nothing more is written: its glyphs' traces are empty; None), `drop_cause` (why:
    an `END_CAUSES` name such as "slid", the grasp sliding along the pen; None),
    `touch_force`, `text`, `size_mm`, `speed_mm_s` (the glyphs' pace), `arm_follow`,
    `slide_limit_mm` and `wrist_xy` [T_k, 2] per glyph (m, from the line's start: where the
    stage stood when the glyph began plus the arm's offset at each step, the command it was
    sent)."""
    check_arm_follow(arm_follow)
    glyphs = text_layout(text, size_mm, line_mm)
    strokes = tuple(g.stroke for g in glyphs)
    cfg = dataclasses.replace(
        config.task(),
        strokes=strokes,
        randomize=0.0,
        pool_size=1,
        drop_distance=check_slide_limit(slide_limit_mm, params),
    )
    if speed_mm_s is not None:
        if not (math.isfinite(speed_mm_s) and speed_mm_s > 0):
            raise ParameterError(f"write speed = {speed_mm_s!r} must be a positive number of mm/s")
        cfg = dataclasses.replace(cfg, glyph_speed=speed_mm_s / 1000.0)
    task = WritingTask(params, cfg, 1, seed=seed)
    r = task.reset(strokes=np.zeros(1, np.int64))
    origin0 = task.origin[0].copy()
    stage0 = task.sim.wrist_xy()[0]
    out = {k: [] for k in (*STEP_KEYS, "slide", "wrist_xy")}
    completed = np.zeros(len(glyphs), dtype=bool)
    alive, dropped_at, drop_cause = True, None, None
    bar = tqdm(total=int(task.stroke_len.sum()), desc="write", disable=not progress)
    for k, glyph in enumerate(glyphs):
        shift = glyph.centre - glyphs[0].centre  # the glyph's place on the page (m)
        if k > 0:
            if alive:
                q_now = task.sim.finger_targets()[0]
                r = _carry(task, task.sim.wrist_xy()[0], stage0 + shift, q_now)
            r = task.begin_stroke(k, origin0 + [*shift, 0.0])
        trace = _write_glyph(task, actor, r, alive, bar, arm_follow)
        trace["wrist_xy"] = trace["wrist_xy"] - stage0
        if alive and not trace["alive"]:
            dropped_at, drop_cause = k, END_CAUSES[int(task.end_cause[0])]
        alive = trace.pop("alive")
        completed[k] = trace.pop("completed")
        for key, v in trace.items():
            if key in _XY:
                v = v + glyph.centre  # glyph frame -> page frame
            out[key].append(v)
    bar.close()
    return {
        **out,
        "glyphs": glyphs,
        "completed": completed,
        "dropped_at": dropped_at,
        "drop_cause": drop_cause,
        "touch_force": cfg.touch_force,
        "text": text,
        "size_mm": size_mm,
        "speed_mm_s": 1000.0 * cfg.glyph_pace,
        "arm_follow": arm_follow,
        "slide_limit_mm": slide_limit_mm,
    }


def _write_glyph(task: WritingTask, actor, r, alive: bool, bar, arm_follow: float) -> dict:
    """One glyph's stroke with the policy, from result `r`, the arm following `arm_follow` of
    the target's offset along the line (x) from the glyph's centre, where the carry left the
    wrist stage; traces in the glyph's frame."""
    k = int(task.stroke[0])
    steps = int(task.stroke_len[k]) - 1
    rec = new_trace()
    centre = task.sim.wrist_xy()[0].copy()  # the stage where the carry left it (m)
    dt = 1.0 / task.params.physics.policy_hz
    gain = 1.0 - math.exp(-dt / ARM_FOLLOW_TAU)
    offset = np.zeros(2)
    wrist = []
    for _ in range(steps if alive else 0):
        if arm_follow > 0.0:  # the target at this step's end, stroke frame (m)
            target = task.targets(task.t + 1)[0, TARGET["pos"]]
            offset += gain * (arm_follow * target * [1.0, 0.0] - offset)
            task.sim.set_wrist_xy((centre + offset)[None])
        wrist.append(centre + offset)
        r = task.step(_actor_action(actor, r.observation))
        trace_step(rec, r, task.targets(), np.ones(1, dtype=bool), task)
        bar.update(1)
        if r.terminated[0] or r.unstable[0]:
            alive = False
            break
    n = len(rec["tip"])  # one environment: keep x, y of the positions, drop the batch axis
    # (n is 0 for a glyph after the pen was dropped: nothing written, empty traces)
    trace = {
        k: np.array(rec[k], dtype=float).reshape(n, -1)[:, :2] if n else np.zeros((0, 2))
        for k in _XY
    }
    trace |= {k: np.array(rec[k], dtype=float).reshape(n) for k in ("force", "slide")}
    trace |= {k: np.array(rec[k], dtype=bool).reshape(n) for k in ("pen_down", "active")}
    trace["wrist_xy"] = np.array(wrist, dtype=float).reshape(n, 2)
    trace["completed"] = alive and int(task.t[0]) >= steps
    trace["alive"] = alive
    return trace


def _max_mm(slide: np.ndarray) -> float:
    """The largest of a slide trace [T] (m) in mm; NaN for an empty trace."""
    return float(1000.0 * slide.max()) if len(slide) else float("nan")


def glyph_metrics(run: dict) -> dict:
    """Per glyph (`<index>:<char>`) and for the whole text: Table I's errors (mm), the
    grasp's largest slide on the pen (mm) and the legibility figures
    (`writing_rl.task.legibility`)."""
    per_glyph, errs, nan = {}, [], float("nan")
    for k, glyph in enumerate(run["glyphs"]):
        m = run["pen_down"][k] & run["active"][k]
        tip, tg = run["tip"][k][m], run["target"][k][m]
        errs.append(tip - tg)
        paths = [p + glyph.centre for p in glyph.stroke.paths]
        leg = legibility(glyph.char, tip, tg, paths, in_line=True, steps=np.nonzero(m)[0])
        err = (tip - tg) * 1000
        per_glyph[f"{k}:{glyph.char}"] = {
            "x_err_mm": float(np.abs(err[:, 0]).mean()) if len(err) else nan,
            "y_err_mm": float(np.abs(err[:, 1]).mean()) if len(err) else nan,
            "completed": bool(run["completed"][k]),
            "max_slide_mm": _max_mm(run["slide"][k]),
            **leg.as_dict(),
        }
    allerr = np.concatenate(errs) * 1000 if errs else np.zeros((0, 2))
    shares = [g["rmse_share"] for g in per_glyph.values()]
    return {
        "text": run["text"],
        "size_mm": run["size_mm"],
        "speed_mm_s": run["speed_mm_s"],
        "x_err_mm": float(np.abs(allerr[:, 0]).mean()) if len(allerr) else nan,
        "y_err_mm": float(np.abs(allerr[:, 1]).mean()) if len(allerr) else nan,
        "rmse_share_mean": float(np.nanmean(shares)) if np.isfinite(shares).any() else nan,
        "recognized_fraction": float(np.mean([g["recognized"] for g in per_glyph.values()])),
        "completed": bool(run["completed"].all()),
        "max_slide_mm": _max_mm(np.concatenate(run["slide"])),
        "slide_limit_mm": run["slide_limit_mm"],
        "dropped_at_glyph": run.get("dropped_at"),
        "drop_cause": run.get("drop_cause"),
        "glyphs": per_glyph,
    }


def plot_text(run: dict, path, title: str | None = None) -> None:
    """The text as written, line by line: targets in red, the pen tip's path in blue (pen-down
    steps), at a scale a person reads (2 cm of figure per glyph height), recognition marked
    under each glyph."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = glyph_metrics(run)
    pts = np.concatenate([p + g.centre for g in run["glyphs"] for p in g.stroke.paths]) * 1000
    floor = {}  # mm: each line's lowest target point, the marks go under it
    for g in run["glyphs"]:
        low = 1000 * float(np.concatenate(g.stroke.paths)[:, 1].min() + g.centre[1])
        floor[g.line] = min(floor.get(g.line, low), low)
    lo, hi = pts.min(axis=0) - run["size_mm"] * 0.6, pts.max(axis=0) + run["size_mm"] * 0.6
    inch_per_mm = 0.8 / run["size_mm"]  # a glyph is 2 cm tall on the figure
    w, h = (hi - lo) * inch_per_mm
    fig, ax = plt.subplots(figsize=(max(4.0, w), max(2.0, h + 0.6)))
    for k, glyph in enumerate(run["glyphs"]):
        for p in glyph.stroke.paths:
            q = (p + glyph.centre) * 1000
            ax.plot(q[:, 0], q[:, 1], color="tab:red", lw=1.5, alpha=0.8)
        down = run["pen_down"][k] & run["active"][k]
        tip = np.where(down[:, None], run["tip"][k], np.nan) * 1000
        ax.plot(tip[:, 0], tip[:, 1], color="tab:blue", lw=1.5)
        g = metrics["glyphs"][f"{k}:{glyph.char}"]
        mark = "ok" if g["recognized"] else f"-> {g['read_as'] or '?'}"
        if g.get("placed") is False and g["read_as"] == glyph.char:
            mark = "misplaced"
        ax.annotate(
            f"{glyph.char} {mark}\n{100 * g['rmse_share']:.0f}%",
            ((glyph.centre[0]) * 1000, floor[glyph.line] - 0.4 * run["size_mm"]),
            ha="center",
            fontsize=8,
            color="black" if g["recognized"] else "tab:red",
        )
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("mm")
    ax.set_title(
        title
        or f'"{run["text"]}" at {run["size_mm"]:g} mm, {run["speed_mm_s"]:.0f} mm/s: '
        f"{metrics['recognized_fraction']:.0%} "
        f"of glyphs recognized,\nRMSE {100 * metrics['rmse_share_mean']:.0f}% of the height "
        "(target red, tip blue)"
        + (
            f"; the pen dropped in glyph {run['dropped_at']} ({run.get('drop_cause')})"
            if run.get("dropped_at") is not None
            else ""
        ),
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["DEFAULT_SIZE_MM", "Glyph", "glyph_metrics", "plot_text", "write_text"]
