"""Static friction above the kinetic level (stiction), for the gap workflow's joint replays.

MuJoCo's dry friction (`dof_frictionloss`, the library's `coulomb_friction`) is a soft
constraint: under a load below its level a light finger joint creeps (7.4 mrad in 0.5 s at the
default solver settings), and made near-hard it also brakes the servo's deceleration. So the
static part is computed here, once per physics step, and applied as a joint torque
(`qfrc_applied`); the kinetic level Fc stays MuJoCo's frictionloss.

The model (Karnopp's stuck/sliding switch with a Stribeck curve): each joint is stuck or
sliding. Its drive is tau = clip(Kp (u - q), +-limit) + load (N m: the servo's torque on the
clipped command, plus any applied load). A stuck joint holds (the friction takes the whole
drive) while |tau| <= Fc + dF, the breakaway level (dF >= 0 the static excess, N m); in the
physics step where the drive crosses it, the joint holds for the share of the step before the
crossing (interpolated from the previous step's drive). A sliding
joint gets dF exp(-|v| / vs) against its motion here (Fc from MuJoCo): the friction falls from
the breakaway level towards the kinetic one as the joint speeds up (vs, `STRIBECK_VELOCITY` by
default),
so breaking away is continuous in dF (the friction just after it equals the drive just
before it, and the crossing's step is shared) and a finite-difference Jacobian sees dF. A
sliding joint sticks again once its velocity falls below `V_STICK` or turns against its
drive, with |tau| under the breakaway level. A simulation with dF = 0 gets nothing from this
model (MuJoCo's frictionloss alone, as without it: in one batch, models with and without
stiction replay as they would apart).
"""

from __future__ import annotations

import numpy as np

V_STICK = 1e-3
"""rad/s: a sliding joint slower than this sticks (the servo is overdamped: kd 2.63 N m s/rad
turns it into 2.6 mN m of drive)."""
STRIBECK_VELOCITY = 0.05
"""rad/s: the Stribeck curve's default velocity scale vs (the gap workflow profiles it where it
names stiction: `calibration.gap.joints.STRIBECK_BANK`). At 0.05 the friction's fall, dF / vs,
stays under the servo's damping (2.63 N m s/rad) up to dF = 0.13 N m; above it a joint that
breaks away slips (it jumps, as real stick-slip does)."""


class StaticFriction:
    """The stuck/sliding state of n simulations' joints [n, J] and the friction torque they get.

    `excess` [n] (N m, dF >= 0) and `kinetic` [n] (N m, Fc >= 0): per simulation, shared by its
    joints; `stribeck_velocity` (rad/s, > 0): the curve's velocity scale vs, shared by all.
    Every joint starts stuck."""

    def __init__(
        self,
        excess: np.ndarray,
        kinetic: np.ndarray,
        joints: int = 8,
        stribeck_velocity: float = STRIBECK_VELOCITY,
    ):
        excess = np.asarray(excess, dtype=float)
        kinetic = np.broadcast_to(np.asarray(kinetic, dtype=float), excess.shape)
        if (excess < 0).any() or (kinetic < 0).any():
            raise ValueError("static friction: the excess and the kinetic level must be >= 0 N m")
        if not stribeck_velocity > 0:
            raise ValueError(f"static friction: the Stribeck velocity must be > 0 rad/s, got "
                             f"{stribeck_velocity!r}")  # fmt: skip
        self.stribeck_velocity = float(stribeck_velocity)
        ones = np.ones((1, joints))
        self.excess = excess[:, None] * ones
        self.breakaway = (excess + kinetic)[:, None] * ones
        self.stuck = np.ones((len(excess), joints), dtype=bool)
        self._drive_before: np.ndarray | None = None

    def torque(self, drive: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """The friction [n, J] (N m, in the direction of the drive it resists: apply minus it)
        for this physics step, from each joint's drive and velocity [n, J] (rad/s) at its
        start; updates the stuck/sliding state."""
        level = self.breakaway
        before = drive if self._drive_before is None else self._drive_before
        self._drive_before = drive.copy()
        below = np.abs(drive) <= level
        slow = (np.abs(velocity) < V_STICK) | (velocity * drive < 0)
        breaks = self.stuck & ~below
        self.stuck = below & (self.stuck | slow)
        # sliding: against the motion (against the drive while it barely moves)
        direction = np.where(np.abs(velocity) < V_STICK, np.sign(drive), np.sign(velocity))
        sliding = direction * self.excess * np.exp(-np.abs(velocity) / self.stribeck_velocity)
        # the step of the breakaway: held until the drive crossed the level, then sliding at
        # the breakaway level (v ~ 0); `share` is the part of the step after the crossing
        rise = np.abs(drive) - np.abs(before)
        above = np.abs(drive) - level
        share = np.where(rise > above, above / np.where(rise > 0, rise, 1.0), 1.0)
        crossing = drive - share * np.sign(drive) * above - np.sign(drive) * (level - self.excess)
        out = np.where(self.stuck, drive, sliding)
        return np.where(self.excess > 0, np.where(breaks, crossing, out), 0.0)
