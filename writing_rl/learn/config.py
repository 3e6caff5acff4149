"""Training settings: `TrainConfig`, its presets, its JSON form, and the git revision.

Read by the trainer, by evaluation (a run's `config.json` rebuilds its task), by export and by
the controller; living apart from the trainer keeps `learn.evaluate` and `deploy/` from
importing it (and broke the old train <-> evaluate import cycle).
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from writing_rl.errors import ParameterError
from writing_rl.learn.networks import CRITIC_INPUTS, CriticInputs
from writing_rl.sim.params import SimParams, params_from_dict, read_json_file
from writing_rl.sim.randomization import parse_widths
from writing_rl.task.grasp_action import GRASP_SCALES
from writing_rl.task.reward import RewardConfig
from writing_rl.task.writing_task import ActionMode, PoseSourceName, TaskConfig, WristControl

MAX_SEED = 2**32 - 1
"""The largest seed (numpy's and torch's generators take it; the task seeds s + i)."""


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Every training setting; each is also a command-line option (`--num-envs 64`, ...)."""

    preset: str = "default"
    num_envs: int = 256
    """256 environments, 32 steps each per batch: 1.25x the frames per second of 32 environments
    x 128 steps and at 3M frames no worse per frame (Table I mean 6.6 against 8.2 mm over four
    seeds, with a larger spread between seeds; README, "The default training configuration")."""
    frames_per_batch: int = 8192
    total_frames: int = 8_000_000
    """About 45 min on 2 cores; at 3M frames the default run still drew only 10 of the line's
    40 mm, at 8M it tracks Table I's shapes to 2.4 mm (mean of the 12 cells)."""
    strokes: tuple[str, ...] = TaskConfig.strokes
    """Trained strokes: all shapes (one policy, conditioned on the target), or one shape
    (the paper's per-shape mode)."""
    speed: float = TaskConfig.speed  # m/s along the strokes
    glyph_speed_mm_s: float = 0.0
    """mm/s along the digits and text (`TaskConfig.glyph_speed`), in training and in the
    evaluation and writing of the policy trained with it; 0: `speed`. The shapes keep `speed`."""
    centre_strokes: bool = TaskConfig.centre_strokes
    """Centre each stroke on the start point (`TaskConfig.centre_strokes`): half the reach."""
    action_mode: ActionMode = TaskConfig.action_mode
    """`TaskConfig.action_mode` (its default is the one default)."""
    grasp_scales_mm: tuple[float, ...] = tuple(1000.0 * v for v in GRASP_SCALES)
    """mm of pad motion per policy step at |a| = 1 of the `grasp` action's six channels (move
    x, move y, squeeze, lift, shear a, shear b; `TaskConfig.grasp_scales`); other modes ignore
    them."""
    randomize: float = TaskConfig.randomize
    randomize_widths: tuple[str, ...] = ()
    """`section.name=w` entries replacing (or adding) rows of the randomization table in
    training, e.g. `pen.pad_friction=0.4` (the table's 0.25): a run trained on a wider range
    than the one its policy is judged on. Evaluation and the pen sweep keep the table."""
    pool_size: int = TaskConfig.pool_size
    pose_source: PoseSourceName = TaskConfig.pose_source
    wrist: WristControl = TaskConfig.wrist
    """`TaskConfig.wrist`: `compliant` (the project's hand) or `fixed` (the Raw SP ablation)."""
    observe_extrinsic: bool = TaskConfig.observe_extrinsic
    """`TaskConfig.observe_extrinsic`: False for the ablation's SP variants (no estimate of the
    pen's pose or its tip contact in the observation)."""
    track_termination_mm: float = 10.0
    """Early termination on a lost track in training (`TaskConfig.max_track_error`, mm): a
    pen-down step whose tip is further than this from the target ends the episode; 0: off.
    Never applied when evaluating, writing or exporting (`TrainConfig.task` leaves it out;
    `training_task` adds it). With it (and the asymmetric critic) seed 0 left the ~10 mm
    plateau by 1.6M frames; without it, with or without that critic, it stayed there (README,
    "The default training configuration")."""
    chain_glyphs: float = 0.0
    """In training, the probability that an environment whose glyph ended complete writes
    another glyph in the same grasp (`TaskConfig.chain_glyphs`), as `inhand write` writes a
    line: the policy then also learns from the slid, tilted grasps a line's later glyphs start
    from. 0: every episode from a fresh grasp. Never applied when evaluating or writing."""
    reward_sigma_pos_mm: float = 5.0
    """The tracking reward's scale (`RewardConfig.sigma_pos`, mm): r_pos = exp(-d / sigma),
    whose slope 1 / sigma is what pays for the last millimetres (5 mm: 0.23 per step between
    2 and 0.5 mm off; 2 mm: 0.41)."""
    reward_smooth: float = 0.05
    """The weight of the smoothness term (`RewardConfig.r_smooth`: -mean_j (a_j - a_prev_j)^2
    per step). At 0.05 it costs the shipped writer about 0.01 per step against up to 1 for
    tracking, and its actions change sign every other step (70% of steps on the digits, 42-45%
    of their power above 5 Hz at the 50 Hz policy rate): the drawn lines' zig-zag."""
    reward_grip: float = 0.0
    """The weight of the grip term (`RewardConfig.r_grip`: -mean over pads of their friction-
    cone use squared, per step; not in the paper). 0: off, the paper's six terms."""
    reward_slide: float = 0.0
    """The weight of the slide term (`RewardConfig.r_slide`: -(slide / drop distance)^2 per
    step, the grasp's slide on the pen since it began). 0: off. With `chain_glyphs` it is paid
    from the slide the earlier glyphs of the grasp left."""
    lr: float = 3e-4
    critic_lr: float = 0.0
    """The value network's own learning rate; 0: `lr` (one rate for both, as before). A
    fine-tune at a small `lr` otherwise teaches its fresh critic slowly too (README, "The
    shipped policy")."""
    anchor_kl: float = 0.0
    """With `--init-from`: the weight of a KL penalty that holds the actor near the policy it
    started from, KL(start || actor) of the pre-tanh Normals (summed over the six actions,
    averaged over the minibatch's observations; the start's own observation normalization,
    frozen). 0: off. A fine-tune otherwise loses what the batch does not pay for (the shipped
    writer's small circle, README "The shipped policy")."""
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    epochs: int = 4
    minibatch: int = 1024
    entropy_coeff: float = 0.01
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 256
    layers: int = 2
    init_scale: float = 0.3
    seed: int = 0
    physics_threads: int = 2
    """MuJoCo's threads for the batched simulation (collection); 2 for this 2-core machine:
    the results do not depend on it (`mujoco.batch` is bit-identical across thread counts)."""
    update_threads: int = 2
    """torch's threads for the PPO update (collection runs the policy on one)."""
    collectors: int = 1
    """Processes collecting on this machine (`writing_rl.learn.collection`): 1, the trainer's
    own in-process collector; N > 1, TorchRL's `MultiSyncCollector`, each process with
    `num_envs / N` environments and `physics_threads` MuJoCo threads (on 2 cores: 2 with
    `physics_threads` 1). Reproducible for a given N, not across N."""
    ray: str = ""
    """A Ray cluster's address (`HEAD:6379`; `local`: start a Ray instance here) to collect on
    `workers` Ray workers (TorchRL's `RayCollector`, synchronous); empty: no Ray. Needs the
    `distributed` extra."""
    workers: int = 1
    """Ray workers (with `ray`), each with `num_envs / workers` environments."""
    checkpoint_minutes: float = 5.0
    keep_checkpoints: int = 3
    picture_minutes: float = 5.0
    """How often the writing picture and the legibility scalars go to TensorBoard
    (`writing_rl.learn.pictures`; about 5 s each); 0: never."""
    critic_inputs: CriticInputs = "observation+truth"
    """What the value network sees: `observation` (the policy's input, the paper's PPO) or
    `observation+truth` (asymmetric actor-critic: also the simulator's ground truth of the step,
    `writing_rl.learn.networks.TruthCritic`; the policy still sees touch alone)."""
    critic_warmup_frames: int = 0
    """Frames at the start of a run in which only the critic learns (the actor's PPO loss and
    entropy are not applied): for fine-tuning an actor-only checkpoint such as the shipped
    policy, whose fresh critic's advantages would otherwise push the policy at random (a
    fine-tune without it lost every digit's legibility in 1M frames)."""
    evaluate: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_type(f.name, getattr(self, f.name), _HINTS[f.name])
        for name, (allowed, ok) in ALLOWED.items():
            if not ok(getattr(self, name)):
                raise ParameterError(f"train.{name} = {getattr(self, name)!r}: allowed {allowed}")
        if self.frames_per_batch % self.num_envs:
            raise ParameterError(
                f"train.frames_per_batch = {self.frames_per_batch} must be a multiple of "
                f"train.num_envs = {self.num_envs}"
            )
        if self.workers > 1 and not self.ray:
            raise ParameterError(
                f"train.workers = {self.workers} needs train.ray (a Ray address or 'local'); "
                "processes on this machine: train.collectors"
            )
        if self.ray and self.collectors > 1:
            raise ParameterError(
                f"train.collectors = {self.collectors} and train.ray = {self.ray!r}: one or the "
                "other (Ray workers: train.workers)"
            )
        name, count = ("workers", self.workers) if self.ray else ("collectors", self.collectors)
        if self.num_envs % count:
            raise ParameterError(
                f"train.{name} = {count}: train.num_envs = {self.num_envs} is not a multiple "
                "of it (each collecting worker gets the same share of the environments)"
            )
        if self.critic_inputs not in CRITIC_INPUTS:
            raise ParameterError(
                f"train.critic_inputs = {self.critic_inputs!r}: expected one of {CRITIC_INPUTS}"
            )
        self.task()  # the task's own checks (strokes, action mode, pose source, pool), before work

    def training_task(self) -> TaskConfig:
        """The task the trainer's environments run: `task()` with the training-only early
        termination (`track_termination_mm`) and glyph chaining (`chain_glyphs`)."""
        task = dataclasses.replace(self.task(), chain_glyphs=self.chain_glyphs)
        if self.track_termination_mm <= 0:
            return task
        return dataclasses.replace(task, max_track_error=self.track_termination_mm / 1000)

    def task(self) -> TaskConfig:
        return TaskConfig(
            strokes=self.strokes,
            speed=self.speed,
            glyph_speed=self.glyph_speed_mm_s / 1000,
            centre_strokes=self.centre_strokes,
            action_mode=self.action_mode,
            grasp_scales=tuple(v / 1000.0 for v in self.grasp_scales_mm),
            randomize=self.randomize,
            randomize_widths=tuple(parse_widths(self.randomize_widths).items()),
            pool_size=self.pool_size,
            pose_source=self.pose_source,
            wrist=self.wrist,
            observe_extrinsic=self.observe_extrinsic,
            reward=RewardConfig(
                sigma_pos=self.reward_sigma_pos_mm / 1000,
                r_smooth=self.reward_smooth,
                r_grip=self.reward_grip,
                r_slide=self.reward_slide,
            ),
        )


