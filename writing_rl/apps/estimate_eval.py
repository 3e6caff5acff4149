"""`inhand estimate`: the tactile estimator against simulator ground truth.

Writing episodes with scripted finger motion (each built-in stroke, scaled down, as the grasp
point's path, moved by the flexion joints; the wrist on the true tip force, so every
formulation sees the same episodes) in four scenarios:

- `nominal`: the default simulator;
- `contact_loss`: finger 2's taxels read nothing for 10 steps mid-episode (a pad losing touch,
  as the estimator sees it; the physical grasp is unchanged);
- `spikes`: each taxel reads a spurious 0.5-2 N spike with probability 0.5% per step;
- `randomized`: pens drawn from the domain-randomization table (the estimator knows only the
  nominal pen);

and on the trained policy's own motion (about 8x faster than the scripted writing, tilting the
pen up to ~30 deg), episodes driven by the shipped policy (`writing_rl/shipped`) with the
default estimator in its observation, one per Table I shape and digit:

- `on_policy`: the nominal simulator, as `inhand evaluate` runs it;
- `on_policy_randomized`: the same with the training's domain randomization (one pool variant
  per episode).

Every formulation estimates from the same inputs (the loop's measured taxels, joint angles,
wrist stages and load); on the policy only the default estimator closes the loop.

Metrics per formulation and scenario, over all steps after the first 5 and all strokes (on the
policy: the pen-down steps while the episode runs): `axis_deg` (angle between the estimated and
true pen axes), `ext_pos_mm` (tip position on the paper), `ext_force_N` (tip normal force),
`int_pos_mm` (in-hand contact positions against MuJoCo's pad-pen contact points, in contact
only); median and 95th percentile. Beside them, under `bins`, `by_tilt` (the true tilt from
vertical in `TILT_BINS_DEG`) and `by_speed` (the true tip's speed per 50 Hz step in
`SPEED_BINS_MM`): per bin `steps` and `axis_deg`, `ext_pos_mm` (median, p95); and under
`lag_steps` the delay L (steps) at which the estimate best matches the truth of L steps
earlier (median axis error): 0 for an estimator that keeps up.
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
from writing_rl.task.strokes import DIGITS, SHAPES, make_stroke, sample_stroke

SCRIPTED = ("nominal", "contact_loss", "spikes", "randomized")
ON_POLICY = ("on_policy", "on_policy_randomized")
SCENARIOS = SCRIPTED + ON_POLICY
METRICS = ("axis_deg", "ext_pos_mm", "ext_force_N", "int_pos_mm")
BINNED = ("axis_deg", "ext_pos_mm")
TILT_BINS_DEG = (0.0, 5.0, 10.0, 20.0, 30.0, 90.0)  # the last bin: beyond Table I's reach
SPEED_BINS_MM = (0.0, 0.25, 0.5, 1.0, 2.0, 1000.0)  # tip speed, mm per policy step
MAX_LAG = 25  # steps searched for `lag_steps`
SCRIPTED_STEPS = 200  # policy steps per scripted episode (on the policy: the whole stroke)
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


def _record_step(sim, sources: dict, measured: np.ndarray, ids, rec: dict, est_rec: dict) -> None:
    """One step's estimates (every formulation, from the measured taxels [N, 3, T]) and the
    simulator's truth, appended to the per-step records."""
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
        _record_step(sim, sources, measured, ids, rec, est_rec)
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


