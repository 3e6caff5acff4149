"""Benchmarks that print JSON.

`inhand bench env`: policy steps per second of the TorchRL environment at several N, beside
the raw physics limit of the same batch measured in the same run: one `Batch.rollout` call
(bare `mj_step`, `substeps_per_policy` per policy step, sensors on as the model defines them)
replaying the controls a timed block of the environment produced, from the same starting
states, on the same models; `ratio` = full cost / raw cost. The environment computes sensors
on the last substep of a policy step only, so it can beat that limit; the raw limit with
sensors off (`raw_physics_no_sensor_steps_per_s`, `ratio_vs_no_sensor`) is the stricter peer.
Also the time shares of physics, touch, observation building (with reward and
termination), action handling, resets and TorchRL.

`inhand bench sim`: raw physics against the full step with touch.

`raw_steps_per_s`: bare `mj_step` of the grasped, writing model (sensors disabled), the physical
limit. `full_steps_per_s`: physics steps per second of the full policy-rate loop: 5 control
cycles (2 substeps each, sensors on, the compliant wrist on the tip force) and, once per policy
step, the touch pipeline (taxel forces, signal model, contact features). `ratio` = full cost /
raw cost. Medians of `repeats` timed blocks; CPU time reported beside wall time.
"""

from __future__ import annotations

import statistics
import time

import mujoco
import numpy as np

from writing_rl.sim.grasp import descend, run_grasp
from writing_rl.sim.model import make_model
from writing_rl.sim.params import SimParams
from writing_rl.sim.simulator import HandSim
from writing_rl.sim.tactile import contact_features


def _timed(fn, repeats: int) -> tuple[float, float]:
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def bench_sim(params: SimParams, policy_steps: int = 200, repeats: int = 7) -> dict:
    """Physics steps per second, raw and full, on one simulation and one thread."""
    sim = HandSim(params, 1)
    run_grasp(sim)
    descend(sim)
    physics = params.physics
    n_sub = physics.substeps_per_policy
    state = sim.batch.state.copy()

    model = make_model(params)  # a separate copy: the batch keeps its own
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state[0], mujoco.mjtState.mjSTATE_INTEGRATION)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)

    def raw() -> None:
        for _ in range(policy_steps * n_sub):
            mujoco.mj_step(model, data)

    raw_wall, raw_cpu = _timed(raw, repeats)

    def full() -> None:
        sim.batch.state[:] = state
        for _ in range(policy_steps):
            for _ in range(physics.controls_per_policy):
                sim.control_step()
            measured = sim.tactile.measure(sim.taxel_forces())
            pos_w, normal_w = sim.taxel_frames_w()
            contact_features(measured, pos_w, normal_w, params.tactile)

    full_wall, full_cpu = _timed(full, repeats)
    steps = policy_steps * n_sub
    raw_rate, full_rate = steps / raw_wall, steps / full_wall
    return {
        "raw_steps_per_s": raw_rate,
        "full_steps_per_s": full_rate,
        "ratio": raw_rate / full_rate,
        "full_policy_steps_per_s": policy_steps / full_wall,
        "raw_cpu_steps_per_s": steps / raw_cpu,
        "full_cpu_steps_per_s": steps / full_cpu,
        "substeps_per_policy_step": n_sub,
        "timestep_s": physics.timestep,
        "policy_steps_per_repeat": policy_steps,
        "repeats": repeats,
        "statistic": "median",
        "threads": 1,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
    }


