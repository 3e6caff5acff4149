"""`inhand ablation`: the paper's ablation (Sec. V-C.1, Fig. 8), trained and measured here.

Three variants of the writer, trained with the same strokes, budget and seeds:

- **Raw SP** (`--preset raw_sp`): the wrist holds the height the grasp's descent left it at,
  and the observation has no estimate of the pen or its tip contact (fingertip touch, joints
  and the target only): contact with the paper is the fingers' alone;
- **Compliant SP** (`--preset compliant_sp`): the same observation, with the compliant wrist
  keeping 0.5 N (Sec. IV-B.2; its force input is the estimator's, which the policy never sees);
- **full** (`--preset default`): the project's writer.

Each run is evaluated like Fig. 8: the policy writes each stroke once (nominal simulator, mean
action); over its pen-down steps, the true tip force's mean and spread (N), the fraction of
steps in contact (force above `touch_force`), the longest loss of contact (s), Table I's
errors (mm) and how the episode ended; per variant the mean and spread over its seeds. The
figure: the tip force along each stroke's arc for the three variants (b), and the full
variant's finger targets against the joints' angles and the wrist's command against its height
along the small circle (a).

Runs live in one folder, `<root>/<preset>-seed<k>` (`run_folder`); `train_all` trains the
missing ones (and resumes unfinished ones), `evaluate_all` measures whatever is there.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from writing_rl.errors import InhandError
from writing_rl.json_text import dumps
from writing_rl.learn.evaluate import load_policy, metrics, run_episodes
from writing_rl.task.writing_task import TARGET, WritingTask

VARIANTS = {"raw_sp": "Raw SP", "compliant_sp": "Compliant SP", "default": "full"}
"""Preset -> the paper's name for it, in the paper's order (weakest first)."""
STROKES = ("circle_small", "circle_big")
"""The paper's ablation strokes (Fig. 8: the circle)."""
FIGURES = (
    "contact_fraction",
    "f_ext_mean_N",
    "f_ext_std_N",
    "longest_loss_s",
    "x_err_mm",
    "y_err_mm",
    "completed",
)
"""Per run and stroke, averaged over seeds in the summary."""


def run_folder(root: str | Path, preset: str, seed: int) -> Path:
    """Where the ablation keeps one variant's run of one seed."""
    return Path(root) / f"{preset}-seed{seed}"


def train_commands(
    root, seeds, frames: int, strokes=STROKES, init_from=None, warmup: int = 0
) -> list[str]:
    """The command lines that train every run (what `train_all` does in-process)."""
    start = f" --init-from {init_from} --critic-warmup-frames {warmup}" if init_from else ""
    return [
        f"inhand train --preset {preset} --run {run_folder(root, preset, s)} "
        f"--strokes {' '.join(strokes)} --total-frames {frames} --seed {s} --evaluate false" + start
        for s in dict.fromkeys(seeds)
        for preset in VARIANTS
    ]


def train_all(
    root,
    seeds,
    frames: int,
    strokes=STROKES,
    progress: bool = True,
    init_from: Path | None = None,
    **settings,
) -> list[Path]:
    """Train each variant and seed that has no final policy yet (an unfinished run resumes to
    its budget); the same strokes, budget, seed and further `settings` (`TrainConfig` fields)
    for every variant, no evaluation of their own (`evaluate_all` measures them). With
    `init_from`, every variant starts from that checkpoint's networks (the paper fine-tunes
    its SP variants from a pretrained policy; an actor-only checkpoint such as the shipped
    policy wants `critic_warmup_frames` in `settings`)."""
    from writing_rl.learn.config import make_config
    from writing_rl.learn.train import train_main
    from writing_rl.sim.params import SimParams

    done = []
    for seed in dict.fromkeys(seeds):  # each seed once, in the order given
        for preset in VARIANTS:
            folder = run_folder(root, preset, seed)
            if (folder / "policy.torchrl").exists():
                done.append(folder)
                continue
            if (folder / "config.json").exists():
                train_main(None, None, folder, resume=True, progress=progress)
            else:
                config = make_config(
                    preset,
                    **{"evaluate": False, **settings},
                    strokes=tuple(strokes),
                    total_frames=frames,
                    seed=seed,
                )
                train_main(config, SimParams(), folder, progress=progress, init_from=init_from)
            done.append(folder)
    return done


def run_checkpoint(folder: Path) -> Path | None:
    """A run's final policy, else its newest checkpoint, else None."""
    from writing_rl.learn.train import _latest_checkpoint

    final = folder / "policy.torchrl"
    return final if final.exists() else _latest_checkpoint(folder / "checkpoints")


def _responses(task: WritingTask) -> dict[str, np.ndarray]:
    """Per step, for Fig. 8 (a): the flexion joints' targets and angles [N, 6] (rad) and the
    wrist's height command and height [N] (m)."""
    sim = task.sim
    flex = sim.index.flexion
    return {
        "finger_target": sim.finger_targets()[:, flex],
        "finger_q": sim.finger_qpos()[:, flex],
        "wrist_cmd": sim.wrist.z_cmd.copy(),
        "wrist_z": sim.qpos[:, sim.index.wrist_qpos[2]].copy(),
    }


