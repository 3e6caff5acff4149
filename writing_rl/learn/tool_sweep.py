"""`inhand tools`: a policy, zero-shot, on pens it was not trained on (the paper's Sec. V-D).

The paper's real hand wrote with tools of other radius, length, mass and friction than the one
it was trained with. Here the simulated pen's properties are swept one at a time across and
beyond the domain-randomization range the policy was trained on (`sim.randomization`: a field
declared with `randomize=w` is drawn from v (1 +- w)), and in a few combinations; every other
parameter stays nominal and nothing is randomized. Each setting's pen is grasped afresh (the
grasp's own procedure) and the policy writes the small circle and the heart, `episodes` times
each, each episode with its own sensor noise.

A value is named by its place against the range: `steps` in units of the randomization
half-width w (0: nominal, +-1: the range's edges, +-1.5: half as far again outside). Per
value and stroke: Table I's errors (mm; each episode's over its pen-down steps, then the mean
over episodes), the contact fraction and the tip force's mean and spread (N), likewise; the
fractions of episodes that completed and in which the grasp held (not ended by the grasp
sliding, the pen tilting or the grip lost); the grasp's largest slide on the pen (mm) and the
pen's largest tilt (deg), over all episodes; and every episode's end.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from writing_rl.errors import InhandError, ParameterError
from writing_rl.json_text import dumps
from writing_rl.learn.evaluate import load_policy, metrics, rollout, subset
from writing_rl.sim.params import SimParams
from writing_rl.sim.randomization import randomization_ranges, randomization_table

PROPERTIES = ("radius", "length", "mass", "pad_friction", "tip_friction")
"""The pen's properties swept (`PenParams` fields, all randomized in training)."""
STEPS = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
"""Values in units of the randomization half-width: well inside to 1.5x outside, each side."""
COMBINATIONS = {
    "short_heavy": {"length": -1.5, "mass": 1.5},
    "long_light": {"length": 1.5, "mass": -1.5},
    "slippery": {"pad_friction": -1.5, "tip_friction": -1.5},
}
"""A few pens that differ in more than one way, as `property -> steps`."""
STROKES = ("circle_small", "heart")
GRASP_FAILURES = ("slid", "tilted", "grip lost")
"""End causes (`writing_rl.task.writing_task.END_CAUSES`) that mean the grasp did not hold."""
WITHIN_RANGE_LIMIT = 1.5
"""The issue's goal: inside the range the small circle's error within 1.5x of nominal."""
INTERVAL_LEVEL = 0.9
"""The ratios' bootstrap intervals (over episodes, `ratio_interval`) cover this share."""
_BOOTSTRAP_DRAWS = 4000


def _resampled_means(errors, rng: np.random.Generator) -> np.ndarray | None:
    """`_BOOTSTRAP_DRAWS` means of `errors` resampled with replacement (non-finite ones
    dropped); None with fewer than two finite ones."""
    a = np.asarray([e for e in errors if math.isfinite(e)], dtype=float)
    return rng.choice(a, (_BOOTSTRAP_DRAWS, len(a))).mean(axis=1) if len(a) >= 2 else None


def _percentile_interval(samples: np.ndarray, level: float) -> list[float]:
    tail = 100 * (1 - level) / 2
    return [float(v) for v in np.percentile(samples, [tail, 100 - tail])]


def mean_interval(errors, level: float = INTERVAL_LEVEL, seed: int = 0):
    """A bootstrap percentile interval (`level`) of the mean of per-episode `errors` (mm;
    non-finite ones dropped); None with fewer than two finite episodes."""
    means = _resampled_means(errors, np.random.default_rng(seed))
    return None if means is None else _percentile_interval(means, level)


def ratio_interval(errors, nominal_errors, level: float = INTERVAL_LEVEL, seed: int = 0):
    """A bootstrap percentile interval (`level`) of mean(`errors`) / mean(`nominal_errors`),
    each resampled over its own episodes (per-episode errors, mm; non-finite ones dropped):
    how far the episodes' sensor noise alone moves a ratio of a few episodes. None with
    fewer than two finite episodes on either side."""
    rng = np.random.default_rng(seed)
    num, den = _resampled_means(errors, rng), _resampled_means(nominal_errors, rng)
    return None if num is None or den is None else _percentile_interval(num / den, level)


