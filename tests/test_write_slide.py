"""The writer's slide limit: a line of text ends where the grasp has slid `SLIDE_LIMIT` on the
pen (not training's 10 mm stroke bound), the slide is measured per glyph, and a limit that
would put the pads on the pen's tip cone is refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.learn.evaluate import SHIPPED, load_policy
from writing_rl.learn.write import SLIDE_LIMIT, check_slide_limit, glyph_metrics, write_text


@pytest.fixture(scope="module")
def shipped():
    return load_policy(SHIPPED)


def test_a_limit_off_the_pens_shaft_or_not_a_positive_number_is_refused(shipped):
    _, _, params = shipped
    pen = params.pen
    most_mm = 1000 * (pen.grasp_height - pen.tip_length - 0.01)
    assert check_slide_limit(25.0, params) == pytest.approx(0.025)
    assert check_slide_limit(most_mm, params) == pytest.approx(most_mm / 1000)
    for bad in (0.0, -1.0, float("nan"), float("inf"), most_mm + 1.0):
        with pytest.raises(ParameterError, match="slide limit"):
            check_slide_limit(bad, params)


def test_the_text_stops_as_slid_where_the_grasp_passes_the_limit_and_not_before(shipped):
    actor, config, params = shipped
    whole = write_text(actor, params, config, "11", size_mm=10.0)
    assert whole["completed"].all() and whole["dropped_at"] is None
    m = glyph_metrics(whole)
    peak = m["max_slide_mm"]
    assert 0.0 < peak < 1000 * SLIDE_LIMIT and m["slide_limit_mm"] == 1000 * SLIDE_LIMIT
    per_glyph = [g["max_slide_mm"] for g in m["glyphs"].values()]
    assert max(per_glyph) == pytest.approx(peak)
    # the same text with a limit below the slide it reached: stopped, as slid, where it passed
    limit = 0.5 * peak
    cut = write_text(actor, params, config, "11", size_mm=10.0, slide_limit_mm=limit)
    assert cut["drop_cause"] == "slid" and cut["dropped_at"] is not None
    k = cut["dropped_at"]
    assert 1000 * cut["slide"][k][-1] > limit  # the step that ended it had passed the limit
    assert (1000 * np.concatenate(cut["slide"])[:-1] <= limit).all()  # and none before it


def test_inhand_write_takes_the_limit_and_its_default_is_the_writers(capsys, tmp_path):
    from writing_rl.apps.cli import main, make_parser

    args = make_parser().parse_args(["write", "1"])
    assert args.slide_limit_mm == 1000 * SLIDE_LIMIT
    out = tmp_path / "n.png"
    for bad in ("0", "nan", "500"):
        assert main(["write", "1", "--slide-limit-mm", bad, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "slide" in err, err
    assert main(["write", "1", "--seed", "-1", "--out", str(out)]) == 2
    assert "--seed" in capsys.readouterr().err
    assert not out.exists()
    # the seed reaches the simulation: the touch noise, so the drawn line, differs
    assert main(["write", "1", "--size", "10", "--seed", "3", "--quiet", "--out", str(out)]) == 0
    assert out.stat().st_size > 0


def test_inhand_write_says_where_the_slide_limit_ended_the_text(capsys, tmp_path):
    from writing_rl.apps.cli import main

    out = tmp_path / "w.png"
    args = ["write", "11", "--size", "10", "--slide-limit-mm", "0.1", "--quiet", "--out", str(out)]
    assert main(args) == 0  # what was written is kept: the picture and the metrics
    err = capsys.readouterr().err
    assert "the grasp slid 0.1 mm on the pen: --slide-limit-mm" in err, err
    assert out.stat().st_size > 0


def test_another_seed_writes_another_line(shipped):
    actor, config, params = shipped
    a, b = (write_text(actor, params, config, "1", size_mm=10.0, seed=s) for s in (0, 3))
    assert a["completed"].all() and b["completed"].all()
    n = min(len(a["tip"][0]), len(b["tip"][0]))
    assert not np.allclose(a["tip"][0][:n], b["tip"][0][:n])
