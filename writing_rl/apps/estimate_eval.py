"""`inhand estimate`: the tactile estimator against simulator ground truth.

Writing episodes with scripted finger motion (each built-in stroke, scaled down, as the grasp
point's path, moved by the flexion joints; the wrist on the true tip force, so every
formulation sees the same episodes) in four scenarios:

- `nominal`: the default simulator;
- `contact_loss`: finger 2's taxels read nothing for 10 steps mid-episode (a pad losing touch,
  as the estimator sees it; the physical grasp is unchanged);
- `spikes`: each taxel reads a spurious 0.5-2 N spike with probability 0.5% per step;
- `randomized`: pens drawn from the domain-randomization table (the estimator knows only the
  nominal pen).

Metrics per formulation and scenario, over all steps after the first 5 and all strokes:
`axis_deg` (angle between the estimated and true pen axes), `ext_pos_mm` (tip position on the
paper), `ext_force_N` (tip normal force), `int_pos_mm` (in-hand contact positions against
MuJoCo's pad-pen contact points, in contact only); median and 95th percentile.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from writing_rl.sim.params import SimParams
from writing_rl.sim.pool import grasped_pool
from writing_rl.sim.scripted import flexion_offsets
from writing_rl.sim.simulator import HandSim
from writing_rl.task.estimator_source import EstimatorSource
from writing_rl.task.strokes import SHAPES, make_stroke, sample_stroke

SCENARIOS = ("nominal", "contact_loss", "spikes", "randomized")
METRICS = ("axis_deg", "ext_pos_mm", "ext_force_N", "int_pos_mm")
_SKIP = 5  # steps: the estimators' start-up


def true_pad_contacts(sim: HandSim) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's pad-pen contact points [N, 3, 3] (m, force-weighted mean per pad) and whether
    each pad touches [N, 3]."""
    import mujoco

    idx = sim.index
    pos = np.zeros((sim.num_envs, 3, 3))
    touching = np.zeros((sim.num_envs, 3), dtype=bool)
    force6 = np.zeros(6)
    for i in range(sim.num_envs):
        model = sim.models_of(i)[0]
        data = sim.batch.get_data(i)
        mujoco.mj_forward(model, data)
        for f, geom in enumerate(idx.pad_geom):
            acc, total = np.zeros(3), 0.0
            for c in range(data.ncon):
                con = data.contact[c]
                if geom in (con.geom1, con.geom2):
                    mujoco.mj_contactForce(model, data, c, force6)
                    acc += abs(force6[0]) * con.pos
                    total += abs(force6[0])
            if total > 0:
                pos[i, f] = acc / total
                touching[i, f] = True
    return pos, touching


