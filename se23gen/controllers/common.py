"""The plumbing every controller of the package shares (docs/CONVENTIONS.md's layouts).

* **Inputs** -- :func:`check_step` / :func:`check_inputs`: a step's (t, state,
  window) as float arrays, or None when unusable (wrong shape or dtype,
  non-finite, an attitude that is not a rotation, or implausible by
  :class:`~se23gen.controllers.base.InputLimits`: :func:`plausible`,
  :func:`window_mass_plausible`); the generated C makes the same tests.
  :func:`check_reference_mass`: a reference built for another vehicle's mass
  is a ConfigError at construction.
* **Outputs** -- :func:`saturate` (u clamped to the vehicle limits) and
  :func:`fallback_input` (the safe finite u of a refused step).
* **The error of a measured state** -- :func:`error_and_rotation`: the
  left-invariant error ``xi = log(X^-1 X_r)^vee`` (eq:inv-error,
  eq:algebra-error) and ``dR = R^T R_r`` against one stage, from the CasADi
  :func:`error_function` the generated ``se23_error`` is exported from.
* **Stage models** -- :func:`stage_models`: the discrete (A_k, B_k) of many
  reference stages (eq:error-se23 linearised, augmented by eq:error-state-aug,
  discretised), one mapped call of :func:`stage_model_function` (also the
  source of the generated ``se23_stage_model``); :func:`hover_stage`,
  :func:`model_drag_matrix`.
* **Weights** -- :func:`weight_matrix`: n diagonal values or an (n, n)
  symmetric matrix, validated.
"""

from __future__ import annotations

from functools import cache, lru_cache

import casadi as ca
import numpy as np

from se23gen import error, validate
from se23gen.controllers.base import InputLimits
from se23gen.exceptions import ConfigError
from se23gen.model import QuadrotorParams
from se23gen.reference import STAGE_SIZE

__all__ = [
    "ORTHONORMALITY_TOL",
    "check_inputs",
    "check_reference_mass",
    "check_step",
    "error_and_rotation",
    "error_function",
    "fallback_input",
    "hover_stage",
    "input_limits",
    "model_drag_matrix",
    "plausible",
    "saturate",
    "stage_model_expr",
    "stage_model_function",
    "stage_models",
    "weight_matrix",
    "window_mass_plausible",
]

#: Largest accepted |R^T R - I| entry of a measured attitude.
ORTHONORMALITY_TOL = 1e-3
#: The integral-state constant of the paper's LQR (eq:error-state-aug), the default of
#: :func:`stage_models`.
PAPER_C1 = 0.01


# --------------------------------------------------------------------------------------
# Inputs: what a step may use
# --------------------------------------------------------------------------------------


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
    w: np.ndarray, h: float, params: QuadrotorParams, limits: InputLimits, D=None
) -> bool:
    """A window of n + 1 >= 2 stages at spacing h (or n stage lengths h_k: a non-uniform
    grid) is flyable by the params' mass (:class:`~se23gen.controllers.base.InputLimits`,
    ``thrust_mass_tol``): m (v_n - v_0) / T + m g e3 against the time average over the
    window of f_r R_r e3 - R_r D R_r^T v_r (the control model's force balance; ``D`` the
    drag the controller models, default none: a drag-aware reference then passes only
    within the tolerance, which a long window at speed exceeds)."""
    n = w.shape[0] - 1
    if n < 1:
        return True
    m, g = params.mass, params.g
    f_dir = w[:n, 15:16] * w[:n, [8, 11, 14]]  # f_r R_r e3 (the third column of row-major R_r)
    if D is not None and np.any(D):
        R = w[:n, 6:15].reshape(n, 3, 3)
        vb = np.einsum("kij,ki->kj", R, w[:n, 3:6])  # R^T v
        f_dir = f_dir - np.einsum("kij,kj->ki", R, vb @ np.asarray(D, float).T)
    if np.ndim(h) == 0:
        a = (w[n, 3:6] - w[0, 3:6]) / (n * h)
        fz = np.mean(f_dir, axis=0)
    else:
        hs = np.asarray(h, dtype=float)[:n]
        a = (w[n, 3:6] - w[0, 3:6]) / np.sum(hs)
        fz = hs @ f_dir / np.sum(hs)
    r = m * (a + np.array([0.0, 0.0, g])) - fz
    return float(r @ r) <= (limits.thrust_mass_tol * m * g) ** 2


