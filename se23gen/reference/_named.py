"""The named trajectories: hover, circle, lemniscate, helix, and their registry.

Each is a :class:`~se23gen.reference.Reference` built from flat outputs
written in closed form; the configuration is validated (every error names its
field) and the result is checked for feasibility.  :data:`TRAJECTORIES` is the
one registry of the names (the CLI's ``--trajectory`` spelling), :func:`named`
builds one by name.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from se23gen import validate
from se23gen.exceptions import TrajectoryError
from se23gen.model import QuadrotorParams
from se23gen.reference._trajectory import Reference

__all__ = [
    "TRAJECTORIES",
    "circle",
    "circle_fast",
    "helix",
    "hover",
    "lemniscate",
    "lemniscate_fast",
    "named",
]


def _yaw_mode(field: str, yaw: Any, modes: tuple[str, ...]):
    """'constant' -> 0.0, a mode string -> itself, a number -> float."""
    allowed = " | ".join(f'"{m}"' for m in ("constant", *modes)) + " | a finite angle (rad)"
    if isinstance(yaw, str):
        if yaw == "constant":
            return 0.0
        if yaw in modes:
            return yaw
        raise TrajectoryError(field, allowed, yaw)
    return validate.number(field, yaw, allowed=allowed, error=TrajectoryError)


def hover(
    position=(0.0, 0.0, 1.0),
    yaw: float = 0.0,
    *,
    duration: float = 30.0,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Hold a position and yaw: f_r = m g, R_r = Rz(yaw), w_r = 0."""
    pos = np.array(validate.vector("hover.position", position, 3, unit="m", error=TrajectoryError))
    yaw = validate.number("hover.yaw", yaw, unit="rad", error=TrajectoryError)
    duration = validate.positive("hover.duration", duration, unit="s", error=TrajectoryError)
    t = ca.SX.sym("t")
    p = ca.SX(ca.DM(pos)) + 0.0 * t
    return Reference.from_flat_outputs(
        "hover",
        t,
        p,
        ca.SX(yaw),
        duration=duration,
        params=params,
        drag_aware=drag_aware,
        field="hover.position",
        field_value=tuple(float(x) for x in pos),
    )


def _circular(
    kind: str,
    radius,
    period,
    height,
    center,
    phase,
    yaw,
    *,
    climb_rate,
    duration,
    params,
    drag_aware,
) -> Reference:
    """The circle (``climb_rate`` None) or the helix climbing at ``climb_rate`` m/s,
    its inputs validated under ``kind``'s field names."""
    r = validate.positive(f"{kind}.radius", radius, unit="m", error=TrajectoryError)
    T = validate.positive(f"{kind}.period", period, unit="s", error=TrajectoryError)
    h = validate.number(f"{kind}.height", height, unit="m", error=TrajectoryError)
    c = np.array(validate.vector(f"{kind}.center", center, 2, unit="m", error=TrajectoryError))
    ph = validate.number(f"{kind}.phase", phase, unit="rad", error=TrajectoryError)
    vz = (
        0.0
        if climb_rate is None
        else validate.number(f"{kind}.climb_rate", climb_rate, unit="m/s", error=TrajectoryError)
    )
    dur = (
        T
        if duration is None
        else validate.positive(f"{kind}.duration", duration, unit="s", error=TrajectoryError)
    )
    mode = _yaw_mode(f"{kind}.yaw", yaw, ("tangent",))
    t = ca.SX.sym("t")
    th = 2.0 * math.pi * t / T + ph
    p = ca.vertcat(c[0] + r * ca.cos(th), c[1] + r * ca.sin(th), h + vz * t)
    psi = th + 0.5 * math.pi if mode == "tangent" else ca.SX(mode)
    return Reference.from_flat_outputs(
        kind,
        t,
        p,
        psi,
        duration=dur,
        params=params,
        drag_aware=drag_aware,
        field=f"{kind}.period",
        field_value=T,
    )