def longest_loss_s(force: np.ndarray, touch_force: float, hz: float) -> float:
    """The longest run of consecutive steps with the tip force at or below `touch_force` (s)."""
    longest = run = 0
    for lost in np.asarray(force) <= touch_force:
        run = run + 1 if lost else 0
        longest = max(longest, run)
    return longest / hz


def measure_run(checkpoint: Path, strokes=STROKES) -> dict:
    """One run's policy on each stroke once: Table I's errors, the contact figures and the
    traces for the figure (pen-down steps: force, and the responses)."""
    import dataclasses

    actor, config, params = load_policy(checkpoint)
    cfg = dataclasses.replace(config.task(), strokes=tuple(strokes), randomize=0.0, pool_size=1)
    task = WritingTask(params, cfg, len(strokes), seed=0)
    run = run_episodes(task, actor, record=_responses)
    report = metrics(run)
    hz = params.physics.policy_hz
    pen_down = task.stroke_targets[..., TARGET["pen_down"]][..., 0] > 0.5  # [strokes, steps]
    traces = {}
    for i, stroke in enumerate(run["strokes"]):
        down = run["active"][i] & run["pen_down"][i]
        force = run["force"][i][down]
        report[stroke]["longest_loss_s"] = (
            longest_loss_s(force, run["touch_force"], hz) if len(force) else math.nan
        )
        traces[stroke] = {
            "pen_down_steps": int(pen_down[i, 1 : task.stroke_len[i]].sum()),
            "force": force.tolist(),
            **{
                k: run[k][i][down].tolist()
                for k in ("finger_target", "finger_q", "wrist_cmd", "wrist_z")
            },
        }
    return {
        "checkpoint": str(checkpoint),
        "preset": config.preset,
        "wrist": config.wrist,
        "observe_extrinsic": config.observe_extrinsic,
        "seed": config.seed,
        "strokes": {s: {k: report[s][k] for k in (*FIGURES, "end_cause")} for s in strokes},
        "traces": traces,
        "policy_hz": hz,
    }


def _spread(values: list[float]) -> dict:
    vals = [float(v) for v in values if v == v]
    if not vals:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)}


def evaluate_all(root, seeds, strokes=STROKES, progress: bool = True) -> dict:
    """Every variant's runs under `root` for `seeds` (a missing run is listed, not measured),
    per variant the seeds' mean and spread of each figure, and the paper's ordering checked."""
    variants = {}
    missing = []
    seeds = list(dict.fromkeys(seeds))  # a seed given twice is one run
    todo = [(p, s) for p in VARIANTS for s in seeds]
    for preset, seed in tqdm(todo, desc="ablation", disable=not progress):
        folder = run_folder(root, preset, seed)
        ckpt = run_checkpoint(folder)
        if ckpt is None:
            missing.append(str(folder))
            continue
        m = measure_run(ckpt, strokes)
        if m["preset"] != preset:
            raise InhandError(f"{folder}: trained with preset {m['preset']!r}, not {preset!r}")
        variants.setdefault(preset, []).append(m)
    if not variants:
        raise InhandError(
            f"no ablation runs under {root} for seeds {list(seeds)}: train them first "
            "(`inhand ablation --train`, or the commands `inhand ablation --commands` prints)"
        )
    summary = {
        preset: {
            stroke: {f: _spread([r["strokes"][stroke][f] for r in runs]) for f in FIGURES}
            for stroke in strokes
        }
        for preset, runs in variants.items()
    }
    return {
        "root": str(root),
        "seeds": list(seeds),
        "strokes": list(strokes),
        "variants": variants,
        "missing": missing,
        "summary": summary,
        "ordering": ordering(summary, strokes),
    }


def ordering(summary: dict, strokes=STROKES) -> dict:
    """The paper's claim, per stroke: contact fraction full > Compliant SP > Raw SP and the
    force spread in the reverse order; `holds` on the seeds' means, `separated` when each
    neighbour's means differ by more than the sum of their spreads (seeds that separate them;
    never with fewer than two seeds a variant: one seed has no spread to compare)."""
    order = [p for p in ("default", "compliant_sp", "raw_sp") if p in summary]
    out = {}
    for stroke in strokes:
        checks = {}
        for figure, better in (("contact_fraction", 1.0), ("f_ext_std_N", -1.0)):
            stats = [summary[p][stroke][figure] for p in order]
            pairs = list(zip(stats, stats[1:], strict=False))
            checks[figure] = {
                "order": order,
                "means": [s["mean"] for s in stats],
                "holds": all(better * (a["mean"] - b["mean"]) > 0 for a, b in pairs),
                "separated": all(
                    a["n"] >= 2
                    and b["n"] >= 2
                    and better * (a["mean"] - b["mean"]) > a["std"] + b["std"]
                    for a, b in pairs
                ),
            }
        out[stroke] = checks
    return out