def _positive(v: float) -> bool:
    return math.isfinite(v) and v > 0


def _non_negative(v: float) -> bool:
    return math.isfinite(v) and v >= 0


ALLOWED: dict[str, tuple[str, Any]] = {
    **{
        name: ("> 0", _positive)
        for name in (
            "num_envs",
            "frames_per_batch",
            "total_frames",
            "epochs",
            "minibatch",
            "hidden",
            "layers",
            "lr",
            "pool_size",
            "physics_threads",
            "update_threads",
            "collectors",
            "workers",
            "max_grad_norm",
            "init_scale",
            "checkpoint_minutes",
            "keep_checkpoints",
        )
    },
    **{
        name: (">= 0", _non_negative)
        for name in (
            "entropy_coeff",
            "critic_coeff",
            "critic_lr",
            "anchor_kl",
            "randomize",
            "picture_minutes",
            "critic_warmup_frames",
            "track_termination_mm",
            "reward_smooth",
            "reward_grip",
            "reward_slide",
        )
    },
    "reward_sigma_pos_mm": ("> 0", _positive),
    # mm/s: a value in m/s (as --speed takes) would make a glyph tens of thousands of steps
    "glyph_speed_mm_s": ("0 or >= 1", lambda v: v == 0 or (math.isfinite(v) and v >= 1)),
    "chain_glyphs": ("[0, 1)", lambda v: 0 <= v < 1),
    "gamma": ("(0, 1]", lambda v: 0 < v <= 1),
    "lmbda": ("(0, 1]", lambda v: 0 < v <= 1),
    "clip_epsilon": ("(0, 1)", lambda v: 0 < v < 1),
    "seed": (f"[0, {MAX_SEED}]", lambda v: 0 <= v <= MAX_SEED),
}
"""Each numeric setting's allowed values (type checks come from the annotations)."""
_HINTS = get_type_hints(TrainConfig)


