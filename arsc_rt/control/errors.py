"""Exceptions of the control core.

The tree is small on purpose: every error of this layer is a :class:`ControlError`,
and the ones caused by a bad argument also subclass :class:`ValueError`, so callers
that only know the built-ins still catch them.
"""

from __future__ import annotations

__all__ = [
    "ControlError",
    "DimensionError",
    "GainRejectedError",
    "GainStructureError",
    "InvalidParameterError",
    "NonFiniteError",
    "PoleError",
]


class ControlError(Exception):
    """Base class of every error raised by ``arsc_rt.control``."""


class DimensionError(ControlError, ValueError):
    """An array has the wrong shape.

    The message names the array and gives the expected and the actual size,
    e.g. ``"G1 has 3 columns; expected α=2"``.
    """


class InvalidParameterError(ControlError, ValueError):
    """A configuration value is out of range or of the wrong kind."""


class GainStructureError(InvalidParameterError):
    """A gain structure entry is neither a finite number nor a unique gain name."""


class PoleError(InvalidParameterError):
    """A set of desired poles or modes cannot give a real polynomial."""


class NonFiniteError(ControlError, ValueError):
    """A measurement, reference or input contains NaN or infinity."""


class GainRejectedError(ControlError):
    """The initial gain computation was rejected by the acceptance policy."""