@dataclass(frozen=True)
class Setting:
    """One pen: a name, its changes as `property -> steps` and the resulting values."""

    name: str
    steps: dict[str, float]
    values: dict[str, float]
    inside: bool = True
    """Every changed property within the randomization range the policy trained on."""


def half_widths(params: SimParams) -> dict[str, float]:
    """`property` -> its randomization half-width w (relative) for the swept pen properties."""
    table = {row.name: row.width for row in randomization_table(params) if row.section == "pen"}
    missing = [p for p in PROPERTIES if p not in table]
    if missing:
        raise InhandError(f"pen properties {missing} are not randomized: nothing to sweep around")
    return {p: table[p] for p in PROPERTIES}


def make_setting(name: str, steps: dict[str, float], params: SimParams, scale: float) -> Setting:
    """The pen `params.pen` with each property moved by `steps` half-widths (times the run's
    randomization `scale`); `inside` from the range training drew from (clipped, as the draws
    are, to the field's allowed range). A value outside the allowed range is refused when the
    setting's parameters are made (`pen_params`)."""
    widths = half_widths(params)
    ranges = randomization_ranges(params, scale)
    values, inside = {}, True
    for prop, k in steps.items():
        if prop not in widths:
            raise InhandError(f"unknown pen property {prop!r}: expected one of {PROPERTIES}")
        if not math.isfinite(k):
            raise InhandError(f"tool setting {name}: {prop} steps = {k!r} is not a number")
        values[prop] = float(getattr(params.pen, prop) * (1.0 + k * widths[prop] * scale))
        lo, hi = ranges[f"pen.{prop}"]
        inside &= bool(lo * (1 - 1e-9) <= values[prop] <= hi * (1 + 1e-9))
    return Setting(name, dict(steps), values, inside)


def settings(
    params: SimParams,
    scale: float = 1.0,
    properties=PROPERTIES,
    steps=STEPS,
    combinations: dict | None = None,
) -> list[Setting]:
    """The sweep: each property alone at each of `steps` (the nominal pen once, first), then
    the `combinations` (default `COMBINATIONS`)."""
    out = [make_setting("nominal", {}, params, scale)]
    for prop in properties:
        for k in steps:
            if k != 0.0:
                out.append(make_setting(f"{prop}{k:+g}", {prop: k}, params, scale))
    for name, combo in (COMBINATIONS if combinations is None else combinations).items():
        out.append(make_setting(name, combo, params, scale))
    return out


def pen_params(params: SimParams, setting: Setting) -> SimParams:
    """`params` with the setting's pen; the grasp height is kept inside a shorter pen."""
    pen = dict(setting.values)
    length = pen.get("length", params.pen.length)
    lo, hi = params.pen.tip_length + 0.01, length - 0.01
    pen["grasp_height"] = float(np.clip(params.pen.grasp_height, lo, hi))
    try:
        return params.replace(pen=pen)
    except ParameterError as e:
        raise InhandError(f"tool setting {setting.name}: {e}") from None


def _summary(per_episode: list[dict]) -> dict:
    """One stroke's figures over its episodes (means, and the end causes counted)."""

    def mean(key):
        vals = [m[key] for m in per_episode if math.isfinite(m[key])]
        return float(np.mean(vals)) if vals else float("nan")

    ends = [
        m["end_cause"] or ("completed" if m["completed"] else "unfinished") for m in per_episode
    ]
    return {
        **{
            k: mean(k)
            for k in (
                "x_err_mm",
                "y_err_mm",
                "rmse_mm",
                "contact_fraction",
                "f_ext_mean_N",
                "f_ext_std_N",
            )
        },
        **{
            k: max((m[k] for m in per_episode), default=math.nan)
            for k in ("max_slide_mm", "max_tilt_deg")
        },
        "err_mm": mean("x_err_mm") / 2 + mean("y_err_mm") / 2,
        "err_mm_episodes": [m["x_err_mm"] / 2 + m["y_err_mm"] / 2 for m in per_episode],
        "completed": float(np.mean([m["completed"] for m in per_episode])),
        "held": float(np.mean([c not in GRASP_FAILURES for c in ends])),
        "end_causes": dict(Counter(ends)),
    }


