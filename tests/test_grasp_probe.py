"""`inhand grasp-probe`: the tip's response to scripted finger moves. The hand is symmetric
about its x axis (fingers 2 and 3 at +-60 degrees from finger 1's opposite): mirrored moves must
give mirrored responses, whatever the physics says about their size."""

from __future__ import annotations

import json

import pytest

from writing_rl.apps.cli import main
from writing_rl.apps.grasp_probe import MOVES, grasp_probe, probe_move, probe_task
from writing_rl.sim.params import SimParams


def test_mirrored_moves_give_mirrored_tip_motions():
    task = probe_task(SimParams())
    up, down = probe_move(task, MOVES["translate +y"]), probe_move(task, MOVES["translate -y"])
    assert up["tip_mm"][1] == pytest.approx(-down["tip_mm"][1], abs=0.02)
    assert up["tip_mm"][0] == pytest.approx(down["tip_mm"][0], abs=0.02)
    f = down["pad_force_N"]
    assert up["pad_force_N"] == pytest.approx([f[0], f[2], f[1]], abs=0.02)  # f2 and f3 swap
    assert up["tip_mm"][1] > 0  # the tip goes the way the grasp point went


def test_the_probe_reports_every_move_and_the_cli_prints_it(capsys):
    result = grasp_probe(SimParams(), amplitude=0.001)
    assert set(result["moves"]) == set(MOVES) and result["amplitude_mm"] == pytest.approx(1.0)
    assert set(result["translation_gain"]) == {"+x", "-x", "+y", "-y"}
    assert result["translation_gain"]["+x"] > 0.5  # finger 1 pushes the pen along +x
    assert main(["grasp-probe", "--amplitude", "1"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["translation_gain"] == pytest.approx(result["translation_gain"])
    assert main(["grasp-probe", "--amplitude", "0"]) == 2  # refused in one line
    assert "--amplitude 0.0: expected a finite number >= 0.05" in capsys.readouterr().err
