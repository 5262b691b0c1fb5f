"""SO(3) and SE_2(3) group maps and Jacobians, one implementation for numpy and CasADi.

This is the Lie-group layer of the paper's Section II-A (eqs. SE_2(3),
se_2(3), se_2(3)wedge).  Conventions are fixed in ``docs/CONVENTIONS.md``:

* ``X = [[R, v, p], [0, 1, 0], [0, 0, 1]]`` (5x5) and the tangent vector
  ``xi = (xi_theta, xi_v, xi_p)`` in R^9, in that order;
* left Jacobian ``Jl``: ``exp(xi + d) ~= exp(Jl(xi) d) exp(xi)``;
  right Jacobian ``Jr``: ``exp(xi + d) ~= exp(xi) exp(Jr(xi) d)``; ``Jr(xi) = Jl(-xi)``.

Every function accepts either numpy arrays (vectors of shape (3,) / (9,),
matrices (3, 3) / (5, 5) / (9, 9)) and returns numpy float64 arrays, or CasADi
``SX`` / ``MX`` / ``DM`` (vectors as columns) and returns CasADi expressions of
the same type.  Names follow manif / jaxlie: ``so3_*`` for SO(3), ``se23_*``
for SE_2(3).

Singular points.  The closed forms divide by powers of theta = |xi_theta|.
CasADi's ``if_else`` evaluates both branches (and differentiates both), so a
plain ``if_else(theta < eps, taylor, closed)`` still produces NaN Jacobians at
theta = 0.  Every closed form therefore runs on a *safe* theta (replaced by 1
where the Taylor branch is taken), the jaxlie idiom; theta itself is never
computed as ``sqrt(theta^2)`` at 0 either.  Near theta = pi the SO(3) log takes
its axis from the symmetric part of R (the antisymmetric part vanishes there).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

Array = Any  # numpy.ndarray or a CasADi SX / MX / DM

# Below this theta^2 the coefficient functions use their power series in
# theta^2 (truncated where the next term is < 1e-19 relative at theta^2 = 0.5):
# the closed forms cancel catastrophically for small theta (c3's numerator is
# theta^5 / 60 from terms of size 2 theta), so the switch is placed where the
# closed forms have lost at most ~1e-13 relative.
_SERIES_THETA_SQ = 0.5
_SERIES_TERMS = 10
# Where cos(theta) < this, the SO(3) log uses the symmetric-part axis formula.
_NEAR_PI_COS = -0.9


# --------------------------------------------------------------------------------------
# Backend shim: the few primitives whose numpy and CasADi spellings differ.
# --------------------------------------------------------------------------------------


def _is_casadi(x: Array) -> bool:
    return isinstance(x, (ca.SX, ca.MX, ca.DM))


class _Np:
    """numpy spellings of the primitives the formulas use."""

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    sqrt = staticmethod(np.sqrt)
    atan2 = staticmethod(np.arctan2)

    @staticmethod
    def vec(x: Array, n: int) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.shape not in ((n,), (n, 1)):
            raise ValueError(f"expected a vector of length {n}, got shape {a.shape}")
        return a.reshape(n)

    @staticmethod
    def mat(x: Array, n: int, m: int) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.shape != (n, m):
            raise ValueError(f"expected a ({n}, {m}) matrix, got shape {a.shape}")
        return a

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def block(rows) -> np.ndarray:
        return np.block([[np.asarray(e, dtype=float) for e in r] for r in rows])

    @staticmethod
    def col(x) -> np.ndarray:  # a (n,) numpy vector stays (n,)
        return np.asarray(x, dtype=float)

    @staticmethod
    def cat(parts) -> np.ndarray:
        return np.concatenate([np.asarray(p, dtype=float).reshape(-1) for p in parts])

    @staticmethod
    def eye(n: int, like=None) -> np.ndarray:
        return np.eye(n)

    @staticmethod
    def zeros(n: int, m: int, like=None) -> np.ndarray:
        return np.zeros((n, m))

    @staticmethod
    def dot(a, b):
        return float(np.dot(a, b)) if np.ndim(a) == 1 else np.dot(a, b)

    @staticmethod
    def outer(a, b) -> np.ndarray:
        return np.outer(a, b)

    @staticmethod
    def trace(m):
        return np.trace(m)

    @staticmethod
    def solve(a, b):
        return np.linalg.solve(a, b)


class _Ca:
    """CasADi spellings of the same primitives."""

    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    sqrt = staticmethod(ca.sqrt)
    atan2 = staticmethod(ca.atan2)

    @staticmethod
    def vec(x: Array, n: int):
        if x.shape == (1, n):
            x = x.T
        if x.shape != (n, 1):
            raise ValueError(f"expected a vector of length {n}, got shape {x.shape}")
        return x

    @staticmethod
    def mat(x: Array, n: int, m: int):
        if x.shape != (n, m):
            raise ValueError(f"expected a ({n}, {m}) matrix, got shape {x.shape}")
        return x

    @staticmethod
    def where(cond, a, b):
        return ca.if_else(cond, a, b)

    @staticmethod
    def block(rows):
        return ca.blockcat([[e for e in r] for r in rows])

    @staticmethod
    def col(x):
        return x

    @staticmethod
    def cat(parts):
        return ca.vertcat(*parts)

    @staticmethod
    def eye(n: int, like=None):
        return type(like)(ca.DM.eye(n)) if like is not None else ca.DM.eye(n)

    @staticmethod
    def zeros(n: int, m: int, like=None):
        return type(like).zeros(n, m) if like is not None else ca.DM.zeros(n, m)

    @staticmethod
    def dot(a, b):
        return ca.dot(a, b)

    @staticmethod
    def outer(a, b):
        return ca.mtimes(a, b.T)

    @staticmethod
    def trace(m):
        return ca.trace(m)

    @staticmethod
    def solve(a, b):
        return ca.solve(a, b)


def _ops(*xs: Array):
    return _Ca if any(_is_casadi(x) for x in xs) else _Np


def _entry(x: Array, i: int):
    return x[i] if not _is_casadi(x) else x[i, 0]


# --------------------------------------------------------------------------------------
# Safe-theta coefficient functions (the "shim"): value and derivatives finite at 0.
# --------------------------------------------------------------------------------------


def _series_coeffs(kind: str) -> tuple[float, ...]:
    """Power-series coefficients in x = theta^2 of each coefficient function."""
    from fractions import Fraction
    from math import factorial

    n = _SERIES_TERMS
    if kind == "a":  # sin t / t
        cs = [Fraction((-1) ** j, factorial(2 * j + 1)) for j in range(n)]
    elif kind == "b":  # (1 - cos t) / t^2
        cs = [Fraction((-1) ** j, factorial(2 * j + 2)) for j in range(n)]
    elif kind == "c":  # (t - sin t) / t^3
        cs = [Fraction((-1) ** j, factorial(2 * j + 3)) for j in range(n)]
    elif kind == "c2":  # (t^2 + 2 cos t - 2) / (2 t^4)
        cs = [Fraction((-1) ** j, factorial(2 * j + 4)) for j in range(n)]
    elif kind == "c3":  # (2 t - 3 sin t + t cos t) / (2 t^5)
        cs = [Fraction((-1) ** j * (j + 1), factorial(2 * j + 5)) for j in range(n)]
    elif kind == "d":  # 1/t^2 - cot(t/2) / (2 t) = sum |B_2k| t^(2k-2) / (2k)!
        bern = _bernoulli_abs(2 * n + 2)
        cs = [bern[2 * k] / factorial(2 * k) for k in range(1, n + 1)]
    else:  # pragma: no cover - internal
        raise KeyError(kind)
    return tuple(float(c) for c in cs)


def _bernoulli_abs(m: int):
    """|B_0| .. |B_m| as Fractions (Akiyama-Tanigawa)."""
    from fractions import Fraction

    out = []
    a = [Fraction(0)] * (m + 1)
    for i in range(m + 1):
        a[i] = Fraction(1, i + 1)
        for j in range(i, 0, -1):
            a[j - 1] = j * (a[j - 1] - a[j])
        out.append(abs(a[0]))
    return out


_SERIES = {k: _series_coeffs(k) for k in ("a", "b", "c", "c2", "c3", "d")}


def _series(x, kind: str):
    """Horner evaluation of the series of ``kind`` at x = theta^2."""
    cs = _SERIES[kind]
    acc = cs[-1] + 0.0 * x
    for c in reversed(cs[:-1]):
        acc = acc * x + c
    return acc


def _theta_safe(o, theta_sq):
    """Series flag, and theta^2, theta replaced by 1 on the series branch.

    Both branches of a CasADi ``if_else`` are evaluated and differentiated, so
    the closed form must never see theta = 0; nor is sqrt taken at 0.
    """
    small = theta_sq < _SERIES_THETA_SQ
    theta_sq_safe = o.where(small, 1.0, theta_sq)
    return small, theta_sq_safe, o.sqrt(theta_sq_safe)


def _coeffs(o, theta_sq):
    """(a, b, c) with a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3."""
    small, tsq, t = _theta_safe(o, theta_sq)
    s = o.sin(t)
    sh = o.sin(0.5 * t)
    a = o.where(small, _series(theta_sq, "a"), s / t)
    b = o.where(small, _series(theta_sq, "b"), 2.0 * sh * sh / tsq)
    c = o.where(small, _series(theta_sq, "c"), (t - s) / (tsq * t))
    return a, b, c


def _jl_inv_coeff(o, theta_sq):
    """d with Jl^-1 = I - W/2 + d W^2: d = 1/t^2 - (1 + cos t) / (2 t sin t)."""
    small, tsq, t = _theta_safe(o, theta_sq)
    # (1 + cos t) / sin t = cot(t/2): finite up to t = pi, unlike the printed form.
    half = 0.5 * t
    closed = 1.0 / tsq - o.cos(half) / (2.0 * t * o.sin(half))
    return o.where(small, _series(theta_sq, "d"), closed)


def _q_coeffs(o, theta_sq):
    """Coefficients of the SE(3)-type coupling block Q(theta, rho) (Barfoot, eq. 7.86)."""
    small, tsq, t = _theta_safe(o, theta_sq)
    s, co = o.sin(t), o.cos(t)
    c1 = o.where(small, _series(theta_sq, "c"), (t - s) / (tsq * t))
    c2 = o.where(small, _series(theta_sq, "c2"), (tsq + 2.0 * co - 2.0) / (2.0 * tsq * tsq))
    c3 = o.where(
        small, _series(theta_sq, "c3"), (2.0 * t - 3.0 * s + t * co) / (2.0 * tsq * tsq * t)
    )
    return c1, c2, c3


# --------------------------------------------------------------------------------------
# SO(3)
# --------------------------------------------------------------------------------------


def skew(w: Array) -> Array:
    """The 3x3 skew-symmetric matrix of w (SO(3) hat): skew(a) b = a x b."""
    o = _ops(w)
    w = o.vec(w, 3)
    x, y, z = _entry(w, 0), _entry(w, 1), _entry(w, 2)
    zero = 0.0 * x
    return o.block([[zero, -z, y], [z, zero, -x], [-y, x, zero]])


so3_hat = skew


def so3_vee(W: Array) -> Array:
    """Inverse of :func:`skew`, reading the antisymmetric part of W."""
    o = _ops(W)
    W = o.mat(W, 3, 3)
    return 0.5 * o.cat([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def so3_exp(w: Array) -> Array:
    """Rodrigues' formula: exp(skew(w)) = I + a W + b W^2."""
    o = _ops(w)
    w = o.vec(w, 3)
    a, b, _ = _coeffs(o, o.dot(w, w))
    W = skew(w)
    return o.eye(3, w) + a * W + b * (W @ W)


