"""`inhand evaluate` and `inhand write`: a policy writing strokes, measured like Table I.

Each stroke runs in its own environment of one batch (nominal simulator, no randomization),
with the policy's mean action, until the stroke ends or the episode terminates. Metrics, over
the pen-down steps (Table I's definitions): `x_err_mm`, `y_err_mm` (mean absolute error of the
pen tip against the target along x and y), `rmse_mm`, `perimeter_m` (the length the tip
actually drew), `f_ext_mean_N`, `f_ext_std_N` (tip force), `contact_fraction` (pen-down steps
with the tip on the paper), `completed` (the stroke reached its end), and the policy's own
view: `estimate_x_err_mm`, `estimate_y_err_mm`, the mean absolute error of the tip position in
its observation (the pose source's estimate) against the true tip. A policy that closes the
loop on that estimate can track no better than it, on average, unless the estimate's error is
a constant offset.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from writing_rl.errors import InhandError
from writing_rl.json_text import dumps
from writing_rl.learn.networks import make_networks
from writing_rl.learn.traces import new_trace, trace_step
from writing_rl.learn.write import (
    ARM_FOLLOW,
    DEFAULT_SIZE_MM,
    glyph_metrics,
    plot_text,
    write_text,
)
from writing_rl.sim.params import SimParams
from writing_rl.task.legibility import legibility
from writing_rl.task.strokes import DEFAULT_SPEED, DIGITS, SHAPES, make_stroke
from writing_rl.task.writing_task import END_CAUSES, WritingTask

TABLE_I = {  # the paper's simulated results (m for the perimeter, mm for the errors)
    "circle_small": {"perimeter_m": 0.094, "x_err_mm": 0.087, "y_err_mm": 0.074},
    "circle_big": {"perimeter_m": 0.126, "x_err_mm": 0.845, "y_err_mm": 0.515},
    "line": {"perimeter_m": 0.004, "x_err_mm": 0.063, "y_err_mm": 1.726},
    "heart": {"perimeter_m": 0.093, "x_err_mm": 0.613, "y_err_mm": 1.162},
    "eight": {"perimeter_m": 0.122, "x_err_mm": 3.624, "y_err_mm": 3.039},
    "spiral": {"perimeter_m": 0.631, "x_err_mm": 3.227, "y_err_mm": 3.247},
}
SHIPPED = Path(__file__).resolve().parents[1] / "shipped" / "policy.torchrl"


def run_config_path(checkpoint: Path) -> Path:
    """The run's `config.json` for a checkpoint: beside it (a run's `policy.torchrl`, the
    shipped policy) or one folder up (a file under `checkpoints/`)."""
    for folder in (checkpoint.parent, checkpoint.parent.parent):
        if (folder / "config.json").exists():
            return folder / "config.json"
    raise InhandError(f"no config.json beside {checkpoint} or in its parent folder")


def load_policy(path: str | Path):
    """The actor of a training checkpoint (tensors only, `writing_rl.learn.safe_load`: nothing
    is unpickled; corrupt, tampered or non-finite weights are refused) and the run's
    configuration (`config.json` beside the checkpoint or one folder up)."""
    from writing_rl.learn.config import read_run_config
    from writing_rl.learn.safe_load import load_checkpoint

    path = Path(path)
    if not path.exists():
        raise InhandError(f"checkpoint {path} does not exist")
    config, params, _ = read_run_config(run_config_path(path))
    actor, critic, _ = make_networks(config.hidden, config.layers, config.init_scale)
    load_checkpoint(path, {"actor": actor})
    return actor, config, params


def save_actor(checkpoint: str | Path, folder: str | Path, history: str = "") -> Path:
    """Write a run's policy as it is shipped: `folder/policy.torchrl` holding the actor alone
    (its observation normalization included; weights only, no optimizer, critic or random
    state) and the run's `config.json` beside it, so that `load_policy` reads it back. The
    config gets `shipped_from`: the source checkpoint and `history` (how the run came to be)."""
    actor, _, _ = load_policy(checkpoint)
    shipped_from = {"checkpoint": str(checkpoint), "history": history}
    return write_policy(actor, checkpoint, folder, shipped_from)


def write_policy(actor, run_checkpoint: str | Path, folder: str | Path, shipped_from: dict) -> Path:
    """`actor` as a shipped policy: `folder/policy.torchrl` (the actor alone, weights only)
    and the `config.json` of `run_checkpoint`'s run beside it, with `shipped_from` added."""
    from torchrl.checkpoint import Checkpoint

    from writing_rl.learn.config import read_run_config

    _, _, saved = read_run_config(run_config_path(Path(run_checkpoint)))
    saved["shipped_from"] = shipped_from
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "policy.torchrl"
    Checkpoint(format="archive", actor=actor).save(out)
    (folder / "config.json").write_text(json.dumps(saved, indent=2) + "\n")
    return out