def _bench_env_at(params: SimParams, n: int, steps: int, repeats: int, pool_size: int) -> dict:
    import torch

    from writing_rl.task.env import WritingEnv
    from writing_rl.task.writing_task import TaskConfig

    env = WritingEnv(n, params, TaskConfig(pool_size=pool_size), seed=0)
    task, sim = env.task, env.task.sim
    gen = torch.Generator().manual_seed(0)
    state = {"td": env.reset()}

    def full() -> None:
        td = state["td"]
        for _ in range(steps):
            td["action"] = torch.rand(n, 6, generator=gen) * 0.2 - 0.1
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td

    full()  # warm up, into a writing state
    start = sim.snapshot()
    sim.control_log = []
    full()  # the controls of one block, to replay as the raw physics
    per_cycle = np.stack(sim.control_log, axis=1)  # [N, cycles, nu]
    controls = np.repeat(per_cycle, params.physics.substeps_per_control, axis=1)
    sim.control_log = None
    ids = np.arange(n)

    def raw() -> None:
        sim.restore(ids, start, ids)
        sim.batch.rollout(controls.shape[1], control=controls, record=(_TIME,))

    def raw_without_sensors() -> None:
        with sim.sensors_off():
            raw()

    raw_wall, raw_cpu = _timed(raw, repeats)
    quiet_wall, _ = _timed(raw_without_sensors, repeats)
    sim.restore(ids, start, ids)
    task.timings.clear()
    walls, cpus = zip(*(_timed(full, 1) for _ in range(repeats)), strict=True)
    full_wall, full_cpu = statistics.median(walls), statistics.median(cpus)
    timings = dict(task.timings)
    timings["observation"] -= timings.pop("estimator", 0.0)
    timings["estimator"] = task.timings.get("estimator", 0.0)
    shares = {k: v / sum(walls) for k, v in sorted(timings.items())}
    shares["torchrl"] = max(0.0, 1.0 - sum(shares.values()))
    return {
        "num_envs": n,
        "steps_per_s": n * steps / full_wall,
        "raw_physics_steps_per_s": n * steps / raw_wall,
        "ratio": full_wall / raw_wall,
        "cpu_steps_per_s": n * steps / full_cpu,
        "raw_physics_cpu_steps_per_s": n * steps / raw_cpu,
        "raw_physics_no_sensor_steps_per_s": n * steps / quiet_wall,
        "ratio_vs_no_sensor": full_wall / quiet_wall,
        "time_share": shares,
        "policy_steps_per_repeat": steps,
        "unstable_steps": env.unstable_count,
        "episodes": task.episodes,
    }


_TIME = mujoco.mjtState.mjSTATE_TIME


