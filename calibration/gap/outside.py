"""Joint recordings with effects from outside the effect library, simulated by another route
than the library's own code: the gap workflow must not call them a clean fit.

`record_outside` steps one MuJoCo hand physics step at a time with the actuators' gains set to
zero and the servo's torque written here into `qfrc_applied` (the command clipped to the
actuator's range and the torque to its force range, as the actuator does; with no effect
the joint angles equal `calibration.joint_sim.JointReplay`'s to rounding), then adds an effect
the library has no hook for:

- `asymmetric_kp`: the servo's Kp is (1 + value) x Kp for a positive position error and Kp for a
  negative one (a servo amplifier stronger in one direction);
- `position_torque`: a torque value x sin(40 (q - q_open)) N m on every finger joint, q in rad
  (a cogging or spring torque that depends on the joint's position).

And one that the library has, by a model of its own: `lugre_stiction`, static friction of
level value (N m) over a kinetic level of a third of it, as a LuGre bristle model (`LuGre`: an
elastic pre-sliding deflection, a Stribeck curve; the library's `stiction` is Karnopp's
stuck/sliding switch on top of MuJoCo's frictionloss). Its truth in the library's terms is
`library_truth`.

The measurement is drawn here too (Gaussian noise, optionally AR(1) coloured, 1 mrad rounding,
1% dropouts as held frames), so neither the effect nor the noise comes from the code under test.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from calibration.errors import CalibrationError
from calibration.record_sim import joint_commands
from calibration.recordings import JointResponse
from writing_rl.sim.model import ModelIndex, make_model
from writing_rl.sim.params import FINGER_JOINTS, SimParams

OUTSIDE_EFFECTS = {
    "asymmetric_kp": "Kp x (1 + value) for a positive position error (share)",
    "position_torque": "a torque value x sin(40 (q - q_open)) on every finger joint (N m)",
    "lugre_stiction": "LuGre friction: static level value, kinetic value / 3 (N m)",
}
LUGRE_KINETIC_SHARE = 1.0 / 3.0
"""`lugre_stiction`'s kinetic level over its static one (the issue's case: 0.05 against 0.15)."""
LUGRE_STRIBECK_VELOCITY = 0.02
"""rad/s: where `lugre_stiction`'s friction has fallen most of the way from static to kinetic."""
LUGRE_STIFFNESS = 1000.0
"""N m/rad: the bristles' stiffness (0.15 mrad of pre-sliding deflection at 0.15 N m)."""


def library_truth(effect: str, value: float) -> dict[str, float]:
    """An outside effect's value in the library's terms where the library has it (else {})."""
    if effect == "lugre_stiction":
        kinetic = LUGRE_KINETIC_SHARE * value
        return {"coulomb_friction": kinetic, "stiction": value - kinetic}
    return {}


class LuGre:
    """LuGre friction on [J] joints: a bristle deflection z (rad) with dz/dt = v - |v| z / z_ss
    (z_ss = g(v) / sigma0, g the Stribeck curve Fk + (Fs - Fk) exp(-(v / vs)^2)), integrated
    exactly over a step for the step's velocity; the friction is sigma0 z (N m)."""

    def __init__(self, static: float, joints: int):
        self.fs, self.fk = static, LUGRE_KINETIC_SHARE * static
        self.z = np.zeros(joints)

    def step(self, v: np.ndarray, dt: float) -> np.ndarray:
        """The friction torque [J] (N m, opposing the deflection) after a step at velocity v."""
        g = self.fk + (self.fs - self.fk) * np.exp(-((v / LUGRE_STRIBECK_VELOCITY) ** 2))
        z_ss = np.sign(v) * g / LUGRE_STIFFNESS
        decay = np.exp(-np.abs(v) * dt / np.maximum(np.abs(z_ss), 1e-12))
        self.z = np.where(v != 0, z_ss + (self.z - z_ss) * decay, self.z)
        return LUGRE_STIFFNESS * self.z