def rollout(
    actor,
    params: SimParams,
    config,
    strokes: tuple[str, ...],
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """Every stroke once, one environment each, with the training run's task settings
    (`config`: a TrainConfig) but no randomization; per-step traces [N, T, ...]."""
    cfg = dataclasses.replace(config.task(), strokes=strokes, randomize=0.0, pool_size=1)
    return run_episodes(WritingTask(params, cfg, len(strokes), seed=seed), actor, progress)


def run_episodes(
    task: WritingTask,
    actor,
    progress: bool = False,
    max_steps: int | None = None,
    record=None,
) -> dict:
    """Stroke i in environment i of `task`, from a reset, with the actor's mean action, until
    every stroke ended or terminated (or `max_steps` steps); per-step traces [N, T, ...]
    (`rollout`'s result). `record(task)`, if given, returns more per-step arrays [N, ...] by
    name, traced after each step beside the others."""
    n, cfg = task.num_envs, task.config
    strokes = task.stroke_names
    r = task.reset(strokes=np.arange(n))
    steps = int(task.stroke_len.max()) - 1
    if max_steps is not None:
        steps = min(steps, max_steps)
    active = np.ones(n, dtype=bool)
    ended = np.zeros(n, dtype=bool)  # terminated or unstable before the stroke's end
    rec = new_trace()
    own = set(rec)
    for _ in tqdm(range(steps), desc="evaluate", disable=not progress):
        obs = torch.from_numpy(r.observation)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = actor(TensorDict({"observation": obs}, [n]))["action"].numpy()
        r = task.step(action)
        trace_step(rec, r, task.targets(), active.copy(), task)
        for key, value in (record(task) if record else {}).items():
            if key in own:
                raise ValueError(f"record's {key!r} would overwrite the trace's own")
            rec.setdefault(key, []).append(np.array(value, copy=True))
        ended |= active & (r.terminated | r.unstable)
        active &= ~(r.terminated | r.truncated)
        if not active.any():
            break
    out = {k: np.stack(v, axis=1) for k, v in rec.items() if v}
    # (an environment that ended early keeps stepping while others run: its step counter
    # alone would call it completed)
    out["completed"] = (task.t >= task.stroke_len[task.stroke] - 1) & ~ended
    out["strokes"] = strokes
    out["touch_force"] = cfg.touch_force
    return out


def metrics(run: dict) -> dict[str, dict[str, float]]:
    nan = float("nan")
    out = {}
    for i, name in enumerate(run["strokes"]):
        m = run["active"][i] & run["pen_down"][i]
        tip, tg = run["tip"][i][m], run["target"][i][m]
        err = (tip[:, :2] - tg) * 1000
        est_err = (run["estimate"][i][m][:, :2] - tip[:, :2]) * 1000
        both = m[1:] & m[:-1]
        drawn = np.linalg.norm(np.diff(run["tip"][i][:, :2], axis=0), axis=1)[both].sum()
        f = run["force"][i][m]
        out[name] = {
            "x_err_mm": float(np.abs(err[:, 0]).mean()) if len(err) else nan,
            "y_err_mm": float(np.abs(err[:, 1]).mean()) if len(err) else nan,
            "rmse_mm": float(np.sqrt((err**2).sum(1).mean())) if len(err) else nan,
            "perimeter_m": float(drawn),
            "f_ext_mean_N": float(f.mean()) if len(f) else nan,
            "f_ext_std_N": float(f.std()) if len(f) else nan,
            "contact_fraction": float((f > run["touch_force"]).mean()) if len(f) else 0.0,
            "completed": bool(run["completed"][i]),
            "estimate_x_err_mm": float(np.abs(est_err[:, 0]).mean()) if len(err) else nan,
            "estimate_y_err_mm": float(np.abs(est_err[:, 1]).mean()) if len(err) else nan,
        }
        if "end_cause" in run:  # the grasp over the episode, and why it ended
            out[name].update(grasp_metrics(run, i))
        if name in DIGITS:  # a glyph: how legible (`writing_rl.task.legibility`)
            paths = list(make_stroke(name).paths)
            leg = legibility(name, tip[:, :2], tg, paths, steps=np.nonzero(m)[0])
            out[name].update(leg.as_dict())
    return out


def grasp_metrics(run: dict, i: int) -> dict:
    """Episode `i`'s grasp (a trace recorded with the task): `max_slide_mm` (the grasp's
    furthest slide on the pen), `max_tilt_deg` (the pen's largest tilt from its start), over
    the running steps, `end_cause` (`END_CAUSES`: why it ended early, "unstable" included;
    "" if it ran to its end), and where the trace has the pads' cone use: `pad_on_cone_share`
    (the share of running steps with some pad at `ON_CONE` or more of its friction cone: the
    fingers slide on the pen rather than carry it) and `pad_cone_use_median` (the median over
    those steps of the most-loaded pad's use)."""
    running = run["active"][i]
    if not running.any():
        out = {"max_slide_mm": float("nan"), "max_tilt_deg": float("nan"), "end_cause": ""}
        if "cone_use" in run:
            out.update(pad_on_cone_share=float("nan"), pad_cone_use_median=float("nan"))
        return out
    out = {
        "max_slide_mm": float(1000 * run["slide"][i][running].max()),
        "max_tilt_deg": float(run["tilt_deg"][i][running].max()),
        "end_cause": END_CAUSES[int(run["end_cause"][i][running][-1])],
    }
    if "cone_use" in run:
        most = run["cone_use"][i][running].max(axis=-1)  # [steps]: the most-loaded pad
        out["pad_on_cone_share"] = float(np.mean(most >= ON_CONE))
        out["pad_cone_use_median"] = float(np.median(most))
    return out


ON_CONE = 0.99
"""A pad using this much of its friction cone or more slides (or spins, or rolls) on the pen
(`HandSim.pad_cone_use`; MuJoCo's soft contacts reach 1 only while slipping)."""


def subset(run: dict, rows: list[int]) -> dict:
    """The environments `rows` of a `rollout` result (its per-environment arrays and names)."""
    out = dict(run)
    n = len(run["strokes"])
    for k, v in run.items():
        if isinstance(v, np.ndarray) and v.shape[:1] == (n,):
            out[k] = v[rows]
    out["strokes"] = tuple(run["strokes"][i] for i in rows)
    return out


def digit_episodes(
    actor, params: SimParams, config, episodes: int = 1, digits=DIGITS, progress=False
) -> tuple[dict, dict]:
    """The digits written `episodes` times each, in one batch (episode k of digit i in
    environment k * len(digits) + i: its own seed, so its own sensor noise; episode 0 has the
    seeds of the single-episode `rollout`, and agrees with it to a few percent: in a larger
    batch the closed loop does not repeat bit for bit). Returns (the report's `digits`:
    episode 0's metrics, with more than one episode also `episodes` (per episode:
    `rmse_share`, `recognized`, `read_as`), `rmse_share_median` and `recognized_episodes`;
    the run of episode 0, for the pictures)."""
    if episodes < 1:
        raise InhandError(f"episodes = {episodes}: expected at least 1")
    n = len(digits)
    run = rollout(actor, params, config, tuple(digits) * episodes, progress=progress)
    per = [metrics(subset(run, list(range(k * n, (k + 1) * n)))) for k in range(episodes)]
    report = per[0]
    if episodes > 1:
        for d in digits:
            eps = [p[d] for p in per]
            report[d]["episodes"] = {
                "rmse_share": [e["rmse_share"] for e in eps],
                "recognized": [bool(e["recognized"]) for e in eps],
                "read_as": [e["read_as"] for e in eps],
            }
            report[d]["rmse_share_median"] = float(np.median([e["rmse_share"] for e in eps]))
            report[d]["recognized_episodes"] = int(sum(e["recognized"] for e in eps))
    return report, subset(run, list(range(n)))


def text_run(
    actor,
    params: SimParams,
    config,
    text: str,
    size_mm: float,
    progress=False,
    arm_follow: float = ARM_FOLLOW,
):
    """`text` written glyph by glyph (`writing_rl.learn.write`, the arm following
    `arm_follow` of each glyph), as one run in `rollout`'s form (traces [1, T, ...], the
    line's frame) for `metrics` and `plot_runs`, and its per-glyph legibility
    (`write.glyph_metrics`)."""
    run = write_text(actor, params, config, text, size_mm, progress=progress, arm_follow=arm_follow)
    flat = {k: np.concatenate(run[k])[None] for k in ("tip", "estimate", "target", "pen_down")}
    flat |= {k: np.concatenate(run[k])[None] for k in ("force", "active")}
    flat["completed"] = np.array([bool(run["completed"].all())])
    flat["strokes"] = (f"text:{text}",)
    flat["touch_force"] = run["touch_force"]
    return flat, run


def evaluate_checkpoint(
    path: str | Path,
    text: str = "hello 42",
    progress: bool = True,
    size_mm: float = DEFAULT_SIZE_MM,
    episodes: int = 1,
    glyph_speed_mm_s: float | None = None,
    arm_follow: float = ARM_FOLLOW,
):
    """Report (`shapes`, `digits`, `text`, and the `arm_follow` the text was written with) and
    the runs, for the checkpoint at `path`; the text is written glyph by glyph at cap height
    `size_mm` (`inhand write`'s writer, the arm following `arm_follow` of each glyph); each
    digit `episodes` times (`digit_episodes`: one episode says little, a checkpoint's digit
    count moves by 2 between seeds); digits and text at `glyph_speed_mm_s` (None: the pace
    the policy trained its glyphs at, `TrainConfig.glyph_speed_mm_s`)."""
    if episodes < 1:
        raise InhandError(f"episodes = {episodes}: expected at least 1")
    actor, config, params = load_policy(path)
    if glyph_speed_mm_s is not None:
        if not (math.isfinite(glyph_speed_mm_s) and glyph_speed_mm_s > 0):
            raise InhandError(f"glyph speed = {glyph_speed_mm_s!r}: expected a number of mm/s > 0")
        config = dataclasses.replace(config, glyph_speed_mm_s=float(glyph_speed_mm_s))
    if not text.strip():
        raise InhandError(f"evaluate text {text!r} has nothing to write")
    flat, line = text_run(actor, params, config, text, size_mm, progress, arm_follow)
    digits, digit_run = digit_episodes(actor, params, config, episodes, progress=progress)
    runs = {
        "shapes": rollout(actor, params, config, tuple(SHAPES), progress=progress),
        "digits": digit_run,
        "text": flat,
    }
    report = {k: metrics(v) for k, v in runs.items() if k != "digits"}
    report["digits"] = digits
    legible = glyph_metrics(line)
    report["text"][f"text:{text}"].update(
        {k: legible[k] for k in ("size_mm", "rmse_share_mean", "recognized_fraction", "glyphs")}
    )
    runs["line"] = line
    report["checkpoint"] = str(path)
    task = config.task()
    report["speeds_mm_s"] = {  # the shapes' pace; the digits' and text's (as asked or trained)
        "shapes": 1000.0 * task.speed,
        "glyphs": 1000.0 * task.glyph_pace,
    }
    report["arm_follow"] = arm_follow
    report["table_i"] = TABLE_I
    return report, runs


def markdown(report: dict) -> str:
    lines = [
        "| shape | x_err mm (ours) | x_err mm (paper) | y_err mm (ours) | y_err mm (paper) "
        "| rmse mm | perimeter m | f_ext N | contact | completed | estimate x/y err mm |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in report["shapes"].items():
        p = TABLE_I.get(name, {})
        lines.append(
            f"| {name} | {m['x_err_mm']:.3f} | {p.get('x_err_mm', float('nan')):.3f} | "
            f"{m['y_err_mm']:.3f} | {p.get('y_err_mm', float('nan')):.3f} | {m['rmse_mm']:.3f} | "
            f"{m['perimeter_m']:.3f} | {m['f_ext_mean_N']:.2f} +- {m['f_ext_std_N']:.2f} | "
            f"{m['contact_fraction']:.2f} | {m['completed']} | "
            f"{m['estimate_x_err_mm']:.3f} / {m['estimate_y_err_mm']:.3f} |"
        )
    speeds = report.get("speeds_mm_s")
    if speeds:
        lines += [
            "",
            f"Shapes drawn at {speeds['shapes']:.1f} mm/s"
            + (" (Table I's pace)" if abs(speeds["shapes"] - 1000 * DEFAULT_SPEED) < 1e-9 else "")
            + f", digits and text at {speeds['glyphs']:.1f} mm/s.",
        ]
    lines += ["", *legibility_markdown(report)]
    return "\n".join(lines) + "\n"


def _recognized_cell(m: dict) -> str:
    """yes / no, and why not where the shape was right but the glyph stood elsewhere."""
    if m["recognized"]:
        return "yes"
    return "no (misplaced)" if m.get("placed") is False else "no"


def legibility_markdown(report: dict) -> list[str]:
    """The digits' and the text's legibility: RMSE as a share of the glyph's height and the
    recognition check (read as, margin), per glyph."""
    lines = [
        "| glyph | x_err mm | y_err mm | rmse / height | recognized | read as | distance "
        "| margin |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = list(report["digits"].items())
    for name, text in report["text"].items():
        rows += [
            (f"{name.removeprefix('text:')!r} {g}", m) for g, m in text.get("glyphs", {}).items()
        ]
    for name, m in rows:
        if "rmse_share" not in m:
            continue
        lines.append(
            f"| {name} | {m['x_err_mm']:.2f} | {m['y_err_mm']:.2f} | {100 * m['rmse_share']:.1f}% "
            f"| {_recognized_cell(m)} | {m['read_as'] or '-'} | "
            f"{m['recognition_distance']:.3f} | {m['recognition_margin']:.2f} |"
        )
    digits = [m for m in report["digits"].values() if "rmse_share" in m]
    if digits:
        ok = sum(m["recognized"] for m in digits)
        within = sum(m["rmse_share"] <= 0.05 for m in digits)
        shares = [m["rmse_share"] for m in digits]
        lines += [
            "",
            f"Digits: {ok} of {len(digits)} recognized, {within} of {len(digits)} with RMSE "
            f"<= 5% of the height (median {100 * np.median(shares):.1f}%).",
        ]
        if "episodes" in digits[0]:
            count = len(digits[0]["episodes"]["rmse_share"])
            shares = [m["rmse_share_median"] for m in digits]
            per_digit = ", ".join(
                f"{d} {m['recognized_episodes']}/{count}" for d, m in report["digits"].items()
            )
            lines.append(
                f"Over {count} episodes each (the table: episode 0): recognized {per_digit}; "
                f"{sum(m['recognized_episodes'] * 2 > count for m in digits)} of {len(digits)} "
                f"recognized in most episodes, {sum(s <= 0.05 for s in shares)} with a median "
                f"RMSE <= 5% of the height (median of medians {100 * np.median(shares):.1f}%)."
            )
    for name, text in report["text"].items():
        if "recognized_fraction" in text:
            lines.append(
                f"Text {name.removeprefix('text:')!r} at {text['size_mm']:g} mm: "
                f"{100 * text['recognized_fraction']:.0f}% of glyphs recognized, RMSE "
                f"{100 * text['rmse_share_mean']:.1f}% of the height (mean over glyphs)."
            )
    return lines


def plot_runs(runs: dict, path: str | Path, columns: int = 6, report: dict | None = None) -> None:
    """Fig. 5 style: target (red) and the tip's path (blue), pen-down steps, one panel each,
    large enough to read; with `report`, a glyph's title says whether it was recognized."""
    import matplotlib.pyplot as plt

    fig = figure_runs(runs, columns, report)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def figure_runs(runs: dict, columns: int = 6, report: dict | None = None):
    """`plot_runs`'s matplotlib figure (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(run, i) for run in runs.values() for i in range(len(run["strokes"]))]
    cols = min(columns, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    found = {
        n: m for part in (report or {}).values() if isinstance(part, dict) for n, m in part.items()
    }
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (run, i) in zip(axes.flat, panels, strict=False):
        down = run["pen_down"][i] & run["active"][i]
        tg = np.where(down[:, None], run["target"][i], np.nan) * 1000
        tip = np.where(down[:, None], run["tip"][i][:, :2], np.nan) * 1000
        ax.plot(tg[:, 0], tg[:, 1], color="tab:red", lw=1.6)
        ax.plot(tip[:, 0], tip[:, 1], color="tab:blue", lw=1.4)
        ax.set_aspect("equal", adjustable="datalim")
        name = run["strokes"][i]
        title, m = name.removeprefix("text:"), found.get(name, {})
        if "recognized" in m:
            read = "recognized" if m["recognized"] else f"read as {m['read_as'] or 'nothing'}"
            title += f"  ({read}, RMSE {100 * m['rmse_share']:.0f}% of height)"
        ax.set_title(title, fontsize=10, color="black" if m.get("recognized", True) else "tab:red")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return fig


def write_report(report: dict, runs: dict, prefix: str | Path) -> None:
    """`prefix`.json, `prefix`.md (beside Table I, with the legibility table), `prefix`.png
    (shapes, digits, the text) and `prefix`_text.png (the text along its line)."""
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    prefix.with_suffix(".json").write_text(dumps(report, indent=2))
    prefix.with_suffix(".md").write_text(markdown(report))
    plot_runs(
        {k: v for k, v in runs.items() if k != "line"}, prefix.with_suffix(".png"), report=report
    )
    if "line" in runs:  # the text as written along its line, at a readable scale
        plot_text(runs["line"], prefix.with_name(prefix.name + "_text.png"))