def so3_exp_fast(d) -> np.ndarray:
    """:func:`so3_exp` of one numpy (3,) vector in plain scalar arithmetic (~10 us, not ~80).

    The same Rodrigues formula, ``I + a W + b W^2`` with ``a = sin t / t`` and
    ``b = (1 - cos t) / t^2``, on Python floats, with a three-term series below
    ``t^2 = 1e-8``.  It agrees with :func:`so3_exp` to round-off (~1e-16), not
    bit for bit; the simulator's and the SITL's attitude noise (and so their
    pinned figures) are drawn through this one.  numpy only.
    """
    x, y, z = float(d[0]), float(d[1]), float(d[2])
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    W = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + a * W + b * (W @ W)


def so3_from_yaw(yaw: Array) -> Array:
    """The rotation by ``yaw`` about z: ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``.

    numpy (a float: ``math.cos`` / ``math.sin``) or CasADi (a scalar expression).
    """
    if _is_casadi(yaw):
        c, s = ca.cos(yaw), ca.sin(yaw)
        return ca.vertcat(ca.horzcat(c, -s, 0.0), ca.horzcat(s, c, 0.0), ca.horzcat(0.0, 0.0, 1.0))
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def so3_yaw(R: Array) -> Array:
    """Yaw of R, ``atan2(R[1, 0], R[0, 0])``: the heading of the body x axis in the world.

    numpy: a (3, 3) matrix or its row-major 9-vector, returns a float;
    CasADi: a 3x3 expression.  ``so3_yaw(so3_from_yaw(psi)) = psi`` for psi in (-pi, pi].
    """
    if _is_casadi(R):
        return ca.atan2(R[1, 0], R[0, 0])
    R = np.asarray(R, dtype=float).reshape(3, 3)
    return math.atan2(R[1, 0], R[0, 0])


