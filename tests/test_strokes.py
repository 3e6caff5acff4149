from __future__ import annotations

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.strokes import DEFAULT_SPEED, SHAPES, make_stroke, sample_stroke

TABLE_I = {  # m; the line's 0.004 m is read as a misprint of 0.040 m (see writing_rl.strokes)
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
    pos, vel = sample_stroke(stroke)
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
    pos, _ = sample_stroke(make_stroke("circle_small"))
    assert len(pos) == 141  # 140 steps and the end point
    np.testing.assert_allclose(pos[-1], pos[0], atol=1e-9)  # a closed circle


def test_unknown_stroke_and_bad_speed_are_errors():
    with pytest.raises(ParameterError, match="unknown stroke 'square'"):
        make_stroke("square")
    with pytest.raises(ParameterError, match="speed"):
        sample_stroke(make_stroke("line"), speed=0.0)


def test_plot_of_every_stroke(tmp_path):
    from writing_rl.strokes import plot_strokes

    plot_strokes(tmp_path / "strokes.png")
    assert (tmp_path / "strokes.png").read_bytes()[:4] == b"\x89PNG"