def _servo_torque(effect: str, value: float, err, q, q_open, kp) -> np.ndarray:
    if effect == "asymmetric_kp":
        return np.where(err > 0, kp * (1.0 + value), kp) * err
    if effect == "position_torque":
        return kp * err + value * np.sin(40.0 * (q - q_open))
    if effect == "lugre_stiction":  # the friction is added in the loop (`LuGre`)
        return kp * err
    raise CalibrationError(f"unknown outside effect {effect!r}: expected one of "
                           f"{sorted(OUTSIDE_EFFECTS)}")  # fmt: skip


def record_outside(
    params: SimParams,
    effect: str,
    value: float,
    signal: str = "step",
    duration: float = 2.0,
    offset: float = 0.0,
    seed: int = 0,
    noise_std: float = 0.002,
    ar1: float = 0.0,
    amplitude: float = 0.15,
    measured: bool = True,
) -> JointResponse:
    """A joint-response recording of the hand in `params` (its Kp and Kd) with the outside
    `effect` at `value`, excited as `calibration.record_sim.record_joint_response` excites it
    (the same signal, phases and open-hand posture); `measured` False: the true angles."""
    _servo_torque(effect, value, 0.0, 0.0, 0.0, 0.0)  # an unknown name fails before the work
    model = make_model(params)
    idx = ModelIndex.of(model)
    data = mujoco.MjData(model)
    rate, substeps = params.physics.control_hz, params.physics.substeps_per_control
    t, q_open, q_cmd = joint_commands(params, signal, duration, amplitude, offset)
    dof = model.jnt_dofadr[model.actuator_trnid[idx.finger_ctrl, 0]]
    ctrl_lo, ctrl_hi = model.actuator_ctrlrange[idx.finger_ctrl].T
    limit = params.hand.torque_limit
    kp = np.asarray(params.hand.kp, dtype=float)
    model.dof_damping[dof] = np.asarray(params.hand.kd, dtype=float)
    model.actuator_gainprm[idx.finger_ctrl, 0] = 0.0  # the servo's torque is written below
    model.actuator_biasprm[idx.finger_ctrl, 1] = 0.0
    data.qpos[idx.finger_qpos] = q_open
    data.qpos[idx.pen_qpos : idx.pen_qpos + 7] = [0.5, 0.0, 0.05, 1, 0, 0, 0]  # out of reach
    data.eq_active[:] = 0
    mujoco.mj_forward(model, data)
    q = np.empty((len(t), 8))
    q[0] = data.qpos[idx.finger_qpos]
    lugre = LuGre(value, len(dof)) if effect == "lugre_stiction" else None
    dt = model.opt.timestep
    for k in range(len(t) - 1):
        target = np.clip(q_cmd[k], ctrl_lo, ctrl_hi)
        for _ in range(substeps):
            qj = data.qpos[idx.finger_qpos]
            tau = np.clip(_servo_torque(effect, value, target - qj, qj, q_open, kp), -limit, limit)
            if lugre is not None:
                tau = tau - lugre.step(data.qvel[dof].copy(), dt)
            data.qfrc_applied[:] = 0.0
            data.qfrc_applied[dof] = tau
            mujoco.mj_step(model, data)
        q[k + 1] = data.qpos[idx.finger_qpos]
    if not np.isfinite(q).all():
        raise CalibrationError(f"the outside simulation of {effect}={value} went unstable")
    if measured:
        q = _measure(q, noise_std, ar1, np.random.default_rng(seed))
    meta = {"source": "calibration.gap.outside", "outside_effect": {effect: value}, "ar1": ar1}
    return JointResponse(t, q_cmd, q, FINGER_JOINTS, float(rate), signal, meta)


def _measure(q: np.ndarray, noise_std: float, ar1: float, rng: np.random.Generator):
    """Noise (AR(1) with coefficient ar1, the same variance), 1 mrad rounding, 1% dropouts."""
    w = rng.standard_normal(q.shape)
    for k in range(1, len(w)) if ar1 > 0 else ():
        w[k] = ar1 * w[k - 1] + math.sqrt(1.0 - ar1 * ar1) * w[k]
    out = np.round((q + noise_std * w) / 0.001) * 0.001
    drop = rng.random(len(out)) < 0.01
    drop[0] = False
    for k in np.flatnonzero(drop):
        out[k] = out[k - 1]
    return out