def _check_type(name: str, value: Any, hint: Any) -> None:
    """`train.<name>` against its annotation: int, float (finite or not: the ranges say),
    bool, str, a tuple of strings or a Literal (checked by the task)."""
    origin = get_origin(hint)
    if origin is Literal:
        ok = isinstance(value, str)
        expected = f"one of {get_args(hint)}"
    elif hint is bool:
        ok, expected = isinstance(value, bool), "true or false"
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        expected = "an integer"
    elif hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        expected = "a number"
    elif origin is tuple and get_args(hint)[0] is float:
        ok = isinstance(value, tuple) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        )
        expected = "a list of numbers"
    elif origin is tuple:
        ok = isinstance(value, tuple) and all(isinstance(v, str) for v in value)
        expected = "a list of names"
    else:
        ok, expected = isinstance(value, str), "a string"
    if not ok:
        raise ParameterError(f"train.{name} = {value!r}: expected {expected}")


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # the paper's setup: 12 environments, 8e6 frames, one policy per shape (here: the small
    # circle; pass --strokes NAME for another), the estimator's observations, eq. 3's terms
    "paper": {
        "num_envs": 12,
        "frames_per_batch": 12 * 256,
        "total_frames": 8_000_000,
        "strokes": ("circle_small",),
    },
    # the paper's ablation (Sec. V-C.1, Fig. 8; `inhand ablation`): Raw SP, a policy on
    # fingertip touch and joints alone with the wrist holding its height; Compliant SP, the
    # same observation with the compliant wrist keeping 0.5 N. Everything else is the
    # default's, so `--preset default` with the same strokes and budget is the full variant.
    "raw_sp": {"wrist": "fixed", "observe_extrinsic": False},
    "compliant_sp": {"observe_extrinsic": False},
}


