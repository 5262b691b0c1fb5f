"""Minimum-snap piecewise polynomials (degree 7, C^6 at the knots, at rest at both ends).

:func:`minimum_snap_coefficients` solves the QP of one axis through given
times and values in normalised segment time; :func:`snap_cost` is its
objective, int snap^2 dt; :func:`piecewise_expr` turns the coefficients into
a CasADi expression of t (the waypoint trajectories' flat outputs).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["minimum_snap_coefficients", "piecewise_expr", "snap_cost"]

_DEG = 7
_NC = _DEG + 1


def _falling(k: int, r: int) -> float:
    """k! / (k - r)! (0 for r > k)."""
    if r > k:
        return 0.0
    out = 1.0
    for i in range(r):
        out *= k - i
    return out


def _deriv_row(tau: float, r: int) -> np.ndarray:
    """Row c -> d^r/dtau^r sum_k c_k tau^k at tau."""
    return np.array([_falling(k, r) * tau ** (k - r) if k >= r else 0.0 for k in range(_NC)])


def _snap_hessian() -> np.ndarray:
    """Q with int_0^1 (d^4/dtau^4 sum c_k tau^k)^2 dtau = c^T Q c."""
    Q = np.zeros((_NC, _NC))
    for k in range(4, _NC):
        for m in range(4, _NC):
            Q[k, m] = _falling(k, 4) * _falling(m, 4) / (k + m - 7)
    return Q


def snap_cost(times: Any, coeffs: Any) -> float:
    """int (d^4 x/dt^4)^2 dt of a piecewise polynomial in normalised segment time.

    Segment i spans [times[i], times[i+1]] with T_i = times[i+1] - times[i] and
    x(t) = sum_k coeffs[i, k] tau^k, tau = (t - times[i]) / T_i; its cost is
    T_i^-7 c_i^T Q c_i.
    """
    ts = np.asarray(times, dtype=float)
    c = np.asarray(coeffs, dtype=float)
    Q = _snap_hessian()
    T = np.diff(ts)
    return float(sum(T[i] ** -7 * c[i] @ Q @ c[i] for i in range(len(T))))


def minimum_snap_coefficients(times: Any, values: Any) -> np.ndarray:
    """Minimum-snap piecewise degree-7 polynomial through (times[i], values[i]).

    Returns coeffs (M, 8), M = len(times) - 1, in normalised segment time
    tau = (t - times[i]) / T_i in [0, 1] (for conditioning): segment i is
    sum_k coeffs[i, k] tau^k, and d^r/dt^r = T_i^-r d^r/dtau^r.

    The QP, in the stacked coefficients c (8 M unknowns)::

        minimise   sum_i T_i^-7 c_i^T Q c_i        (= int snap^2 dt)
        subject to c_i(0) = x_i,  c_i(1) = x_{i+1}                  (2 M rows)
                   x', x'', x''' = 0 at both ends                   (6 rows)
                   x^(r) continuous at interior knots, r = 1..6     (6 (M - 1) rows)

    solved through its KKT system [[2 H, A^T], [A, 0]] [c; lambda] = [0; b]
    (H scaled to unit size, which leaves the minimiser unchanged, and every
    row of A scaled to unit max-norm; the solution is accepted when its
    backward error |A c - b| / (|A| |c| + |b|) is below 1e-10).  These 8 M constraints make A square
    and invertible, so the feasible set is a single point: the C^6 septic spline
    is the minimiser of int snap^2 over all C^3 interpolants with these end
    conditions (its Euler-Lagrange optimality conditions are exactly the
    continuity of derivatives 4..6), which is why imposing 1..6 is consistent.
    """
    ts = np.asarray(times, dtype=float).reshape(-1)
    xs = np.asarray(values, dtype=float).reshape(-1)
    if ts.size < 2 or ts.size != xs.size:
        raise ValueError("need at least 2 times and one value per time")
    T = np.diff(ts)
    if np.any(T <= 0):
        raise ValueError("times must be strictly increasing")
    M = T.size
    n = _NC * M
    rows: list[np.ndarray] = []
    rhs: list[float] = []

    def add(entries, value):
        row = np.zeros(n)
        for seg, vec in entries:
            row[seg * _NC : (seg + 1) * _NC] += vec
        rows.append(row)
        rhs.append(value)

    for i in range(M):
        add([(i, _deriv_row(0.0, 0))], xs[i])
        add([(i, _deriv_row(1.0, 0))], xs[i + 1])
    for r in (1, 2, 3):
        add([(0, _deriv_row(0.0, r))], 0.0)
        add([(M - 1, _deriv_row(1.0, r))], 0.0)
    for i in range(1, M):
        Tl, Tr = T[i - 1], T[i]
        for r in range(1, 7):
            # Tl^-r D_r c_{i-1}(1) - Tr^-r D_r c_i(0) = 0  (t-derivatives agree)
            add([(i - 1, Tl**-r * _deriv_row(1.0, r)), (i, -(Tr**-r) * _deriv_row(0.0, r))], 0.0)
    A = np.array(rows)
    b = np.array(rhs)
    row_scale = np.max(np.abs(A), axis=1)
    A /= row_scale[:, None]
    b /= row_scale
    Q = _snap_hessian()
    H = np.zeros((n, n))
    for i in range(M):
        H[i * _NC : (i + 1) * _NC, i * _NC : (i + 1) * _NC] = T[i] ** -7 * Q
    H /= np.max(np.abs(H))
    m = A.shape[0]
    K = np.block([[2.0 * H, A.T], [A, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([np.zeros(n), b]))
    c = sol[:n]
    if not np.all(np.isfinite(c)):
        raise ValueError("minimum-snap KKT system is singular")
    backward = np.linalg.norm(A @ c - b) / (
        np.linalg.norm(A, 2) * np.linalg.norm(c) + np.linalg.norm(b) + 1e-300
    )
    if backward > 1e-10:
        raise ValueError(
            f"minimum-snap KKT system is ill-conditioned (backward error {backward:.1e})"
        )
    return c.reshape(M, _NC)


def piecewise_expr(t: ca.SX, times: np.ndarray, coeffs: np.ndarray) -> ca.SX:
    """Nested if_else over segments; before/after the span it holds the end values."""
    M = coeffs.shape[0]
    T = np.diff(times)
    first = float(coeffs[0, 0])
    last = float(np.sum(coeffs[-1]))
    out = ca.SX(last)
    for i in reversed(range(M)):
        tau = (t - float(times[i])) / float(T[i])
        poly = ca.SX(float(coeffs[i, -1]))
        for c in reversed(coeffs[i, :-1]):
            poly = poly * tau + float(c)
        cond = t <= float(times[i + 1]) if i == M - 1 else t < float(times[i + 1])
        out = ca.if_else(cond, poly, out)
    return ca.if_else(t < float(times[0]), ca.SX(first), out)
