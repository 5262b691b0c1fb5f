"""Left-invariant tracking error on SE_2(3), its exact dynamics, A, B and discretisation.

Implements the paper's Section III:

* the left-invariant error ``dX = X^-1 X_r`` (eq. inv-error), i.e.
  ``dR = R^T R_r``, ``dv = R^T (v_r - v)``, ``dp = R^T (p_r - p)``
  (eqs. error-R/v/p; docs/CONVENTIONS.md: the paper prints dR transposed), and the
  error state ``xi = log(dX)^vee`` (eq. algebra-error);
* the input error ``du = (f_r - f, dR w_r - w)`` (eq. inputs-quad);
* the exact nonlinear error dynamics ``xi' = F(xi, du; ref)``, whose Jacobian
  at ``xi = 0, du = 0`` is the linear model of eq. error-se23;
* the closed-form ``A(ref)``, ``B(ref)`` with rotor drag (docs/CONVENTIONS.md's form,
  the paper's eq. low-level-A-elements without its typesetting errors), the
  integral-augmented 12-state form (eq. error-state-aug), and discretisation
  (forward Euler, as in the paper, or exact zero-order hold);
* the body-rate loop in the model (not in the paper): rate-lag states xi_w =
  dR w_r - w with w' = (w_cmd - w) / tau, their exact dynamics and their
  closed-form linearisation (:func:`with_rate_lag`, :func:`linearize_lag`).

Exact error dynamics.  With ``dX = exp(xi)``, ``xi' = Jr(xi)^-1 vee(dX^-1 dX')``
and, from the control model and ``R = R_r dR^T``, ``v = v_r - R dv``,
``p = p_r - R dp``, ``f = f_r - du_f``, ``w = dR w_r - du_w``::

    vee(dR^T dR')   = dR^T du_w
    dR^T dv'        = dR^T ( -w x dv + dR R_r^T (a_r + g e3) - f e3 / m + D R^T v / m )
    dR^T dp'        = dR^T ( -w x dp + dv )

Everything is a CasADi expression; numeric functions evaluate cached CasADi
Functions built from those expressions, so numeric and generated C code share
one source.
"""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np

from se23gen import lie, validate
from se23gen.exceptions import ConfigError
from se23gen.lie import skew

E3 = np.array([0.0, 0.0, 1.0])
NXI = 9
NXI_AUG = 12
NU = 4


def _o(*xs):
    return lie._ops(*xs)


# --------------------------------------------------------------------------------------
# Error and input error (numpy or CasADi)
# --------------------------------------------------------------------------------------


def left_invariant_error(R, v, p, R_r, v_r, p_r):
    """(dR, dv, dp) of ``dX = X^-1 X_r``."""
    Rt = R.T
    return Rt @ R_r, Rt @ (v_r - v), Rt @ (p_r - p)


def error_state(R, v, p, R_r, v_r, p_r):
    """xi = vee(log(X^-1 X_r)) in R^9, ordered (xi_theta, xi_v, xi_p)."""
    dR, dv, dp = left_invariant_error(R, v, p, R_r, v_r, p_r)
    return lie.se23_log(lie.se23_from(dR, dv, dp))


def input_error(u, f_r, w_r, dR):
    """du = (f_r - f, dR w_r - w) for u = (f, w)."""
    o = _o(u, dR)
    return o.cat([f_r - u[0], dR @ w_r - u[1:4]])


def input_from_error(du, f_r, w_r, dR):
    """u = (f_r - du_f, dR w_r - du_w): what the vehicle gets for a controller's du."""
    o = _o(du, dR)
    return o.cat([f_r - du[0], dR @ w_r - du[1:4]])


# --------------------------------------------------------------------------------------
# Exact error dynamics (CasADi expressions)
# --------------------------------------------------------------------------------------


def error_dynamics_expr(xi, du, R_r, v_r, a_r, f_r, w_r, mass, D, g):
    """xi' = F(xi, du; ref) for the control model with drag D (exact, nonlinear).

    ``a_r`` is the reference's actual acceleration; for a reference that is a
    trajectory of the same model (same D, mass) it equals
    ``-g e3 + f_r R_r e3 / m - R_r D R_r^T v_r / m`` and F(0, 0) = 0.
    """
    return _xi_dot(xi, du[1:4], du[0], R_r, v_r, a_r, f_r, w_r, mass, D, g)[0]


