"""The controller as one deployable step, for a real-time loop (and the simulator).

`Controller(export_dir, backend)` is called once per 50 Hz policy step with one tactile frame
(taxel forces [3, 128] N, or voltages through the calibrated curve), the eight joint angles, the
wrist's stage position and velocity, and the current target (position, velocity, pen down). It
runs the estimator (kinematics from the joint angles, never simulator poses), assembles the
observation exactly as the environment does
(`writing_rl.task.writing_task.assemble_observation`), runs the
exported policy (ONNX Runtime, TorchScript or eager; non-finite input refused), maps the mean
action to the six flexion targets (offset or delta mode, clipped to the grasp's range) and
returns them with the wrist's vertical command, which its compliant controller updates with the
estimated f_ext (`wrist_command`, 250 Hz, between policy steps).

State (estimator window, wrist mode and transition, previous action, grasp reference) is
explicit and `reset` starts an episode. Every input is checked before any state changes
(`check_input`: its shape, and finite values, named with the count of bad entries): a refused
frame raises `InhandError` and leaves the estimator, the wrist and the previous action as
they were.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from writing_rl.deploy.export import PolicyRunner
from writing_rl.errors import InhandError
from writing_rl.sense.estimator import TactileEstimator
from writing_rl.sim.model import ModelIndex, make_model
from writing_rl.sim.params import load_params
from writing_rl.sim.tactile import curve_force
from writing_rl.sim.wrist import CompliantWrist
from writing_rl.task.writing_task import (
    NUM_ACTIONS,
    OBS_DIM,
    assemble_observation,
    estimator_formulation,
)

FLEXION = [0, 1, 3, 4, 6, 7]  # in the eight finger joints


def check_input(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """`value` as a float array of `shape` (a scalar for ()), or `InhandError` naming `name`:
    not numeric, the wrong size, or any NaN or infinite entry."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InhandError(f"controller input {name}: expected numbers, got {value!r}") from None
    size = int(np.prod(shape))
    if a.size != size:
        raise InhandError(
            f"controller input {name}: expected {size} values {shape}, got shape {a.shape}"
        )
    bad = ~np.isfinite(a)
    if bad.any():
        raise InhandError(
            f"controller input {name}: {int(bad.sum())} NaN or infinite of {a.size}; "
            "frame refused, state unchanged"
        )
    return a.reshape(shape)


@dataclass
class ControllerOutput:
    finger_targets: np.ndarray  # [8] rad
    wrist_command: float  # m, the wrist z stage
    action: np.ndarray  # [6] in [-1, 1]
    observation: np.ndarray  # [49]
    f_ext: float  # N, estimated


