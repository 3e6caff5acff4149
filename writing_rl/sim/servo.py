"""The finger servos' command path: what drives the joints, from what was commanded.

A calibration can name servo effects (`HandParams.command_delay`, `servo_lag`, `backlash`;
found by `inhand gap`). Once per control cycle the commanded targets [N, 8] pass, in this
order, through a transport delay (linear interpolation between control cycles), a
first-order low-pass (exact discretization) and a play of total width `backlash`: the same
operators, in the same order, as `calibration.effects.effective_command` applies to recorded
commands, so the simulator and the gap workflow's replays agree. With every effect at 0 the
command passes unchanged (and the simulator skips this path).
"""

from __future__ import annotations

import math

import numpy as np

from writing_rl.sim.params import HandParams


class ServoCommand:
    def __init__(self, hand: HandParams, num_envs: int, control_hz: float, joints: int = 8):
        self.delay_cycles = hand.command_delay * control_hz
        self.alpha = 1.0 - math.exp(-1.0 / (control_hz * hand.servo_lag)) if hand.servo_lag else 1.0
        self.half_play = 0.5 * hand.backlash
        self.active = bool(hand.command_delay or hand.servo_lag or hand.backlash)
        depth = int(math.ceil(self.delay_cycles)) + 1
        self.history = np.zeros((num_envs, depth, joints))  # newest last
        self.lagged = np.zeros((num_envs, joints))
        self.played = np.zeros((num_envs, joints))

    def settle(self, ids: np.ndarray, command: np.ndarray) -> None:
        """Environments `ids` start at rest on `command` [n, 8] (a reset or a restore)."""
        self.history[ids] = command[:, None, :]
        self.lagged[ids] = command
        self.played[ids] = command

    def __call__(self, command: np.ndarray) -> np.ndarray:
        """One control cycle: the commanded targets [N, 8] in, what drives the joints out."""
        self.history = np.roll(self.history, -1, axis=1)
        self.history[:, -1] = command
        d = self.delay_cycles
        k = int(math.floor(d))
        frac = d - k
        newest = self.history.shape[1] - 1
        delayed = self.history[:, newest - k]
        if frac > 0:
            delayed = (1 - frac) * delayed + frac * self.history[:, newest - k - 1]
        self.lagged = self.lagged + self.alpha * (delayed - self.lagged)
        self.played = np.clip(
            self.played, self.lagged - self.half_play, self.lagged + self.half_play
        )
        return self.played.copy()
