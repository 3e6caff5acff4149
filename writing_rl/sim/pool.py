"""A pool of grasped starting states: grasp once per model variant, start many episodes.

The scripted grasp and the wrist's descent to the paper take ~450 control cycles (1.8 s of
simulated time), ten times a typical episode's own length, so episodes do not repeat them: a
`GraspedPool` draws `size` model variants (domain randomization, `writing_rl.sim.randomization`),
runs the grasp and the descent for all of them in one batch, and keeps each variant's model and
its state with the pen on the paper in force mode. An environment reset then assigns a variant
and copies its state (`HandSim.restore`): microseconds instead of seconds.

Pools are cached per process by (parameters, size, seed, scale, widths), so environments built
with the same settings share one.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from writing_rl.errors import InhandError
from writing_rl.sim.grasp import descend, run_grasp
from writing_rl.sim.params import SimParams, params_to_dict
from writing_rl.sim.randomization import sample_params
from writing_rl.sim.simulator import HandSim

_MAX_ROUNDS = 4
HELD_FRACTION = 0.5
"""A variant whose grasp servo did not settle within its tolerance by the time limit is kept
when every pad still presses at least this share of the grasp force after the pen was let go
(it holds the pen) and the pen reached the paper. Requiring the tolerance redrew 50 of 256
draws (seed 0), all of them holding the pen at 1.18-1.5 N a pad and most of them heavy (their
mass +0.47 randomization half-widths on average, the others' -0.13): the pool was biased
towards light pens."""


@dataclass(frozen=True)
class GraspedPool:
    """`size` variants: their parameters, models, sensor-less twins and grasped states."""

    params: tuple[SimParams, ...]
    models: tuple[mujoco.MjModel, ...]
    quiet_models: tuple[mujoco.MjModel, ...]
    states: dict[str, np.ndarray]  # HandSim.snapshot of the grasped states, rows = variants

    @property
    def size(self) -> int:
        return len(self.params)


_CACHE: dict[tuple, GraspedPool] = {}


def grasped_pool(
    params: SimParams,
    size: int,
    seed: int = 0,
    scale: float = 1.0,
    nthread: int = 1,
    widths: Mapping[str, float] | None = None,
) -> GraspedPool:
    """The pool for these settings (built on first use, then cached)."""
    widths = dict(widths or {})
    key = (
        json.dumps(params_to_dict(params), sort_keys=True),
        size,
        seed,
        scale,
        json.dumps(widths, sort_keys=True),
    )
    if key not in _CACHE:
        _CACHE[key] = build_pool(params, size, seed, scale, nthread, widths)
    return _CACHE[key]


def build_pool(
    params: SimParams,
    size: int,
    seed: int = 0,
    scale: float = 1.0,
    nthread: int = 1,
    widths: Mapping[str, float] | None = None,
) -> GraspedPool:
    """Draw `size` variants (variant 0 is `params` itself; `widths` override the randomization
    table's half-widths, `writing_rl.sim.randomization`), grasp, descend, keep the states.

    A variant is kept when its grasp holds the pen (`grasp_holds`) and the wrist's descent
    put the pen on the paper; one whose grasp fails or whose simulation goes unstable is
    redrawn (a few rounds); if some still fail, raises `InhandError` naming the parameters of
    one that failed.
    """
    if size < 1:
        raise InhandError(f"pool size = {size} must be >= 1")
    rng = np.random.default_rng(seed)
    variants = [params] + [sample_params(params, rng, scale, widths) for _ in range(size - 1)]
    kept: dict[int, tuple] = {}
    for _ in range(_MAX_ROUNDS):
        todo = [k for k in range(size) if k not in kept]
        sim = HandSim(
            params, len(todo), seed=seed, nthread=nthread, variants=[variants[k] for k in todo]
        )
        grasp = run_grasp(sim)
        on_paper = descend(sim)
        ok = grasp_holds(grasp, params.grasp.grasp_force) & on_paper
        snap = sim.snapshot()
        for row, k in enumerate(todo):
            if ok[row]:
                model, quiet = sim.models_of(row)
                kept[k] = (variants[k], model, quiet, {f: v[row] for f, v in snap.items()})
            else:
                failed = variants[k]
                variants[k] = sample_params(params, rng, scale, widths)
        if len(kept) == size:
            break
    else:
        raise InhandError(
            f"{size - len(kept)} of {size} pool variants never grasped the pen and reached the "
            f"paper; last failure: {params_to_dict(failed)['pen']}"
        )
    rows = [kept[k] for k in range(size)]
    states = {f: np.stack([r[3][f] for r in rows]) for f in rows[0][3]}
    return GraspedPool(
        params=tuple(r[0] for r in rows),
        models=tuple(r[1] for r in rows),
        quiet_models=tuple(r[2] for r in rows),
        states=states,
    )


def grasp_holds(grasp, grasp_force: float) -> np.ndarray:
    """[N] bool: the scripted grasp holds the pen: stable, and either settled within its
    tolerance (`closed`) or, at the time limit, every pad pressing at least `HELD_FRACTION`
    of `grasp_force` (N) once the pen hangs in the grasp."""
    pressing = (grasp.pad_force >= HELD_FRACTION * grasp_force).all(axis=1)
    return (grasp.closed | pressing) & ~grasp.unstable
