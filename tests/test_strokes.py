from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.task.strokes import (
    DEFAULT_SPEED,
    DIGITS,
    SHAPES,
    centred,
    make_stroke,
    sample_stroke,
    text_stroke,
)

TABLE_I = {  # m; the line's 0.004 m is read as a misprint of 0.040 m (see writing_rl.task.strokes)
    "circle_small": 0.094,
    "circle_big": 0.126,
    "line": 0.040,
    "heart": 0.093,
    "eight": 0.122,
    "spiral": 0.631,
}


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_stroke_has_the_stated_perimeter_and_is_continuous(name):
    stroke = make_stroke(name)
    assert stroke.length == pytest.approx(TABLE_I[name], rel=0.01)
    traj = sample_stroke(stroke)
    pos, vel = traj.pos, traj.vel
    assert traj.pen_down.all()  # one path: never lifted
    # the sampled path (50 Hz) also has the perimeter, to 1%
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).sum() == pytest.approx(
        TABLE_I[name], rel=0.01
    )
    step = DEFAULT_SPEED / 50.0
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() <= step * (1 + 1e-9)
    np.testing.assert_allclose(pos[0], 0.0)
    # velocity agrees with the finite difference of position (a chord matches the mean of the
    # tangents at its ends), except across the sharpest turns
    fd = np.diff(pos, axis=0) * 50.0
    mid = 0.5 * (vel[:-1] + vel[1:])
    close = np.linalg.norm(fd - mid, axis=1) < 0.05 * DEFAULT_SPEED
    assert close.mean() > 0.9
    assert np.abs(pos).max() < 0.05  # inside the hand's reach


def test_default_speed_draws_the_small_circle_in_140_steps():
    pos = sample_stroke(make_stroke("circle_small")).pos
    assert len(pos) == 141  # 140 steps and the end point
    np.testing.assert_allclose(pos[-1], pos[0], atol=1e-9)  # a closed circle


def test_unknown_stroke_and_bad_speed_are_errors():
    with pytest.raises(ParameterError, match="unknown stroke 'hexagon'"):
        make_stroke("hexagon")
    with pytest.raises(ParameterError, match="speed"):
        sample_stroke(make_stroke("line"), speed=0.0)


