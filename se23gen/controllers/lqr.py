"""SE_2(3) LQR on the integral-augmented error dynamics (Cohen et al., the paper's baseline).

The paper's Section III: the left-invariant error ``xi = log(X^-1 X_r)^vee``
(eq:inv-error, eq:algebra-error), its linearised dynamics ``xi' = A xi + B du``
(eq:error-se23) with the input error ``du = (f_r - f, dR w_r - w)``
(eq:inputs-quad), augmented with the integral state ``xi_int' = c1 xi_p + xi_v``
(eq:error-state-aug), discretised by forward Euler as the paper says.

* :class:`TVLQR` -- the baseline: a finite-horizon, time-varying discrete LQR
  over the whole trajectory.  ``A_k, B_k`` come from the reference stage at
  ``t_k = start + k dt`` (one vectorised CasADi evaluation of
  :func:`se23gen.error.linearization_function`, augmented and discretised, mapped
  over all stages); the gains come from the backward Riccati recursion::

      K_k = (R + B_k' P_{k+1} B_k)^-1 B_k' P_{k+1} A_k
      P_k = Q + A_k' P_{k+1} (A_k - B_k K_k)

  with ``P_N`` the DARE solution of the final stage's model.  The gain table
  ``gains`` (n_steps, 4, 12) is plain numpy data (the C export loads it).
* :class:`DARELQR` -- infinite-horizon: one constant gain from the DARE of a
  stationary stage (hover by default).
* :func:`dare` -- the discrete algebraic Riccati equation by the structured
  doubling algorithm (no scipy at runtime); also the MPC's terminal cost.

Control law of both: ``du = -K_k [xi; xi_int]``, ``u = (f_r - du_f, dR w_r -
du_w)`` (eq:inputs-quad solved for u), then u is clamped to the vehicle limits
(thrust in [thrust_min, thrust_max], |w_i| <= rate_max_i; the attribute
``saturated`` tells whether the last step clamped).  The integral state
accumulates with the control period after the control is computed,
``xi_int += dt (c1 xi_p + xi_v)``, clamped to ``|xi_int_i| <= integral_max``
(anti-windup), unless ``freeze_integral`` is set (e.g. on the ground).  An
input that is not finite, not a rotation or implausible
(:class:`~se23gen.controllers.base.InputLimits`: |v|, |p|, the reference
thrust within the vehicle's limits, R_r a rotation) is INVALID_INPUT and
changes nothing.  The controllers' model ignores rotor drag unless
``model_drag=True`` (the paper's mismatch: drag only in the plant).

This module also holds the plumbing shared by every controller of the package
(input validation, the error state and dR of a measured state against a stage,
saturation, the vectorised stage models).
"""

from __future__ import annotations

import math
import time
from functools import cache

import casadi as ca
import numpy as np

from se23gen import error, validate
from se23gen.controllers.base import InputLimits, Status, StepInfo
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.model import QuadrotorParams
from se23gen.reference import STAGE_SIZE

__all__ = [
    "DARELQR",
    "PAPER_LQR_Q",
    "PAPER_LQR_R",
    "TVLQR",
    "dare",
    "error_and_rotation",
    "hover_stage",
    "saturate",
    "stage_models",
]

#: The paper's LQR weights (Section IV-A): Q = diag(10 I, 10 I, 100 I, 0.1 I)
#: over (theta, v, p, int) and R = diag(0.05, 2.5, 2.5, 2.5) over (f, w).
PAPER_LQR_Q = (10.0,) * 3 + (10.0,) * 3 + (100.0,) * 3 + (0.1,) * 3
PAPER_LQR_R = (0.05, 2.5, 2.5, 2.5)
PAPER_C1 = 0.01
#: Largest accepted |R^T R - I| entry of a measured attitude.
ORTHONORMALITY_TOL = 1e-3


# --------------------------------------------------------------------------------------
# Shared plumbing
# --------------------------------------------------------------------------------------


def model_drag_matrix(params: QuadrotorParams, model_drag: bool) -> np.ndarray:
    """D the controller's model uses: params.D if ``model_drag`` else 0."""
    return params.D if model_drag else np.zeros((3, 3))