def _xi_dot(xi, w_err, du_f, R_r, v_r, a_r, f_r, w_r, mass, D, g):
    """(xi', dR) for the rate error ``w_err`` = dR w_r - w (the input error du_w of the
    base model, the state xi_w with the rate lag) and the thrust error du_f."""
    e3 = ca.DM(E3)
    dX = lie.se23_exp(xi)
    dR, dv, dp = lie.se23_split(dX)
    w = dR @ w_r - w_err
    f = f_r - du_f
    R = R_r @ dR.T
    v = v_r - R @ dv
    dv_dot = (
        -ca.cross(w, dv) + dR @ (R_r.T @ (a_r + g * e3)) - f * e3 / mass + (D @ (R.T @ v)) / mass
    )
    dp_dot = -ca.cross(w, dp) + dv
    body = ca.vertcat(dR.T @ w_err, dR.T @ dv_dot, dR.T @ dp_dot)
    return lie.se23_right_jacobian_inv(xi) @ body, dR


def linearization_expr(R_r, v_r, f_r, w_r, mass, D):
    """Closed-form (A (9x9), B (9x4)) of the error dynamics about the reference.

    theta row: A = 0, B = [0, I]; v row: A21 = (-skew(f_r e3) + skew(D u_r) -
    D skew(u_r)) / m, A22 = -skew(w_r) - D / m, B = [e3 / m, 0]; p row:
    A32 = I, A33 = -skew(w_r), B = 0; u_r = R_r^T v_r.
    """
    e3 = ca.DM(E3)
    u_r = R_r.T @ v_r
    Z = ca.SX.zeros(3, 3) if isinstance(R_r, ca.SX) else ca.MX.zeros(3, 3)
    Id = ca.DM.eye(3)
    A21 = (-skew(f_r * e3) + skew(D @ u_r) - D @ skew(u_r)) / mass
    A22 = -skew(w_r) - D / mass
    A = ca.blockcat([[Z, Z, Z], [A21, A22, Z], [Z, Id, -skew(w_r)]])
    B = ca.blockcat(
        [
            [ca.DM.zeros(3, 1), Id],
            [e3 / mass, ca.DM.zeros(3, 3)],
            [ca.DM.zeros(3, 1), ca.DM.zeros(3, 3)],
        ]
    )
    return A, B


def augment(A, B, c1: float):
    """Integral-augmented (12-state) model, eq. error-state-aug.

    xi_int' = c1 xi_p + xi_v (docs/CONVENTIONS.md), appended after (theta, v, p).
    Works on numpy or CasADi matrices.
    """
    o = _o(A, B)
    Z93 = o.zeros(9, 3, A)
    row = o.block([[o.zeros(3, 3, A), o.eye(3, A), c1 * o.eye(3, A), o.zeros(3, 3, A)]])
    A_aug = o.block([[A, Z93], [row]])
    B_aug = o.block([[B], [o.zeros(3, 4, B)]])
    return A_aug, B_aug


def _expm_taylor(M, order: int = 12, squarings: int = 8):
    """exp(M) by a fixed Taylor polynomial and scaling-and-squaring.

    Fixed so that it is a plain expression graph (generatable as C).  With
    ||M|| <= 100 (for A h: |w_r| h and f_r h / m far below that) the scaled
    matrix has norm <= 0.39, where the order-12 remainder is below 1e-15.
    """
    o = _o(M)
    n = M.shape[0]
    S = M / float(2**squarings)
    E = o.eye(n, M)
    term = o.eye(n, M)
    for k in range(1, order + 1):
        term = (term @ S) / float(k)
        E = E + term
    for _ in range(squarings):
        E = E @ E
    return E


def discretize(A, B, h: float, method: str = "euler"):
    """(A_d, B_d) for step h: ``euler`` (A_d = I + h A, B_d = h B, the paper's) or ``zoh``.

    Works on numpy arrays or CasADi matrices; ``zoh`` is exact for piecewise
    constant du: [[A_d, B_d], [0, I]] = exp(h [[A, B], [0, 0]]).  h may be a CasADi
    symbol (a generated step's per-stage h on a non-uniform grid).
    """
    if not isinstance(h, ca.SX):
        validate.positive("discretize.h", h, allowed="a finite step > 0 s")
    o = _o(A, B)
    n, m = A.shape[0], B.shape[1]
    if method == "euler":
        return o.eye(n, A) + h * A, h * B
    if method == "zoh":
        M = o.block([[A, B], [o.zeros(m, n, A), o.zeros(m, m, A)]])
        E = _expm_taylor(h * M)
        return E[0:n, 0:n], E[0:n, n : n + m]
    raise ConfigError("discretize.method", "'euler' or 'zoh'", method)