def run_scenario(
    params: SimParams,
    scenario: str,
    formulations: tuple[str, ...] = ("default", "paper"),
    strokes: tuple[str, ...] = tuple(SHAPES),
    max_steps: int = 200,
    amplitude: float = 0.003,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """One episode per stroke, all in one batch; returns the time series per formulation."""
    n = len(strokes)
    pool = grasped_pool(params, n, seed, 1.0 if scenario == "randomized" else 0.0)
    sim = HandSim(params, n, seed=seed)
    ids = np.arange(n)
    sim.assign_models(ids, pool.models, pool.quiet_models, pool.params)
    sim.restore(ids, pool.states, ids)
    sources = {f: EstimatorSource(sim, f) for f in formulations}
    for s in sources.values():
        s.reset(sim, ids)
    trajs = [sample_stroke(make_stroke(name)) for name in strokes]
    steps = min(max_steps, max(len(t) for t in trajs) - 1)
    paths = np.zeros((n, steps + 1, 2))
    for i, t in enumerate(trajs):
        pos = t.pos[np.minimum(np.arange(steps + 1), len(t) - 1)]
        extent = max(np.abs(t.pos).max(), 1e-9)
        paths[i] = pos * (amplitude / extent)
    q0 = sim.finger_targets()
    flex = sim.index.flexion
    rng = np.random.default_rng(seed + 1)
    rec: dict[str, list] = {k: [] for k in ("tip", "axis", "force", "pads", "touching")}
    est_rec = {f: {k: [] for k in ("tip", "axis", "force", "pads", "gates")} for f in formulations}
    loss_start = steps // 3
    for k in tqdm(range(steps), desc=f"estimate {scenario}", disable=not progress):
        q = q0.copy()
        q[:, flex] += flexion_offsets(params, paths[:, k + 1])
        sim.set_finger_targets(q)
        sim.policy_step()
        measured = sim.tactile.measure(sim.taxel_forces())
        if scenario == "contact_loss" and loss_start <= k < loss_start + 10:
            measured[:, 1] = 0.0
        if scenario == "spikes":
            spikes = rng.random(measured.shape) < 0.005
            measured = np.where(spikes, rng.uniform(0.5, 2.0, measured.shape), measured)
        for f, src in sources.items():
            src.estimate(sim, measured, ids)
            e = src.last
            est_rec[f]["tip"].append(e.tip.numpy().copy())
            est_rec[f]["axis"].append(e.axis.numpy().copy())
            est_rec[f]["force"].append(e.tip_force.numpy().copy())
            est_rec[f]["pads"].append(e.contact_pos.numpy().copy())
            est_rec[f]["gates"].append(e.in_contact.numpy().copy())
        tip, axis = sim.pen_pose()
        rec["tip"].append(tip)
        rec["axis"].append(axis)
        rec["force"].append(sim.tip_force())
        pads, touching = true_pad_contacts(sim)
        rec["pads"].append(pads)
        rec["touching"].append(touching)
    truth = {k: np.stack(v, axis=1) for k, v in rec.items()}  # [N, S, ...]
    est = {f: {k: np.stack(v, axis=1) for k, v in r.items()} for f, r in est_rec.items()}
    return {
        "truth": truth,
        "estimates": est,
        "strokes": strokes,
        "dt": 1.0 / 50,
        "loss_window": (loss_start, loss_start + 10) if scenario == "contact_loss" else None,
        "unstable": int(sim.unstable_total),
    }


def errors(run: dict, formulation: str) -> dict[str, np.ndarray]:
    """Per metric, the flat array of errors over strokes and steps (after start-up)."""
    t, e = run["truth"], run["estimates"][formulation]
    s = slice(_SKIP, None)
    cos = np.clip(np.abs((e["axis"] * t["axis"]).sum(-1)), -1.0, 1.0)
    out = {
        "axis_deg": np.degrees(np.arccos(cos))[:, s],
        "ext_pos_mm": 1000 * np.linalg.norm(e["tip"][..., :2] - t["tip"][..., :2], axis=-1)[:, s],
        "ext_force_N": np.abs(e["force"] - t["force"])[:, s],
    }
    both = (t["touching"] & e["gates"])[:, s]
    d = 1000 * np.linalg.norm(e["pads"] - t["pads"], axis=-1)[:, s]
    out["int_pos_mm"] = d[both]
    return {k: np.asarray(v).ravel() for k, v in out.items()}


def summarize(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


def evaluate(
    params: SimParams,
    formulations=("default", "paper"),
    scenarios=SCENARIOS,
    max_steps: int = 200,
    progress: bool = True,
) -> tuple[dict, dict]:
    """The report (`formulations` -> name -> scenario -> metric -> median, p95) and the runs."""
    torch.set_num_threads(1)
    runs = {
        s: run_scenario(params, s, tuple(formulations), max_steps=max_steps, progress=progress)
        for s in scenarios
    }
    report = {
        "formulations": {
            f: {s: {m: summarize(v) for m, v in errors(runs[s], f).items()} for s in scenarios}
            for f in formulations
        },
        "max_step_jump_mm": {
            f: {
                s: float(
                    1000
                    * np.linalg.norm(
                        np.diff(runs[s]["estimates"][f]["tip"][..., :2], axis=1), axis=-1
                    ).max()
                )
                for s in scenarios
            }
            for f in formulations
        },
        "steps_per_episode": int(runs[scenarios[0]]["truth"]["tip"].shape[1]),
        "strokes": list(runs[scenarios[0]]["strokes"]),
        "unstable_steps": {s: runs[s]["unstable"] for s in scenarios},
    }
    return report, runs


def plot(runs: dict, path, scenario: str = "nominal", stroke: int = 0) -> None:
    """A Fig. 6-style figure: estimates against ground truth over time for one episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = runs[scenario]
    t, est = run["truth"], run["estimates"]
    time = np.arange(t["tip"].shape[1]) * run["dt"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5))
    panels = [
        ("tip x / mm", lambda d: 1000 * d["tip"][stroke, :, 0]),
        ("tip y / mm", lambda d: 1000 * d["tip"][stroke, :, 1]),
        ("tip force f_ext / N", lambda d: d["force"][stroke]),
        (
            "pen axis tilt / deg",
            lambda d: np.degrees(np.arccos(np.clip(d["axis"][stroke, :, 2], -1, 1))),
        ),
    ]
    colors = {"default": "tab:blue", "paper": "tab:orange"}
    for ax, (label, get) in zip(axes.flat, panels, strict=True):
        ax.plot(time, get(t), color="k", lw=1.5, label="ground truth")
        for f, e in est.items():
            ax.plot(time, get(e), color=colors.get(f), lw=1.0, label=f)
        if run["loss_window"]:
            a, b = run["loss_window"]
            ax.axvspan(a * run["dt"], b * run["dt"], color="0.9")
        ax.set_ylabel(label)
        ax.set_xlabel("t / s")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"estimator vs ground truth: {run['strokes'][stroke]}, {scenario}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
