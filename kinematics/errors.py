"""The project's one exception base, in the lowest package so that every package can raise
its subclasses (imports point one way: kinematics <- estimation <- writing_rl <- calibration).

`writing_rl.errors` re-exports `InhandError` beside its own subclasses; catching it catches
every error the project raises on purpose.
"""

from __future__ import annotations


class InhandError(Exception):
    """Base of every error the project raises on purpose."""


class KinematicsError(InhandError, ValueError):
    """A kinematic tree or query is malformed (a missing body, an unknown fingertip)."""