def so3_log(R: Array) -> Array:
    """The rotation vector w with so3_exp(w) = R, |w| in [0, pi].

    theta comes from atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2), which is
    accurate over the whole range.  Away from pi the axis is the antisymmetric
    part; for cos(theta) < -0.9 the axis is the largest column of the symmetric
    part (R + R^T)/2 - cos(theta) I = (1 - cos theta) n n^T, with its sign taken
    from the antisymmetric part, which still carries it until theta = pi.
    """
    o = _ops(R)
    R = o.mat(R, 3, 3)
    anti = so3_vee(R)  # = sin(theta) n
    cos_t = 0.5 * (o.trace(R) - 1.0)
    sin_sq = o.dot(anti, anti)
    small = sin_sq < 1e-30
    sin_t = o.sqrt(o.where(small, 1.0, sin_sq))
    sin_t = o.where(small, 0.0, sin_t)
    theta = o.atan2(sin_t, cos_t)
    theta_sq = theta * theta

    # Branch 1 (theta not near pi): w = theta / sin(theta) * anti.
    a, _, _ = _coeffs(o, theta_sq)
    near_pi = cos_t < _NEAR_PI_COS
    a_safe = o.where(near_pi, 1.0, a)
    w_regular = anti / a_safe

    # Branch 2 (theta near pi): axis from the symmetric part.
    one_minus_cos = o.where(near_pi, 1.0 - cos_t, 1.0)  # in [1.9, 2] where used
    S = 0.5 * (R + R.T)
    d0 = S[0, 0] - cos_t
    d1 = S[1, 1] - cos_t
    d2 = S[2, 2] - cos_t
    c0 = o.cat([d0, S[1, 0], S[2, 0]])
    c1 = o.cat([S[0, 1], d1, S[2, 1]])
    c2 = o.cat([S[0, 2], S[1, 2], d2])
    pick0 = (d0 >= d1) * (d0 >= d2)
    pick1 = (1 - pick0) * (d1 >= d2)
    col = o.where(pick0, c0, o.where(pick1, c1, c2))
    diag = o.where(pick0, d0, o.where(pick1, d1, d2))
    diag_safe = o.where(near_pi, diag, 1.0)
    diag_safe = o.where(diag_safe > 1e-12, diag_safe, 1.0)
    axis = col / o.sqrt(diag_safe * one_minus_cos)  # unit vector, sign unknown
    sgn = o.where(o.dot(axis, anti) < 0.0, -1.0, 1.0)
    w_near_pi = sgn * theta * axis

    return o.where(near_pi, w_near_pi, w_regular)


