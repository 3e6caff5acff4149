"""The estimator's errors: subclasses of the project's one base (`kinematics.errors`)."""

from __future__ import annotations

from kinematics.errors import InhandError


class EstimationError(InhandError, ValueError):
    """An estimator or solver setting is invalid; the message names it and what is allowed."""


class UnknownFactorError(EstimationError, KeyError):
    """A factor name that the formulation does not have."""
