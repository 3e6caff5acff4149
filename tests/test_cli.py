from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from writing_rl.apps.cli import main


def test_sim_demo_writes_picture_and_summary(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["sim-demo", "--out", str(out), "--circles", "1", "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("force_mode_mean_N", "force_mode_std_N", "pen_slip_mm", "mujoco_warnings"):
        assert key in summary
    assert abs(summary["force_mode_mean_N"] - 0.5) < 0.05  # the issue's 10%
    assert summary["pen_slip_mm"] < 3.0
    assert sum(summary["mujoco_warnings"].values()) == 0
    png = (out / "sim_demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert json.loads((out / "params.json").read_text())["hand"]["kp"][0] == 33.9


def test_bench_sim_prints_one_json_object(capsys):
    assert main(["bench", "sim", "--json", "--steps", "5", "--repeats", "1"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["raw_steps_per_s"] > 0 and result["full_steps_per_s"] > 0
    assert result["ratio"] == pytest.approx(result["raw_steps_per_s"] / result["full_steps_per_s"])


def test_bench_env_prints_the_issue_keys(capsys):
    args = ["bench", "env", "--json", "--num-envs", "1", "2", "--env-steps", "20"]
    assert main(args + ["--repeats", "1", "--pool-size", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert [r["num_envs"] for r in result["results"]] == [1, 2]
    for r in result["results"]:
        assert r["steps_per_s"] > 0 and r["raw_physics_steps_per_s"] > 0
        assert r["ratio"] == pytest.approx(r["raw_physics_steps_per_s"] / r["steps_per_s"])
        assert sum(r["time_share"].values()) == pytest.approx(1.0)


def test_estimate_writes_the_report_shape_and_a_plot(tmp_path, capsys):
    out, png = tmp_path / "est.json", tmp_path / "est.png"
    args = ["estimate", "--json", str(out), "--plot", str(png), "--steps", "12", "--quiet"]
    assert main(args + ["--scenarios", "nominal", "contact_loss"]) == 0
    report = json.loads(out.read_text())
    for formulation in ("default", "paper"):
        for scenario in ("nominal", "contact_loss"):
            metrics = report["formulations"][formulation][scenario]
            assert set(metrics) == {"axis_deg", "ext_pos_mm", "ext_force_N", "int_pos_mm"}
            assert all(set(v) == {"median", "p95"} for v in metrics.values())
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["estimate", "--scenarios", "sideways", "--quiet"]) == 2


def test_strokes_command_plots_text(tmp_path):
    out = tmp_path / "s.png"
    assert main(["strokes", "--out", str(out), "circle_small", "7", "text:ab"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert main(["strokes", "--out", str(out), "hexagon"]) == 2


def test_bad_parameter_file_fails_before_work(tmp_path, capsys):
    bad = tmp_path / "p.json"
    bad.write_text(json.dumps({"hand": {"kd": -2.0}}))
    out = tmp_path / "demo"
    assert main(["sim-demo", "--params", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "hand.kd = -2.0" in err and "allowed" in err
    assert not (out / "summary.json").exists()


def test_console_script_is_installed():
    proc = subprocess.run(
        [sys.executable, "-m", "writing_rl.apps.cli", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and "sim-demo" in proc.stdout and "bench" in proc.stdout


def test_a_misspelt_boolean_option_is_refused_not_read_as_false(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--run", str(tmp_path / "r"), "--evaluate", "ture"])
    assert exit_.value.code == 2
    assert "'ture' is not a boolean" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_evaluate_never_rewrites_the_shipped_evaluation(tmp_path):
    from writing_rl.apps.cli import evaluation_path
    from writing_rl.learn.evaluate import SHIPPED

    assert evaluation_path(SHIPPED, None) == Path("runs/evaluate-shipped/evaluate.json")
    assert evaluation_path(SHIPPED, "x/e.json") == Path("x/e.json")
    ckpt = tmp_path / "run" / "policy.torchrl"
    assert evaluation_path(ckpt, None) == tmp_path / "run" / "evaluate.json"


def test_resume_refuses_settings_that_would_be_ignored(tmp_path, capsys):
    run = str(tmp_path / "r")
    assert main(["train", "--resume", run, "--preset", "paper"]) == 2
    assert "not --preset" in capsys.readouterr().err
    assert main(["train", "--resume", run, "--lr", "0.001"]) == 2
    assert "not lr" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--preset", "papr"])


def test_what_a_command_prints_is_standard_json_with_null_for_what_is_not_a_number():
    """`inhand write` printed NaN for the glyphs after a dropped pen (not JSON: a strict
    reader refuses it); every command's printed JSON now goes through `_json`."""
    from writing_rl.apps.cli import _json

    text = _json({"12:n": {"x_err_mm": float("nan"), "d": [1.5, float("inf")]}}, indent=2)
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} is not JSON")) == {
        "12:n": {"x_err_mm": None, "d": [1.5, None]}
    }
