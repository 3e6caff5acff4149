"""Domain randomization: the table, the draws, and per-simulation models that really differ."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from writing_rl.errors import ParameterError
from writing_rl.sim.grasp import run_grasp
from writing_rl.sim.params import SimParams, params_to_dict
from writing_rl.sim.pool import build_pool, grasp_holds
from writing_rl.sim.randomization import randomization_ranges, randomization_table, sample_params
from writing_rl.sim.simulator import HandSim
from writing_rl.task.writing_task import TaskConfig, WritingTask

PAPER_SET = {  # Sec. IV-C.3: pen mass, geometry, grasp position, frictions; joint gains
    "pen.mass",
    "pen.radius",
    "pen.length",
    "pen.grasp_height",
    "pen.pad_friction",
    "pen.tip_friction",
    "hand.kp",
    "hand.kd",
}


def _value(params: SimParams, path: str):
    section, name = path.split(".")
    return np.asarray(getattr(getattr(params, section), name), dtype=float)


def test_the_table_is_the_parameter_metadata():
    assert {row.path for row in randomization_table()} == PAPER_SET


def test_draws_stay_in_bounds_vary_and_centre_on_the_configured_values():
    base = SimParams().replace(hand={"kp": (40.0,) * 8})  # e.g. a calibration's gains
    ranges = randomization_ranges(base)
    lo, hi = ranges["hand.kp"]
    np.testing.assert_allclose(0.5 * (lo + hi), 40.0)  # centred on the calibrated value
    rng = np.random.default_rng(0)
    draws = [sample_params(base, rng) for _ in range(200)]
    for path, (lo, hi) in ranges.items():
        values = np.array([_value(d, path) for d in draws])
        assert np.all(values >= lo - 1e-12) and np.all(values <= hi + 1e-12), path
        assert values.std(axis=0).min() > 0, path  # it does vary
    kp = np.array([d.hand.kp for d in draws])
    assert not np.allclose(kp[:, 0], kp[:, 1])  # per joint, independently
    # the rest of the parameters is untouched
    fixed = params_to_dict(base)
    for d in draws[:5]:
        got = params_to_dict(d)
        assert got["tactile"] == fixed["tactile"] and got["wrist"] == fixed["wrist"]
        assert got["pen"]["tip_radius"] == fixed["pen"]["tip_radius"]
    assert sample_params(base, rng, scale=0.0) is base
    with pytest.raises(ParameterError, match="scale"):
        sample_params(base, rng, scale=-1.0)


def test_pool_variants_have_their_own_models_and_the_batch_runs_them():
    pool = build_pool(SimParams(), 3, seed=1)
    pen_masses = []
    for params, model in zip(pool.params, pool.models, strict=True):
        pen = model.body("pen")
        assert pen.mass[0] == pytest.approx(params.pen.mass)
        np.testing.assert_allclose(model.actuator_gainprm[:8, 0], params.hand.kp)
        barrel = model.geom("pen_barrel")
        assert barrel.size[0] == pytest.approx(params.pen.radius)
        assert barrel.friction[0] == pytest.approx(params.pen.pad_friction)
        pen_masses.append(pen.mass[0])
    assert len(set(pen_masses)) == 3
    # the same seed draws the same variants
    again = build_pool(SimParams(), 3, seed=1)
    assert [params_to_dict(p) for p in again.params] == [params_to_dict(p) for p in pool.params]

    task = WritingTask(config=TaskConfig(pool_size=4), num_envs=6, seed=0)
    task.reset()
    for i in range(6):
        model = task.sim.batch.get_model(i)
        variant = task.pool.params[task.variant[i]]
        assert model.body("pen").mass[0] == pytest.approx(variant.pen.mass)
        assert model.geom("pen_barrel").size[0] == pytest.approx(variant.pen.radius)
    assert len(set(task.variant.tolist())) > 1


def test_a_pen_whose_grasp_servo_stops_short_of_its_tolerance_is_kept_not_redrawn():
    # Draw 9 of seed 0 (a 16.6 g pen): its grasp servo ends at 1.32-1.45 N a pad, outside the
    # 5% tolerance of 1.5 N at the time limit, yet holds the pen and reaches the paper. The
    # pool refused such pens and redrew them (7 of the shipped policy's 32, mostly the heavy
    # ones), so the pool under-represented heavy pens; it must keep them.
    base = SimParams()
    rng = np.random.default_rng(0)
    heavy = [sample_params(base, rng, 1.0) for _ in range(9)][-1]
    sim = HandSim(heavy, 1, seed=0, variants=[heavy])
    grasp = run_grasp(sim)
    assert not grasp.closed[0] and (grasp.pad_force[0] > 1.0).all()  # the case itself
    assert grasp_holds(grasp, heavy.grasp.grasp_force)[0]
    pool = build_pool(heavy, 1, seed=0, scale=0.0)  # no redraw possible: refused before
    assert params_to_dict(pool.params[0]) == params_to_dict(heavy)
    # a grasp that lost a pad, or went unstable, is not held
    lost = dataclasses.replace(grasp, pad_force=grasp.pad_force * [[1.0, 0.2, 1.0]])
    unstable = dataclasses.replace(grasp, unstable=np.ones(1, dtype=bool))
    assert not grasp_holds(lost, 1.5)[0] and not grasp_holds(unstable, 1.5)[0]


def test_the_pool_keeps_its_first_draws_so_its_pens_are_the_randomization_distribution():
    # With every grasp held, no variant is redrawn: the kept pool is the first-round draws.
    base = SimParams()
    rng = np.random.default_rng(0)
    first = [base] + [sample_params(base, rng, 1.0) for _ in range(15)]
    pool = build_pool(base, 16, seed=0)
    assert [params_to_dict(p) for p in pool.params] == [params_to_dict(p) for p in first]


def test_a_width_override_widens_its_row_alone_and_leaves_the_other_draws_as_they_were():
    base = SimParams()
    widths = {"pen.pad_friction": 0.4}  # the table's 0.25
    lo, hi = randomization_ranges(base, 1.0, widths)["pen.pad_friction"]
    assert (lo, hi) == pytest.approx((0.6, 1.4))
    rng_plain, rng_wide = np.random.default_rng(3), np.random.default_rng(3)
    plain = [sample_params(base, rng_plain) for _ in range(300)]
    wide = [sample_params(base, rng_wide, 1.0, widths) for _ in range(300)]
    friction = np.array([p.pen.pad_friction for p in wide])
    assert friction.min() < 0.7 and friction.max() > 1.3  # beyond the table's 0.75-1.25
    assert ((friction >= 0.6 - 1e-12) & (friction <= 1.4 + 1e-12)).all()
    for a, b in zip(plain, wide, strict=True):
        da, db = params_to_dict(a), params_to_dict(b)
        da["pen"].pop("pad_friction"), db["pen"].pop("pad_friction")
        assert da == db  # every other row drew the same values
    # a field the table leaves fixed can be randomized; width 0 removes a row
    assert "pen.tip_radius" in randomization_ranges(base, 1.0, {"pen.tip_radius": 0.1})
    assert "pen.mass" not in randomization_ranges(base, 1.0, {"pen.mass": 0.0})


@pytest.mark.parametrize(
    ("entries", "message"),
    [
        (("pen.padfriction=0.4",), "'pen.padfriction': not a real-valued parameter"),
        (("tactile.rows=0.1",), "'tactile.rows': not a real-valued parameter"),
        (("pen.pad_friction",), "expected section.name=half-width"),
        (("pen.pad_friction=wide",), "expected section.name=half-width"),
        (("pen.pad_friction=1.2",), "expected a half-width in [0, 1)"),
        (("pen.pad_friction=0.3", "pen.pad_friction=0.4"), "given twice"),
    ],
)
def test_a_bad_width_override_is_refused_naming_it(entries, message):
    from writing_rl.learn.config import TrainConfig

    with pytest.raises(ParameterError, match=re.escape(message)):
        TrainConfig(randomize_widths=entries)


def test_a_run_s_pool_draws_the_widened_row_and_its_config_keeps_the_widths():
    from writing_rl.learn.config import TrainConfig, config_from_dict, config_to_dict

    cfg = TrainConfig(randomize_widths=("pen.pad_friction=0.9",), pool_size=6)
    again = config_from_dict(json.loads(json.dumps(config_to_dict(cfg))))
    assert again == cfg and again.task().randomize_widths == (("pen.pad_friction", 0.9),)
    pool = WritingTask(config=again.task(), num_envs=1, seed=0).pool
    rng = np.random.default_rng(0)  # the pool's own draws: pool seed 0
    expected = [SimParams()] + [
        sample_params(SimParams(), rng, 1.0, {"pen.pad_friction": 0.9}) for _ in range(5)
    ]
    assert [p.pen.pad_friction for p in pool.params] == pytest.approx(
        [p.pen.pad_friction for p in expected]
    )
    assert min(p.pen.pad_friction for p in pool.params) < 0.75  # outside the table's range
    assert [m.geom("pen_barrel").friction[0] for m in pool.models] == pytest.approx(
        [p.pen.pad_friction for p in pool.params]
    )