def make_config(preset: str = "default", **overrides: Any) -> TrainConfig:
    if preset not in PRESETS:
        raise ParameterError(f"unknown preset {preset!r}: expected one of {sorted(PRESETS)}")
    values = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
    names = {f.name for f in fields(TrainConfig)}
    unknown = set(values) - names
    if unknown:
        raise ParameterError(f"unknown training settings {sorted(unknown)}")
    return TrainConfig(preset=preset, **values)


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    d["strokes"] = list(config.strokes)
    d["grasp_scales_mm"] = list(config.grasp_scales_mm)
    d["randomize_widths"] = list(config.randomize_widths)
    return d


def config_from_dict(d: Mapping[str, Any]) -> TrainConfig:
    """A `TrainConfig` from its JSON form (a run's config.json); unknown keys are errors."""
    if not isinstance(d, Mapping):
        raise ParameterError(f"train: expected an object, got {type(d).__name__}")
    d = dict(d)
    unknown = set(d) - {f.name for f in fields(TrainConfig)}
    if unknown:
        raise ParameterError(f"unknown training settings {sorted(unknown)}")
    # runs from before these settings existed ran without them
    d.setdefault("critic_inputs", "observation")
    d.setdefault("track_termination_mm", 0.0)
    if "strokes" in d:
        if not isinstance(d["strokes"], list | tuple):
            raise ParameterError(f"train.strokes = {d['strokes']!r}: expected a list of names")
        d["strokes"] = tuple(d["strokes"])
    if "grasp_scales_mm" in d:
        if not isinstance(d["grasp_scales_mm"], list | tuple):
            raise ParameterError(
                f"train.grasp_scales_mm = {d['grasp_scales_mm']!r}: expected a list of numbers"
            )
        d["grasp_scales_mm"] = tuple(d["grasp_scales_mm"])
    if "randomize_widths" in d:
        if not isinstance(d["randomize_widths"], list | tuple):
            raise ParameterError(
                f"train.randomize_widths = {d['randomize_widths']!r}: expected a list of "
                "section.name=w entries"
            )
        d["randomize_widths"] = tuple(d["randomize_widths"])
    return TrainConfig(**d)


def read_run_config(path: str | Path) -> tuple[TrainConfig, SimParams, dict[str, Any]]:
    """A run's `config.json`: its settings, its simulator parameters and the whole JSON; a
    file that is not one raises `ParameterError` naming it."""
    path = Path(path)
    saved = read_json_file(path, "run config")
    if not isinstance(saved, dict) or not all(k in saved for k in ("train", "params")):
        raise ParameterError(f"{path}: not a run's config.json (no 'train' and 'params')")
    try:
        return config_from_dict(saved["train"]), params_from_dict(saved["params"]), saved
    except ParameterError as e:
        raise ParameterError(f"{path}: {e}") from None


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["git", *args],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parent,
        timeout=10,
    )


def git_revision() -> str:
    """The checkout's commit, `+dirty` with uncommitted changes; `unknown` outside git."""
    try:
        out = _git("rev-parse", "HEAD")
        if out.returncode != 0:
            return "unknown"
        dirty = _git("status", "--porcelain").stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