def run_on_policy(
    params: SimParams,
    scenario: str,
    formulations: tuple[str, ...] = ("default", "paper"),
    strokes: tuple[str, ...] = tuple(SHAPES) + DIGITS,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    checkpoint=None,
) -> dict:
    """One episode per stroke driven by a trained policy (default: the shipped one; mean
    action, its training's task settings, the default estimator in its observation), every
    formulation estimating beside it from the same inputs; the time series as `run_scenario`'s,
    with `valid` [N, S] (the episode runs and the target's pen is down)."""
    import dataclasses

    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from writing_rl.learn.evaluate import SHIPPED, load_policy
    from writing_rl.task.writing_task import TARGET, WritingTask

    actor, config, _ = load_policy(SHIPPED if checkpoint is None else checkpoint)
    n = len(strokes)
    randomized = scenario == "on_policy_randomized"
    cfg = dataclasses.replace(
        config.task(),
        strokes=strokes,
        randomize=1.0 if randomized else 0.0,
        pool_size=n if randomized else 1,
        pool_seed=seed,
        pose_source="estimator",
    )
    task = WritingTask(params, cfg, n, seed=seed)
    r = task.reset(np.arange(n), strokes=np.arange(n))  # randomized: variants drawn per episode
    sim, ids = task.sim, np.arange(n)
    sources = {f: EstimatorSource(sim, f, kin=task.kin) for f in formulations}
    for src in sources.values():
        src.reset(sim, ids)
    steps = int(task.stroke_len.max()) - 1
    steps = steps if max_steps is None else min(steps, max_steps)
    active = np.ones(n, dtype=bool)
    rec: dict[str, list] = {k: [] for k in ("tip", "axis", "force", "pads", "touching", "valid")}
    est_rec = {f: {k: [] for k in ("tip", "axis", "force", "pads", "gates")} for f in formulations}
    for _ in tqdm(range(steps), desc=f"estimate {scenario}", disable=not progress):
        obs = torch.from_numpy(r.observation)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = actor(TensorDict({"observation": obs}, [n]))["action"].numpy()
        r = task.step(action)
        pen_down = task.targets()[:, TARGET["pen_down"]][:, 0] > 0.5
        rec["valid"].append(active & pen_down)
        active = active & ~(r.terminated | r.truncated)
        _record_step(sim, sources, task.last_measured, ids, rec, est_rec)
        if not active.any():
            break
    truth = {k: np.stack(v, axis=1) for k, v in rec.items()}
    truth["valid"][:, :_SKIP] = False
    est = {f: {k: np.stack(v, axis=1) for k, v in r_.items()} for f, r_ in est_rec.items()}
    return {
        "truth": truth,
        "estimates": est,
        "strokes": strokes,
        "dt": 1.0 / 50,
        "loss_window": None,
        "unstable": int(task.unstable_count),
    }


def _valid(run: dict) -> np.ndarray:
    """[N, S] the steps measured: on the policy `truth["valid"]`, else all after start-up."""
    t = run["truth"]
    if "valid" in t:
        return t["valid"]
    valid = np.ones(t["tip"].shape[:2], dtype=bool)
    valid[:, :_SKIP] = False
    return valid


def _axis_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.clip(np.abs((a * b).sum(-1)), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def step_errors(run: dict, formulation: str) -> dict[str, np.ndarray]:
    """Per metric, the errors [N, S] at every step (`int_pos_mm` [N, S, 3], NaN where the pad
    or its gate is off)."""
    t, e = run["truth"], run["estimates"][formulation]
    d = 1000 * np.linalg.norm(e["pads"] - t["pads"], axis=-1)
    return {
        "axis_deg": _axis_deg(e["axis"], t["axis"]),
        "ext_pos_mm": 1000 * np.linalg.norm(e["tip"][..., :2] - t["tip"][..., :2], axis=-1),
        "ext_force_N": np.abs(e["force"] - t["force"]),
        "int_pos_mm": np.where(t["touching"] & e["gates"], d, np.nan),
    }


def errors(run: dict, formulation: str) -> dict[str, np.ndarray]:
    """Per metric, the flat array of errors over strokes and steps (after start-up)."""
    valid = _valid(run)
    out = {}
    for k, v in step_errors(run, formulation).items():
        v = v[valid]
        out[k] = v[np.isfinite(v)].ravel()
    return out


def tilt_and_speed(run: dict) -> tuple[np.ndarray, np.ndarray]:
    """The true tilt from vertical (deg) and the true tip's speed (mm per step), [N, S]."""
    t = run["truth"]
    tilt = np.degrees(np.arccos(np.clip(t["axis"][..., 2], -1.0, 1.0)))
    step = 1000 * np.linalg.norm(np.diff(t["tip"][..., :2], axis=1), axis=-1)
    speed = np.concatenate([step[:, :1], step], axis=1)
    return tilt, speed


def _bin_label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}"


def binned(run: dict, formulation: str) -> dict[str, dict]:
    """`by_tilt` and `by_speed`: per bin the steps and the median and p95 of `BINNED`."""
    valid = _valid(run)
    err = step_errors(run, formulation)
    out = {}
    for key, value, edges in zip(
        ("by_tilt", "by_speed"), tilt_and_speed(run), (TILT_BINS_DEG, SPEED_BINS_MM), strict=True
    ):
        bins = {}
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            m = valid & (value >= lo) & (value < hi)
            bins[_bin_label(lo, hi)] = {"steps": int(m.sum())} | {
                name: summarize(err[name][m]) for name in BINNED
            }
        out[key] = bins
    return out


