"""Benchmarks that print JSON. `inhand bench sim`: raw physics against the full step with touch.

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