# --------------------------------------------------------------------------------------
# Cached CasADi Functions and their numeric wrappers
# --------------------------------------------------------------------------------------


def _ref_symbols():
    R_r = ca.SX.sym("R_r", 3, 3)
    v_r = ca.SX.sym("v_r", 3)
    p_r = ca.SX.sym("p_r", 3)
    a_r = ca.SX.sym("a_r", 3)
    f_r = ca.SX.sym("f_r")
    w_r = ca.SX.sym("w_r", 3)
    return R_r, v_r, p_r, a_r, f_r, w_r


@cache
def error_state_function() -> ca.Function:
    """``error_state(R, v, p, R_r, v_r, p_r) -> xi`` (matrices as 3x3 inputs)."""
    R = ca.SX.sym("R", 3, 3)
    v = ca.SX.sym("v", 3)
    p = ca.SX.sym("p", 3)
    R_r, v_r, p_r, _, _, _ = _ref_symbols()
    xi = error_state(R, v, p, R_r, v_r, p_r)
    return ca.Function(
        "error_state",
        [R, v, p, R_r, v_r, p_r],
        [xi],
        ["R", "v", "p", "R_r", "v_r", "p_r"],
        ["xi"],
    )


@cache
def error_dynamics_function() -> ca.Function:
    """``F(xi, du, R_r, v_r, a_r, f_r, w_r, mass, D, g) -> xi_dot``, exact."""
    xi = ca.SX.sym("xi", 9)
    du = ca.SX.sym("du", 4)
    R_r, v_r, _, a_r, f_r, w_r = _ref_symbols()
    m = ca.SX.sym("mass")
    D = ca.SX.sym("D", 3, 3)
    g = ca.SX.sym("g")
    out = error_dynamics_expr(xi, du, R_r, v_r, a_r, f_r, w_r, m, D, g)
    return ca.Function(
        "error_dynamics",
        [xi, du, R_r, v_r, a_r, f_r, w_r, m, D, g],
        [out],
        ["xi", "du", "R_r", "v_r", "a_r", "f_r", "w_r", "mass", "D", "g"],
        ["xi_dot"],
    )


@cache
def linearization_function() -> ca.Function:
    """``linearization(R_r, v_r, f_r, w_r, mass, D) -> (A, B)``, the closed form."""
    R_r, v_r, _, _, f_r, w_r = _ref_symbols()
    m = ca.SX.sym("mass")
    D = ca.SX.sym("D", 3, 3)
    A, B = linearization_expr(R_r, v_r, f_r, w_r, m, D)
    return ca.Function(
        "linearization",
        [R_r, v_r, f_r, w_r, m, D],
        [A, B],
        ["R_r", "v_r", "f_r", "w_r", "mass", "D"],
        ["A", "B"],
    )