def lag_steps(run: dict, formulation: str) -> int:
    """The delay L in 0..MAX_LAG that minimizes the median axis error between the estimate at
    step k and the truth at step k - L (over the measured steps)."""
    t, e = run["truth"]["axis"], run["estimates"][formulation]["axis"]
    valid = _valid(run)
    best, best_err = 0, np.inf
    for lag in range(min(MAX_LAG, t.shape[1] - 1) + 1):
        m = valid[:, lag:]
        if not m.any():
            break
        err = float(np.median(_axis_deg(e[:, lag:], t[:, : t.shape[1] - lag])[m]))
        if err < best_err:
            best, best_err = lag, err
    return best


def summarize(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


def evaluate(
    params: SimParams,
    formulations=("default", "paper"),
    scenarios=SCENARIOS,
    max_steps: int | None = None,
    progress: bool = True,
    strokes: tuple[str, ...] | None = None,
) -> tuple[dict, dict]:
    """The report (`formulations` -> name -> scenario -> metric -> median, p95; `bins` -> name
    -> scenario -> `by_tilt`, `by_speed`; `lag_steps` -> name -> scenario) and the runs.
    `max_steps`: steps per episode (default: `SCRIPTED_STEPS` scripted, the whole stroke on the
    policy); `strokes`: the episodes (default: the shapes scripted, the shapes and digits on the
    policy)."""
    torch.set_num_threads(1)
    runs = {}
    for s in scenarios:
        kw = {} if strokes is None else {"strokes": tuple(strokes)}
        if s in ON_POLICY:
            runs[s] = run_on_policy(params, s, tuple(formulations), max_steps=max_steps,
                                    progress=progress, **kw)  # fmt: skip
        else:
            steps = SCRIPTED_STEPS if max_steps is None else max_steps
            runs[s] = run_scenario(params, s, tuple(formulations), max_steps=steps,
                                   progress=progress, **kw)  # fmt: skip
    report = {
        "formulations": {
            f: {s: {m: summarize(v) for m, v in errors(runs[s], f).items()} for s in scenarios}
            for f in formulations
        },
        "bins": {f: {s: binned(runs[s], f) for s in scenarios} for f in formulations},
        "lag_steps": {f: {s: lag_steps(runs[s], f) for s in scenarios} for f in formulations},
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
        "steps_measured": {s: int(_valid(runs[s]).sum()) for s in scenarios},
        "strokes": list(runs[scenarios[0]]["strokes"]),
        "unstable_steps": {s: runs[s]["unstable"] for s in scenarios},
        "tilt_bins_deg": list(TILT_BINS_DEG),
        "speed_bins_mm_per_step": list(SPEED_BINS_MM),
    }
    return report, runs


def plot(runs: dict, path, scenario: str = "nominal", stroke: int = 0) -> None:
    """A Fig. 6-style figure: estimates against ground truth over time for one episode, and
    below it every scenario's median axis and tip errors by true tilt and by pen speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = runs[scenario]
    t, est = run["truth"], run["estimates"]
    time = np.arange(t["tip"].shape[1]) * run["dt"]
    fig, axes = plt.subplots(3, 2, figsize=(11, 9.5))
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
    for ax, (label, get) in zip(axes.flat[:4], panels, strict=True):
        ax.plot(time, get(t), color="k", lw=1.5, label="ground truth")
        for f, e in est.items():
            ax.plot(time, get(e), color=colors.get(f), lw=1.0, label=f)
        if run["loss_window"]:
            a, b = run["loss_window"]
            ax.axvspan(a * run["dt"], b * run["dt"], color="0.9")
        ax.set_ylabel(label)
        ax.set_xlabel("t / s")
    axes[0, 0].legend(fontsize=8)
    styles = {"default": "-", "paper": ":"}
    for ax, key, xlabel in (
        (axes[2, 0], "by_tilt", "true tilt bin / deg"),
        (axes[2, 1], "by_speed", "true tip speed bin / mm per step"),
    ):
        for name, r in runs.items():
            for f in r["estimates"]:
                bins = binned(r, f)[key]
                labels = list(bins)
                med = [bins[b]["axis_deg"]["median"] for b in labels]
                ax.plot(labels, med, styles.get(f, "-"), marker="o", ms=3, label=f"{name} {f}")
        ax.set_yscale("log")
        ax.set_ylabel("median axis error / deg")
        ax.set_xlabel(xlabel)
    axes[2, 0].legend(fontsize=6, ncol=2)
    fig.suptitle(f"estimator vs ground truth: {run['strokes'][stroke]}, {scenario}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