class Controller:
    def __init__(
        self, export_dir: str | Path, backend: str = "onnx", formulation: str | None = None
    ):
        """`formulation`: the estimator's (default: the one the policy was trained with, from
        the manifest's `pose_source`). A policy trained on the simulator's own pose
        (`privileged`) is refused: the hand has only touch."""
        folder = Path(export_dir)
        self.runner = PolicyRunner(folder, backend)
        self.manifest = self.runner.manifest
        source = self.manifest.get("pose_source", "estimator")
        if source == "privileged":
            raise InhandError(
                f"{folder}: the policy was trained on the simulator's privileged pose "
                "(pose_source = privileged); a controller has only the tactile estimator: "
                "export a policy trained with pose_source estimator"
            )
        if formulation is None:
            formulation = estimator_formulation(source)
        self.params = load_params(folder / self.manifest["params_file"])
        p = self.params
        model = make_model(p)
        idx = ModelIndex.of(model)
        ranges = model.jnt_range[model.actuator_trnid[idx.finger_ctrl, 0]]
        self.q_lo, self.q_hi = ranges[:, 0], ranges[:, 1]
        self.source = TactileEstimator(p, 1, formulation)
        self.wrist = CompliantWrist(p.wrist, 1, p.physics.timestep * p.physics.substeps_per_control)
        action = self.manifest["action"]
        self.mode, self.scale, self.max_offset = (
            action["mode"],
            action["scale_rad"],
            action["max_offset_rad"],
        )
        self.reset(np.zeros(8), np.zeros(3), np.array([0.0, 0.0, 1.0]))

    def reset(
        self,
        q_grasp: np.ndarray,
        origin: np.ndarray,
        axis0: np.ndarray,
        wrist_state: dict | None = None,
    ) -> None:
        """Start an episode from the grasp's joint targets [8], the stroke origin [3] (m) and
        the start axis [3]; `wrist_state` (CompliantWrist.state) continues a descended wrist."""
        q_grasp = check_input("q_grasp", q_grasp, (8,))
        origin = check_input("origin", origin, (3,))
        axis0 = check_input("axis0", axis0, (3,))
        if wrist_state is not None:
            wrist_state = {
                k: check_input(f"wrist_state[{k!r}]", v, np.shape(v))
                for k, v in wrist_state.items()
            }
        self.q_grasp = q_grasp.copy()
        self.q_target = self.q_grasp.copy()
        self.origin = origin.reshape(1, 3)
        self.axis0 = axis0.reshape(1, 3)
        self.prev_action = np.zeros((1, NUM_ACTIONS))
        self.source.reset_to_grasp(np.arange(1), self.params.wrist.f_desired)
        if wrist_state is not None:
            self.wrist.set_state(
                np.arange(1), {k: np.atleast_1d(v) for k, v in wrist_state.items()}
            )
        self.f_ext = 0.0

    def wrist_load(self, z: float, zdot: float) -> float:
        """The wrist servo's upward force (N) from its own command and the measured height."""
        w = self.params.wrist
        return w.servo_kp * (float(self.wrist.z_cmd[0]) - z) - w.servo_damping * zdot

    def observe(
        self,
        taxels: np.ndarray,
        q: np.ndarray,
        wrist_q: np.ndarray,
        zdot: float,
        target: np.ndarray,
        voltages: bool = False,
    ) -> np.ndarray:
        """The observation [1, 49] for one frame (and the estimator's update); a frame with a
        non-finite or ill-shaped input is refused before anything changes."""
        t = self.params.tactile
        frame = check_input("taxels", taxels, (1, 3, t.rows * t.cols))
        q = check_input("q", q, (1, 8))
        wrist_q = check_input("wrist_q", wrist_q, (1, 3))
        zdot = float(check_input("zdot", zdot, ()))
        target = check_input("target", target, (5,))
        if voltages:
            frame = np.where(frame > 0, curve_force(frame, t.curve_a, t.curve_b, t.curve_c), 0.0)
            if not np.isfinite(frame).all():  # a voltage at or past the curve's pole
                raise InhandError(
                    "controller input taxels: a voltage at or beyond the calibrated curve's "
                    "pole (force not finite); frame refused, state unchanged"
                )
        f_meas = float(self.wrist.air_load[0]) - self.wrist_load(float(wrist_q[0, 2]), zdot)
        est = self.source.estimate_from(
            frame, q, wrist_q, np.array([f_meas]), np.arange(1), self.params
        )
        in_contact, pos, force = self.source.last_contacts
        self.f_ext = float(est.tip_force[0])
        return assemble_observation(
            in_contact,
            pos,
            force,
            est.axis.numpy(),
            est.tip.numpy(),
            est.tip_force.numpy(),
            self.axis0,
            self.origin,
            q,
            self.q_lo,
            self.q_hi,
            target[None],
            self.prev_action,
        )

    def act(self, observation: np.ndarray) -> np.ndarray:
        """The policy's mean action [6] and the new finger targets [8]."""
        obs = check_input("observation", observation, (1, OBS_DIM))
        action = self.runner(obs.astype(np.float32))[0].astype(float)
        if not np.isfinite(action).all():
            raise InhandError("the policy's action is not finite; refused, state unchanged")
        flex = self.q_grasp[FLEXION]
        base = flex if self.mode == "offset" else self.q_target[FLEXION]
        step = self.scale * action
        self.q_target[FLEXION] = np.clip(
            base + step, flex - self.max_offset, flex + self.max_offset
        )
        self.q_target = np.clip(self.q_target, self.q_lo, self.q_hi)
        self.prev_action = action[None].copy()
        return action

    def step(self, taxels, q, wrist_q, zdot, target, voltages: bool = False) -> ControllerOutput:
        obs = self.observe(taxels, q, wrist_q, zdot, target, voltages)
        action = self.act(obs)
        return ControllerOutput(
            self.q_target.copy(), float(self.wrist.z_cmd[0]), action, obs[0], self.f_ext
        )

    def wrist_command(self, z: float, zdot: float) -> float:
        """One 250 Hz cycle of the compliant wrist on the latest f_ext estimate."""
        z = float(check_input("z", z, ()))
        zdot = float(check_input("zdot", zdot, ()))
        return float(self.wrist.update(np.array([z]), np.array([zdot]), np.array([self.f_ext]))[0])


