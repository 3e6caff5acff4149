"""The wrist's compliant position-force controller (Sec. IV-B.2, eqs. 4 and 5), batched.

It runs once per control cycle (250 Hz) and outputs the vertical position command of the arm's
wrist servo as increments:

- position mode (eq. 4): u_pos = K_{p,w} (z_target - z_wrist) - K_{d,w} zdot_wrist, bounded by
  `max_speed`. (The paper prints "+ K_{d,w} zdot"; with a positive gain that would be
  anti-damping, so the sign here is the dissipative one.)
- force mode (eq. 5): u_force = K_{f,w} (f_desired - f_ext), an increment towards the paper,
  so the height command moves by -u_force (too little force: down; too much: up).
- transition: once f_ext has exceeded f_th for N consecutive cycles, for i = 1..N the command
  increment is (1 - i/N) u_pos + (i/N) u_force; then force mode.

The force input is whatever the caller passes (the simulator's ground-truth tip force now, the
estimator's f_ext later). It is low-pass filtered (`force_filter`) before use.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from writing_rl.sim.params import WristParams


class WristMode(IntEnum):
    POSITION = 0
    TRANSITION = 1
    FORCE = 2


class CompliantWrist:
    """Mode, transition counter and command of N wrists. Arrays are [N]; heights in m, in the
    wrist z joint's coordinate (0 = the start height)."""

    def __init__(self, params: WristParams, num_envs: int, control_dt: float):
        self.params = params
        self.control_dt = control_dt
        self.mode = np.zeros(num_envs, dtype=np.int64)
        self.cycles_above = np.zeros(num_envs, dtype=np.int64)
        self.transition_i = np.zeros(num_envs, dtype=np.int64)
        self.z_cmd = np.zeros(num_envs)
        self.z_target = np.zeros(num_envs)
        self.force = np.zeros(num_envs)
        self.armed = np.ones(num_envs, dtype=bool)  # may contact start the transition?
        self.air_load = np.zeros(num_envs)  # N: the servo's load with the pen in the air (tare)
        self.fixed = np.zeros(num_envs, dtype=bool)
        """[N] wrists that hold their command whatever the force and the target (a setting,
        not state: the Raw SP ablation's wrist without control)."""

    def reset(self, ids: np.ndarray | slice, z_cmd: np.ndarray | float, z_target: float) -> None:
        """Position mode, command `z_cmd`, descending towards `z_target`."""
        self.mode[ids] = WristMode.POSITION
        self.cycles_above[ids] = 0
        self.transition_i[ids] = 0
        self.z_cmd[ids] = z_cmd
        self.z_target[ids] = z_target
        self.force[ids] = 0.0
        self.armed[ids] = True

    _STATE = (
        "mode",
        "cycles_above",
        "transition_i",
        "z_cmd",
        "z_target",
        "force",
        "armed",
        "air_load",
    )

    def state(self, ids: np.ndarray | slice) -> dict[str, np.ndarray]:
        """Copies of the controller state of wrists `ids`, by name, [n] each."""
        return {k: getattr(self, k)[ids].copy() for k in self._STATE}

    def set_state(self, ids: np.ndarray | slice, state: dict[str, np.ndarray]) -> None:
        for k in self._STATE:
            getattr(self, k)[ids] = state[k]

    def move_to(self, ids: np.ndarray, z_target: np.ndarray | float) -> None:
        """Position mode towards `z_target`, from the current command. Upwards it lifts the
        pen, and contact does not bring force mode back; downwards it descends again, and the
        transition to force mode follows contact."""
        self.mode[ids] = WristMode.POSITION
        self.cycles_above[ids] = 0
        self.transition_i[ids] = 0
        self.z_target[ids] = z_target
        self.armed[ids] = self.z_target[ids] < self.z_cmd[ids]

    def update(self, z: np.ndarray, zdot: np.ndarray, f_ext: np.ndarray) -> np.ndarray:
        """One control cycle: new vertical commands [N] from heights, velocities and forces [N]."""
        p = self.params
        a = p.force_filter
        self.force = (1.0 - a) * self.force + a * f_ext
        step_max = p.max_speed * self.control_dt
        u_pos = np.clip(p.kp_pos * (self.z_target - z) - p.kd_pos * zdot, -step_max, step_max)
        u_force = -np.clip(p.kf * (p.f_desired - self.force), -step_max, step_max)

        n = p.transition_cycles
        blend = np.where(
            self.mode == WristMode.FORCE,
            1.0,
            np.where(self.mode == WristMode.TRANSITION, self.transition_i / n, 0.0),
        )
        moved = self.z_cmd + (1.0 - blend) * u_pos + blend * u_force  # (this order: as ever)
        self.z_cmd = np.where(self.fixed, self.z_cmd, moved)

        # mode changes for the next cycle
        pos = self.mode == WristMode.POSITION
        above = pos & self.armed & (self.force > p.f_threshold)
        self.cycles_above = np.where(above, self.cycles_above + 1, 0)
        start = pos & (self.cycles_above >= n)
        trans = self.mode == WristMode.TRANSITION
        self.transition_i = np.where(start, 1, np.where(trans, self.transition_i + 1, 0))
        done = trans & (self.transition_i > n)
        self.mode = np.where(
            start, WristMode.TRANSITION, np.where(done, WristMode.FORCE, self.mode)
        )
        return self.z_cmd
