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

from writing_rl.grasp import descend, run_grasp
from writing_rl.model import make_model
from writing_rl.params import SimParams
from writing_rl.sim import HandSim
from writing_rl.tactile import contact_features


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

    from writing_rl.env import WritingEnv
    from writing_rl.task import TaskConfig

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
    shares = {k: v / sum(walls) for k, v in sorted(task.timings.items())}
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