def measure(actor, params: SimParams, config, setting: Setting, episodes: int) -> dict:
    """The policy on one pen: `STROKES` x `episodes` in one batch (environment
    k * len(STROKES) + i is episode k of stroke i, seeded as `rollout` seeds it)."""
    run = rollout(actor, pen_params(params, setting), config, STROKES * episodes)
    n = len(STROKES)
    per = [metrics(subset(run, list(range(k * n, (k + 1) * n)))) for k in range(episodes)]
    return {
        "name": setting.name,
        "steps": setting.steps,
        "values": setting.values,
        "inside_range": setting.inside,
        "strokes": {s: _summary([p[s] for p in per]) for s in STROKES},
    }


def sweep(
    path: str | Path,
    episodes: int = 9,
    properties=PROPERTIES,
    steps=STEPS,
    combinations: dict | None = None,
    progress: bool = True,
) -> dict:
    """The whole sweep for the policy at `path`: per setting `measure`'s figures, and the
    summary (`summarize`)."""
    if episodes < 1:
        raise InhandError(f"episodes = {episodes}: expected at least 1")
    unknown = [p for p in properties if p not in PROPERTIES]
    if unknown:
        raise InhandError(f"unknown pen properties {unknown}: expected some of {PROPERTIES}")
    actor, config, params = load_policy(path)
    scale = config.randomize
    if scale <= 0:
        raise InhandError(f"{path}: trained without randomization: there is no range to sweep")
    todo = settings(params, scale, properties, steps, combinations)
    for setting in todo:  # every pen valid before any is measured
        pen_params(params, setting)
    rows = []
    for setting in tqdm(todo, desc="tools", disable=not progress):
        rows.append(measure(actor, params, config, setting, episodes))
    return {
        "checkpoint": str(path),
        "episodes": episodes,
        "strokes": list(STROKES),
        "nominal": {p: float(getattr(params.pen, p)) for p in PROPERTIES},
        "randomization": {
            p: [float(v) for v in randomization_ranges(params, scale)[f"pen.{p}"]]
            for p in PROPERTIES
        },
        "settings": rows,
        "summary": summarize(rows),
    }


def summarize(rows: list[dict]) -> dict:
    """Against the nominal pen (the first row): the small circle's largest error ratio inside
    the range (the goal: <= `WITHIN_RANGE_LIMIT`); each row's ratio's bootstrap interval over
    episodes (`ratio_interval`; None where a row has no per-episode errors, or fewer than
    two) and the settings inside the range over the goal beyond that noise (the interval's
    low end above it) or within it (the ratio above, the low end not); the settings inside
    the range where an episode ended early (and why); the worst setting; and per property how
    far out it still writes (`writes`: most episodes of each stroke completed, the small
    circle within 1.5x nominal), in half-widths."""
    nominal = rows[0]["strokes"]["circle_small"]["err_mm"]

    def writes(row) -> bool:
        m = row["strokes"]["circle_small"]
        done = all(row["strokes"][s]["completed"] > 0.5 for s in row["strokes"])
        return done and m["err_mm"] <= WITHIN_RANGE_LIMIT * nominal

    inside = [r for r in rows if r["inside_range"]]
    ratio = {r["name"]: r["strokes"]["circle_small"]["err_mm"] / nominal for r in rows}

    def completed(r) -> float:
        return float(np.mean([m["completed"] for m in r["strokes"].values()]))

    worst = min(rows, key=lambda r: (completed(r), -ratio[r["name"]]))  # fewest completed
    reach = {}
    for prop in PROPERTIES:
        alone = [r for r in rows if list(r["steps"]) == [prop]]
        if not alone:
            continue
        sides = {}
        for side, sign in (("low", -1), ("high", 1)):
            ok = [0.0]
            for r in sorted(alone, key=lambda r: abs(r["steps"][prop])):
                k = r["steps"][prop]
                if k * sign <= 0:
                    continue
                if not writes(r):
                    break
                ok.append(k)
            sides[side] = ok[-1]
        reach[prop] = sides
    nominal_eps = rows[0]["strokes"]["circle_small"].get("err_mm_episodes", [])
    interval = {
        r["name"]: ratio_interval(r["strokes"]["circle_small"].get("err_mm_episodes", []),
                                  nominal_eps)
        for r in rows
    }  # fmt: skip
    known = [r["name"] for r in inside if r is not rows[0] and interval[r["name"]]]
    return {
        "nominal_circle_small_err_mm": nominal,
        "within_range_max_ratio": max(ratio[r["name"]] for r in inside),
        "within_range_goal_met": all(ratio[r["name"]] <= WITHIN_RANGE_LIMIT for r in inside),
        "ratio_interval_level": INTERVAL_LEVEL,
        "ratio_intervals": interval,
        "within_range_over_beyond_noise": [n for n in known if interval[n][0] > WITHIN_RANGE_LIMIT],
        "within_range_over_within_noise": [
            n for n in known if interval[n][0] <= WITHIN_RANGE_LIMIT < ratio[n]
        ],
        "within_range_ended_early": {
            r["name"]: {s: m["end_causes"] for s, m in r["strokes"].items() if m["completed"] < 1.0}
            for r in inside
            if any(m["completed"] < 1.0 for m in r["strokes"].values())
        },
        "worst": {
            "name": worst["name"],
            "ratio": ratio[worst["name"]],
            "completed": completed(worst),
            "end_causes": {s: m["end_causes"] for s, m in worst["strokes"].items()},
        },
        "still_writes_steps": reach,
    }


