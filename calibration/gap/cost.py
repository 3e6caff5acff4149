"""What the taxel gap workflow costs against the length of its recordings: `inhand bench gap-cost`.

The issue's recordings are four minute-long presses at 100 Hz (6001 frames each, 27 presses of
1 s holds); a user's may be shorter or longer. `bench_gap_cost` times `run_gap` on recordings
of each of several durations, the press count growing with the duration (the same press
density, `PRESSES_PER_MINUTE`), once with nothing hidden (a control) and once with creep and
hysteresis hidden (the expensive path: both are named, creep's time constant profiled). The
cost grows no faster than linearly where the log-log slope of wall time against frames
(`slope`, a least-squares line through the durations' points) is at most 1; `s_per_kframe`
says what a given recording length costs. The workflow's own count of the frames its fits
simulated (`passes`: over the recordings' frames, `work_slope`) tells a search that grows with
the length (more fits, more iterations: `work_slope` above 1) from a simulation that costs more
per frame (`us_per_simulated_frame` growing with the length: the wall `slope` above
`work_slope`).
"""

from __future__ import annotations

import math
import time

import numpy as np

from calibration.errors import CalibrationError
from calibration.record_sim import record_tactile_press
from writing_rl.sim.params import SimParams

PRESSES_PER_MINUTE = 27
"""The issue's recordings: 27 presses (the `gap` pattern, 1 s holds) in 60 s."""
HIDDEN = {"taxel_creep": 0.2, "taxel_hysteresis": 0.04}
"""The expensive case: both named, creep's time constant profiled."""
CASES = {"control": {}, "creep_hysteresis": HIDDEN}


def presses_in(duration_s: float) -> int:
    """The presses of a recording of `duration_s`: `PRESSES_PER_MINUTE`, at least two."""
    return max(2, round(PRESSES_PER_MINUTE * duration_s / 60.0))


def gap_cost_recordings(
    params: SimParams, duration_s: float, effects: dict, recordings: int = 4, rate_hz: float = 100.0
) -> list:
    """`recordings` tactile presses of `duration_s` at `rate_hz` (frames: duration x rate + 1),
    `presses_in(duration_s)` presses, `effects` hidden, the curve the configured one (no
    per-taxel spread: the cost, not the fit, is measured)."""
    presses = presses_in(duration_s)
    return [
        record_tactile_press(
            params,
            seed=i,
            pattern="gap",
            presses=presses,
            duration=duration_s,
            rate_hz=rate_hz,
            curve_spread=0.0,
            effects=dict(effects),
        )
        for i in range(recordings)
    ]


def loglog_slope(frames: list[int], seconds: list[float]) -> float:
    """The least-squares slope of log(seconds) against log(frames) (1 = linear cost)."""
    if len(frames) < 2 or len(set(frames)) < 2:
        raise CalibrationError("a slope needs at least two different frame counts")
    if min(seconds) <= 0 or min(frames) <= 0:
        raise CalibrationError(f"frames {frames} and seconds {seconds}: expected positive numbers")
    return float(np.polyfit(np.log(frames), np.log(seconds), 1)[0])


def bench_gap_cost(
    params: SimParams,
    durations_s: tuple[float, ...] = (15.0, 30.0, 60.0),
    recordings: int = 4,
    rate_hz: float = 100.0,
    cases: dict[str, dict] | None = None,
    repeats: int = 1,
) -> dict:
    """`run_gap`'s wall time (s) on `recordings` presses of each duration, per case (`CASES`:
    a control, creep with hysteresis hidden). Per case and duration: `frames` (one
    recording's), `presses`, `run_gap_s`, `s_per_kframe` (wall time over every recording's
    frames, per thousand), `named`, `passes` (the frames the taxel fits simulated over the
    recordings' frames) and `us_per_simulated_frame`; per case the log-log `slope` of wall time
    against frames, `linear_or_better` (slope <= 1.05: a few percent of timing noise), the
    `work_slope` of the simulated frames against frames, and `within_5_min_at_60s` where 60 s
    is among the durations (the issue's goal). Each point is timed `repeats` times; the
    median is reported (`run_gap_s`), every run in `run_gap_s_all`."""
    from calibration.gap.workflow import run_gap

    durations = [float(d) for d in durations_s]
    if len(durations) < 2 or any(not math.isfinite(d) or d < 2.0 for d in durations):
        raise CalibrationError(f"durations {durations_s}: expected two or more, each >= 2 s")
    if sorted(set(durations)) != durations:
        raise CalibrationError(f"durations {durations_s}: expected increasing, no repeats")
    if repeats < 1:
        raise CalibrationError(f"repeats = {repeats}: expected at least 1")
    if recordings < 2:
        raise CalibrationError(
            f"recordings = {recordings}: the workflow holds the last one out (at least 2)"
        )
    out: dict = {"recordings": recordings, "rate_hz": rate_hz, "repeats": repeats, "cases": {}}
    for name, effects in (CASES if cases is None else cases).items():
        rows = []
        for d in durations:
            recs = gap_cost_recordings(params, d, effects, recordings, rate_hz)
            walls = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                report = run_gap(recs, params, 2, progress=False)
                walls.append(time.perf_counter() - t0)
            wall = float(np.median(walls))
            frames = int(len(recs[0].t))
            work = report["taxel_work"]
            rows.append(
                {
                    "duration_s": d,
                    "frames": frames,
                    "presses": presses_in(d),
                    "run_gap_s": wall,
                    "run_gap_s_all": walls,
                    "s_per_kframe": 1000.0 * wall / (frames * recordings),
                    "passes": work["passes"],
                    "us_per_simulated_frame": 1e6 * wall / max(work["simulated_frames"], 1),
                    "named": sorted(e["name"] for e in report["effects"]),
                }
            )
        slope = loglog_slope([r["frames"] for r in rows], [r["run_gap_s"] for r in rows])
        work_slope = loglog_slope(
            [r["frames"] for r in rows], [r["passes"] * r["frames"] for r in rows]
        )
        case = {"rows": rows, "slope": slope, "linear_or_better": slope <= 1.05,
                "work_slope": work_slope}  # fmt: skip
        at60 = [r for r in rows if r["duration_s"] == 60.0]
        if at60:
            case["within_5_min_at_60s"] = at60[0]["run_gap_s"] <= 300.0
        out["cases"][name] = case
    return out
