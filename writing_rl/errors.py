"""The project's exceptions: one base, specific subclasses that say what went wrong."""

from __future__ import annotations


class InhandError(Exception):
    """Base of every error the project raises on purpose."""


class ParameterError(InhandError, ValueError):
    """A parameter, config key or value is invalid; the message names it and its allowed range."""


class SimulationInstabilityError(InhandError, RuntimeError):
    """MuJoCo's warning counters rose (diverged state, full contact buffer, ...)."""