def test_plot_of_every_stroke(tmp_path):
    from writing_rl.task.strokes import plot_strokes

    plot_strokes(tmp_path / "strokes.png")
    assert (tmp_path / "strokes.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("name", DIGITS)
def test_digits_are_continuous_targets_with_pen_lifts_inside_the_reach(name):
    stroke = make_stroke(name)
    traj = sample_stroke(stroke)
    step = DEFAULT_SPEED / 50.0
    assert np.linalg.norm(np.diff(traj.pos, axis=0), axis=1).max() <= step * (1 + 1e-9)
    np.testing.assert_allclose(traj.pos[0], 0.0)  # starts where the pen is
    assert np.abs(traj.pos).max() <= 0.020 + 1e-9  # centred, inside a 40 mm box
    # the pen-down samples retrace the paths: their length is the drawn length, to 3% (chords
    # of 0.67 mm cut the glyphs' sharp corners, as they would for any 50 Hz target)
    down = traj.pen_down
    both = down[:-1] & down[1:]
    drawn = np.linalg.norm(np.diff(traj.pos, axis=0), axis=1)[both].sum()
    assert drawn == pytest.approx(stroke.length, rel=0.03)
    lifts = np.count_nonzero(np.diff(down.astype(int)) == 1)  # up -> down transitions
    assert lifts == len(stroke.paths)  # the first path is reached pen-up from the centre
    # at rest while lifting and lowering
    assert np.all(traj.vel[~down][:5] == 0.0)


def test_text_is_in_reading_order_and_fits_the_reach():
    stroke = text_stroke("hi 42")
    starts = [p[:, 0].min() for p in stroke.paths]
    # glyph by glyph, left to right: each path starts right of the previous glyph's left edge
    lefts = np.maximum.accumulate(starts)
    assert np.all(np.diff(lefts) >= 0)
    assert starts[0] == pytest.approx(np.concatenate(stroke.paths)[:, 0].min())
    assert stroke.paths[-1][:, 0].max() == pytest.approx(np.concatenate(stroke.paths)[:, 0].max())
    pts = np.concatenate(stroke.paths)
    assert (pts.max(axis=0) - pts.min(axis=0)).max() <= 0.040 + 1e-9
    assert make_stroke("text:hi 42").length == pytest.approx(stroke.length)
    # a short word keeps the 15 mm cap height; a long sentence is scaled down to fit
    h = text_stroke("H")
    assert np.ptp(np.concatenate(h.paths)[:, 1]) == pytest.approx(0.015)
    long = np.concatenate(text_stroke("the quick brown fox").paths)
    assert np.ptp(long[:, 0]) == pytest.approx(0.040)


def test_bad_text_is_an_error():
    with pytest.raises(ParameterError, match="nothing to write"):
        text_stroke("   ")
    with pytest.raises(ParameterError, match="unknown Hershey font"):
        text_stroke("a", font="comic")


def test_practice_strokes_lift_the_pen_between_their_paths():
    from writing_rl.task.strokes import PRACTICE

    for name in PRACTICE:
        stroke = make_stroke(name)
        assert len(stroke.paths) >= 2, name
        traj = sample_stroke(stroke)
        assert traj.pen_down.any() and not traj.pen_down.all(), name


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_a_centred_shape_keeps_its_form_and_halves_the_reach(name):
    shape = make_stroke(name)
    moved = centred(shape)
    pts, orig = moved.points, shape.points
    assert np.allclose(pts.max(axis=0), -pts.min(axis=0))  # the box is centred
    assert np.allclose(np.diff(pts, axis=0), np.diff(orig, axis=0))  # a pure translation
    assert moved.length == pytest.approx(shape.length)
    traj = sample_stroke(moved)
    starts_on_shape = np.linalg.norm(moved.paths[0][0]) < 1e-9
    assert traj.pen_down[0] == starts_on_shape  # otherwise a pen-up move to the first point
    assert np.abs(traj.pos).max() <= np.abs(sample_stroke(shape).pos).max() + 1e-9


def test_glyph_speed_paces_digits_and_text_and_leaves_the_shapes_at_table_is_pace():
    """`TaskConfig.glyph_speed`: digits, text strokes and a line's glyphs are sampled at it,
    the shapes at `speed`; 0 keeps every stroke at `speed`. The velocity targets follow."""
    from writing_rl.task.strokes import glyph_line, is_glyph
    from writing_rl.task.writing_task import TaskConfig, WritingTask

    glyph = glyph_line("a")[0].stroke
    assert [is_glyph(s) for s in (make_stroke("5"), make_stroke("text:ab"), glyph)] == [True] * 3
    assert not any(is_glyph(make_stroke(n)) for n in ("circle_small", "spiral", "line"))
    cfg = TaskConfig(strokes=("circle_small", "5", "text:a"), pool_size=1)
    slow = dataclasses.replace(cfg, glyph_speed=0.5 * cfg.speed)
    assert [slow.stroke_speed(make_stroke(n)) for n in cfg.strokes] == pytest.approx(
        [cfg.speed, 0.5 * cfg.speed, 0.5 * cfg.speed]
    )
    assert {cfg.stroke_speed(make_stroke(n)) for n in cfg.strokes} == {cfg.speed}
    base, half = WritingTask(config=cfg), WritingTask(config=slow)
    assert half.stroke_len[0] == base.stroke_len[0]  # the circle: 140 steps either way

    def down_steps(task, s):
        return int(task.stroke_targets[s, : task.stroke_len[s], 4].sum())

    def top_speed(task, s):
        return np.linalg.norm(task.stroke_targets[s, :, 2:4], axis=1).max()

    for s in (1, 2):  # twice the pen-down steps (the lifts and rests are times, unchanged)
        assert down_steps(half, s) == pytest.approx(2 * down_steps(base, s), abs=3)
        assert top_speed(half, s) == pytest.approx(0.5 * top_speed(base, s), rel=1e-6)
    with pytest.raises(ParameterError, match="glyph_speed"):
        TaskConfig(glyph_speed=-0.01)


def test_the_training_setting_is_in_mm_s_and_the_evaluation_says_both_paces():
    from writing_rl.learn.config import make_config
    from writing_rl.learn.evaluate import markdown

    assert make_config(glyph_speed_mm_s=25.0, pool_size=1).task().glyph_speed == 0.025
    assert make_config(pool_size=1).task().glyph_speed == 0.0  # unset: the shapes' speed
    with pytest.raises(ParameterError, match="glyph_speed_mm_s"):
        make_config(glyph_speed_mm_s=-1.0)
    from writing_rl.task.strokes import DEFAULT_SPEED

    def pace_line(shapes: float) -> str:
        speeds = {"shapes": shapes, "glyphs": 25.0}
        md = markdown({"shapes": {}, "digits": {}, "text": {}, "speeds_mm_s": speeds})
        return next(line for line in md.splitlines() if line.startswith("Shapes drawn"))

    paper = 1000.0 * DEFAULT_SPEED
    assert pace_line(paper) == (
        f"Shapes drawn at {paper:.1f} mm/s (Table I's pace), digits and text at 25.0 mm/s."
    )
    assert pace_line(20.0) == "Shapes drawn at 20.0 mm/s, digits and text at 25.0 mm/s."