def evaluate_seed(stroke: str) -> int:
    """The seed `inhand evaluate` gives a stroke's episode: it runs the shapes, the digits and
    the text each as one batch seeded 0, and environment i of a batch seeded s is the single
    environment seeded s + i."""
    from writing_rl.task.strokes import DIGITS, SHAPES

    for group in (tuple(SHAPES), DIGITS):
        if stroke in group:
            return group.index(stroke)
    return 0


def replay(
    export_dir: str | Path, stroke: str, backend: str = "onnx", seed: int | None = None
) -> dict:
    """The controller driving the simulated hand in closed loop on one stroke, with the same
    simulator, episode (by default `evaluate_seed(stroke)`) and metrics as `inhand evaluate`;
    returns its metrics and the largest difference between the controller's observation and
    the environment's."""
    from writing_rl.learn.config import config_from_dict
    from writing_rl.learn.evaluate import metrics, new_trace, trace_step
    from writing_rl.task.writing_task import TaskConfig, WritingTask

    folder = Path(export_dir)
    ctrl = Controller(folder, backend)
    ckpt = Path(ctrl.manifest["checkpoint"])
    saved = None
    for f in (ckpt.parent, ckpt.parent.parent):
        if (f / "config.json").exists():
            saved = json.loads((f / "config.json").read_text())
    if saved is None:
        raise InhandError(
            f"{folder / 'manifest.json'}: replay needs the training run's config.json beside "
            f"the exported checkpoint {ckpt} (or one folder up), and there is none: export "
            "again from where the checkpoint is now"
        )
    config = config_from_dict(saved["train"])
    import dataclasses

    cfg = dataclasses.replace(config.task(), strokes=(stroke,), randomize=0.0, pool_size=1)
    if not isinstance(cfg, TaskConfig):
        raise TypeError(cfg)
    task = WritingTask(ctrl.params, cfg, 1, seed=evaluate_seed(stroke) if seed is None else seed)
    r = task.reset(strokes=np.arange(1))
    sim = task.sim
    ctrl.reset(task.q_grasp[0], task.origin[0], task.axis0[0], sim.wrist.state(np.arange(1)))
    rec = new_trace()
    worst = 0.0
    steps = int(task.stroke_len[0]) - 1
    active = True
    idx = sim.index
    for _ in range(steps):
        target = task.targets(task.t + 1)[0, :5]
        ctrl.wrist.set_state(np.arange(1), sim.wrist.state(np.arange(1)))  # the sim's wrist
        obs = ctrl.observe(
            task.last_measured[0],
            sim.finger_qpos()[0],
            sim.wrist_stages()[0],
            float(sim.qvel[0, idx.wrist_qvel[2]]),
            target,
        )
        worst = max(worst, float(np.abs(obs - r.observation.astype(float)).max()))
        action = ctrl.act(obs)
        r = task.step(action[None])
        trace_step(rec, r, task.targets(), np.array([active]), task)
        active = active and not bool(r.terminated[0] | r.truncated[0])
        if not active:
            break
    run = {k: np.stack(v, axis=1) for k, v in rec.items()}
    run["completed"] = task.t >= task.stroke_len[task.stroke] - 1
    run["strokes"] = (stroke,)
    run["touch_force"] = cfg.touch_force
    return {"metrics": metrics(run)[stroke], "max_observation_difference": worst}