def markdown(report: dict) -> str:
    """One table of every setting, and the summary's lines."""
    s = report["summary"]
    lines = [
        f"Pen sweep of {report['checkpoint']} ({report['episodes']} episodes per stroke; "
        f"err = mean of Table I's x and y errors, mm; steps in randomization half-widths, "
        "|steps| <= 1 inside the range trained on; the ratio's bracket: its "
        f"{100 * s.get('ratio_interval_level', INTERVAL_LEVEL):.0f}% bootstrap interval over "
        "the episodes).",
        "",
        "| setting | values | inside | circle_small err | ratio | heart err | contact "
        "| f_ext N | held | max slide mm | max tilt deg | ends |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    nominal = s["nominal_circle_small_err_mm"]
    for r in report["settings"]:
        c, h = r["strokes"]["circle_small"], r["strokes"]["heart"]
        values = ", ".join(f"{p} {v:.4g}" for p, v in r["values"].items()) or "nominal"
        ends = "; ".join(
            f"{s}: " + ", ".join(f"{k} {n}" for k, n in r["strokes"][s]["end_causes"].items())
            for s in r["strokes"]
        )
        lines.append(
            f"| {r['name']} | {values} | {'yes' if r['inside_range'] else 'no'} | "
            f"{c['err_mm']:.2f} | {c['err_mm'] / nominal:.2f}{_interval_text(s, r['name'])} | "
            f"{h['err_mm']:.2f} | "
            f"{(c['contact_fraction'] + h['contact_fraction']) / 2:.2f} | "
            f"{c['f_ext_mean_N']:.2f} +- {c['f_ext_std_N']:.2f} | "
            f"{min(c['held'], h['held']):.2f} | {max(c['max_slide_mm'], h['max_slide_mm']):.1f} | "
            f"{max(c['max_tilt_deg'], h['max_tilt_deg']):.0f} | {ends} |"
        )
    reach = ", ".join(
        f"{p} {v['low']:+g} .. {v['high']:+g}" for p, v in s["still_writes_steps"].items()
    )
    lines += [
        "",
        f"Inside the randomization range the small circle's error is at most "
        f"{s['within_range_max_ratio']:.2f}x nominal ({nominal:.2f} mm; goal <= "
        f"{WITHIN_RANGE_LIMIT}x: {'met' if s['within_range_goal_met'] else 'not met'}).",
        "Over the goal inside the range beyond the episodes' noise (the interval's low end above "
        f"{WITHIN_RANGE_LIMIT}x): {_names(s.get('within_range_over_beyond_noise'))}; over it "
        f"within the noise: {_names(s.get('within_range_over_within_noise'))}.",
        "Inside the range, episodes ended early at: "
        + (
            "; ".join(
                f"{name} ({', '.join(f'{k}: {v}' for k, v in ends.items())})"
                for name, ends in s["within_range_ended_early"].items()
            )
            or "none"
        )
        + ".",
        f"Still writes (most episodes of each stroke completed, the small circle within "
        f"{WITHIN_RANGE_LIMIT}x nominal) out to, in half-widths: {reach}.",
        f"Worst setting (fewest episodes completed): {s['worst']['name']} "
        f"({100 * s['worst']['completed']:.0f}% completed, the small circle "
        f"{s['worst']['ratio']:.2f}x nominal; episodes: {s['worst']['end_causes']}).",
    ]
    return "\n".join(lines) + "\n"


def _names(names) -> str:
    return ", ".join(names or []) or "none"


def _interval_text(summary: dict, name: str) -> str:
    interval = summary.get("ratio_intervals", {}).get(name)
    return "" if interval is None else f" ({interval[0]:.2f}-{interval[1]:.2f})"


UNITS = {"radius": ("mm", 1e3), "length": ("mm", 1e3), "mass": ("g", 1e3)}


def plot_property(report: dict, prop: str, path: str | Path) -> None:
    """Error against value for one property (both strokes), the randomization range shaded,
    nominal and 1.5x nominal marked, episodes that did not complete marked with a cross; below,
    the contact fraction and the share of episodes whose grasp held."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [report["settings"][0]] + [r for r in report["settings"] if list(r["steps"]) == [prop]]
    unit, factor = UNITS.get(prop, ("", 1.0))
    nominal_value = report["nominal"][prop]
    rows.sort(key=lambda r: r["values"].get(prop, nominal_value))
    x = np.array([r["values"].get(prop, nominal_value) for r in rows]) * factor
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6, 5.8), sharex=True)
    lo, hi = np.array(report["randomization"][prop]) * factor
    for ax in (top, bottom):
        ax.axvspan(lo, hi, color="tab:green", alpha=0.12, label="randomization range")
        ax.axvline(nominal_value * factor, color="gray", lw=0.8, ls=":")
    nominal = report["summary"]["nominal_circle_small_err_mm"]
    for stroke, color in zip(report["strokes"], ("tab:blue", "tab:orange"), strict=False):
        err = np.array([r["strokes"][stroke]["err_mm"] for r in rows])
        top.plot(x, err, "o-", color=color, label=stroke)
        bars = [mean_interval(r["strokes"][stroke].get("err_mm_episodes", [])) for r in rows]
        if all(b is not None for b in bars):  # the episodes' spread of each mean
            lo, hi = np.array(bars).T
            top.errorbar(x, err, yerr=[err - lo, hi - err], fmt="none", ecolor=color,
                         capsize=3, lw=1)  # fmt: skip
        failed = np.array([r["strokes"][stroke]["completed"] < 1 for r in rows])
        top.plot(x[failed], err[failed], "x", color="tab:red", ms=12, mew=2)
        contact = [r["strokes"][stroke]["contact_fraction"] for r in rows]
        bottom.plot(x, contact, "o-", color=color, label=f"{stroke} contact")
        held = [r["strokes"][stroke]["held"] for r in rows]
        bottom.plot(x, held, "s--", color=color, alpha=0.6, label=f"{stroke} grasp held")
    top.axhline(WITHIN_RANGE_LIMIT * nominal, color="tab:blue", lw=0.8, ls="--")
    top.set_ylabel("Table I error, mean of x and y (mm)")
    top.set_title(
        f"pen {prop}: the policy zero-shot (x: an episode did not complete;\n"
        f"bars: the mean's {100 * INTERVAL_LEVEL:.0f}% bootstrap interval over the episodes;\n"
        f"dashed: {WITHIN_RANGE_LIMIT}x the nominal small circle)",
        fontsize=9,
    )
    top.legend(fontsize=7)
    bottom.set_ylim(-0.05, 1.05)
    bottom.set_ylabel("fraction")
    bottom.set_xlabel(f"pen {prop}" + (f" ({unit})" if unit else ""))
    bottom.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_sweep(report: dict, out: str | Path) -> list[Path]:
    """`out` (JSON), `out`.md beside it, and `<stem>_<property>.png` per property swept."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dumps(report, indent=2))
    written = [out, out.with_suffix(".md")]
    written[1].write_text(markdown(report))
    for prop in PROPERTIES:
        if any(list(r["steps"]) == [prop] for r in report["settings"]):
            png = out.with_name(f"{out.stem}_{prop}.png")
            plot_property(report, prop, png)
            written.append(png)
    return written


__all__ = ["COMBINATIONS", "PROPERTIES", "STEPS", "STROKES", "settings", "sweep", "write_sweep"]
