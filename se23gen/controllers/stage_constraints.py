"""Linearised state constraints along the MPC's window: one CasADi expression, two forms.

The physical quantities of a predicted state, as functions of its error xi against one
reference stage (docs/CONVENTIONS.md: dX = X^-1 X_r = exp(xi), so the state is
X = X_r exp(xi)^-1 = X_r exp(-xi), with the project's closed-form exp of
:func:`se23gen.lie.se23_exp`)::

    g(xi) = ( p(xi)                        world position (3)
              sqrt(v(xi)'v(xi) + eps^2)    speed, smooth at hover (eps = SPEED_EPS)
              e3' R(xi) e3 )               cos(tilt)

:func:`constraint_function` is g itself (the tests' nonlinear truth);
:func:`rows_function` its first-order form at the reference of one stage and the
limits: C = dg/dxi at xi = 0 (``casadi.jacobian``) and the bounds lo - g(0), hi - g(0)
of ``lo - g(0) <= C xi <= hi - g(0)``, with (lo, hi) from the limits of
:class:`~se23gen.codegen_config.StageConstraints` (:meth:`limits_vector`, absent ones
infinite)::

    p_i in [max(fence_lower_i, floor if i = z), fence_upper_i],
    speed <= speed_max,  cos(tilt) >= cos(tilt_max_deg)

To first order p ~ p_r - R_r xi_p, v ~ v_r - R_r xi_v, e3'R e3 ~ r33 + e3' R_r
skew(e3) xi_theta; the speed and the tilt rows vanish at hover (their quantity is
stationary there), where their bounds are met by g(0) itself.  The Python MPC evaluates
:func:`rows_function` (:func:`window_rows`), the generated C calls its CasADi C
(``PREFIX_stage_constraints`` in ``se23_model.c``): the same expression.
"""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np

from se23gen.lie import se23_exp
from se23gen.reference import STAGE_SIZE

__all__ = [
    "NCONS",
    "ROW_NAMES",
    "SPEED_EPS",
    "constraint_function",
    "constraint_values",
    "rows_function",
    "window_rows",
]

#: The rows per stage, in order.
ROW_NAMES = ("p_x", "p_y", "p_z", "speed", "cos_tilt")
NCONS = len(ROW_NAMES)
#: The speed row's smoothing (m/s): sqrt(v'v + eps^2) is smooth at v = 0.
SPEED_EPS = 1e-3
#: The limits' count (StageConstraints.limits_vector).
NLIMITS = 9


def constraint_values(xi, stage):
    """g(xi) (5) at one reference stage (19, the window's layout), CasADi SX."""
    R_r = ca.reshape(stage[6:15], 3, 3).T
    E = se23_exp(-xi)  # X = X_r exp(xi)^-1
    R = R_r @ E[0:3, 0:3]
    v = stage[3:6] + R_r @ E[0:3, 3]
    p = stage[0:3] + R_r @ E[0:3, 4]
    speed = ca.sqrt(ca.dot(v, v) + SPEED_EPS**2)
    return ca.vertcat(p, speed, R[2, 2])


@cache
def constraint_function() -> ca.Function:
    """CasADi ``(xi[9], stage[19]) -> g[5]``: the nonlinear constraint values."""
    xi = ca.SX.sym("xi", 9)
    s = ca.SX.sym("stage", STAGE_SIZE)
    return ca.Function("se23_constraint_values", [xi, s], [constraint_values(xi, s)],
                       ["xi", "stage"], ["g"])  # fmt: skip


@cache
def rows_function(name: str = "se23_stage_constraints", at_points: bool = False) -> ca.Function:
    """CasADi ``(stage[19], limits[9]) -> (C[5*9] row-major, lo[5], hi[5])``.

    C = dg/dxi at xi = 0, lo / hi the limits less g(0) (module docstring); an absent
    limit (infinite) stays infinite.  Dense outputs (the C reads every entry).

    ``at_points``: ``(stage[19], limits[9], point[9]) -> (C, lo, hi)`` with the position
    rows (p_x, p_y, p_z: the geofence and the floor) linearised at the error ``point``
    (a rollout's, ``StageConstraints.points = "rollout"``) instead of xi = 0:
    C_p = dp/dxi at the point, bounds lo - p(point) + C_p point (so that C_p xi is
    p's first-order value at xi); the speed and tilt rows stay at xi = 0 (at 0 for a
    point of 0, the reference's rows)."""
    xi = ca.SX.sym("xi", 9)
    s = ca.SX.sym("stage", STAGE_SIZE)
    lim = ca.SX.sym("limits", NLIMITS)
    g = constraint_values(xi, s)
    J = ca.jacobian(g, xi)
    zero = ca.DM.zeros(9)
    C = ca.substitute(J, xi, zero)
    g0 = ca.substitute(g, xi, zero)
    inputs, names = [s, lim], ["stage", "limits"]
    if at_points:
        pt = ca.SX.sym("point", 9)
        Cp = ca.substitute(J[0:3, :], xi, pt)
        C = ca.vertcat(Cp, C[3:, :])
        g0 = ca.vertcat(ca.substitute(g[0:3], xi, pt) - Cp @ pt, g0[3:])
        inputs, names = [s, lim, pt], ["stage", "limits", "point"]
    inf = ca.inf
    cos_min = ca.if_else(lim[8] < 90, ca.cos(lim[8] * (np.pi / 180)), -inf)
    lo = ca.vertcat(lim[0], lim[1], ca.fmax(lim[2], lim[6]), -inf, cos_min)
    hi = ca.vertcat(lim[3], lim[4], lim[5], lim[7], inf)
    return ca.Function(
        name,
        inputs,
        [ca.densify(ca.reshape(C.T, NCONS * 9, 1)), ca.densify(lo - g0), ca.densify(hi - g0)],
        names,
        ["C", "lo", "hi"],
    )


def window_rows(stages, limits, points=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C (n, 5, 9), lo (n, 5), hi (n, 5)) of n reference stages (n, 19) at ``limits``
    (9: :meth:`~se23gen.codegen_config.StageConstraints.limits_vector`), one mapped call;
    with ``points`` (n, 9) the position rows at those errors (``rows_function(at_points=
    True)``)."""
    S = np.asarray(stages, dtype=float).reshape(-1, STAGE_SIZE)
    n = S.shape[0]
    lim = np.asarray(limits, dtype=float).reshape(NLIMITS, 1)
    if points is None:
        C, lo, hi = _mapped(n, False)(S.T, lim)
    else:
        P = np.asarray(points, dtype=float).reshape(n, 9)
        C, lo, hi = _mapped(n, True)(S.T, lim, P.T)
    C = np.asarray(C).T.reshape(n, NCONS, 9)
    return C, np.asarray(lo).T.reshape(n, NCONS), np.asarray(hi).T.reshape(n, NCONS)


@cache
def _mapped(n: int, at_points: bool) -> ca.Function:
    return rows_function(at_points=at_points).map(n)