def hover_stage(params: QuadrotorParams, position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The (19,) stationary hover stage: p, v = 0, R = I, f = m g, w = 0."""
    s = np.zeros(STAGE_SIZE)
    s[0:3] = np.asarray(position, float)
    s[6:15] = np.eye(3).reshape(9)
    s[15] = params.hover_thrust
    return s


def saturate(u: np.ndarray, params: QuadrotorParams) -> np.ndarray:
    """u clamped to thrust in [thrust_min, thrust_max] and |w_i| <= rate_max_i."""
    rm = np.asarray(params.rate_max)
    out = np.empty(4)
    out[0] = min(max(float(u[0]), params.thrust_min), params.thrust_max)
    out[1:4] = np.clip(u[1:4], -rm, rm)
    return out


def fallback_input(window, params: QuadrotorParams) -> np.ndarray:
    """A safe finite input: the reference's (f_r, w_r) if finite with f_r within
    [thrust_min, thrust_max] (w_r clamped), else hover (m g, 0)."""
    try:
        s = np.asarray(window)
        if s.dtype.kind in "fiu":
            s = s.astype(float).reshape(-1, STAGE_SIZE)[0]
            u = np.concatenate([[s[15]], s[16:19]])
            if np.all(np.isfinite(u)) and params.thrust_min <= u[0] <= params.thrust_max:
                return saturate(u, params)
    except (TypeError, ValueError, IndexError):
        pass
    return saturate(np.array([params.hover_thrust, 0.0, 0.0, 0.0]), params)


def _is_rotation9(r) -> bool:
    """The 9 floats (row-major R) of a rotation: max |R^T R - I| <= ORTHONORMALITY_TOL and
    det R > 0, in plain float arithmetic (a 3x3 through numpy costs ten times more)."""
    a, b, c, d, e, f, g, h, i = r
    tol = ORTHONORMALITY_TOL
    return (
        abs(a * a + d * d + g * g - 1.0) <= tol
        and abs(b * b + e * e + h * h - 1.0) <= tol
        and abs(c * c + f * f + i * i - 1.0) <= tol
        and abs(a * b + d * e + g * h) <= tol
        and abs(a * c + d * f + g * i) <= tol
        and abs(b * c + e * f + h * i) <= tol
        and a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0.0
    )


def _is_rotation(R: np.ndarray) -> bool:
    return _is_rotation9(np.asarray(R, dtype=float).reshape(9).tolist())


def _all_rotations(Rs: np.ndarray) -> bool:
    """Every row of Rs (n, 9, row-major) a rotation (vectorised over the stages)."""
    if Rs.shape[0] == 1:
        return _is_rotation9(Rs[0].tolist())
    M = Rs.reshape(-1, 3, 3)
    G = np.einsum("nki,nkj->nij", M, M)
    G[:, [0, 1, 2], [0, 1, 2]] -= 1.0
    return bool(np.max(np.abs(G)) <= ORTHONORMALITY_TOL) and bool(np.all(np.linalg.det(M) > 0))


def plausible(x: np.ndarray, w: np.ndarray, params: QuadrotorParams, limits: InputLimits) -> bool:
    """The plausibility tests of :class:`~se23gen.controllers.base.InputLimits` on a
    finite state (15+,) and window (n, 19); the generated C makes the same ones."""
    pm, vm = limits.position_max, limits.speed_max
    px, py, pz, vx, vy, vz = x[0:6].tolist()
    if not (abs(px) <= pm and abs(py) <= pm and abs(pz) <= pm):
        return False
    if (
        not (abs(vx) <= vm and abs(vy) <= vm and abs(vz) <= vm)
        or vx * vx + vy * vy + vz * vz > vm * vm
    ):
        return False
    if w.shape[0] == 1:
        s = w[0].tolist()
        if not (abs(s[0]) <= pm and abs(s[1]) <= pm and abs(s[2]) <= pm):
            return False
        if not (abs(s[3]) <= vm and abs(s[4]) <= vm and abs(s[5]) <= vm):
            return False
        if s[3] * s[3] + s[4] * s[4] + s[5] * s[5] > vm * vm:
            return False
        if not (params.thrust_min <= s[15] <= params.thrust_max):
            return False
        return _is_rotation9(s[6:15])
    if (
        np.max(np.abs(w[:, 0:3])) > pm
        or np.max(np.abs(w[:, 3:6])) > vm
        or np.max(np.einsum("ij,ij->i", w[:, 3:6], w[:, 3:6])) > vm * vm
    ):
        return False
    f = w[:, 15]
    if np.min(f) < params.thrust_min or np.max(f) > params.thrust_max:
        return False
    return _all_rotations(w[:, 6:15])


def window_mass_plausible(
    w: np.ndarray, h: float, params: QuadrotorParams, limits: InputLimits
) -> bool:
    """A window of n + 1 >= 2 stages at spacing h is flyable by the params' mass
    (:class:`~se23gen.controllers.base.InputLimits`, ``thrust_mass_tol``)."""
    n = w.shape[0] - 1
    if n < 1:
        return True
    m, g = params.mass, params.g
    a = (w[n, 3:6] - w[0, 3:6]) / (n * h)
    # mean over stages 0..n-1 of f_r R_r e3 (the third column of row-major R_r)
    fz = np.mean(w[:n, 15:16] * w[:n, [8, 11, 14]], axis=0)
    r = m * (a + np.array([0.0, 0.0, g])) - fz
    return float(r @ r) <= (limits.thrust_mass_tol * m * g) ** 2


def check_inputs(
    state,
    window,
    n_stages: int,
    params: QuadrotorParams | None = None,
    limits: InputLimits | None = None,
    h: float | None = None,
):
    """(state (15+,), window (n_stages, 19)) as float arrays, or None if unusable.

    Unusable: wrong shapes, a dtype that is not real (complex is refused, never
    truncated), non-finite entries, fewer than ``n_stages`` stages, or an
    attitude that is not a rotation (|R^T R - I| > 1e-3 or det R <= 0).  With
    ``params`` and ``limits`` also an implausible state or window
    (:func:`plausible`; with ``h`` also :func:`window_mass_plausible`).
    Extra stages beyond ``n_stages`` are ignored.
    """
    try:
        x = np.asarray(state)
        w = np.asarray(window)
        if x.dtype.kind not in "fiu" or w.dtype.kind not in "fiu":
            return None
        x = x.astype(float).reshape(-1)
        w = w.astype(float)
    except (TypeError, ValueError):
        return None
    if x.size < 15 or not np.all(np.isfinite(x)):
        return None
    if w.ndim == 1 and w.size == STAGE_SIZE:
        w = w.reshape(1, STAGE_SIZE)
    if w.ndim != 2 or w.shape[1] != STAGE_SIZE or w.shape[0] < n_stages:
        return None
    w = w[:n_stages]
    if not np.all(np.isfinite(w)):
        return None
    if not _is_rotation9(x[6:15].tolist()):
        return None
    if params is not None and limits is not None:
        if not plausible(x, w, params, limits):
            return None
        if h is not None and not window_mass_plausible(w, h, params, limits):
            return None
    return x[:15], w


def check_step(t, state, window, n_stages: int, params=None, limits=None, h=None):
    """(t, state, window) of a controller step, or None if unusable.

    ``t`` must be a finite real number (a bool or a string is refused); state
    and window as in :func:`check_inputs`.
    """
    if isinstance(t, (bool, np.bool_, str, bytes)) or not isinstance(
        t, (int, float, np.integer, np.floating)
    ):
        return None
    t = float(t)
    if not math.isfinite(t):
        return None
    checked = check_inputs(state, window, n_stages, params, limits, h)
    return None if checked is None else (t, *checked)


def check_reference_mass(field: str, ref, params: QuadrotorParams) -> None:
    """ConfigError unless ``ref`` (a Reference, or None) was built for ``params``' hover
    thrust m g: a reference's f_r is m_ref |a + g e3|, so one built for another mass
    (``reference.circle()`` defaults to 1 kg) would be flown with a wrong feed-forward."""
    if ref is None:
        return
    rp = getattr(ref, "params", None)
    if not isinstance(rp, QuadrotorParams):
        return
    want, got = params.hover_thrust, rp.hover_thrust
    if abs(got - want) > 1e-9 * want:
        raise ConfigError(
            field,
            f"a reference built for the controller's vehicle (hover thrust m g = {want:.6g} N, "
            f"mass {params.mass:g} kg)",
            f"{ref.name} built for mass {rp.mass:g} kg (m g = {got:.6g} N)",
            "pass params= to the reference factory",
        )


@cache
def _error_function() -> ca.Function:
    """CasADi ``(x[15], stage[19]) -> (xi[9], dR row-major[9])``, from error.error_state."""
    x = ca.SX.sym("x", 15)
    s = ca.SX.sym("stage", STAGE_SIZE)
    R = ca.reshape(x[6:15], 3, 3).T
    R_r = ca.reshape(s[6:15], 3, 3).T
    xi = error.error_state_function()(R, x[3:6], x[0:3], R_r, s[3:6], s[0:3])
    dR = R.T @ R_r
    return ca.Function(
        "se23_error", [x, s], [xi, ca.reshape(dR.T, 9, 1)], ["x", "stage"], ["xi", "dR"]
    )


def error_and_rotation(state: np.ndarray, stage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xi (9,), dR (3, 3)) of a measured 15-state against one reference stage."""
    xi, dR = _error_function()(state[:15], stage)
    return np.asarray(xi).reshape(9), np.asarray(dR).reshape(3, 3)


@cache
def _stage_model_function(integral: bool, c1: float, h: float, method: str) -> ca.Function:
    """CasADi ``(stage[19], mass, D) -> (A_d, B_d)``: linearise, augment, discretise."""
    s = ca.SX.sym("stage", STAGE_SIZE)
    mass = ca.SX.sym("mass")
    D = ca.SX.sym("D", 3, 3)
    R_r = ca.reshape(s[6:15], 3, 3).T
    A, B = error.linearization_function()(R_r, s[3:6], s[15], s[16:19], mass, D)
    if integral:
        A, B = error.augment(A, B, c1)
    Ad, Bd = error.discretize(A, B, h, method)
    return ca.Function(
        "se23_stage_model", [s, mass, D], [Ad, Bd], ["stage", "mass", "D"], ["A_d", "B_d"]
    )


_MAPS: dict = {}


def _mapped(fn: ca.Function, n: int) -> ca.Function:
    key = (fn.name(), id(fn), n)
    m = _MAPS.get(key)
    if m is None:
        if len(_MAPS) > 64:
            _MAPS.clear()
        m = fn.map(n)
        _MAPS[key] = m
    return m


def stage_models(
    stages: np.ndarray,
    params: QuadrotorParams,
    *,
    model_drag: bool = False,
    integral: bool = True,
    c1: float = PAPER_C1,
    h: float = 0.002,
    method: str = "euler",
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (A_k (n, nx, nx), B_k (n, nx, 4)) of n stages (n, 19), one mapped call.

    nx = 12 with the integral state (eq:error-state-aug), else 9; discretised by
    ``method`` ("euler", the paper's, or "zoh") with step h.
    """
    S = np.asarray(stages, dtype=float).reshape(-1, STAGE_SIZE)
    n = S.shape[0]
    nx = error.NXI_AUG if integral else error.NXI
    h = validate.number("stage_models.h", h, 0.0, lo_open=True, unit="s")
    if method not in ("euler", "zoh"):
        raise ConfigError("stage_models.method", "'euler' or 'zoh'", method)
    fn = _stage_model_function(bool(integral), float(c1), float(h), method)
    D = model_drag_matrix(params, model_drag)
    A, B = _mapped(fn, n)(S.T, params.mass, D)
    As = np.asarray(A).reshape(nx, n, nx).transpose(1, 0, 2)
    Bs = np.asarray(B).reshape(nx, n, error.NU).transpose(1, 0, 2)
    return np.ascontiguousarray(As), np.ascontiguousarray(Bs)


def _weight(name: str, w, n: int) -> np.ndarray:
    """A weight given as n diagonal values or an (n, n) symmetric matrix."""
    a = np.asarray(w, dtype=float)
    if a.shape == (n,):
        a = np.diag(a)
    if a.shape != (n, n) or not np.all(np.isfinite(a)):
        raise ConfigError(name, f"{n} diagonal values or an ({n}, {n}) matrix", w)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(a)))):
        raise ConfigError(name, "a symmetric matrix", w)
    return 0.5 * (a + a.T)


def _positive(name: str, x, unit: str) -> float:
    return validate.number(name, x, 0.0, lo_open=True, unit=unit)


# --------------------------------------------------------------------------------------
# DARE
# --------------------------------------------------------------------------------------


def dare(A, B, Q, R, tol: float = 1e-12, max_iter: int = 100) -> np.ndarray:
    """Stabilising solution P of P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q.

    Structured doubling algorithm (Chu, Fan, Lin 2005): with G = B R^-1 B'
    and A_0 = A, G_0 = G, H_0 = Q::

        W_k = I + G_k H_k
        A_{k+1} = A_k W_k^-1 A_k
        G_{k+1} = G_k + A_k W_k^-1 G_k A_k'
        H_{k+1} = H_k + A_k' H_k W_k^-1 A_k      -> P

    Quadratic convergence: each iteration doubles the horizon, so closed-loop
    poles near the unit circle (small Euler steps) cost only their log2.
    Stops when ||H_{k+1} - H_k|| <= tol ||H_{k+1}|| (Frobenius), then checks
    the Riccati residual and that the closed loop A - B K is Schur stable;
    raises :class:`~se23gen.exceptions.Se23genError` otherwise (unstabilisable
    (A, B) or undetectable (A, Q)).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    if A.shape != (n, n) or B.ndim != 2 or B.shape[0] != n:
        raise ConfigError("dare.A/B", "A (n, n) and B (n, m)", (A.shape, B.shape))
    m = B.shape[1]
    Q = _weight("dare.Q", Q, n)
    R = _weight("dare.R", R, m)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ConfigError("dare.A/B", "finite matrices", "non-finite entries")
    if np.min(np.linalg.eigvalsh(R)) <= 0:
        raise ConfigError("dare.R", "a positive definite matrix", R)
    if np.min(np.linalg.eigvalsh(Q)) < -1e-12 * max(1.0, float(np.max(np.abs(Q)))):
        raise ConfigError("dare.Q", "a positive semidefinite matrix", Q)
    with np.errstate(over="ignore", invalid="ignore"):
        P = _sda(A, B, Q, R, float(tol), int(max_iter))
    if P is None:
        raise Se23genError(
            "dare: no stabilising solution found (is (A, B) stabilisable and (A, Q) detectable?)"
        )
    return P


def _sda(A, B, Q, R, tol: float = 1e-12, max_iter: int = 100):
    """The doubling iteration of :func:`dare` on validated inputs; None on failure."""
    n = A.shape[0]
    Id = np.eye(n)
    G = B @ np.linalg.solve(R, B.T)
    G = 0.5 * (G + G.T)
    H = Q.copy()
    Ak = A.copy()
    converged = False
    for _ in range(max_iter):
        W = Id + G @ H
        X = np.linalg.solve(W, np.hstack([Ak, G]))
        WA, WG = X[:, :n], X[:, n:]
        H_new = H + Ak.T @ H @ WA
        G = G + Ak @ WG @ Ak.T
        Ak = Ak @ WA
        H_new = 0.5 * (H_new + H_new.T)
        G = 0.5 * (G + G.T)
        if not (np.all(np.isfinite(H_new)) and np.all(np.isfinite(G))):
            break
        delta = np.linalg.norm(H_new - H)
        H = H_new
        if delta <= tol * np.linalg.norm(H):
            converged = True
            break
    if not converged:
        return None
    P = H
    PB = P @ B
    K = np.linalg.solve(R + B.T @ PB, PB.T @ A)
    resid = A.T @ P @ A - A.T @ PB @ K + Q - P
    rho = np.max(np.abs(np.linalg.eigvals(A - B @ K)))
    if np.linalg.norm(resid) <= 1e-8 * max(1.0, np.linalg.norm(P)) and rho < 1.0:
        return P
    return None


def lqr_gain(A, B, P, R) -> np.ndarray:
    """K = (R + B'PB)^-1 B'PA."""
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


# --------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------


class _ErrorStateLQR:
    """Shared step logic of the gain-scheduled LQRs: du = -K [xi; xi_int]."""

    name = "lqr"
    n_stages = 1

    def __init__(self, params, dt, Q, R, c1, integral, model_drag, integral_max=2.0, limits=None):
        if not isinstance(params, QuadrotorParams):
            raise ConfigError(f"{type(self).__name__}.params", "a QuadrotorParams", params)
        self.params = params
        self.dt = _positive(f"{type(self).__name__}.dt", dt, "s")
        self.window_step = self.dt
        self.integral = validate.boolean(f"{type(self).__name__}.integral", integral)
        self.nx = error.NXI_AUG if self.integral else error.NXI
        self.c1 = _positive(f"{type(self).__name__}.c1", c1, "")
        self.integral_max = validate.number(
            f"{type(self).__name__}.integral_max", integral_max, 0.0, 1e6, lo_open=True, unit="m"
        )
        self.limits = InputLimits() if limits is None else limits
        if not isinstance(self.limits, InputLimits):
            raise ConfigError(f"{type(self).__name__}.limits", "an InputLimits", limits)
        self.model_drag = validate.boolean(f"{type(self).__name__}.model_drag", model_drag)
        self.Q = _weight(f"{type(self).__name__}.Q", Q, self.nx)
        self.R = _weight(f"{type(self).__name__}.R", R, error.NU)
        if np.min(np.linalg.eigvalsh(self.R)) <= 0:
            raise ConfigError(f"{type(self).__name__}.R", "positive definite", R)
        self.freeze_integral = False
        self.saturated = False
        self.xi_int = np.zeros(3)

    def reset(self) -> None:
        self.xi_int = np.zeros(3)
        self.saturated = False

    def _gain(self, t: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        t_start = time.perf_counter()
        checked = check_step(t, state, window, self.n_stages, self.params, self.limits)
        if checked is None:
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        t, x, W = checked
        stage = W[0]
        xi, dR = error_and_rotation(x, stage)
        z = np.concatenate([xi, self.xi_int]) if self.integral else xi
        du = -(self._gain(t) @ z)
        u_raw = error.input_from_error(du, stage[15], stage[16:19], dR)
        u = saturate(u_raw, self.params)
        self.saturated = bool(np.any(u != u_raw))
        if self.integral and not self.freeze_integral:
            lim = self.integral_max
            self.xi_int = np.clip(self.xi_int + self.dt * (self.c1 * xi[6:9] + xi[3:6]), -lim, lim)
        return u, StepInfo(Status.OK, time.perf_counter() - t_start, 0)


class TVLQR(_ErrorStateLQR):
    """Finite-horizon time-varying LQR over the whole reference (the paper's baseline).

    Args:
        ref: a :class:`~se23gen.reference.Reference`; stages at
            ``t_k = ref.start + k dt``, k = 0 .. n_steps - 1, covering ``duration``.
        params: the controller's vehicle parameters (mass; limits for clamping).
        dt: control period = discretisation step (s), default 0.002.
        Q, R: weights, 12 (or 9 without ``integral``) and 4 diagonal values or
            matrices; default the paper's (:data:`PAPER_LQR_Q`, :data:`PAPER_LQR_R`).
        c1: integral-state constant (eq:error-state-aug), default 0.01.
        duration: horizon in s (default ``ref.duration``); after it the last
            (DARE) gain is held.
        terminal_cost: P_N; default the DARE solution of the final stage's model.
        model_drag: include the params' rotor drag D in A, B (default False).
        discretization: "euler" (the paper's) or "zoh".
        integral_max: anti-windup clamp of each |xi_int_i| (m), default 2.
        limits: :class:`~se23gen.controllers.base.InputLimits` (plausibility of the
            inputs; default limits).

    ``ref`` must have been built for ``params``' mass (ConfigError otherwise).

    Attributes:
        gains: (n_steps, 4, nx) numpy gain table, K_k for t_k.
        times: (n_steps,) the t_k.
    """

    name = "lqr"

    def __init__(
        self,
        ref,
        params: QuadrotorParams,
        dt: float = 0.002,
        *,
        Q=PAPER_LQR_Q,
        R=PAPER_LQR_R,
        c1: float = PAPER_C1,
        integral: bool = True,
        duration: float | None = None,
        terminal_cost=None,
        model_drag: bool = False,
        discretization: str = "euler",
        integral_max: float = 2.0,
        limits: InputLimits | None = None,
    ) -> None:
        super().__init__(params, dt, Q, R, c1, integral, model_drag, integral_max, limits)
        check_reference_mass("TVLQR.ref", ref, params)
        T = ref.duration if duration is None else _positive("TVLQR.duration", duration, "s")
        self.t0 = float(ref.start)
        n = int(round(T / self.dt)) + 1
        self.times = self.t0 + self.dt * np.arange(n)
        stages = ref.stages(self.times)
        As, Bs = stage_models(
            stages,
            params,
            model_drag=self.model_drag,
            integral=self.integral,
            c1=self.c1,
            h=self.dt,
            method=discretization,
        )
        if terminal_cost is None:
            P = dare(As[-1], Bs[-1], self.Q, self.R)
        else:
            P = _weight("TVLQR.terminal_cost", terminal_cost, self.nx)
        self.terminal_cost = P
        self.gains = riccati_recursion(As, Bs, self.Q, self.R, P)

    def _gain(self, t: float) -> np.ndarray:
        k = int(round((t - self.t0) / self.dt))
        k = min(max(k, 0), self.gains.shape[0] - 1)
        return self.gains[k]


def riccati_recursion(As, Bs, Q, R, P_terminal) -> np.ndarray:
    """Gains K_k (n, m, nx) of the backward Riccati recursion from P_n = P_terminal."""
    n, nx, m = Bs.shape
    gains = np.empty((n, m, nx))
    P = np.array(P_terminal, dtype=float)
    for k in range(n - 1, -1, -1):
        A = As[k]
        B = Bs[k]
        PB = P @ B
        K = np.linalg.solve(R + B.T @ PB, PB.T @ A)
        P = Q + A.T @ P @ (A - B @ K)
        P = 0.5 * (P + P.T)
        gains[k] = K
    return gains


class DARELQR(_ErrorStateLQR):
    """Infinite-horizon LQR: one constant gain from the DARE at a stationary stage.

    ``stage`` (19,) defaults to hover (R_r = I, v_r = 0, f_r = m g, w_r = 0); at
    hover A, B do not depend on the position or the yaw.  Other arguments as
    for :class:`TVLQR`.
    """

    name = "lqr-dare"

    def __init__(
        self,
        params: QuadrotorParams,
        dt: float = 0.002,
        *,
        Q=PAPER_LQR_Q,
        R=PAPER_LQR_R,
        c1: float = PAPER_C1,
        integral: bool = True,
        stage=None,
        model_drag: bool = False,
        discretization: str = "euler",
        integral_max: float = 2.0,
        limits: InputLimits | None = None,
    ) -> None:
        super().__init__(params, dt, Q, R, c1, integral, model_drag, integral_max, limits)
        s = hover_stage(params) if stage is None else np.asarray(stage, float).reshape(STAGE_SIZE)
        As, Bs = stage_models(
            s,
            params,
            model_drag=self.model_drag,
            integral=self.integral,
            c1=self.c1,
            h=self.dt,
            method=discretization,
        )
        self.P = dare(As[0], Bs[0], self.Q, self.R)
        self.gain = lqr_gain(As[0], Bs[0], self.P, self.R)

    def _gain(self, t: float) -> np.ndarray:
        return self.gain
