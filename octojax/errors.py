"""Exceptions octojax raises for bad user input.

Every error names the argument, field or file at fault and what was expected, so a user
can fix the input without reading the source.
"""

from __future__ import annotations


class InputError(ValueError):
    """An argument has the wrong shape, type or value (NaN/inf, too few points, degenerate)."""


class CalibrationFileError(InputError):
    """A calibration file is missing, unreadable, or lacks a required field."""