def so3_left_jacobian(w: Array) -> Array:
    """Jl(w) = I + b W + c W^2 (Barfoot eq. 7.77)."""
    o = _ops(w)
    w = o.vec(w, 3)
    _, b, c = _coeffs(o, o.dot(w, w))
    W = skew(w)
    return o.eye(3, w) + b * W + c * (W @ W)


def so3_left_jacobian_inv(w: Array) -> Array:
    """Jl(w)^-1 = I - W/2 + d W^2, finite for |w| < 2 pi."""
    o = _ops(w)
    w = o.vec(w, 3)
    d = _jl_inv_coeff(o, o.dot(w, w))
    W = skew(w)
    return o.eye(3, w) - 0.5 * W + d * (W @ W)


def so3_right_jacobian(w: Array) -> Array:
    """Jr(w) = Jl(-w) = Jl(w)^T."""
    return so3_left_jacobian(-w)


def so3_right_jacobian_inv(w: Array) -> Array:
    """Jr(w)^-1 = Jl(-w)^-1."""
    return so3_left_jacobian_inv(-w)


# --------------------------------------------------------------------------------------
# SE_2(3)
# --------------------------------------------------------------------------------------


def _split9(xi: Array):
    o = _ops(xi)
    xi = o.vec(xi, 9)
    return o, xi[0:3], xi[3:6], xi[6:9]


