"""The project's exceptions: one base, specific subclasses that say what went wrong.

The base `InhandError` lives in `kinematics.errors` (the lowest package, so that `estimation`
and `calibration` raise subclasses of it too); it is re-exported here.
"""

from __future__ import annotations

from kinematics.errors import InhandError

__all__ = ["InhandError", "ParameterError", "SimulationInstabilityError"]


class ParameterError(InhandError, ValueError):
    """A parameter, config key or value is invalid; the message names it and its allowed range."""


class SimulationInstabilityError(InhandError, RuntimeError):
    """MuJoCo's warning counters rose (diverged state, full contact buffer, ...)."""
