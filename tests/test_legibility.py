"""Legibility: the recognition check reads the font's own glyphs and refuses wrong ones; the
glyph-by-glyph writer moves the hand along the line; training logs the writing picture."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensordict.nn import TensorDictModule

from writing_rl.apps.bench_legibility import pen_samples
from writing_rl.errors import ParameterError
from writing_rl.json_text import dumps
from writing_rl.learn.config import make_config
from writing_rl.learn.evaluate import SHIPPED, load_policy, text_run
from writing_rl.learn.train import Trainer
from writing_rl.learn.write import glyph_metrics, plot_text, write_text
from writing_rl.sim.params import SimParams
from writing_rl.task.legibility import (
    MAX_DISTANCE,
    cloud,
    cloud_distance,
    legibility,
    pen_down_stretches,
    read_glyph,
)
from writing_rl.task.strokes import DIGITS, glyph_line, make_stroke, sample_stroke, text_stroke


def _drawn(name: str) -> tuple[np.ndarray, list[np.ndarray]]:
    stroke = make_stroke(name)
    traj = sample_stroke(stroke)
    return traj.pos[traj.pen_down], list(stroke.paths)


@pytest.mark.parametrize("digit", DIGITS)
def test_a_digit_drawn_as_its_target_is_recognized_and_others_are_not(digit):
    pts, paths = _drawn(digit)
    own = legibility(digit, pts, pts, paths)
    assert own.recognized and own.read_as == digit and own.margin > 2.0
    assert own.rmse_share == 0.0
    # the same drawing judged against another digit's target: not that digit
    other = DIGITS[(DIGITS.index(digit) + 5) % 10]
    wrong = legibility(other, pts, pts, list(make_stroke(other).paths))
    assert not wrong.recognized and wrong.read_as != other


def test_scale_and_offset_do_not_change_the_reading_but_noise_and_nothing_do():
    pts, paths = _drawn("3")
    moved = legibility("3", 0.5 * pts + [0.004, -0.002], pts, paths)
    assert moved.recognized  # a "3" half size, elsewhere, is still a "3"
    assert moved.rmse_share > 0.1  # but it does not track the target
    rng = np.random.default_rng(0)
    scribble = rng.uniform(-0.0075, 0.0075, pts.shape)
    assert not legibility("3", scribble, pts, paths).recognized
    dot = pts[:1] + rng.normal(0, 1e-5, (20, 2))
    assert not legibility("3", dot, pts[:20], paths).recognized  # almost nothing drawn


def test_in_a_line_a_glyph_must_also_stand_at_its_place_and_size():
    pts, paths = _drawn("3")  # 15 mm tall
    # its own place, with a tremor: recognized in a line as alone
    rng = np.random.default_rng(1)
    shaky = pts + rng.normal(0, 2e-4, pts.shape)
    assert legibility("3", shaky, pts, paths, in_line=True).recognized
    assert legibility("3", shaky, pts, paths, in_line=True).placed is True
    # drawn over the neighbour's place (8 mm to the left) or half size: the shape is a "3",
    # the line does not read it
    for moved in (pts + [-0.008, 0.0], 0.4 * (pts - pts.mean(0)) + pts.mean(0)):
        alone = legibility("3", moved, pts, paths)
        assert alone.recognized and alone.placed is None
        in_line = legibility("3", moved, pts, paths, in_line=True)
        assert in_line.read_as == "3" and in_line.placed is False and not in_line.recognized
    # 3 mm off (20% of the height) is still at its place
    assert legibility("3", pts + [0.003, 0.0], pts, paths, in_line=True).recognized


@pytest.mark.parametrize("letter", ["o", "c", "s", "v", "w", "x", "z"])
def test_in_a_line_a_letter_and_its_capital_are_told_apart_by_size(letter):
    """The font draws "o" and "O" alike (the small one at 2/3 of the capital's height): shape
    alone reads an "o" as either; a reader of the line reads the size."""
    glyph = glyph_line(letter, size=0.012)[0]  # at its place in a line of 12 mm capitals
    paths = [p + glyph.centre for p in glyph.stroke.paths]
    traj = sample_stroke(glyph.stroke)
    pts = traj.pos[traj.pen_down] + glyph.centre
    rng = np.random.default_rng(2)
    shaky = pts + rng.normal(0, 1e-4, pts.shape)
    small = legibility(letter, shaky, shaky, paths, in_line=True)
    assert small.recognized and small.read_as == letter and small.margin > 1.0
    # the same shape at the capital's size is the capital (placed: within 0.5-2x of the target)
    centre = pts.mean(axis=0)
    big = centre + 1.5 * (shaky - centre)
    as_capital = legibility(letter, big, shaky, paths, in_line=True)
    assert as_capital.placed and as_capital.read_as == letter.upper()
    assert not as_capital.recognized
    # alone (no line to measure against) the shape decides, as for a digit
    alone = legibility(letter, shaky, shaky, paths)
    assert alone.read_as in (letter, letter.upper())
    # a letter the font draws unlike its capital keeps the shape's reading at any size
    # an "i" is as tall as an "I": in a line either reads as the "i" written
    i = glyph_line("i", size=0.012)[0]
    traj = sample_stroke(i.stroke)
    i_pts = traj.pos[traj.pen_down] + i.centre
    for scale in (0.95, 1.0, 1.05):
        drawn = i_pts.mean(axis=0) + scale * (i_pts - i_pts.mean(axis=0))
        leg = legibility("i", drawn, i_pts, [p + i.centre for p in i.stroke.paths], in_line=True)
        assert leg.recognized and leg.margin > 1.0, (scale, leg)
    a = glyph_line("a", size=0.012)[0]
    traj = sample_stroke(a.stroke)
    a_pts = traj.pos[traj.pen_down] + a.centre
    big_a = a_pts.mean(axis=0) + 1.5 * (a_pts - a_pts.mean(axis=0))
    assert (
        legibility("a", big_a, a_pts, [p + a.centre for p in a.stroke.paths], in_line=True).read_as
        == "a"
    )


def test_rmse_share_is_the_rmse_over_the_glyph_height():
    pts, paths = _drawn("1")  # the "1" is 15 mm tall
    shifted = pts + [0.0003, 0.0004]  # 0.5 mm everywhere
    assert legibility("1", shifted, pts, paths).rmse_share == pytest.approx(0.0005 / 0.015)


def test_a_line_of_glyphs_keeps_the_font_spacing_at_any_size():
    small, large = glyph_line("hi 42", size=0.01), glyph_line("hi 42", size=0.02)
    assert [g.char for g in small] == ["h", "i", "4", "2"]  # the space draws nothing
    for a, b in zip(small, large, strict=True):
        np.testing.assert_allclose(2 * a.centre, b.centre, atol=1e-12)
        c = np.concatenate(a.stroke.paths)
        np.testing.assert_allclose(0.5 * (c.min(0) + c.max(0)), 0.0, atol=1e-12)
    assert small[2].centre[0] - small[1].centre[0] > small[1].centre[0] - small[0].centre[0]
    h = np.concatenate(small[0].stroke.paths)
    assert np.ptp(h[:, 1]) == pytest.approx(0.01)  # the "h" is a cap-height glyph


def test_the_writer_carries_the_hand_between_glyphs():
    actor, config, params = load_policy(SHIPPED)
    run = write_text(actor, params, config, "1 1", size_mm=10.0)
    assert len(run["glyphs"]) == 2 and run["completed"].all()
    gap = run["glyphs"][1].centre[0] - run["glyphs"][0].centre[0]
    assert gap > 0.015  # two glyph widths apart: out of the fingers' easy reach
    # each "1" drawn near its own place on the line, not squeezed together
    x = [np.median(run["tip"][k][run["pen_down"][k], 0]) for k in range(2)]
    assert x[1] - x[0] == pytest.approx(gap, abs=0.004)
    m = glyph_metrics(run)
    assert set(m["glyphs"]) == {"0:1", "1:1"} and 0.0 <= m["recognized_fraction"] <= 1.0


def test_the_writer_paces_its_glyphs_at_the_policys_glyph_speed_or_the_one_asked(capsys):
    """`write_text(speed_mm_s=...)` (`inhand write --speed`): the glyph is drawn at that pace
    (twice the pen-down steps at half the speed), and the run says which; by default the pace
    the policy trained its glyphs at (`TrainConfig.glyph_speed_mm_s`, 0: its shapes' speed)."""
    from writing_rl.apps.cli import main

    actor, config, params = load_policy(SHIPPED)
    pace = 1000.0 * config.task().stroke_speed(make_stroke("1"))
    runs = {v: write_text(actor, params, config, "1", speed_mm_s=v) for v in (None, pace / 2)}
    assert runs[None]["speed_mm_s"] == pytest.approx(pace)
    assert glyph_metrics(runs[pace / 2])["speed_mm_s"] == pytest.approx(pace / 2)
    down = {v: int(r["pen_down"][0].sum()) for v, r in runs.items()}
    assert down[pace / 2] == pytest.approx(2 * down[None], abs=3)
    # a policy trained with its glyphs at a slower pace writes at it by default
    slow = dataclasses.replace(config, glyph_speed_mm_s=pace / 2)
    run = write_text(actor, params, slow, "1")
    assert run["speed_mm_s"] == pytest.approx(pace / 2)
    assert int(run["pen_down"][0].sum()) == down[pace / 2]
    for bad in ("0", "nan"):
        assert main(["write", "1", "--speed", bad, "--out", "never.png"]) == 2
        assert "--speed" in capsys.readouterr().err
        assert main(["evaluate", "--glyph-speed", bad, "--json", "never.json"]) == 2
        assert "--glyph-speed" in capsys.readouterr().err


def test_the_arm_carries_a_share_of_each_glyph_along_the_line_while_the_fingers_write(capsys):
    """`write_text(arm_follow=a)` (`inhand write --arm-follow`): inside a glyph the wrist stage
    follows a x the target's offset along the line (x), low-passed with `ARM_FOLLOW_TAU`, and
    never moves across it (y); the fingers then cover less of the glyph's width. With 0 the
    stage stays where the carry left it."""
    from writing_rl.apps.cli import main
    from writing_rl.learn.write import ARM_FOLLOW_TAU

    actor, config, params = load_policy(SHIPPED)
    runs = {a: write_text(actor, params, config, "w", arm_follow=a) for a in (0.0, 0.3)}
    assert runs[0.3]["arm_follow"] == 0.3
    still = runs[0.0]["wrist_xy"][0]
    assert np.abs(still).max() == 0.0
    wrist, target = runs[0.3]["wrist_xy"][0], runs[0.3]["target"][0]
    glyph = runs[0.3]["glyphs"][0]
    gain = 1.0 - math.exp(-1.0 / (params.physics.policy_hz * ARM_FOLLOW_TAU))
    expected, offset = [], 0.0
    for tx in target[:, 0] - glyph.centre[0]:  # back to the glyph's frame
        offset += gain * (0.3 * tx - offset)
        expected.append(offset)
    np.testing.assert_allclose(wrist[:, 0], expected, atol=1e-12)
    assert np.abs(wrist[:, 1]).max() == 0.0 and np.ptp(wrist[:, 0]) > 0.002
    # the fingers' share of the drawn width: the tip's x relative to the stage
    tip, down = runs[0.3]["tip"][0], runs[0.3]["pen_down"][0]
    fingers = np.ptp((tip[:, 0] - wrist[:, 0])[down]) / np.ptp(tip[down, 0])
    assert fingers < 0.85
    for bad in ("1.5", "-0.1", "nan"):
        assert main(["write", "1", "--arm-follow", bad, "--out", "never.png"]) == 2
        assert "--arm-follow" in capsys.readouterr().err
        assert main(["evaluate", "--arm-follow", bad, "--json", "never.json"]) == 2
        assert "--arm-follow" in capsys.readouterr().err
    # evaluate's text is this writer: its share reaches the writer
    flat, line = text_run(actor, params, config, "1", 15.0, arm_follow=0.0)
    assert line["arm_follow"] == 0.0 and np.abs(line["wrist_xy"][0]).max() == 0.0


class _PushOneFinger(torch.nn.Module):
    """An "actor" that drives one finger's flexion to its limit: it throws the pen away."""

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action = torch.zeros(observation.shape[0], 6)
        action[:, :2] = 1.0
        return action


def test_after_a_dropped_pen_the_writer_stops_and_says_where(tmp_path):
    _, config, params = load_policy(SHIPPED)
    actor = TensorDictModule(_PushOneFinger(), in_keys=["observation"], out_keys=["action"])
    run = write_text(actor, params, config, "1 1 1", size_mm=10.0)
    assert run["dropped_at"] == 0 and not run["completed"].any()
    assert len(run["tip"][0]) > 0 and [len(t) for t in run["tip"][1:]] == [0, 0]
    assert all(t.shape == (0, 2) for t in run["target"][1:])
    m = glyph_metrics(run)
    assert m["dropped_at_glyph"] == 0 and m["recognized_fraction"] == 0.0
    # why it stopped, by name: one finger pushed to its limit throws the pen out of the grasp
    assert (
        m["drop_cause"] in ("slid", "tilted", "grip lost") and m["drop_cause"] == run["drop_cause"]
    )
    # the glyphs never written have no figures: the evaluation's JSON holds null, not NaN
    unwritten = m["glyphs"]["1:1"]
    assert math.isnan(unwritten["x_err_mm"]), unwritten
    strict = json.loads(dumps(m), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert strict["glyphs"]["1:1"]["x_err_mm"] is None
    plot_text(run, tmp_path / "w.png")  # the picture of a dropped pen still draws
    assert (tmp_path / "w.png").stat().st_size > 0


def test_training_logs_the_writing_picture_and_legibility(tmp_path):
    cfg = make_config(total_frames=64, **{**TINY_TRAIN, "picture_minutes": 0.001})
    trainer = Trainer.create(cfg, SimParams(), tmp_path / "run")
    trainer.train(progress=False)
    trainer.close()
    acc = EventAccumulator(str(tmp_path / "run" / "tb"), size_guidance={"images": 0})
    acc.Reload()
    assert "writing" in acc.Tags()["images"]
    image = acc.Images("writing")[0]
    assert image.step == 64 and image.width > 500 and image.height > 300
    scalars = acc.Tags()["scalars"]
    for tag in ("legibility/digits_recognized", "legibility/digit_rmse_share_median"):
        assert tag in scalars, tag
    recognized = acc.Scalars("legibility/digits_recognized")[0].value
    assert 0 <= recognized <= 10


def test_a_seven_without_its_bar_is_not_a_seven():
    # nearer to the "7" than to any other digit, but a reader sees a slash
    pts, paths = _drawn("7")
    diagonal = pts[pts[:, 1] < pts[:, 1].max() - 1e-4]
    check = legibility("7", diagonal, pts[: len(diagonal)], paths)
    assert check.distance > MAX_DISTANCE and not check.recognized


@pytest.mark.parametrize("font", ["rowmans", "scripts", "cursive", "timesi", "greeks"])
def test_digits_written_in_another_hand_are_read_as_themselves(font):
    """Another route than the templates: the digits of other Hershey fonts (roman, script,
    cursive, italic, Greek), drawn with their pen lifts, are each nearest their own digit."""
    for digit in DIGITS:
        paths = list(text_stroke(digit, height=0.015, max_extent=1.0, font=font).paths)
        pts, steps = pen_samples(paths, 5e-4)  # a sample every 0.5 mm, a lift between paths
        assert read_glyph(pts, DIGITS, steps)[0] == digit, f"{font} {digit}"


def test_a_line_drawn_either_way_is_the_same_shape():
    bar = np.stack([np.linspace(0, 0.01, 50), np.zeros(50)], axis=1)
    assert cloud_distance(cloud([bar]), cloud([bar[::-1]])) < 1e-9
    steep = bar[:, ::-1]  # the same bar upright: a different shape
    assert cloud_distance(cloud([bar]), cloud([steep])) > MAX_DISTANCE


def test_pen_lifts_come_from_the_skipped_steps_or_from_long_jumps():
    a = np.stack([np.linspace(0, 0.01, 20), np.zeros(20)], axis=1)
    b = a + [0.0, 0.01]
    drawn = np.concatenate([a, b])
    steps = np.concatenate([np.arange(20), np.arange(30, 50)])
    assert [len(p) for p in pen_down_stretches(drawn, steps)] == [20, 20]
    assert [len(p) for p in pen_down_stretches(drawn)] == [20, 20]  # a 10 mm jump in 10 mm
    assert len(pen_down_stretches(drawn, np.arange(40))) == 1  # no step skipped: one line
    with pytest.raises(ParameterError, match="39 steps for a drawing of 40"):
        pen_down_stretches(drawn, np.arange(39))


def test_digit_episodes_repeat_each_digit_with_its_own_noise_and_episode_zero_is_the_rollout():
    """`inhand evaluate --episodes N`: episode k is environments k * n .. of one batch of the
    digits repeated (exactly that batch's figures); episode 0 has the seeds of the one-episode
    rollout: its first steps are the same to round-off (1e-8 m over 20 steps), where episode 1's
    own sensor noise moves the tip by 0.3 mm. Over a whole digit the closed loop does not repeat
    bit for bit in a larger batch (the policy's and the estimator's batched arithmetic rounds
    differently, and the loop amplifies it: the shipped writer's 1 at 3.95% against 4.65%), so
    only the first steps are compared; the other episodes differ, and the medians and counts
    are theirs."""
    from writing_rl.learn.evaluate import digit_episodes, metrics, rollout, subset

    actor, config, params = load_policy(SHIPPED)
    digits = ("1", "7")
    report, run = digit_episodes(actor, params, config, episodes=3, digits=digits)
    batch = rollout(actor, params, config, digits * 3)
    single = rollout(actor, params, config, digits)
    for k in range(3):
        same = metrics(subset(batch, [2 * k, 2 * k + 1]))
        for d in digits:
            assert report[d]["episodes"]["rmse_share"][k] == same[d]["rmse_share"]
    for d in digits:
        eps = report[d]["episodes"]
        assert report[d]["rmse_share"] == eps["rmse_share"][0]
    for i in range(len(digits)):  # episode 0 (row i) has the single rollout's seeds; 1 not
        first = slice(0, 20)
        assert np.abs(batch["tip"][i, first] - single["tip"][i, first]).max() < 1e-6
        assert np.abs(batch["tip"][i + 2, first] - single["tip"][i, first]).max() > 1e-4
    for d in digits:
        eps = report[d]["episodes"]
        assert len(eps["rmse_share"]) == 3 and len(set(eps["rmse_share"])) == 3
        assert report[d]["rmse_share_median"] == float(np.median(eps["rmse_share"]))
        assert report[d]["recognized_episodes"] == sum(eps["recognized"])
    assert run["strokes"] == digits and run["tip"].shape[0] == 2
    with pytest.raises(Exception, match="episodes = 0"):
        digit_episodes(actor, params, config, episodes=0, digits=digits)


def test_the_legibility_benchmark_reads_other_hands_and_the_eyes_labels_beside_the_chamfer():
    """`inhand bench legibility`: the check against another font and the digits read by eye,
    with the chamfer check it replaced measured the same way."""
    from writing_rl.apps.bench_legibility import bench_legibility

    result = bench_legibility(fonts=("scripts",), augmented=1)
    fonts = result["other_fonts"]
    assert fonts["drawings"] == 20 and set(fonts) == {"drawings", "cloud", "chamfer"}
    assert fonts["cloud"]["per_font"]["scripts"] >= fonts["chamfer"]["per_font"]["scripts"]
    eye = result["read_by_eye"]
    assert eye["drawings"] == 150 and eye["eye_read"] == 115
    # the check's nearest glyph is the eye's reading wherever the eye read one; the chamfer's
    # was not (it took clear 5s for 6s)
    assert eye["cloud"]["nearest_is_the_eyes_reading"] == 115
    assert eye["chamfer"]["nearest_is_the_eyes_reading"] < 110
    assert eye["cloud"]["agrees_with_the_eye"] > eye["chamfer"]["agrees_with_the_eye"]