def markdown(report: dict) -> str:
    lines = [
        f"Ablation (Sec. V-C.1) under {report['root']}: seeds {report['seeds']}; per variant "
        "the mean +- spread over its seeds (pen-down steps of one episode per stroke).",
        "",
        "| stroke | variant | seeds | contact | f_ext mean N | f_ext spread N | longest loss s "
        "| x_err mm | y_err mm | completed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(s, digits=2):
        return f"{s['mean']:.{digits}f} +- {s['std']:.{digits}f}"

    for stroke in report["strokes"]:
        for preset, name in VARIANTS.items():
            if preset not in report["summary"]:
                continue
            s = report["summary"][preset][stroke]
            lines.append(
                f"| {stroke} | {name} | {s['contact_fraction']['n']} | "
                f"{cell(s['contact_fraction'])} | {cell(s['f_ext_mean_N'])} | "
                f"{cell(s['f_ext_std_N'])} | {cell(s['longest_loss_s'])} | "
                f"{cell(s['x_err_mm'])} | {cell(s['y_err_mm'])} | {cell(s['completed'])} |"
            )
    lines.append("")
    for stroke, checks in report["ordering"].items():
        for figure, c in checks.items():
            names = " > ".join(VARIANTS[p] for p in c["order"])
            verdict = "holds" if c["holds"] else "does not hold"
            sep = ", separated by the seeds" if c["separated"] else ", not separated by the seeds"
            kind = "contact fraction" if figure == "contact_fraction" else "force steadiness"
            means = ", ".join(f"{m:.3f}" for m in c["means"])
            lines.append(f"{stroke}, {kind} ({names}; {means}): {verdict}{sep}.")
    if report["missing"]:
        lines += ["", f"Not trained (not measured): {', '.join(report['missing'])}."]
    return "\n".join(lines) + "\n"


def plot(report: dict, path: str | Path) -> None:
    """Fig. 8 style: (b) the tip force along each stroke's arc, every variant (its first seed
    bold, the others thin); (a) the full variant's finger targets against angles and the
    wrist's command against its height, along the first stroke."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    strokes = report["strokes"]
    fig, axes = plt.subplots(2, max(2, len(strokes)), figsize=(6 * max(2, len(strokes)), 7.5))
    colors = {"raw_sp": "tab:red", "compliant_sp": "tab:orange", "default": "tab:blue"}
    for col, stroke in enumerate(strokes):
        ax = axes[1, col]
        for preset, runs in report["variants"].items():
            for k, r in enumerate(runs):
                force = np.array(r["traces"][stroke]["force"])
                # degrees of the whole stroke: an episode that ended early stops short
                arc = 360.0 * np.arange(len(force)) / max(1, r["traces"][stroke]["pen_down_steps"])
                ax.plot(
                    arc,
                    force,
                    color=colors[preset],
                    lw=1.4 if k == 0 else 0.6,
                    alpha=1.0 if k == 0 else 0.5,
                    label=VARIANTS[preset] if k == 0 else None,
                )
        ax.axhline(0.5, color="gray", lw=0.8, ls=":")
        ax.set_xlabel(f"{stroke}: arc (deg of the stroke; an early end stops short)")
        ax.set_ylabel("tip force (N, true)")
        ax.set_title(f"(b) tip force along {stroke}", fontsize=10)
        ax.legend(fontsize=8)
    full = report["variants"].get("default", [])
    ax_f, ax_w = axes[0, 0], axes[0, 1]
    if full:
        tr = full[0]["traces"][strokes[0]]
        t = np.arange(len(tr["force"])) / full[0]["policy_hz"]
        target, q = np.array(tr["finger_target"]), np.array(tr["finger_q"])
        for j in range(target.shape[1] if target.ndim == 2 else 0):
            (line,) = ax_f.plot(t, q[:, j], lw=1.2, label=f"flexion joint {j}")
            ax_f.plot(t, target[:, j], lw=0.8, ls="--", color=line.get_color())
        ax_f.set_title("(a) full: finger joints (solid) against targets (dashed)", fontsize=10)
        ax_f.set_xlabel("s")
        ax_f.set_ylabel("rad")
        ax_f.legend(fontsize=6, ncol=2)
        ax_w.plot(t, 1000 * np.array(tr["wrist_z"]), label="wrist height")
        ax_w.plot(t, 1000 * np.array(tr["wrist_cmd"]), ls="--", label="wrist command")
        ax_w.set_title("(a) full: the compliant wrist", fontsize=10)
        ax_w.set_xlabel("s")
        ax_w.set_ylabel("mm")
        ax_w.legend(fontsize=8)
    for ax in [*axes[0, 2:], *axes[1, len(strokes) :]]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_ablation(report: dict, out: str | Path) -> list[Path]:
    """`out` (JSON), `out`.md and `out`.png beside it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dumps(report, indent=2))
    out.with_suffix(".md").write_text(markdown(report))
    plot(report, out.with_suffix(".png"))
    return [out, out.with_suffix(".md"), out.with_suffix(".png")]


__all__ = [
    "STROKES",
    "VARIANTS",
    "evaluate_all",
    "train_all",
    "train_commands",
    "write_ablation",
]
