"""Bad input on the command line gets one line and exit 2, before any work (issue 21)."""

from __future__ import annotations

import json
import math
import shutil

import pytest

from writing_rl.apps.cli import main
from writing_rl.errors import SimulationInstabilityError
from writing_rl.learn.evaluate import SHIPPED


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("inhand: error:"), err
    return err[0]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "a folder, not a parameter file"),
        (b"\xff\xfe{}", "not UTF-8"),
        (b"[" * 100_000, "nested too deeply"),
        (b'{"tactile": {"rows": 1e400}}', "tactile.rows: expected an integer, got inf"),
        (b'{"hand": {"kp": [1, 2]}}', "hand.kp"),
    ],
)
def test_a_bad_parameter_file_gets_one_line(tmp_path, capsys, content, message):
    path = tmp_path / "params.json"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    assert main(["bench", "sim", "--params", str(path)]) == 2
    line = _one_line(capsys)
    assert message in line and str(path) in line


@pytest.mark.parametrize(
    "setting",
    [
        ["--lr", "inf"],
        ["--clip-epsilon", "-1"],
        ["--entropy-coeff", "nan"],
        ["--max-grad-norm", "-1"],
        ["--init-scale", "inf"],
        ["--seed", "-1"],
        ["--keep-checkpoints", "0"],
        ["--checkpoint-minutes", "nan"],
        ["--randomize", "-0.5"],
        ["--anchor-kl", "-1"],
        ["--collectors", "0"],
        ["--collectors", "3"],  # 256 environments do not split in 3
        ["--workers", "2"],  # without --ray
    ],
)
def test_a_setting_out_of_range_is_refused_before_the_run_folder(tmp_path, capsys, setting):
    run = tmp_path / "run"
    assert main(["train", "--run", str(run), "--quiet", *setting]) == 2
    name = setting[0][2:].replace("-", "_")
    assert f"train.{name} = " in _one_line(capsys)
    assert not run.exists()


def test_a_widened_randomization_names_a_bad_entry_before_the_run_folder(tmp_path, capsys):
    run = tmp_path / "run"
    setting = ["--randomize-widths", "pen.pad_friction=0.4", "pen.mass=2"]
    assert main(["train", "--run", str(run), "--quiet", *setting]) == 2
    assert "pen.mass = 2.0: expected a half-width in [0, 1)" in _one_line(capsys)
    assert not run.exists()


def test_a_kl_anchor_without_a_policy_to_start_from_is_refused_before_the_run_folder(
    tmp_path, capsys
):
    run = tmp_path / "run"
    assert main(["train", "--run", str(run), "--quiet", "--anchor-kl", "1"]) == 2
    assert "give that policy with --init-from" in _one_line(capsys)
    assert not run.exists()


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        (["--ray", "127.0.0.1:1", "--workers", "2"], "no Ray head answers there"),
        (["--ray", "headnode", "--workers", "2"], "expected HEAD_HOST:PORT"),
    ],
)
def test_a_ray_head_that_does_not_answer_is_refused_before_the_run_folder(
    tmp_path, capsys, setting, message
):
    run = tmp_path / "run"
    assert main(["train", "--run", str(run), "--quiet", *setting]) == 2
    assert message in _one_line(capsys)
    assert not run.exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["estimate", "--steps", "-5"], "--steps -5"),
        (["bench", "env", "--num-envs", "0"], "--num-envs 0"),
        (["gap-benchmark", "--seeds", "0"], "--seeds 0"),
        (["gap", "x.npz", "--out", "o", "--max-effects", "-1"], "--max-effects -1"),
        (["record-sim", "joint", "--out", "o.npz", "--seed", "-1"], "--seed -1"),
        (["sim-demo", "--seed", "-2"], "--seed -2"),
        (["tools", "--episodes", "0"], "--episodes 0"),
        (["ablation", "--seeds", "-1"], "--seeds -1"),
        (["ablation", "--frames", "0", "--commands"], "--frames 0"),
        (["ablation", "--strokes", "squiggle", "--commands"], "squiggle"),
        (["bench", "train", "--collectors", "0"], "--collectors / --workers 0"),
    ],
)
def test_a_count_below_its_least_value_is_refused(capsys, argv, message):
    assert main(argv) == 2
    assert message in _one_line(capsys)


def test_a_corrupt_config_beside_a_checkpoint_gets_one_line(tmp_path, capsys):
    shutil.copy(SHIPPED, tmp_path / "policy.torchrl")
    for text, message in (
        ("{", "not valid JSON"),
        ("[]", "not a run's config.json"),
        ('{"train": {"bogus": 1}, "params": {}}', "unknown training settings ['bogus']"),
    ):
        (tmp_path / "config.json").write_text(text)
        assert main(["export", str(tmp_path / "policy.torchrl"), "--out", str(tmp_path / "o")]) == 2
        line = _one_line(capsys)
        assert message in line and str(tmp_path / "config.json") in line


def test_a_blown_up_demo_writes_standard_json_and_fails(tmp_path):
    from writing_rl.apps.demo import write_demo

    summary = {"force_mode_mean_N": math.nan, "tip_trace_extent_mm": [1.0, math.inf]}
    with pytest.raises(SimulationInstabilityError, match="force_mode_mean_N"):
        write_demo({"summary": {**summary, "unstable": True}}, tmp_path)
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["force_mode_mean_N"] is None and saved["tip_trace_extent_mm"] == [1.0, None]