def check_inputs(
    state,
    window,
    n_stages: int,
    params: QuadrotorParams | None = None,
    limits: InputLimits | None = None,
    h: float | None = None,
    D=None,
):
    """(state (15,) or (18,) with the measured rates, window (n_stages, 19)) as float
    arrays, or None if unusable.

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
        if h is not None and not window_mass_plausible(w, h, params, limits, D):
            return None
    return (x[:18] if x.size >= 18 else x[:15]), w


def check_step(t, state, window, n_stages: int, params=None, limits=None, h=None, D=None):
    """(t, state, window) of a controller step, or None if unusable.

    ``t`` must be a finite real number (a bool or a string is refused); state
    and window as in :func:`check_inputs` (``D``: the drag the controller models).
    """
    if not validate.is_finite_real(t):
        return None
    t = float(t)
    checked = check_inputs(state, window, n_stages, params, limits, h, D)
    return None if checked is None else (t, *checked)


def input_limits(field: str, limits) -> InputLimits:
    """A controller's ``limits`` argument: default :class:`InputLimits` for None,
    else it must be one (ConfigError naming ``field``)."""
    limits = InputLimits() if limits is None else limits
    if not isinstance(limits, InputLimits):
        raise ConfigError(field, "an InputLimits", limits)
    return limits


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


# --------------------------------------------------------------------------------------
# Outputs: the limits and the safe input
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# The error of a measured state against a stage
# --------------------------------------------------------------------------------------


@cache
def error_function() -> ca.Function:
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
    xi, dR = error_function()(state[:15], stage)
    return np.asarray(xi).reshape(9), np.asarray(dR).reshape(3, 3)


# --------------------------------------------------------------------------------------
# Stage models and weights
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


@cache
def stage_model_function(
    integral: bool, c1: float, h: float, method: str, rate_lag_tau: float | None = None
) -> ca.Function:
    """CasADi ``(stage[19], mass, D) -> (A_d, B_d)``: linearise, augment, append the
    rate-lag states (``rate_lag_tau`` s; :func:`se23gen.error.with_rate_lag`), discretise."""
    s = ca.SX.sym("stage", STAGE_SIZE)
    mass = ca.SX.sym("mass")
    D = ca.SX.sym("D", 3, 3)
    Ad, Bd = stage_model_expr(s, mass, D, integral, c1, h, method, rate_lag_tau)
    return ca.Function(
        "se23_stage_model", [s, mass, D], [Ad, Bd], ["stage", "mass", "D"], ["A_d", "B_d"]
    )


def stage_model_expr(s, mass, D, integral: bool, c1: float, h, method: str,
                     rate_lag_tau: float | None = None):  # fmt: skip
    """(A_d, B_d) as CasADi expressions of the stage s (19), mass, D and the step h (a
    number, or a symbol: a non-uniform grid's stage length): the one expression behind
    :func:`stage_model_function` and the generated ``se23_stage_model``."""
    R_r = ca.reshape(s[6:15], 3, 3).T
    A, B = error.linearization_function()(R_r, s[3:6], s[15], s[16:19], mass, D)
    if integral:
        A, B = error.augment(A, B, c1)
    if rate_lag_tau is not None:
        A, B = error.with_rate_lag(A, B, s[16:19], rate_lag_tau)
    return error.discretize(A, B, h, method)


def rollout_stage_expr(s, xi, du, mass, D, g, integral: bool, c1: float, h):
    """(A_d, B_d, b, xi_next): one Euler stage of the exact error dynamics linearised at
    (xi, du) instead of at the reference (``MPCConfig.linearize = "rollout"``).

    With F the exact xi' = F(xi, du; ref) (:func:`se23gen.error.error_dynamics_expr`,
    the paper's eq. error-se23 before linearisation) about the stage s's reference,
    whose acceleration is the model's own, a_r = -g e3 + (f_r R_r e3 - R_r D R_r^T v_r) / m
    (so F(0, 0) = 0), J_A = dF/dxi and J_B = dF/ddu at (xi, du):

        xi_{k+1} ~ xi_k + h F(xi, du) + h J_A (xi_k - xi) + h J_B (du_k - du)
                 = A_d xi_k + B_d du_k + b,    A_d = I + h J_A,  B_d = h J_B,
        b = h (F(xi, du) - J_A xi - J_B du),   xi_next = xi + h F(xi, du)

    (the integral rows, linear, augmented as eq. error-state-aug with b = 0 there);
    ``xi_next`` is the rollout's next linearisation point.  At xi = 0, du = 0 this is
    :func:`stage_model_expr`'s Euler model with b = 0 (tested).  One expression behind
    the twin (:func:`rollout_stage_function`) and the generated ``se23_stage_model``.
    """
    R_r = ca.reshape(s[6:15], 3, 3).T
    v_r, f_r, w_r = s[3:6], s[15], s[16:19]
    e3 = ca.DM(error.E3)
    a_r = -g * e3 + (f_r * (R_r @ e3) - R_r @ (D @ (R_r.T @ v_r))) / mass
    F = error.error_dynamics_expr(xi, du, R_r, v_r, a_r, f_r, w_r, mass, D, g)
    JA = ca.jacobian(F, xi)
    JB = ca.jacobian(F, du)
    A, B = error.augment(JA, JB, c1) if integral else (JA, JB)
    Ad, Bd = error.discretize(A, B, h, "euler")
    b = h * (F - JA @ xi - JB @ du)
    if integral:
        b = ca.vertcat(b, ca.SX.zeros(3))
    return Ad, Bd, b, xi + h * F


@lru_cache(maxsize=16)
def rollout_stage_function(integral: bool, c1: float) -> ca.Function:
    """CasADi ``(stage[19], h, xi[9], du[4], mass, D, g) -> (A_d, B_d, b, xi_next)`` of
    :func:`rollout_stage_expr`."""
    s = ca.SX.sym("stage", STAGE_SIZE)
    h = ca.SX.sym("h")
    xi = ca.SX.sym("xi", error.NXI)
    du = ca.SX.sym("du", error.NU)
    mass = ca.SX.sym("mass")
    D = ca.SX.sym("D", 3, 3)
    g = ca.SX.sym("g")
    out = rollout_stage_expr(s, xi, du, mass, D, g, integral, c1, h)
    return ca.Function(
        "se23_rollout_stage", [s, h, xi, du, mass, D, g], list(out),
        ["stage", "h", "xi", "du", "mass", "D", "g"], ["A_d", "B_d", "b", "xi_next"],
        {"cse": True},
    )  # fmt: skip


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
    rate_lag: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (A_k (n, nx, nx), B_k (n, nx, 4)) of n stages (n, 19), one mapped call.

    nx = 12 with the integral state (eq:error-state-aug), else 9, plus 3 with
    ``rate_lag`` (the body-rate loop of time constant ``params.rate_time_constant``
    in the model, the rate errors last); discretised by ``method`` ("euler", the
    paper's, or "zoh") with step h (a number, or n steps: a non-uniform grid).
    """
    S = np.asarray(stages, dtype=float).reshape(-1, STAGE_SIZE)
    n = S.shape[0]
    nx = (error.NXI_AUG if integral else error.NXI) + (error.NXI_LAG if rate_lag else 0)
    if np.ndim(h) == 0:
        hs = np.full(n, validate.positive("stage_models.h", h, unit="s"))
    else:  # a non-uniform grid: stage k discretised with h[k]
        hs = np.array(validate.vector("stage_models.h", h, n, 0.0, lo_open=True, unit="s"))
    if method not in ("euler", "zoh"):
        raise ConfigError("stage_models.method", "'euler' or 'zoh'", method)
    tau = float(params.rate_time_constant) if rate_lag else None
    D = model_drag_matrix(params, model_drag)
    As = np.empty((n, nx, nx))
    Bs = np.empty((n, nx, error.NU))
    for hk in np.unique(hs):  # one mapped call per distinct step (one on a uniform grid)
        idx = np.flatnonzero(hs == hk)
        fn = stage_model_function(bool(integral), float(c1), float(hk), method, tau)
        A, B = _mapped(fn, idx.size)(S[idx].T, params.mass, D)
        As[idx] = np.asarray(A).reshape(nx, idx.size, nx).transpose(1, 0, 2)
        Bs[idx] = np.asarray(B).reshape(nx, idx.size, error.NU).transpose(1, 0, 2)
    return As, Bs


def weight_matrix(name: str, w, n: int) -> np.ndarray:
    """A weight given as n diagonal values or an (n, n) symmetric matrix."""
    a = np.asarray(w, dtype=float)
    if a.shape == (n,):
        a = np.diag(a)
    if a.shape != (n, n) or not np.all(np.isfinite(a)):
        raise ConfigError(name, f"{n} diagonal values or an ({n}, {n}) matrix", w)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(a)))):
        raise ConfigError(name, "a symmetric matrix", w)
    return 0.5 * (a + a.T)