def circle(
    radius: float = 1.0,
    period: float = 30.0,
    height: float = 1.0,
    *,
    center=(0.0, 0.0),
    yaw="constant",
    phase: float = 0.0,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Horizontal circle, counter-clockwise: p = c + r (cos th, sin th), z = height,
    th = 2 pi t / T + phase.

    ``yaw``: "constant" (0), a constant angle in rad, or "tangent" (heading along
    the velocity, psi = th + pi/2, continuous, not wrapped).  Duration: one period.
    """
    return _circular(
        "circle",
        radius,
        period,
        height,
        center,
        phase,
        yaw,
        climb_rate=None,
        duration=None,
        params=params,
        drag_aware=drag_aware,
    )


def lemniscate(
    half_width: float = 1.0,
    period: float = 30.0,
    height: float = 1.0,
    *,
    center=(0.0, 0.0),
    yaw="constant",
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Figure-8 (lemniscate of Gerono): x = c_x + a sin(2 pi t / T),
    y = c_y + (a / 2) sin(4 pi t / T), z = height; half-width a.

    ``yaw``: "constant" (0) or a constant angle in rad.  Duration: one period.
    """
    return _figure_eight("lemniscate", half_width, period, height, center, yaw, params, drag_aware)


def _figure_eight(kind, half_width, period, height, center, yaw, params, drag_aware):
    a = validate.positive(f"{kind}.half_width", half_width, unit="m", error=TrajectoryError)
    T = validate.positive(f"{kind}.period", period, unit="s", error=TrajectoryError)
    h = validate.number(f"{kind}.height", height, unit="m", error=TrajectoryError)
    c = np.array(validate.vector(f"{kind}.center", center, 2, unit="m", error=TrajectoryError))
    psi0 = _yaw_mode(f"{kind}.yaw", yaw, ())
    t = ca.SX.sym("t")
    th = 2.0 * math.pi * t / T
    p = ca.vertcat(c[0] + a * ca.sin(th), c[1] + 0.5 * a * ca.sin(2.0 * th), h + 0.0 * t)
    return Reference.from_flat_outputs(
        kind,
        t,
        p,
        ca.SX(psi0),
        duration=T,
        params=params,
        drag_aware=drag_aware,
        field=f"{kind}.period",
        field_value=T,
    )


def helix(
    radius: float = 1.0,
    period: float = 30.0,
    height: float = 1.0,
    climb_rate: float = 0.05,
    *,
    center=(0.0, 0.0),
    yaw="constant",
    phase: float = 0.0,
    duration: float | None = None,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """The circle of :func:`circle` climbing at ``climb_rate`` m/s from ``height``.

    ``yaw`` as for :func:`circle`; ``duration`` defaults to one period.
    """
    return _circular(
        "helix",
        radius,
        period,
        height,
        center,
        phase,
        yaw,
        climb_rate=climb_rate,
        duration=duration,
        params=params,
        drag_aware=drag_aware,
    )


#: Named periodic / stationary trajectories with keyword-only configuration; the one registry.
def circle_fast(*, params: QuadrotorParams | None = None, drag_aware: bool = False) -> Reference:
    """The aggressive circle: radius 1.5 m in 2.0 s (4.7 m/s), heading along the path.

    With the default vehicle (1 kg, thrust_max 24 N): 14.8 m/s^2 of centripetal
    acceleration, f_r = 17.8 N (74 % of thrust_max), 56.5 deg of tilt, body rates
    up to (0, 2.62, 1.74) rad/s (the rate_max check passes with 32 % to spare)."""
    return _circular(
        "circle-fast", 1.5, 2.0, 1.0, (0.0, 0.0), 0.0, "tangent",
        climb_rate=None, duration=None, params=params, drag_aware=drag_aware,
    )  # fmt: skip


def lemniscate_fast(
    *, params: QuadrotorParams | None = None, drag_aware: bool = False
) -> Reference:
    """The aggressive figure-8: half-width 5 m in 5.5 s (up to 8.1 m/s), constant yaw.

    With the default vehicle: f_r up to 17.1 N (71 % of thrust_max), 54.7 deg of
    tilt, roll rate up to 3.04 rad/s (79 % of rate_max) at the crossing."""
    return _figure_eight(
        "lemniscate-fast", 5.0, 5.5, 1.0, (0.0, 0.0), "constant", params, drag_aware
    )


TRAJECTORIES = {
    "hover": hover,
    "circle": circle,
    "lemniscate": lemniscate,
    "helix": helix,
    "circle-fast": circle_fast,
    "lemniscate-fast": lemniscate_fast,
}
#: The named trajectories whose length is set by the run (the others are periodic).
_TAKES_DURATION = ("hover", "helix")


def named(trajectory: str, params=None, duration: float | None = None, **options) -> Reference:
    """The named trajectory for ``params``; ``duration`` sizes hover and helix.

    ConfigError for an unknown name; ``options`` go to the constructor.
    """
    validate.one_of("trajectory", trajectory, TRAJECTORIES)
    if trajectory in _TAKES_DURATION and duration is not None:
        options["duration"] = duration
    return TRAJECTORIES[trajectory](params=params, **options)
