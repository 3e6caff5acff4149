"""The writing task on N simulated hands, in numpy: reset, step, observe, reward, terminate.

This is the environment's logic without any RL framework; `writing_rl.task.env` wraps it as a
TorchRL `EnvBase` and `writing_rl.task.gym_env` as a Gymnasium environment, so both behave alike.

One `step` is one 50 Hz policy step (Sec. IV-B.1):
1. the action a [N, 6] in [-1, 1] is the six flexion joints' desired displacement from the
   grasp's commands, a * `action_scale` rad (or, with `action_mode="delta"`, an increment of
   a * `delta_scale` rad per step; with `action_mode="grasp"`, the grasp's own motions:
   `writing_rl.task.grasp_action`), kept within `max_offset` rad of the grasp's commands and
   inside the joint ranges; the spread joints hold the grasp;
2. `HandSim.policy_step`: five 250 Hz control cycles, the wrist's compliant controller in each,
   sensors on the last substep;
3. touch: true taxel forces -> the tactile signal model -> per-pad contact position and force;
   the `PoseSource` (privileged now, the estimator later) gives pen axis, x_ext and f_ext;
4. reward (eq. 3, `writing_rl.task.reward`) from ground truth; termination and truncation.

Frames: positions in the observation and the truth keys are in the *stroke frame*: the world
frame shifted so that the pen tip's start point on the paper is the origin (the paper is z = 0).

Episodes end with `terminated` when the pen is dropped (fingertip forces all lost, or the
grasp point slid `drop_distance` along the pen, or the pen tilted by `max_tilt_deg`), or when
the tip has been off the paper for longer than `max_off_paper_time` while it should write;
with `truncated` at the stroke's end and when MuJoCo's warning counters rose (the step is then
marked `unstable`, counted, and the environment must be reset: the caller's next reset).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from writing_rl.errors import ParameterError
from writing_rl.sim.params import SimParams
from writing_rl.sim.pool import grasped_pool
from writing_rl.sim.randomization import check_widths
from writing_rl.sim.rng import EnvRandom
from writing_rl.sim.simulator import HandSim
from writing_rl.task.grasp_action import GRASP_SCALES, grasp_step
from writing_rl.task.reward import TERMS, RewardConfig, reward_terms, weigh
from writing_rl.task.sources import PoseSource, PrivilegedSource

if TYPE_CHECKING:
    from writing_rl.sense.kinematics import Touch
from writing_rl.task.strokes import (
    DEFAULT_SPEED,
    SHAPES,
    Stroke,
    centred,
    is_glyph,
    make_stroke,
    sample_stroke,
)

NUM_ACTIONS = 6
ActionMode = Literal["offset", "delta", "grasp"]
ACTION_MODES: tuple[str, ...] = get_args(ActionMode)
PoseSourceName = Literal["estimator", "estimator:paper", "privileged"]
POSE_SOURCES: tuple[str, ...] = get_args(PoseSourceName)
WristControl = Literal["compliant", "fixed"]
WRIST_CONTROLS: tuple[str, ...] = get_args(WristControl)
MAX_CHAIN = 16
"""Glyphs written in one grasp at most when `TaskConfig.chain_glyphs` chains them (a sentence's
worth: "the quick brown fox" is 16)."""
END_CAUSES = ("", "slid", "tilted", "grip lost", "off paper", "off track", "unstable")
"""Why an episode ended early (`WritingTask.end_cause` indexes it; "" while it runs): the
grasp slid `drop_distance` along or across the pen, the pen tilted `max_tilt_deg`, the
fingertips' forces were all lost, the tip was off the paper too long, or (training only) the
tip left the target by `max_track_error`, the first that applies in this order; or MuJoCo's
simulation went unstable (the step is truncated, not terminated)."""


def as_stroke(stroke: str | Stroke) -> Stroke:
    """A `Stroke` as it is, or the stroke a name makes (`strokes.make_stroke`)."""
    return stroke if isinstance(stroke, Stroke) else make_stroke(stroke)


def estimator_formulation(pose_source: str) -> str:
    """The estimator formulation a pose source names ("estimator" -> "default",
    "estimator:paper" -> "paper")."""
    return pose_source.partition(":")[2] or "default"


@dataclass(frozen=True, kw_only=True)
class TaskConfig:
    """Everything about the writing task that is not the simulator's physics."""

    strokes: tuple[str | Stroke, ...] = tuple(SHAPES)
    """Names for `strokes.make_stroke` (or `Stroke`s themselves, as the glyph-by-glyph writer
    passes); each episode draws one uniformly."""
    speed: float = DEFAULT_SPEED  # m/s along the stroke
    glyph_speed: float = 0.0
    """m/s along digits and text (`strokes.is_glyph`); 0: `speed`. The shapes keep `speed`
    (Table I's pace: the small circle in 2.8 s); slower glyphs are drawn more precisely."""
    centre_strokes: bool = False
    """Centre every stroke's bounding box on the start point (`strokes.centred`; digits and
    text already are): the shapes then need half the reach, and the hand first lifts the pen
    and moves to their first point. Off: a shape starts where the pen starts (Fig. 5(a))."""
    lift_time: float = 0.3  # s at rest before a pen-up move
    lower_time: float = 0.6  # s at rest after it, while the wrist lowers the pen
    lift_height: float = 0.002  # m: the tip's target height during a pen-up move
    action_mode: ActionMode = "delta"
    """The one default of the action interface (training reads it from here): `delta`, the
    action moves the commands by a * `delta_scale` rad per step (an integrating action);
    `offset`, the action is the flexion joints' displacement from the grasp's commands,
    a * `action_scale` rad."""
    action_scale: float = 0.5  # rad at |a| = 1 (offset mode)
    delta_scale: float = 0.02  # rad per policy step at |a| = 1 (delta mode)
    grasp_scales: tuple[float, ...] = GRASP_SCALES
    """m of pad motion per policy step at |a| = 1 in `grasp` mode (`writing_rl.task.
    grasp_action`: move x, move y, squeeze, lift, shear a, shear b)."""
    max_offset: float = 0.5  # rad: flexion commands stay within this of the grasp's
    max_off_paper_time: float = 0.3  # s with the tip off the paper while writing: terminate
    drop_distance: float = 0.01  # m the grasp may slide along / across the pen: terminate
    max_tilt_deg: float = 45.0  # deg the pen axis may tilt from its start: terminate
    max_track_error: float = math.inf
    """m: a pen-down step with the true tip further than this from the target ends the episode
    (training's early termination on a lost track, `TrainConfig.track_termination_mm`, as in
    motion imitation: staying on the stroke is what keeps the episode's rewards coming). Off
    (inf) by default, and so whenever a policy is evaluated, writes or is exported."""
    chain_glyphs: float = 0.0
    """Probability that an environment whose glyph (`strokes.is_glyph`) ended complete goes on
    with another glyph, drawn from this task's glyphs, in the same grasp: no reset, the pen
    slid and tilted as the last glyph left it, the slide and tilt bounds and the observation's
    pen axis still counted from the episode's first grasp, the pose source still tracking.
    That is how `inhand write` writes a line (up to `MAX_CHAIN` glyphs); 0: every episode
    starts from a fresh grasp. Training's only (`TrainConfig.training_task`)."""
    touch_force: float = 0.02  # N: the tip touches the paper above this force
    pool_size: int = 32  # grasped model variants (domain randomization draws)
    randomize: float = 1.0  # scale of the randomization table (0: off)
    randomize_widths: tuple[tuple[str, float], ...] = ()
    """(`section.name`, half-width) pairs replacing or adding rows of the randomization table
    (`writing_rl.sim.randomization`) for this task's pool; () the table as declared."""
    pool_seed: int = 0
    pose_source: PoseSourceName = "estimator"
    """Where the observation's pen pose and extrinsic contact come from: `estimator` (the
    tactile estimator, default formulation), `estimator:paper`, or `privileged` (simulator
    values). A `source=` object passed to `WritingTask` overrides it."""
    wrist: WristControl = "compliant"
    """`compliant`: the wrist's position-force controller (Sec. IV-B.2) holds the tip force
    and lifts and lowers the pen; `fixed`: the wrist holds the height the grasp's descent left
    it at (the paper's Raw SP ablation, Sec. V-C.1): contact is the fingers' alone, and a
    pen-up move cannot lift the pen."""
    observe_extrinsic: bool = True
    """The observation carries the pose source's estimate (`OBS_SOURCE_KEYS`: pen axis,
    extrinsic contact position and force, target error). False zeroes those entries (the
    width stays, so the networks are the same): the ablation's SP variants, which see
    fingertip touch, joints and the target only (Sec. V-C.1)."""
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if self.action_mode not in ACTION_MODES:
            raise ParameterError(
                f"task.action_mode = {self.action_mode!r}: expected one of {ACTION_MODES}"
            )
        scales = self.grasp_scales
        if not (
            isinstance(scales, tuple | list)
            and len(scales) == NUM_ACTIONS
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in scales)
            and all(math.isfinite(v) and v > 0 for v in scales)
        ):
            raise ParameterError(
                f"task.grasp_scales = {self.grasp_scales!r}: expected {NUM_ACTIONS} values > 0 (m)"
            )
        for name in (
            "speed",
            "action_scale",
            "delta_scale",
            "max_offset",
            "drop_distance",
            "touch_force",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"task.{name} = {v!r} must be > 0")
        for name in ("glyph_speed", "lift_time", "lower_time", "lift_height", "max_off_paper_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"task.{name} = {v!r} must be >= 0")
        if not (self.max_track_error > 0):  # inf allowed (off); nan and <= 0 refused
            raise ParameterError(f"task.max_track_error = {self.max_track_error!r} must be > 0")
        if not (math.isfinite(self.chain_glyphs) and 0 <= self.chain_glyphs < 1):
            raise ParameterError(
                f"task.chain_glyphs = {self.chain_glyphs!r}: expected a probability in [0, 1)"
            )
        if not 0 < self.max_tilt_deg <= 90:
            raise ParameterError(f"task.max_tilt_deg = {self.max_tilt_deg!r}: allowed (0, 90]")
        if self.pool_size < 1:
            raise ParameterError(f"task.pool_size = {self.pool_size} must be >= 1")
        if len({path for path, _ in self.randomize_widths}) < len(self.randomize_widths):
            raise ParameterError(f"task.randomize_widths = {self.randomize_widths!r}: a path twice")
        check_widths(dict(self.randomize_widths))
        if self.pose_source not in POSE_SOURCES:
            raise ParameterError(
                f"task.pose_source = {self.pose_source!r}: expected one of {POSE_SOURCES}"
            )
        if self.wrist not in WRIST_CONTROLS:
            raise ParameterError(f"task.wrist = {self.wrist!r}: expected one of {WRIST_CONTROLS}")
        if not isinstance(self.observe_extrinsic, bool):
            raise ParameterError(
                f"task.observe_extrinsic = {self.observe_extrinsic!r}: expected true or false"
            )
        if not self.strokes:
            raise ParameterError("task.strokes is empty: name at least one stroke")
        for name in self.strokes:
            as_stroke(name)  # raises, naming the stroke, if unknown

    @property
    def glyph_pace(self) -> float:
        """The speed (m/s) digits and text are drawn at: `glyph_speed`, or `speed` if unset."""
        return self.glyph_speed or self.speed

    def stroke_speed(self, stroke: Stroke) -> float:
        """The speed (m/s) `stroke` is drawn at: `glyph_pace` for a glyph, else `speed`."""
        return self.glyph_pace if is_glyph(stroke) else self.speed


# The policy observation, in order: name -> width. Positions in m (stroke frame), forces in N.
OBSERVATION_LAYOUT = {
    "contact_pos": 9,  # 3 fingertips x (x, y, z): in-hand contact positions (touch)
    "contact_force": 9,  # 3 x vector force on the pen (touch)
    "in_contact": 3,  # 3 x {0, 1} (touch)
    "pen_axis_rel": 3,  # pen axis minus its initial axis (source)
    "ext_pos": 3,  # extrinsic contact (pen tip) position (source)
    "ext_force": 1,  # extrinsic contact normal force f_ext (source)
    "finger_q": 8,  # joint angles, normalized to [-1, 1] over the joint ranges
    "target_pos": 2,  # x_tg for the end of this step
    "target_vel": 2,  # v_tg
    "pen_down": 1,  # 1 while the stroke writes, 0 during a pen-up move
    "target_err": 2,  # x_tg minus ext_pos (x, y): from the source, not the truth
    "prev_action": NUM_ACTIONS,
}
OBS_SOURCE_KEYS = ("pen_axis_rel", "ext_pos", "ext_force", "target_err")
"""Observation parts that come from the `PoseSource` (privileged now, estimated later)."""


def assemble_observation(
    in_contact: np.ndarray,
    contact_pos: np.ndarray,
    contact_force: np.ndarray,
    pen_axis: np.ndarray,
    tip_pos: np.ndarray,
    f_ext: np.ndarray,
    axis0: np.ndarray,
    origin: np.ndarray,
    q: np.ndarray,
    q_lo: np.ndarray,
    q_hi: np.ndarray,
    target: np.ndarray,
    prev_action: np.ndarray,
) -> np.ndarray:
    """The policy observation [n, OBS_DIM] (float64) in `OBSERVATION_LAYOUT` order, from the
    touch features (in contact [n, 3], positions and forces [n, 3, 3], world), the pose
    source's axis [n, 3], tip [n, 3] and f_ext [n], the episode's start axis and origin, the
    joint angles [n, 8] with their ranges, the target [n, >= 5] (pos, vel, pen down) and the
    previous action [n, 6]. Shared by the environment and the real-time controller."""
    n = len(q)
    contact_rel = np.where(in_contact[..., None], contact_pos - origin[:, None, :], 0.0)
    ext_pos = tip_pos - origin
    parts = {
        "contact_pos": contact_rel.reshape(n, 9),
        "contact_force": contact_force.reshape(n, 9),
        "in_contact": in_contact.astype(float),
        "pen_axis_rel": pen_axis - axis0,
        "ext_pos": ext_pos,
        "ext_force": np.asarray(f_ext, dtype=float).reshape(n, 1),
        "finger_q": 2.0 * (q - q_lo) / (q_hi - q_lo) - 1.0,
        "target_pos": target[:, TARGET["pos"]],
        "target_vel": target[:, TARGET["vel"]],
        "pen_down": target[:, TARGET["pen_down"]],
        "target_err": target[:, TARGET["pos"]] - ext_pos[:, 0:2],
        "prev_action": prev_action,
    }
    return np.concatenate([parts[k] for k in OBSERVATION_LAYOUT], axis=1)


def observation_slices() -> dict[str, slice]:
    """Column slices of an observation [..., OBS_DIM] by `OBSERVATION_LAYOUT` name."""
    return _slices(OBSERVATION_LAYOUT)


OBS_DIM = sum(OBSERVATION_LAYOUT.values())

TARGET_LAYOUT = {
    "pos": 2,  # m, stroke frame: x_tg
    "vel": 2,  # m/s: v_tg
    "pen_down": 1,  # 1 while the stroke writes, 0 during a pen-up move
    "wrist_down": 1,  # 1 while the wrist should hold the pen on the paper
}
"""A stroke's target array, one row per policy step: name -> width (`target_columns`)."""


def _slices(layout: dict[str, int]) -> dict[str, slice]:
    out, i = {}, 0
    for name, width in layout.items():
        out[name] = slice(i, i + width)
        i += width
    return out


def target_columns() -> dict[str, slice]:
    """Column slices of a target array [..., 6] by `TARGET_LAYOUT` name."""
    return _slices(TARGET_LAYOUT)


TARGET = target_columns()
_OBS_SLICES = observation_slices()
_UNSTABLE = END_CAUSES.index("unstable")

TRUTH_LAYOUT = {
    "tip_pos": 3,  # m, stroke frame
    "pen_axis": 3,
    "tip_force": 1,  # N
    "pad_force": 3,  # N
    "track_err": 2,  # m: tip minus target, x and y
}
"""Simulator ground truth reported every step, never in the observation."""


@dataclass
class StepResult:
    """What one step (or a reset) gives, [N, ...] numpy arrays."""

    observation: np.ndarray  # [N, OBS_DIM] float32
    truth: dict[str, np.ndarray]  # TRUTH_LAYOUT, float32
    reward: np.ndarray  # [N] float32
    terms: dict[str, np.ndarray]  # weighted terms, [N] float32 each
    terminated: np.ndarray  # [N] bool
    truncated: np.ndarray  # [N] bool
    unstable: np.ndarray  # [N] bool

    def copy_rows_from(self, other: StepResult, ids: np.ndarray) -> StepResult:
        """A copy of this result with rows `ids` taken from `other` (which has len(ids) rows)."""

        def put(mine: np.ndarray, theirs: np.ndarray) -> np.ndarray:
            out = mine.copy()
            out[ids] = theirs
            return out

        return StepResult(
            observation=put(self.observation, other.observation),
            truth={k: put(v, other.truth[k]) for k, v in self.truth.items()},
            reward=put(self.reward, other.reward),
            terms={k: put(v, other.terms[k]) for k, v in self.terms.items()},
            terminated=put(self.terminated, other.terminated),
            truncated=put(self.truncated, other.truncated),
            unstable=put(self.unstable, other.unstable),
        )


class WritingTask:
    """N writing episodes on one `HandSim` batch."""

    def __init__(
        self,
        params: SimParams | None = None,
        config: TaskConfig | None = None,
        num_envs: int = 1,
        *,
        seed: int = 0,
        source: PoseSource | None = None,
        nthread: int = 1,
    ):
        self.params = SimParams() if params is None else params
        self.config = TaskConfig() if config is None else config
        self.num_envs = num_envs
        cfg = self.config
        self.pool = grasped_pool(
            self.params,
            cfg.pool_size,
            cfg.pool_seed,
            cfg.randomize,
            nthread,
            dict(cfg.randomize_widths),
        )
        self.sim = HandSim(self.params, num_envs, seed=seed, nthread=nthread)
        self.sim.wrist.fixed[:] = cfg.wrist == "fixed"
        self.rng = self.sim.rng
        from writing_rl.sense.kinematics import HandKinematics

        # touch features reach the world frame through kinematics on the measured joint
        # angles (as on the real hand), never through the simulator's body poses
        self.kin = HandKinematics(self.params)
        self.source = self._make_source(cfg.pose_source) if source is None else source
        made = [as_stroke(n) for n in cfg.strokes]
        trajs = [
            sample_stroke(
                centred(s) if cfg.centre_strokes else s,
                cfg.stroke_speed(s),
                self.params.physics.policy_hz,
                lift_time=cfg.lift_time,
                lower_time=cfg.lower_time,
            )
            for s in made
        ]
        self.stroke_names = tuple(s.name for s in made)
        self.glyph_strokes = np.flatnonzero([is_glyph(s) for s in made])
        """Indices of this task's glyph strokes (what `TaskConfig.chain_glyphs` chains)."""
        self.stroke_len = np.array([len(t) for t in trajs])
        t_max = self.stroke_len.max()
        self.stroke_targets = np.zeros((len(trajs), t_max, sum(TARGET_LAYOUT.values())))
        """[strokes, steps, 6] per stroke and policy step, columns by `TARGET_LAYOUT`; a
        shorter stroke repeats its last row."""
        for s, t in enumerate(trajs):
            self.stroke_targets[s, : len(t)] = np.concatenate(
                [t.pos, t.vel, t.pen_down[:, None], t.wrist_down[:, None]], axis=1
            )
            self.stroke_targets[s, len(t) :] = self.stroke_targets[s, len(t) - 1]
        idx = self.sim.index
        rng_lo = self.sim.model.jnt_range[self.sim.model.actuator_trnid[idx.finger_ctrl, 0]]
        self._q_lo, self._q_hi = rng_lo[:, 0], rng_lo[:, 1]
        n = num_envs
        self.variant = np.zeros(n, dtype=np.int64)
        self.stroke = np.zeros(n, dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)
        self.origin = np.zeros((n, 3))
        self.axis0 = np.zeros((n, 3))
        self.in_hand0 = np.zeros((n, 3))
        self.q_grasp = np.zeros((n, 8))
        self.z_down = np.zeros(n)  # the wrist's descent target
        self.prev_action = np.zeros((n, NUM_ACTIONS))
        self.off_paper = np.zeros(n, dtype=np.int64)
        self.end_cause = np.zeros(n, dtype=np.int64)
        """[N] index into `END_CAUSES` of the last step's termination (0: not terminated)."""
        self.slide = np.zeros(n)
        """[N] m the grasp has slid on the pen since the grasp began (last step): the episode's
        start, or with `TaskConfig.chain_glyphs` the first glyph of the grasp."""
        self.tilt_deg = np.zeros(n)
        """[N] deg the pen axis has tilted from its start (last step)."""
        self.lifted = np.zeros(n, dtype=bool)  # has the wrist been told to lift the pen?
        self.chain = np.zeros(n, dtype=np.int64)
        """[N] glyphs written in this grasp before the current one (`TaskConfig.chain_glyphs`;
        0: the episode started from a fresh grasp)."""
        self.f_ext = np.zeros(n)
        self._last: StepResult | None = None
        self.timings: defaultdict[str, float] = defaultdict(float)
        """Cumulative wall time (s) in `physics`, `touch`, `observation`, `action`, `reset`;
        `estimator` (the pose source) is part of `observation`."""
        self.unstable_count = 0
        self.episodes = 0

    def _make_source(self, name: str) -> PoseSource:
        if name == "privileged":
            return PrivilegedSource()
        from writing_rl.task.estimator_source import EstimatorSource

        return EstimatorSource(self.sim, estimator_formulation(name), kin=self.kin)

    # --- episodes --------------------------------------------------------------------------

    def seed(self, seed: int) -> None:
        """Re-seed every environment's stream (environment i: seed + i)."""
        rng = EnvRandom.from_seed(seed, self.num_envs)
        self.rng = self.sim.rng = self.sim.tactile.rng = rng

    def reset(self, ids: np.ndarray | None = None, strokes: np.ndarray | None = None) -> StepResult:
        """Start new episodes in `ids` (None: all; an index array or an [N] bool mask), with
        stroke indices `strokes` (one per id; default: drawn from each environment's stream).

        Returns every environment's result: fresh observations for `ids`, the last step's
        result, untouched, for the others (which are not advanced in any way).
        """
        ids = np.arange(self.num_envs) if ids is None else np.asarray(ids)
        if ids.dtype == bool:
            ids = np.flatnonzero(ids)
        ids = ids.astype(np.int64)
        t0 = time.perf_counter()
        if len(ids):
            self._reset_ids(ids, strokes)
        self.timings["reset"] += time.perf_counter() - t0
        fresh = self._observe(
            ids, np.zeros((len(ids), NUM_ACTIONS)), np.zeros(len(ids), bool), reset=True
        )
        if self._last is None or len(ids) == self.num_envs:
            self._last = fresh
            return fresh
        out = self._last.copy_rows_from(fresh, ids)
        self._last = out
        return out

    def _chained(self, ids: np.ndarray, strokes: np.ndarray | None) -> np.ndarray:
        """[len(ids)] bool: which of `ids` go on with another glyph in the same grasp
        (`TaskConfig.chain_glyphs`): their glyph ended complete (not terminated, not unstable:
        the last step of its stroke), fewer than `MAX_CHAIN` glyphs in this grasp, and a draw
        from their stream below `chain_glyphs`. Never when the caller names the strokes."""
        p = self.config.chain_glyphs
        if p <= 0 or strokes is not None or not len(self.glyph_strokes):
            return np.zeros(len(ids), dtype=bool)
        stroke = self.stroke[ids]
        whole = (self.end_cause[ids] == 0) & (self.t[ids] >= self.stroke_len[stroke] - 1)
        glyph = np.isin(stroke, self.glyph_strokes)
        draw = self.rng.random((), ids)  # always drawn: a stream's draws do not depend on it
        return whole & glyph & (self.chain[ids] < MAX_CHAIN - 1) & (draw < p)

    def _chain_ids(self, ids: np.ndarray) -> None:
        """The next glyph in the same grasp for `ids`: a glyph stroke drawn from each one's
        stream, its step counter restarted; the simulation, the grasp's references (origin,
        axis, in-hand point, commands) and the pose source go on as they are."""
        pick = self.rng.integers(len(self.glyph_strokes), ids)
        self._restart_stroke(ids, self.glyph_strokes[pick])
        self.end_cause[ids] = 0
        self.chain[ids] += 1
        self.episodes += len(ids)

    def _restart_stroke(self, ids: np.ndarray, stroke) -> None:
        """Stroke index (or indices) `stroke` from its first step in `ids`, the hand holding
        the pen where it is: the step counter, previous action and off-paper count restart."""
        self.stroke[ids] = stroke
        self.t[ids] = 0
        self.prev_action[ids] = 0.0
        self.off_paper[ids] = 0

    def _reset_ids(self, ids: np.ndarray, strokes: np.ndarray | None = None) -> None:
        chained = self._chained(ids, strokes)
        if chained.any():
            self._chain_ids(ids[chained])
            ids = ids[~chained]  # (never chained when the caller names the strokes)
            if not len(ids):
                return
        pool, sim = self.pool, self.sim
        variant = self.rng.integers(pool.size, ids)
        if strokes is None:
            stroke = self.rng.integers(len(self.stroke_names), ids)
        else:
            stroke = np.asarray(strokes, dtype=np.int64).reshape(len(ids))
        sim.assign_models(
            ids,
            [pool.models[k] for k in variant],
            [pool.quiet_models[k] for k in variant],
            [pool.params[k] for k in variant],
        )
        sim.restore(ids, pool.states, variant)
        self.variant[ids], self.stroke[ids] = variant, stroke
        self.t[ids] = 0
        tip, axis = sim.pen_pose()
        self.origin[ids] = tip[ids] * [1.0, 1.0, 0.0]
        self.axis0[ids] = axis[ids]
        self.in_hand0[ids] = sim.pen_in_hand()[ids]
        self.q_grasp[ids] = sim.finger_targets()[ids]
        self.z_down[ids] = sim.wrist.z_target[ids]
        self.prev_action[ids] = 0.0
        self.off_paper[ids] = 0
        self.end_cause[ids] = 0
        self.slide[ids] = self.tilt_deg[ids] = 0.0
        self.lifted[ids] = False
        self.chain[ids] = 0
        self.source.reset(sim, ids)
        self.episodes += len(ids)

    def targets(self, t: np.ndarray | None = None, stroke: np.ndarray | None = None) -> np.ndarray:
        """[n, 6] targets (columns by `TARGET_LAYOUT`) at step indices t (default: every
        environment's current step) of `stroke` (default: every environment's)."""
        t = self.t if t is None else t
        stroke = self.stroke if stroke is None else stroke
        return self.stroke_targets[stroke, np.minimum(t, self.stroke_len[stroke] - 1)]

    # --- stepping --------------------------------------------------------------------------

    def step(self, action: np.ndarray) -> StepResult:
        """One policy step for every environment; `action` [N, 6] in [-1, 1] (clipped)."""
        t0 = time.perf_counter()
        action = np.asarray(action, dtype=np.float64).reshape(self.num_envs, NUM_ACTIONS)
        if not np.isfinite(action).all():
            bad = np.flatnonzero(~np.isfinite(action).all(axis=1))
            raise ParameterError(f"action is not finite in environments {bad.tolist()}")
        action = np.clip(action, -1.0, 1.0)
        cfg, sim = self.config, self.sim
        flex = sim.index.flexion
        q = sim.finger_targets()
        grasp = self.q_grasp[:, flex]
        if cfg.action_mode == "offset":
            target = grasp + cfg.action_scale * action
        elif cfg.action_mode == "grasp":
            hand = self.params.hand
            target = q[:, flex] + grasp_step(action, q[:, flex], q[:, sim.index.spread],
                                             hand.proximal_length, hand.distal_length,
                                             cfg.grasp_scales)  # fmt: skip
        else:
            target = q[:, flex] + cfg.delta_scale * action
        q[:, flex] = np.clip(target, grasp - cfg.max_offset, grasp + cfg.max_offset)
        sim.set_finger_targets(q)
        # the wrist lifts / lowers the pen when the target's pen state differs from its own
        self._hold_pen(self.targets(self.t + 1)[:, TARGET["wrist_down"]][:, 0] > 0.5)
        t1 = time.perf_counter()
        unstable = sim.policy_step(f_ext=self.f_ext.copy())
        self.timings["action"] += t1 - t0
        self.timings["physics"] += time.perf_counter() - t1
        self.t += 1
        self._last = self._observe(np.arange(self.num_envs), action, unstable, reset=False)
        return self._last

    def _hold_pen(self, want_down: np.ndarray) -> None:
        """The wrist lifts the pen `lift_height` where it is down and should not be, and lowers
        it to its writing height where it is lifted and should write ([N] bool)."""
        sim = self.sim
        lift = np.flatnonzero(~want_down & ~self.lifted)
        lower = np.flatnonzero(want_down & self.lifted)
        if len(lift):
            sim.wrist.move_to(lift, sim.wrist.z_cmd[lift] + self.config.lift_height)
        if len(lower):
            sim.wrist.move_to(lower, self.z_down[lower])
        self.lifted = ~want_down

    # --- a writer's moves between strokes (the arm carries the hand) -------------------------

    def carry(self, wrist_xy: np.ndarray, finger_q: np.ndarray, pen_up: bool) -> StepResult:
        """One policy step without the policy, for every environment: the arm commands the
        wrist stage to `wrist_xy` [N, 2] (m), the fingers are commanded to `finger_q` [N, 8]
        (rad), and the wrist lifts the pen `lift_height` above its writing height (`pen_up`)
        or lowers it again. Touch and the pose source run as in `step` (the estimator keeps
        tracking); the stroke's step counter does not advance. A writer moving the hand
        between glyphs calls this, then `begin_stroke`."""
        sim = self.sim
        every = np.arange(self.num_envs)
        sim.set_wrist_xy(np.asarray(wrist_xy, dtype=float).reshape(self.num_envs, 2))
        sim.set_finger_targets(np.asarray(finger_q, dtype=float).reshape(self.num_envs, 8))
        self._hold_pen(np.full(self.num_envs, not pen_up))
        unstable = sim.policy_step(f_ext=self.f_ext.copy())
        self._last = self._observe(every, np.zeros((self.num_envs, NUM_ACTIONS)), unstable, False)
        return self._last

    def begin_stroke(self, stroke: int, origin: np.ndarray) -> StepResult:
        """Start stroke index `stroke` in every environment without resetting the simulation
        (the hand holds the pen where it is): its frame's origin is `origin` [N, 3] (m,
        world; the paper, z = 0), the step counter restarts, the previous action is zero."""
        every = np.arange(self.num_envs)
        self._restart_stroke(every, stroke)
        self.origin[:] = np.asarray(origin, dtype=float).reshape(self.num_envs, 3) * [1, 1, 0]
        zero = np.zeros((self.num_envs, NUM_ACTIONS))
        self._last = self._observe(every, zero, np.zeros(self.num_envs, bool), reset=True)
        return self._last

    def _observe(
        self, ids: np.ndarray, action: np.ndarray, unstable: np.ndarray, reset: bool
    ) -> StepResult:
        """Observation, truth, reward and done flags of environments `ids` ([n, ...])."""
        t0 = time.perf_counter()
        measured, q, touch = self._touch(ids)
        contacts = touch.world()
        t1 = time.perf_counter()
        self.timings["touch"] += t1 - t0
        est = self.source.estimate(self.sim, measured, ids, touch)
        self.timings["estimator"] += time.perf_counter() - t1
        self.f_ext[ids] = np.asarray(est.tip_force, dtype=float)  # the wrist's next force input
        t, stroke = self.t[ids], self.stroke[ids]
        now = self.targets(t, stroke)
        observation = self._observation(ids, contacts, q, est, self.targets(t + 1, stroke), action)
        truth = self._truth(ids, now)
        terms = self._reward_terms(ids, truth, now, action)
        terminated, truncated = self._termination(ids, truth, now, unstable)
        if reset:  # a fresh episode is neither done nor rewarded
            self.end_cause[ids] = 0
            terminated[:] = truncated[:] = False
        for term in terms.values():
            term[unstable | reset] = 0.0  # an unstable step's state is garbage
        weighted, reward = weigh(self.config.reward, terms)
        self.prev_action[ids] = action
        self.unstable_count += int(unstable.sum())
        result = StepResult(
            observation=observation.astype(np.float32),
            truth={k: v.astype(np.float32) for k, v in truth.items()},
            reward=reward,
            terms=weighted,
            terminated=terminated,
            truncated=truncated,
            unstable=unstable,
        )
        self.timings["observation"] += time.perf_counter() - t1
        return result

    def _touch(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, Touch]:
        """Measured taxel forces [n, 3, T] (the signal model's output), joint angles [n, 8]
        and the touch in the fingertips' link frames (`HandKinematics.touch`)."""
        sim = self.sim
        measured = sim.tactile.measure(sim.taxel_forces()[ids], ids)
        q = sim.finger_qpos()[ids]
        wrist_q = sim.wrist_stages()[ids]
        self.last_measured = measured
        return measured, q, self.kin.touch(measured, q, wrist_q, self.params.tactile)

    def _observation(self, ids, contacts, q, est, target, action) -> np.ndarray:
        """The policy's input [n, OBS_DIM] from touch, the pose source's estimate `est`, the
        joint angles and the target the step should reach (`assemble_observation`)."""
        in_contact, contact_pos, contact_force = contacts
        obs = assemble_observation(
            in_contact,
            contact_pos,
            contact_force,
            est.pen_axis,
            est.tip_pos,
            np.asarray(est.tip_force, dtype=float),
            self.axis0[ids],
            self.origin[ids],
            q,
            self._q_lo,
            self._q_hi,
            target,
            action,
        )
        if not self.config.observe_extrinsic:
            for key in OBS_SOURCE_KEYS:
                obs[:, _OBS_SLICES[key]] = 0.0
        return obs

    def _truth(self, ids: np.ndarray, now: np.ndarray) -> dict[str, np.ndarray]:
        """The simulator's ground truth (`TRUTH_LAYOUT`, stroke frame) against the target of
        the current step `now` [n, 6]."""
        sim = self.sim
        tip, axis = sim.pen_pose()
        tip_rel = tip[ids] - self.origin[ids]
        return {
            "tip_pos": tip_rel,
            "pen_axis": axis[ids],
            "tip_force": sim.tip_force()[ids][:, None],
            "pad_force": sim.pad_forces()[ids],
            "track_err": tip_rel[:, :2] - now[:, TARGET["pos"]],
        }

    def _reward_terms(self, ids, truth, now, action) -> dict[str, np.ndarray]:
        """Eq. 3's unweighted terms (`writing_rl.task.reward`) from the ground truth."""
        cfg = self.config
        pen_down = now[:, TARGET["pen_down"]][:, 0] > 0.5
        tip_force = truth["tip_force"][:, 0]
        return reward_terms(
            cfg.reward,
            tip_err_xy=truth["track_err"],
            tip_height_err=truth["tip_pos"][:, 2] - np.where(pen_down, 0.0, cfg.lift_height),
            action=action,
            prev_action=self.prev_action[ids],
            pad_force=truth["pad_force"],
            grasp_force=self.params.grasp.grasp_force,
            tip_force_err=tip_force - np.where(pen_down, self.params.wrist.f_desired, 0.0),
            pad_cone_use=self.sim.pad_cone_use()[ids] if cfg.reward.r_grip else None,
            slide_share=self._slid(ids) / cfg.drop_distance if cfg.reward.r_slide else None,
        )

    def _slid(self, ids: np.ndarray) -> np.ndarray:
        """[n] m the grasp has slid on the pen since the grasp began (the "slid" bound's)."""
        return np.linalg.norm(self.sim.pen_in_hand()[ids] - self.in_hand0[ids], axis=1)

    def _termination(self, ids, truth, now, unstable) -> tuple[np.ndarray, np.ndarray]:
        """`terminated` [n] (the pen dropped: no grip, slid, tilted; off the paper too long
        while writing; or, in training with `max_track_error`, too far from the target) and
        `truncated` [n] (the stroke's end, or an unstable step)."""
        cfg = self.config
        pen_down = now[:, TARGET["pen_down"]][:, 0] > 0.5
        touching = truth["tip_force"][:, 0] > cfg.touch_force
        off_paper = np.where(pen_down & ~touching, self.off_paper[ids] + 1, 0)
        self.off_paper[ids] = off_paper
        off_limit = int(math.floor(cfg.max_off_paper_time * self.params.physics.policy_hz))
        slid = self._slid(ids)
        tilt_cos = np.einsum("ni,ni->n", truth["pen_axis"], self.axis0[ids])
        lost = truth["pad_force"].sum(axis=1) < cfg.touch_force
        tilted = tilt_cos < math.cos(math.radians(cfg.max_tilt_deg))
        off_track = np.zeros_like(pen_down)
        if math.isfinite(cfg.max_track_error):  # training's early termination only
            off_track = pen_down & (
                np.linalg.norm(truth["track_err"], axis=1) > cfg.max_track_error
            )
        causes = (slid > cfg.drop_distance, tilted, lost, off_paper > off_limit, off_track)
        terminated = np.logical_or.reduce(causes) & ~unstable
        first = 1 + np.argmax(np.stack(causes), axis=0)
        self.end_cause[ids] = np.where(terminated, first, np.where(unstable, _UNSTABLE, 0))
        self.slide[ids] = slid
        self.tilt_deg[ids] = np.degrees(np.arccos(np.clip(tilt_cos, -1.0, 1.0)))
        truncated = (self.t[ids] >= self.stroke_len[self.stroke[ids]] - 1) | unstable
        return terminated, truncated


__all__ = [
    "END_CAUSES",
    "OBSERVATION_LAYOUT",
    "OBS_DIM",
    "TARGET_LAYOUT",
    "TERMS",
    "TRUTH_LAYOUT",
    "TaskConfig",
    "WritingTask",
]