def se23_hat(xi: Array) -> Array:
    """hat(xi) = [[skew(xi_theta), xi_v, xi_p], [0 0 0], [0 0 0]] (5x5), eq. se_2(3)wedge."""
    o, th, xv, xp = _split9(xi)
    z13 = o.zeros(1, 3, xi)
    z11 = o.zeros(1, 1, xi)
    return o.block(
        [
            [skew(th), _as_col(o, xv), _as_col(o, xp)],
            [z13, z11, z11],
            [z13, z11, z11],
        ]
    )


def _as_col(o, v):
    return v.reshape(3, 1) if o is _Np else v


def se23_vee(Xi: Array) -> Array:
    """Inverse of :func:`se23_hat`."""
    o = _ops(Xi)
    Xi = o.mat(Xi, 5, 5)
    th = so3_vee(Xi[0:3, 0:3])
    return o.cat([th, Xi[0:3, 3], Xi[0:3, 4]])


def se23_from(R: Array, v: Array, p: Array) -> Array:
    """Assemble X = [[R, v, p], [0, 1, 0], [0, 0, 1]]."""
    o = _ops(R, v, p)
    if o is _Ca and not _is_casadi(R):
        R = ca.DM(np.asarray(R, dtype=float))
    R = o.mat(R, 3, 3)
    v = o.vec(v if o is _Np or _is_casadi(v) else ca.DM(np.asarray(v, float)), 3)
    p = o.vec(p if o is _Np or _is_casadi(p) else ca.DM(np.asarray(p, float)), 3)
    z13 = o.zeros(1, 3, R)
    one = o.eye(1, R)
    zero = o.zeros(1, 1, R)
    return o.block(
        [
            [R, _as_col(o, v), _as_col(o, p)],
            [z13, one, zero],
            [z13, zero, one],
        ]
    )


def se23_split(X: Array):
    """(R, v, p) of an SE_2(3) element."""
    o = _ops(X)
    X = o.mat(X, 5, 5)
    return X[0:3, 0:3], X[0:3, 3], X[0:3, 4]


def se23_exp(xi: Array) -> Array:
    """exp(hat(xi)) = [[exp(xi_theta), Jl(xi_theta) xi_v, Jl(xi_theta) xi_p], ...]."""
    o, th, xv, xp = _split9(xi)
    Jl = so3_left_jacobian(th)
    return se23_from(so3_exp(th), Jl @ xv, Jl @ xp)


def se23_log(X: Array) -> Array:
    """vee(log X), theta in [0, pi]; eq. algebra-error of the paper."""
    o = _ops(X)
    R, v, p = se23_split(X)
    th = so3_log(R)
    Jinv = so3_left_jacobian_inv(th)
    return o.cat([th, Jinv @ v, Jinv @ p])


def se23_inverse(X: Array) -> Array:
    """X^-1 = [[R^T, -R^T v, -R^T p], ...]."""
    R, v, p = se23_split(X)
    Rt = R.T
    return se23_from(Rt, -(Rt @ v), -(Rt @ p))


def se23_compose(X: Array, Y: Array) -> Array:
    """X Y (the group product)."""
    return X @ Y


