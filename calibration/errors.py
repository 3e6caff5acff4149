"""Calibration's errors: subclasses of the project's one base (`writing_rl.errors`)."""

from __future__ import annotations

from writing_rl.errors import InhandError


class CalibrationError(InhandError, ValueError):
    """A calibration or gap-workflow input or setting is invalid; the message names it."""
