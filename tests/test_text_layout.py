"""Text longer than the arm reaches wraps to lines: the wrist stage stops at its travel, the
layout keeps every line inside it, and the writer carries the hand down to each new line."""

from __future__ import annotations

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.learn.evaluate import SHIPPED, load_policy
from writing_rl.learn.write import LINE_WIDTH, PAGE_DEPTH, plot_text, text_layout, write_text
from writing_rl.sim.model import STAGE_TRAVEL
from writing_rl.task.strokes import LINE_PITCH, glyph_line, glyph_lines

SIZE = 0.015


def _right_edge(glyph) -> float:
    return float(np.concatenate(glyph.stroke.paths)[:, 0].max() + glyph.centre[0])


def _lines(glyphs) -> list[list]:
    """The glyphs grouped by line, top line first (a glyph's centre lies within half a cap
    height of its line's middle; lines are `LINE_PITCH` cap heights apart)."""
    rows: dict[int, list] = {}
    for g in glyphs:
        k = round((0.5 * SIZE - float(g.centre[1])) / (LINE_PITCH * SIZE))
        rows.setdefault(k, []).append(g)
        assert g.line == k  # the glyph knows its line
    assert sorted(rows) == list(range(len(rows)))  # no line skipped
    return [rows[k] for k in sorted(rows)]


def test_the_wrist_stage_stops_at_its_travel(grasped):
    """The stage's slides are limited joints: commanded past `STAGE_TRAVEL` the wrist stays at
    it (why a line must fit inside the travel: past it the fingers alone reach for the rest)."""
    grasped.set_wrist_xy(np.array([[STAGE_TRAVEL + 0.03, 0.0]]))
    for _ in range(150):  # 3 s: the stage's servo settles in well under a second
        grasped.policy_step()
    x = float(grasped.wrist_xy()[0, 0])
    assert STAGE_TRAVEL - 0.003 < x < STAGE_TRAVEL + 0.005  # (a soft limit: ~3 mm past it)
    # inside the travel the stage goes where it is sent
    grasped.set_wrist_xy(np.array([[STAGE_TRAVEL - 0.03, 0.0]]))
    for _ in range(150):
        grasped.policy_step()
    assert float(grasped.wrist_xy()[0, 0]) == pytest.approx(STAGE_TRAVEL - 0.03, abs=1e-3)


def test_a_short_text_is_one_line_as_before():
    one, page = glyph_line("hello 42", size=SIZE), text_layout("hello 42", 15.0)
    assert [g.char for g in page] == [g.char for g in one]
    for a, b in zip(one, page, strict=True):
        np.testing.assert_allclose(a.centre, b.centre, atol=1e-12)


def test_words_wrap_inside_the_width_in_order_a_line_pitch_apart():
    text = "the quick brown fox jumps over the lazy dog"
    width = 0.1
    page = glyph_lines(text, size=SIZE, width=width, depth=1.0)
    assert "".join(g.char for g in page) == text.replace(" ", "")  # every glyph, in order
    rows = _lines(page)
    assert len(rows) >= 3
    words, line_words = text.split(), []
    for row in rows:
        assert max(_right_edge(g) for g in row) <= width + 1e-12  # inside the reach
        left = float(np.concatenate(row[0].stroke.paths)[:, 0].min() + row[0].centre[0])
        assert left == pytest.approx(0.0, abs=1e-12)  # each line starts at the left edge
        n, taken = len(row), []
        while n > 0:  # the words this line holds (glyphs counted off in order)
            taken.append(words.pop(0))
            n -= len(taken[-1])
        assert n == 0  # words do not break when they fit a line
        line_words.append(taken)
        # the line keeps the font's spacing: the line laid out alone, moved down
        alone = glyph_line(" ".join(taken), size=SIZE)
        shift = row[0].centre - alone[0].centre
        assert shift[0] == pytest.approx(0.0, abs=1e-12)
        for a, b in zip(alone, row, strict=True):
            np.testing.assert_allclose(b.centre, a.centre + shift, atol=1e-12)
    shifts = [
        row[0].centre[1] - glyph_line(" ".join(w), size=SIZE)[0].centre[1]
        for row, w in zip(rows, line_words, strict=True)
    ]
    np.testing.assert_allclose(shifts, -LINE_PITCH * SIZE * np.arange(len(rows)), atol=1e-12)
    # greedy: no line could have taken the next line's first word
    for this, after in zip(line_words, line_words[1:], strict=False):
        longer = glyph_line(" ".join([*this, after[0]]), size=SIZE)
        assert max(_right_edge(g) for g in longer) > width


def test_a_word_wider_than_a_line_breaks_between_its_glyphs():
    page = glyph_lines("incomprehensibilities", size=SIZE, width=0.06, depth=1.0)
    assert "".join(g.char for g in page) == "incomprehensibilities"
    rows = _lines(page)
    assert len(rows) >= 3
    assert all(max(_right_edge(g) for g in row) <= 0.06 + 1e-12 for row in rows)


def test_text_that_needs_more_page_than_the_arm_reaches_is_refused_by_name():
    with pytest.raises(ParameterError, match="lines"):
        text_layout("a " * 200, 15.0)
    with pytest.raises(ParameterError, match="line width"):
        text_layout("hello", 15.0, line_mm=1000 * STAGE_TRAVEL + 50)
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(ParameterError, match="line width"):
            text_layout("hello", 15.0, line_mm=bad)
    with pytest.raises(ParameterError, match="size"):
        text_layout("hello", float("nan"))
    # the default page fits the stage with its margin
    assert 0 < LINE_WIDTH < STAGE_TRAVEL and 0 < PAGE_DEPTH < STAGE_TRAVEL


def test_the_writer_carries_the_hand_down_to_the_next_line(tmp_path):
    actor, config, params = load_policy(SHIPPED)
    run = write_text(actor, params, config, "1 1", size_mm=10.0, line_mm=12.0)
    first, second = run["glyphs"]
    assert second.centre[1] - first.centre[1] == pytest.approx(-LINE_PITCH * 0.010)
    assert second.centre[0] == pytest.approx(first.centre[0])  # the next line's start
    assert run["completed"].all()
    # the arm carried the hand there: the stage stood a line lower, the tip wrote there
    assert np.median(run["wrist_xy"][1][:, 1]) == pytest.approx(-LINE_PITCH * 0.010, abs=1e-3)
    y = [np.median(run["tip"][k][run["pen_down"][k], 1]) for k in range(2)]
    assert y[0] - y[1] == pytest.approx(LINE_PITCH * 0.010, abs=0.004)
    plot_text(run, tmp_path / "page.png")  # the picture takes a page of lines
    assert (tmp_path / "page.png").stat().st_size > 0


def test_inhand_write_refuses_a_bad_line_width_or_page_before_loading(capsys, tmp_path):
    from writing_rl.apps.cli import main

    for bad in ("0", "nan", "500"):
        assert main(["write", "1", "--line-mm", bad, "--out", str(tmp_path / "n.png")]) == 2
        err = capsys.readouterr().err
        assert "--line-mm" in err or "line width" in err, err
    assert main(["write", "a " * 200, "--out", str(tmp_path / "n.png")]) == 2
    assert "lines" in capsys.readouterr().err
    assert not (tmp_path / "n.png").exists()