def _mat3(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ConfigError(name, "a finite (3, 3) array", x)
    return a


def _vec3(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ConfigError(name, "a finite 3-vector", x)
    return a


def linearize(R_r, v_r, p_r, f_r, omega_r, mass, drag) -> tuple[np.ndarray, np.ndarray]:
    """Numeric (A (9, 9), B (9, 4)) of the error dynamics about one reference stage.

    ``p_r`` does not enter A or B (the error is left-invariant); it is accepted
    so a reference stage can be passed field by field.  ``drag`` is (3, 3).
    """
    R_r = _mat3("linearize.R_r", R_r)
    v_r = _vec3("linearize.v_r", v_r)
    _vec3("linearize.p_r", p_r)
    w_r = _vec3("linearize.omega_r", omega_r)
    D = _mat3("linearize.drag", drag)
    mass = validate.positive("linearize.mass", mass, allowed="a finite mass > 0 kg")
    f_r = validate.number("linearize.f_r", f_r, allowed="a finite thrust (N)")
    A, B = linearization_function()(R_r, v_r, float(f_r), w_r, float(mass), D)
    return np.asarray(A), np.asarray(B)


def error_dynamics(xi, du, R_r, v_r, a_r, f_r, w_r, mass, drag, g=9.81) -> np.ndarray:
    """Numeric exact xi' (9,)."""
    out = error_dynamics_function()(xi, du, R_r, v_r, a_r, f_r, w_r, mass, drag, g)
    return np.asarray(out).reshape(9)


# --------------------------------------------------------------------------------------
# The body-rate loop in the model: rate-lag states
# --------------------------------------------------------------------------------------
#
# The vehicle's rate loop as a first-order lag, w' = (w_cmd - w) / tau (tau the
# vehicle's ``rate_time_constant``).  The actual body rate becomes a state and
# the command an input.  The rate error is a state of the same form as the input
# error of the base model, xi_w = dR w_r - w, and the rate input error is
# du_w = dR w_cmd_r - w_cmd with the reference command w_cmd_r = w_r + tau w_r'
# (the command under which the lagged rate follows w_r).  Then, exactly,
#
#     vee(dR^T dR') = dR^T xi_w                     (xi_w where the base model has du_w)
#     xi_w'         = -skew(dR w_r) xi_w - (xi_w - du_w) / tau
#
# and the v and p rows keep their form with w = dR w_r - xi_w.  Linearised
# about the reference, the rate columns of B become the coupling of theta to
# xi_w and xi_w gets its own row: A_w = -skew(w_r) - I / tau, B_w = I / tau
# (:func:`with_rate_lag`).  The rate states come last: (theta, v, p, [int], w).

NXI_LAG = 3


def reference_rate_command(w_r, w_r_dot, tau):
    """w_cmd_r = w_r + tau w_r': the command under which the lagged rate follows w_r."""
    return w_r + tau * w_r_dot


def rate_input_from_error(du, f_r, w_cmd_r, dR):
    """u = (f_r - du_f, dR w_cmd_r - du_w): the command for a controller's du (rate lag)."""
    return input_from_error(du, f_r, w_cmd_r, dR)


def error_dynamics_lag_expr(xi, xi_w, du, R_r, v_r, a_r, f_r, w_r, mass, D, g, tau):
    """(xi', xi_w') of the control model with drag D and the rate lag tau (exact).

    ``xi`` (9) the SE_2(3) error, ``xi_w`` (3) the rate error dR w_r - w, ``du``
    = (du_f, du_w) with du_w the error of the rate *command* (module text above)."""
    xi_dot, dR = _xi_dot(xi, xi_w, du[0], R_r, v_r, a_r, f_r, w_r, mass, D, g)
    xi_w_dot = -ca.cross(dR @ w_r, xi_w) - (xi_w - du[1:4]) / tau
    return xi_dot, xi_w_dot


def with_rate_lag(A, B, w_r, tau):
    """The model (9 or 12 states) with the rate-lag states appended, linearised.

    The rate columns of B (they drive theta) become the coupling of theta to xi_w;
    xi_w' = (-skew(w_r) - I / tau) xi_w + du_w / tau.  numpy or CasADi matrices."""
    o = _o(A, B)
    n = A.shape[0]
    A_w = -skew(w_r) - o.eye(3, A) / tau
    A_out = o.block([[A, B[:, 1:4]], [o.zeros(3, n, A), A_w]])
    B_out = o.block([[B[:, 0:1], o.zeros(n, 3, B)], [o.zeros(3, 1, B), o.eye(3, B) / tau]])
    return A_out, B_out


@cache
def error_dynamics_lag_function() -> ca.Function:
    """``F(xi, xi_w, du, R_r, v_r, a_r, f_r, w_r, mass, D, g, tau) -> (xi_dot, xi_w_dot)``."""
    xi = ca.SX.sym("xi", 9)
    xi_w = ca.SX.sym("xi_w", 3)
    du = ca.SX.sym("du", 4)
    R_r, v_r, _, a_r, f_r, w_r = _ref_symbols()
    m, g, tau = ca.SX.sym("mass"), ca.SX.sym("g"), ca.SX.sym("tau")
    D = ca.SX.sym("D", 3, 3)
    xd, wd = error_dynamics_lag_expr(xi, xi_w, du, R_r, v_r, a_r, f_r, w_r, m, D, g, tau)
    return ca.Function(
        "error_dynamics_lag",
        [xi, xi_w, du, R_r, v_r, a_r, f_r, w_r, m, D, g, tau],
        [xd, wd],
        ["xi", "xi_w", "du", "R_r", "v_r", "a_r", "f_r", "w_r", "mass", "D", "g", "tau"],
        ["xi_dot", "xi_w_dot"],
    )


def linearize_lag(R_r, v_r, p_r, f_r, omega_r, mass, drag, tau):
    """Numeric (A (12, 12), B (12, 4)) of the error dynamics with the rate lag tau."""
    A, B = linearize(R_r, v_r, p_r, f_r, omega_r, mass, drag)
    tau = validate.positive("linearize_lag.tau", tau, 1.0, unit="s")
    return with_rate_lag(A, B, _vec3("linearize_lag.omega_r", omega_r), tau)
