"""Waypoint trajectories: a minimum-snap spline per axis through given points and times."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from se23gen import validate
from se23gen.exceptions import TrajectoryError
from se23gen.model import QuadrotorParams
from se23gen.reference._minimum_snap import minimum_snap_coefficients, piecewise_expr
from se23gen.reference._trajectory import Reference

__all__ = ["waypoints"]


def waypoints(
    points: Any,
    times: Any,
    *,
    yaw: Any = 0.0,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Minimum-snap trajectory through ``points`` (K, 3) at ``times`` (K,), at rest at
    both ends (see :func:`minimum_snap_coefficients`, applied per axis).

    ``yaw``: a constant angle, or K yaw angles (rad, taken as given: not wrapped)
    fitted by the same minimum-snap spline.  Before times[0] and after times[-1]
    the reference holds the end point.  ``start`` is times[0] and ``duration``
    the span times[-1] - times[0].
    """
    P = _points(points)
    K = P.shape[0]
    ts = _times(times, K)
    if np.ndim(yaw) == 0:
        yaws = None
        psi0 = validate.number("waypoints.yaw", yaw, unit="rad", error=TrajectoryError)
    else:
        yaws = np.array(validate.vector("waypoints.yaw", yaw, K, unit="rad", error=TrajectoryError))
    t = ca.SX.sym("t")
    try:
        coeffs = [minimum_snap_coefficients(ts, P[:, k]) for k in range(3)]
        yaw_coeffs = None
        if yaws is not None and not np.all(yaws == yaws[0]):
            yaw_coeffs = minimum_snap_coefficients(ts, yaws)
    except ValueError as exc:
        raise TrajectoryError(
            "waypoints.times", "segment durations of comparable length", times, str(exc)
        ) from exc
    p = ca.vertcat(*[piecewise_expr(t, ts, c) for c in coeffs])
    if yaw_coeffs is not None:
        psi = piecewise_expr(t, ts, yaw_coeffs)
    else:
        psi = ca.SX(psi0 if yaws is None else float(yaws[0]))
    return Reference.from_flat_outputs(
        "waypoints",
        t,
        p,
        psi,
        duration=float(ts[-1] - ts[0]),
        start=float(ts[0]),
        params=params,
        drag_aware=drag_aware,
        field="waypoints.times",
        field_value=ts.tolist(),
    )


def _points(points: Any) -> np.ndarray:
    """``points`` as a finite (K, 3) float array with K >= 2, else TrajectoryError."""
    try:
        P = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(
            "waypoints.points", "a (K, 3) array of numbers, K >= 2", points
        ) from exc
    if P.ndim != 2 or P.shape[1] != 3:
        raise TrajectoryError(
            "waypoints.points", "a (K, 3) array, K >= 2", points, f"shape {P.shape}"
        )
    K = P.shape[0]
    if K < 2:
        raise TrajectoryError("waypoints.points", "at least 2 points (K >= 2)", points, f"K = {K}")
    if not np.all(np.isfinite(P)):
        raise TrajectoryError("waypoints.points", "finite coordinates (m)", points)
    return P


def _times(times: Any, K: int) -> np.ndarray:
    """``times`` as K finite, strictly increasing floats (s), else TrajectoryError."""
    try:
        ts = np.asarray(times, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError("waypoints.times", f"{K} finite times (s)", times) from exc
    if ts.shape != (K,):
        raise TrajectoryError(
            "waypoints.times", f"{K} times, one per point (s)", times, f"shape {ts.shape}"
        )
    for i, x in enumerate(ts):
        if not math.isfinite(x):
            raise TrajectoryError(f"waypoints.times[{i}]", "a finite time (s)", float(x))
        if i > 0 and not x > ts[i - 1]:
            raise TrajectoryError(
                f"waypoints.times[{i}]",
                f"> times[{i - 1}] = {ts[i - 1]:g} s (strictly increasing)",
                float(x),
            )
    return ts
