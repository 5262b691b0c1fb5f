"""Typed exceptions of the offline API.

Every validation error names the offending field and the allowed range, so a
user can fix the input without reading the source.  The real-time path (the
generated C and the companion loop) never raises: it returns status codes.
"""

from __future__ import annotations


class Se23genError(Exception):
    """Base class of every error raised by se23gen."""


class ConfigError(Se23genError, ValueError):
    """An invalid parameter or configuration value.

    Attributes:
        field: dotted name of the offending field, e.g. ``"QuadrotorParams.mass"``.
        allowed: human-readable allowed range, e.g. ``"> 0 kg"``.
        value: the rejected value.
    """

    def __init__(self, field: str, allowed: str, value: object, detail: str = "") -> None:
        self.field = field
        self.allowed = allowed
        self.value = value
        msg = f"{field} = {value!r} is invalid: allowed {allowed}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class TrajectoryError(ConfigError):
    """A reference trajectory that the vehicle model cannot follow or that is malformed."""