def se23_Ad(X: Array) -> Array:
    """Adjoint: X hat(xi) X^-1 = hat(Ad(X) xi); [[R,0,0],[v^ R, R, 0],[p^ R, 0, R]]."""
    o = _ops(X)
    R, v, p = se23_split(X)
    Z = o.zeros(3, 3, R)
    return o.block([[R, Z, Z], [skew(v) @ R, R, Z], [skew(p) @ R, Z, R]])


def se23_ad(xi: Array) -> Array:
    """adjoint of the algebra: ad(a) b = vee([hat a, hat b]); [[T,0,0],[V,T,0],[P,0,T]]."""
    o, th, xv, xp = _split9(xi)
    T = skew(th)
    Z = o.zeros(3, 3, xi)
    return o.block([[T, Z, Z], [skew(xv), T, Z], [skew(xp), Z, T]])


def _q_block(o, th, rho):
    """Coupling block Q(theta, rho) of the SE(3) / SE_2(3) left Jacobian."""
    c1, c2, c3 = _q_coeffs(o, o.dot(th, th))
    T = skew(th)
    P = skew(rho)
    TP = T @ P
    PT = P @ T
    TPT = TP @ T
    return (
        0.5 * P
        + c1 * (TP + PT + TPT)
        + c2 * (T @ TP + PT @ T - 3.0 * TPT)
        + c3 * (TPT @ T + T @ TPT)
    )


def se23_left_jacobian(xi: Array) -> Array:
    """Jl(xi) = sum_n ad(xi)^n / (n+1)!, closed form [[J,0,0],[Qv,J,0],[Qp,0,J]]."""
    o, th, xv, xp = _split9(xi)
    J = so3_left_jacobian(th)
    Z = o.zeros(3, 3, xi)
    return o.block([[J, Z, Z], [_q_block(o, th, xv), J, Z], [_q_block(o, th, xp), Z, J]])


def se23_left_jacobian_inv(xi: Array) -> Array:
    """Jl(xi)^-1 = [[Ji,0,0],[-Ji Qv Ji, Ji, 0],[-Ji Qp Ji, 0, Ji]] with Ji = Jl(theta)^-1."""
    o, th, xv, xp = _split9(xi)
    Ji = so3_left_jacobian_inv(th)
    Z = o.zeros(3, 3, xi)
    Qv = _q_block(o, th, xv)
    Qp = _q_block(o, th, xp)
    return o.block([[Ji, Z, Z], [-(Ji @ Qv @ Ji), Ji, Z], [-(Ji @ Qp @ Ji), Z, Ji]])


def se23_right_jacobian(xi: Array) -> Array:
    """Jr(xi) = Jl(-xi)."""
    return se23_left_jacobian(-xi)


def se23_right_jacobian_inv(xi: Array) -> Array:
    """Jr(xi)^-1 = Jl(-xi)^-1."""
    return se23_left_jacobian_inv(-xi)


# --------------------------------------------------------------------------------------
# Short names of the stable public API (docs/CONVENTIONS.md: hat, vee, exp, log on SE_2(3)).
# --------------------------------------------------------------------------------------

hat = se23_hat
vee = se23_vee
exp = se23_exp
log = se23_log
inverse = se23_inverse
compose = se23_compose
Ad = se23_Ad
ad = se23_ad
Jl = se23_left_jacobian
Jr = se23_right_jacobian
Jl_inv = se23_left_jacobian_inv
Jr_inv = se23_right_jacobian_inv

__all__ = [
    "Ad",
    "Jl",
    "Jl_inv",
    "Jr",
    "Jr_inv",
    "ad",
    "compose",
    "exp",
    "hat",
    "inverse",
    "log",
    "se23_Ad",
    "se23_ad",
    "se23_compose",
    "se23_exp",
    "se23_from",
    "se23_hat",
    "se23_inverse",
    "se23_left_jacobian",
    "se23_left_jacobian_inv",
    "se23_log",
    "se23_right_jacobian",
    "se23_right_jacobian_inv",
    "se23_split",
    "se23_vee",
    "skew",
    "so3_exp",
    "so3_exp_fast",
    "so3_from_yaw",
    "so3_hat",
    "so3_left_jacobian",
    "so3_left_jacobian_inv",
    "so3_log",
    "so3_right_jacobian",
    "so3_right_jacobian_inv",
    "so3_vee",
    "so3_yaw",
    "vee",
]