def bench_env(
    params: SimParams,
    num_envs: tuple[int, ...] = (1, 12, 64, 256),
    env_steps: int = 4096,
    repeats: int = 3,
    pool_size: int = 32,
    progress: bool = False,
) -> dict:
    """The environment against raw physics, per N; medians of `repeats` timed blocks of
    max(32, env_steps // N) policy steps with random actions (resets included)."""
    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    results = [
        _bench_env_at(params, n, max(32, env_steps // n), repeats, pool_size)
        for n in tqdm(num_envs, desc="bench env", disable=not progress)
    ]
    return {
        "results": results,
        "substeps_per_policy_step": params.physics.substeps_per_policy,
        "timestep_s": params.physics.timestep,
        "pool_size": pool_size,
        "repeats": repeats,
        "statistic": "median",
        "threads": 1,
        "actions": "uniform in [-0.1, 0.1]",
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "torch": torch.__version__,
    }


def _scipy_geometry_problem(a: np.ndarray, n: np.ndarray, x_prev: np.ndarray, s) -> tuple:
    """The default formulation's per-step geometric problem for one environment in numpy (the
    peer's own implementation of the same residuals and Jacobian; a: the contact centroids,
    x_prev the motion model's prediction)."""

    def fun(x: np.ndarray) -> np.ndarray:
        u, tip = x[:3], np.array([x[3], x[4], 0.0])
        w = np.cross(u, n)
        return np.concatenate(
            [
                (n @ u) / s.axis_normal,
                ((a - tip) * w).sum(-1) / s.contact_line,
                [(u @ u - 1.0) / s.unit_axis],
                (u - x_prev[:3]) / s.axis_motion,
                (x[3:5] - x_prev[3:5]) / s.tip_motion,
            ]
        )

    def jac(x: np.ndarray) -> np.ndarray:
        u, tip = x[:3], np.array([x[3], x[4], 0.0])
        v = a - tip
        j = np.zeros((12, 5))
        j[0:3, 0:3] = n / s.axis_normal
        j[3:6, 0:3] = np.cross(n, v) / s.contact_line
        j[3:6, 3:5] = -np.cross(u, n)[:, :2] / s.contact_line
        j[6, 0:3] = 2 * u / s.unit_axis
        j[7:10, 0:3] = np.eye(3) / s.axis_motion
        j[10:12, 3:5] = np.eye(2) / s.tip_motion
        return j

    return fun, jac


def _pad_taxels(t):
    """2 synthetic taxels per fingertip -> 128 (the rest read nothing)."""
    import torch

    return torch.cat([t, torch.zeros(*t.shape[:2], 126, *t.shape[3:], dtype=t.dtype)], 2)


def bench_estimator(
    batches: tuple[int, ...] = (1, 12, 256, 1024),
    steps: int = 100,
    scipy_problems: int = 32,
    env_share_envs: int = 64,
    params: SimParams | None = None,
    threads: int = 2,
) -> dict:
    """Per-step latency of the estimator (default formulation) on a synthetic writing sequence
    (a pen tilting slowly, 128 taxels per fingertip in the world frame), beside scipy's
    `least_squares(method="lm")` on the same per-step geometric problem, one environment per
    call (measured on min(B, `scipy_problems`) environments, scaled to B).

    `results`: the default backend (compiled) on one thread, the whole `step` from world-frame
    taxels. Beside it: `contacts_us_per_env` (`step_contacts`, from the per-fingertip
    reductions: what the environment and the controller call), the torch reference backend
    (`results_torch`), `threads` numba threads (`results_threads`), and `memory_floor`: the
    time to read the step's world-frame taxel inputs once (a numpy sum over the same bytes), the
    physical limit of any estimator that takes them. Also FK timing at B = 1024 and the
    estimator's share of the environment step at N = `env_share_envs`."""
    import scipy
    import torch

    torch.set_num_threads(1)
    results = [_bench_estimator_batch(b, steps, scipy_problems) for b in batches]
    results_torch = [
        _bench_estimator_batch(b, steps, 0, backend="torch") for b in batches if b != 12
    ]
    results_threads = [
        _bench_estimator_batch(b, steps, 0, threads=threads) for b in batches if b >= 256
    ]
    return {
        "results": results,
        "results_torch": results_torch,
        "results_threads": results_threads,
        "memory_floor": _memory_floor(max(batches)),
        "fk": _bench_fk(),
        "env_share": _estimator_share(params or SimParams(), env_share_envs),
        "footprint": _bench_footprint(params or SimParams(), threads=threads),
        "steps": steps,
        "dtype": "float64",
        "threads": 1,
        "statistic": "median",
        "scipy": scipy.__version__,
        "torch": torch.__version__,
    }


def _synthetic_steps(b: int, steps: int):
    """A pen tilting slowly (phase per environment), noisy taxels padded to 128 per fingertip:
    [(force [b, 3, T], pos, normal [b, 3, T, 3], f_ext [b])] * steps, float64."""
    import math

    import torch

    from estimation.synthetic import synthetic_pen

    gen = torch.Generator().manual_seed(0)
    phase = torch.rand(b, generator=gen, dtype=torch.float64) * 6.28
    out = []
    for k in range(steps):
        ang = 0.02 * math.sin(0.05 * k)
        axis = torch.stack(
            [ang * torch.cos(phase), ang * torch.sin(phase), torch.ones(b, dtype=torch.float64)],
            -1,
        )
        force, pos, normal = synthetic_pen(axis, torch.zeros(b, 2, dtype=torch.float64))
        force = force + 0.01 * torch.randn(force.shape, generator=gen, dtype=torch.float64)
        force, pos, normal = (_pad_taxels(t) for t in (force, pos, normal))
        out.append((force, pos, normal, torch.full((b,), 0.5, dtype=torch.float64)))
    return out


def _bench_estimator_batch(
    b: int, steps: int, scipy_problems: int, backend: str = "auto", threads: int = 1
) -> dict:
    import torch
    from scipy.optimize import least_squares

    from estimation.default import DefaultSigmas
    from estimation.estimator import Estimator, EstimatorConfig
    from estimation.measurements import contact_measurement

    sig = DefaultSigmas()
    est = Estimator(EstimatorConfig(backend=backend, threads=threads), b)
    est.reset(torch.arange(b), torch.tensor([[0.0, 0.0, 1.0]]).expand(b, 3), torch.zeros(b, 3))
    warm = 5
    # at most 25 steps of inputs are held at once (at B = 1024 a step's taxels are 22 MB)
    times, times_contacts = [], []
    done = 0
    while done < steps + warm:
        chunk = _synthetic_steps(b, min(25, steps + warm - done))
        for force, pos, normal, f_ext in chunk:
            t0 = time.perf_counter()
            est.step(force, pos, normal, f_ext)
            if done >= warm:
                times.append(time.perf_counter() - t0)
            done += 1
    # step_contacts on the same sequence's last step, repeated (the reductions precomputed)
    meas = contact_measurement(force, pos, normal, 0.01, 0.05)
    for k in range(steps // 2 + warm):
        t0 = time.perf_counter()
        est.step_contacts(meas, f_ext)
        if k >= warm:
            times_contacts.append(time.perf_counter() - t0)
    times_ms = np.array(times) * 1e3
    median = float(np.median(times_ms))
    row = {
        "batch": b,
        "backend": "compiled" if est.compiled else "torch",
        "threads": threads,
        "median_ms": median,
        "p99_ms": float(np.percentile(times_ms, 99)),
        "per_env_us": 1000.0 * median / b,
        "contacts_us_per_env": 1e6 * float(np.median(times_contacts)) / b,
        "lm_iterations_median": float(est.last_result.iterations.double().median()),
    }
    if scipy_problems:
        # scipy on the same per-step problems (the last step's), one environment per call
        x_prev = est.x_before.numpy()
        a = est.win_a[:, -1].numpy()
        n = est.win_n[:, -1].numpy()
        sp = []
        for i in range(min(b, scipy_problems)):
            fun, jac = _scipy_geometry_problem(a[i], n[i], x_prev[i], sig)
            x0 = x_prev[i].copy()
            t0 = time.perf_counter()
            least_squares(fun, x0, jac=jac, method="lm")
            sp.append(time.perf_counter() - t0)
        row["scipy_median_ms"] = float(np.median(sp)) * 1e3 * b
        row["scipy_per_problem_ms"] = float(np.median(sp)) * 1e3
    return row


def _memory_floor(b: int, steps: int = 12) -> dict:
    """Reading one step's world-frame taxel inputs for b environments (force [b, 3, 128],
    positions and normals [b, 3, 128, 3], float64) once, as the estimator does: each step's
    arrays are new (not in cache); a numpy sum over the same bytes, median over `steps`."""
    rng = np.random.default_rng(0)
    inputs = [
        (rng.random((b, 3, 128)), rng.random((b, 3, 128, 3)), rng.random((b, 3, 128, 3)))
        for _ in range(steps)
    ]
    times = []
    for force, pos, normal in inputs:
        t0 = time.perf_counter()
        force.sum() + pos.sum() + normal.sum()
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    nbytes = sum(x.nbytes for x in inputs[0])
    return {
        "batch": b,
        "bytes_per_env": nbytes // b,
        "read_ms": 1e3 * t,
        "read_us_per_env": 1e6 * t / b,
        "bandwidth_GB_per_s": nbytes / t / 1e9,
    }


def _bench_fk(batch: int = 1024, repeats: int = 50) -> dict:
    import torch

    from kinematics import FusedHandFK, build_chain
    from writing_rl.sim.model import FINGERS, make_spec
    from writing_rl.sim.params import FINGER_JOINTS

    xml = make_spec(SimParams()).to_xml()
    out = {"batch": batch}
    for name, dtype in (("float32", torch.float32), ("float64", torch.float64)):
        chain = build_chain(xml, "hand", dtype)
        fused = FusedHandFK(chain, FINGER_JOINTS, tuple(f"{f}_distal" for f in FINGERS), dtype)
        q = torch.rand(batch, 8, dtype=dtype)
        out[f"fused_{name}_ms"] = 1e3 * _timed(lambda f=fused, q=q: f.forward(q), repeats)[0]
        out[f"pytorch_kinematics_{name}_ms"] = (
            1e3 * _timed(lambda c=chain, q=q: c.forward_kinematics(q), repeats)[0]
        )
    return out


def _estimator_share(params: SimParams, n: int, steps: int = 40) -> dict:
    from writing_rl.task.writing_task import TaskConfig, WritingTask

    task = WritingTask(params, TaskConfig(pool_size=8), n, seed=0)
    task.reset()
    rng = np.random.default_rng(0)
    for k in range(steps):
        if k == 5:
            task.timings.clear()
        r = task.step(rng.uniform(-0.1, 0.1, (n, 6)))
        done = r.terminated | r.truncated
        if done.any():
            task.reset(done)
    total = sum(v for k, v in task.timings.items() if k != "estimator")
    return {
        "num_envs": n,
        "estimator_share_of_step": task.timings["estimator"] / total,
        "estimator_ms_per_step": 1e3 * task.timings["estimator"] / (steps - 5),
    }


def _bench_footprint(
    params: SimParams, batches=(1, 64, 1024), steps: int = 30, threads: int = 2
) -> dict:
    """The footprint model's cost (`HandKinematics.footprint_contacts`: the fit and the move to
    the world) beside the touch it refines (`HandKinematics.touch`: the spike test, the
    mean-normal reductions and the fingertips' FK), per environment,
    on real footprints: the measured taxels of 64 environments writing with random actions,
    tiled to each batch; median over the steps after 5. Also with `threads` numba threads."""
    from writing_rl.task.writing_task import TaskConfig, WritingTask

    n = 64
    task = WritingTask(params, TaskConfig(pool_size=8), n, seed=0)
    task.reset()
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(steps):
        r = task.step(rng.uniform(-0.1, 0.1, (n, 6)))
        frames.append((task.last_measured.copy(), task.sim.finger_qpos().copy(),
                       task.sim.wrist_stages()))  # fmt: skip
        done = r.terminated | r.truncated
        if done.any():
            task.reset(done)
    kin, tactile = task.kin, params.tactile
    axis = np.tile([0.0, 0.0, 1.0], (max(batches), 1))
    rows = []
    for b in batches:
        reps = -(-b // n)
        tiled = [tuple(np.concatenate([x] * reps)[:b] for x in f) for f in frames]
        row = {"batch": b}
        times = {"touch": [], "footprint": [], "footprint_threads": []}
        for k, (m, q, w) in enumerate(tiled):
            t0 = time.perf_counter()
            touch = kin.touch(m, q, w, tactile)
            t1 = time.perf_counter()
            kin.footprint_contacts(touch, tactile, axis[:b], params.pen.radius)
            t2 = time.perf_counter()
            kin.footprint_contacts(touch, tactile, axis[:b], params.pen.radius, threads=threads)
            t3 = time.perf_counter()
            if k >= 5:
                for key, dt in (("touch", t1 - t0), ("footprint", t2 - t1),
                                ("footprint_threads", t3 - t2)):  # fmt: skip
                    times[key].append(dt)
        row["touch_us_per_env"] = 1e6 * statistics.median(times["touch"]) / b
        row["footprint_us_per_env"] = 1e6 * statistics.median(times["footprint"]) / b
        row[f"footprint_{threads}_threads_us_per_env"] = (
            1e6 * statistics.median(times["footprint_threads"]) / b
        )
        rows.append(row)
    return {"results": rows, "environments_recorded": n, "steps": steps}


def bench_train(
    settings: tuple[tuple[int, int, int], ...] = (
        (32, 4096, 1),
        (64, 8192, 1),
        (32, 4096, 2),
        (64, 8192, 2),
        (128, 16384, 2),
        (256, 8192, 2),
        (256, 32768, 2),
    ),
    batches: int = 5,
    params: SimParams | None = None,
) -> dict:
    """End-to-end PPO frames per second (collection + update) beside collection-only frames per
    second with the same collector and policy, per (num_envs, frames_per_batch, MuJoCo
    threads; with 2 MuJoCo threads the update gets 2 torch threads too); medians over `batches`
    batches after one warm-up batch, with the slowest and fastest batch's end-to-end rate
    (`end_to_end_range`) and the share of collection spent inside MuJoCo's batched step
    (`physics_share_of_collect`: what no Python-side work can win back). The policy is a
    fresh one, as at the start of training. The top-level keys are the training default's
    (`TrainConfig`)."""
    import tempfile
    from pathlib import Path

    import torch
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from writing_rl.learn.config import make_config
    from writing_rl.learn.train import Trainer

    params = params or SimParams()
    results = []
    for num_envs, fpb, threads in settings:
        cfg = make_config(
            num_envs=num_envs,
            frames_per_batch=fpb,
            physics_threads=threads,
            update_threads=threads,
            evaluate=False,
            total_frames=fpb * (batches + 1),
            checkpoint_minutes=1e9,
        )
        with tempfile.TemporaryDirectory() as tmp:
            trainer = Trainer.create(cfg, params, Path(tmp) / "run")
            collector = Collector(
                trainer.env,
                trainer.actor,
                frames_per_batch=fpb,
                total_frames=-1,
                exploration_type=ExplorationType.RANDOM,
                auto_register_policy_transforms=False,
            )
            collect, update = [], []
            timings = trainer.env.task.timings
            it = iter(collector)
            for k in range(batches + 1):
                if k == 1:
                    timings.clear()
                t0 = time.perf_counter()
                batch = next(it)
                t1 = time.perf_counter()
                trainer._update(batch)
                t2 = time.perf_counter()
                if k > 0:
                    collect.append(t1 - t0)
                    update.append(t2 - t1)
            collector.shutdown()
        c, u = statistics.median(collect), statistics.median(update)
        per_batch = [fpb / (a + b) for a, b in zip(collect, update, strict=True)]
        results.append(
            {
                "num_envs": num_envs,
                "frames_per_batch": fpb,
                "physics_threads": threads,
                "end_to_end_frames_per_s": fpb / (c + u),
                "collect_only_frames_per_s": fpb / c,
                "update_share": u / (c + u),
                "end_to_end_range": [min(per_batch), max(per_batch)],
                "physics_share_of_collect": timings["physics"] / sum(collect),
            }
        )
    default = make_config()
    top = next(
        (
            r
            for r in results
            if (r["num_envs"], r["frames_per_batch"], r["physics_threads"])
            == (default.num_envs, default.frames_per_batch, default.physics_threads)
        ),
        results[0],
    )
    return {
        "results": results,
        "end_to_end_frames_per_s": top["end_to_end_frames_per_s"],
        "collect_only_frames_per_s": top["collect_only_frames_per_s"],
        "default": {k: top[k] for k in ("num_envs", "frames_per_batch", "physics_threads")},
        "batches": batches,
        "statistic": "median",
        "torch_threads": 1,
        "torch": torch.__version__,
    }


def bench_controller(
    params: SimParams | None = None, calls: int = 300, checkpoint: str | None = None
) -> dict:
    """Per-call latency of the whole controller step (estimator, observation, policy, action
    mapping) with each backend, one CPU thread, on frames recorded from a simulated episode;
    beside the 20 ms budget of a 50 Hz loop."""
    import tempfile

    import torch

    from writing_rl.deploy.controller import Controller
    from writing_rl.deploy.export import BACKENDS, export
    from writing_rl.learn.evaluate import SHIPPED
    from writing_rl.task.writing_task import TaskConfig, WritingTask

    torch.set_num_threads(1)
    task = WritingTask(
        params, TaskConfig(pool_size=1, randomize=0.0, strokes=("circle_small",)), 1, seed=0
    )
    task.reset()
    frames = []
    rng = np.random.default_rng(0)
    idx = task.sim.index
    for _ in range(60):
        task.step(rng.uniform(-0.05, 0.05, (1, 6)))
        frames.append(
            (
                task.last_measured[0].copy(),
                task.sim.finger_qpos()[0].copy(),
                task.sim.wrist_stages()[0],
                float(task.sim.qvel[0, idx.wrist_qvel[2]]),
                task.targets()[0, :5],
            )
        )
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        export(checkpoint or SHIPPED, tmp)
        for backend in BACKENDS:
            ctrl = Controller(tmp, backend)
            ctrl.reset(task.q_grasp[0], task.origin[0], task.axis0[0])
            times = []
            for k in range(calls + 20):
                f = frames[k % len(frames)]
                t0 = time.perf_counter()
                ctrl.step(*f)
                if k >= 20:
                    times.append(time.perf_counter() - t0)
            ms = np.array(times) * 1e3
            results.append(
                {
                    "backend": backend,
                    "median_ms": float(np.median(ms)),
                    "p99_ms": float(np.percentile(ms, 99)),
                    "calls": calls,
                }
            )
            t_pol = []
            obs = ctrl.observe(*frames[0])
            for _ in range(200):
                t0 = time.perf_counter()
                ctrl.runner(obs.astype(np.float32))
                t_pol.append(time.perf_counter() - t0)
            results[-1]["policy_only_median_ms"] = float(np.median(t_pol) * 1e3)
    return {"results": results, "budget_ms": 20.0, "threads": 1, "statistic": "median"}
