"""The flatness map, symbolically: flat outputs (p(t), psi(t)) -> state, inputs and derivatives.

Every derivative is CasADi algorithmic differentiation of the flat outputs
(never a hand-written formula); the drag-free and the drag-aware maps of
Faessler et al. (RA-L 2018) are written out in :mod:`se23gen.reference`'s
docstring, with R_r = [x_b y_b z_b], w_r = vee(R_r^T dR_r/dt) (docs/CONVENTIONS.md).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from se23gen.exceptions import TrajectoryError
from se23gen.lie import so3_vee
from se23gen.model import E3

__all__ = ["as_sx_column", "flat_map"]


def _dt(expr, t):
    return ca.densify(ca.jacobian(expr, t))


def _unit(x):
    return x / ca.norm_2(x)


def flat_map(t, p, psi, mass: float, g: float, D: np.ndarray, drag_aware: bool) -> dict:
    """Attitude, inputs and derivatives of the flat outputs (p, psi), all SX of t."""
    v = _dt(p, t)
    a = _dt(v, t)
    jerk = _dt(a, t)
    snap = _dt(jerk, t)
    e3 = ca.DM(E3)
    acc = a + g * e3
    yc = ca.vertcat(-ca.sin(psi), ca.cos(psi), 0.0)
    if drag_aware:
        dx, dy, dz = float(D[0, 0]), float(D[1, 1]), float(D[2, 2])
        alpha = acc + (dx / mass) * v
        beta = acc + (dy / mass) * v
        xb = _unit(ca.cross(yc, alpha))
        yb = _unit(ca.cross(beta, xb))
        zb = ca.cross(xb, yb)
        f = mass * ca.dot(zb, acc) + dz * ca.dot(zb, v)
    else:
        zb = _unit(acc)
        xb = _unit(ca.cross(yc, zb))
        yb = ca.cross(zb, xb)
        f = mass * ca.dot(zb, acc)
    R = ca.horzcat(xb, yb, zb)
    R_vec = ca.reshape(R.T, 9, 1)  # row-major (CasADi reshapes column-major)
    R_dot = ca.reshape(_dt(R_vec, t), 3, 3).T
    w = so3_vee(R.T @ R_dot)
    w_dot = _dt(w, t)
    return {
        "p": ca.densify(p),
        "v": v,
        "a": a,
        "jerk": jerk,
        "snap": snap,
        "R": R,
        "R_vec": R_vec,
        "f": f,
        "w": w,
        "w_dot": w_dot,
        "psi": ca.densify(psi),
    }


def as_sx_column(field: str, expr: Any, n: int) -> ca.SX:
    if isinstance(expr, (list, tuple)) and any(isinstance(e, ca.SX) for e in expr):
        expr = ca.vertcat(*expr)
    if isinstance(expr, (int, float, np.ndarray, list, tuple, ca.DM)):
        try:
            expr = ca.SX(ca.DM(np.asarray(expr, dtype=float).reshape(-1, 1)))
        except (TypeError, ValueError) as exc:
            raise TrajectoryError(field, f"a {n}x1 CasADi SX expression of t", expr) from exc
    if not isinstance(expr, ca.SX):
        raise TrajectoryError(field, f"a {n}x1 CasADi SX expression of t", type(expr).__name__)
    if expr.shape == (1, n):
        expr = expr.T
    if expr.shape != (n, 1):
        raise TrajectoryError(
            field, f"a {n}x1 CasADi SX expression of t", expr, f"shape {expr.shape}"
        )
    return expr
