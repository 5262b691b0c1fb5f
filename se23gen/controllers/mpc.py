"""SE_2(3) error MPC (the paper's Section III-B), condensed to a box-constrained QP.

The problem of eq:mpc-cost / eq:mpc-restriction-1, with the time-varying
linear error model of eq:error-se23 (optionally the integral form of
eq:error-state-aug) discretised at every window stage::

    min   sum_{k=1..N} xi_k' Q_k xi_k + sum_{k=0..N-1} du_k' R du_k
    s.t.  xi_{k+1} = A_k xi_k + B_k du_k,   xi_0 = log(dX_0)^vee,
          du_min,k <= du_k <= du_max,k

with Q_k = Q, except Q_N = P: the DARE solution of the stage-N model when
``terminal="dare"`` (solved every step), or of the hover-stage model when
``terminal="dare-hover"`` (solved once, :func:`hover_terminal_cost`; the
generated C bakes the same matrix as data).  (The paper's sum runs over
du_1..du_N; the input applied is the first one, so it is du_0 here.)
Condensing eliminates the states,
``Xi = Abar xi_0 + Bbar U`` with ``Abar`` rows ``Phi(k, 0)`` and ``Bbar`` blocks
``(k, j) = Phi(k, j + 1) B_j`` for j < k, ``Phi(k, j) = A_{k-1} ... A_j``; the QP
of eq:mpc-matrix-rep is::

    min 1/2 U' H U + g' U,   lb <= U <= ub
    H = 2 (Bbar' Qbar Bbar + Rbar),   g = 2 Bbar' Qbar Abar xi_0

(eq:Q-bar-mpc, eq:R-bar-mpc; the paper prints G with a spurious transpose of
its \\mathcal{A} and a constant A; here A_k varies along the window).  The box
comes from the vehicle limits (:func:`qp_bounds`); the QP is solved by
Clarabel, optionally tightened and polished on its active set (a
primal-dual active-set iteration whose result is certified by the KKT
conditions), which is the reference the generated C solver is tested against.

``u = (f_r - du_f, dR w_r - du_w)`` (eq:inputs-quad) from the first du.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

from se23gen import error, validate
from se23gen.controllers.base import RESET_AFTER_FAILS, InputLimits, Status, StepInfo
from se23gen.controllers.lqr import (
    PAPER_C1,
    PAPER_LQR_Q,
    PAPER_LQR_R,
    _sda,
    _weight,
    check_step,
    error_and_rotation,
    fallback_input,
    hover_stage,
    saturate,
    stage_models,
)
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.model import QuadrotorParams
from se23gen.reference import STAGE_SIZE

__all__ = [
    "BoxQPResult",
    "MPCConfig",
    "SE23MPC",
    "condense",
    "default_config",
    "hover_terminal_cost",
    "paper_config",
    "qp_bounds",
    "solve_box_qp",
    "sparse_qp",
]


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


def _floats(field: str, value: Any, n: int, *, positive: bool, allowed: str) -> tuple:
    return validate.vector(field, value, n, 0.0, lo_open=positive, allowed=allowed)


#: Terminal costs of :class:`MPCConfig` (``terminal``).
TERMINALS = ("none", "dare", "dare-hover")


@dataclass(frozen=True)
class MPCConfig:
    """Validated configuration of :class:`SE23MPC` (every error names its field).

    Fields:
        horizon: N, integer in [1, 200].
        step: h, the prediction step in s (> 0, <= 1); the window's stage spacing.
        Q: diagonal state weights, 9 values (theta, v, p) or 12 with ``integral``
            (theta, v, p, int); >= 0, and > 0 with a DARE terminal cost.
        R: 4 diagonal input weights (f, w), > 0.
        terminal: "none" (Q_N = Q), "dare" (Q_N = DARE solution of the stage-N
            model, every step) or "dare-hover" (Q_N = DARE solution of the
            hover-stage model, constant: :func:`hover_terminal_cost`).
        integral: use the 12-state integral-augmented model (eq:error-state-aug).
        c1: the integral-state constant, > 0.
        integral_band: conditional integration (anti-windup): the integral state
            advances only while |xi_p| <= integral_band (m); 0 = always.  Without
            it, a large initial error (Cohen's 1 m / 90 deg Monte-Carlo starts)
            winds the fast integral up and the recovery overshoots.
        integral_max: anti-windup clamp: every |xi_int_i| <= integral_max (m),
            in (0, 1e6]; default 2 (the integral of the project's flights stays
            below 0.13).
        discretization: "euler" (the paper's) or "zoh".
        model_drag: put the params' rotor drag D in A, B (default False: D = 0).
        tight: Clarabel tolerances tol_gap_abs/rel, tol_feas = 1e-12 (else ``tol``).
        polish: refine Clarabel's answer on its active set, accepted when the KKT
            conditions certify it.
        tol: Clarabel tolerances (gap, feasibility) when not ``tight``, in (0, 1e-3].
        max_iter: Clarabel iteration cap, integer in [1, 10000].
    """

    horizon: int = 10
    step: float = 0.002
    Q: tuple = PAPER_LQR_Q
    R: tuple = PAPER_LQR_R
    terminal: str = "dare"
    integral: bool = True
    c1: float = PAPER_C1
    integral_band: float = 0.0
    integral_max: float = 2.0
    discretization: str = "euler"
    model_drag: bool = False
    tight: bool = False
    polish: bool = True
    tol: float = 1e-8
    max_iter: int = 200

    def __post_init__(self) -> None:
        cls = "MPCConfig"
        s = object.__setattr__
        for name in ("integral", "model_drag", "tight", "polish"):
            s(self, name, validate.boolean(f"{cls}.{name}", getattr(self, name)))
        s(self, "horizon", validate.integer(f"{cls}.horizon", self.horizon, 1, 200))
        s(self, "step", validate.number(f"{cls}.step", self.step, 0.0, 1.0, lo_open=True, unit="s"))
        validate.choice(f"{cls}.terminal", self.terminal, TERMINALS)
        validate.choice(f"{cls}.discretization", self.discretization, ("euler", "zoh"))
        nq = error.NXI_AUG if self.integral else error.NXI
        what = "(theta, v, p, int)" if self.integral else "(theta, v, p)"
        strict = self.terminal != "none"
        allowed = f"{nq} finite diagonal weights {what} for integral={self.integral}, " + (
            f"> 0 (terminal={self.terminal!r})" if strict else ">= 0"
        )
        s(self, "Q", _floats(f"{cls}.Q", self.Q, nq, positive=strict, allowed=allowed))
        s(
            self,
            "R",
            _floats(
                f"{cls}.R", self.R, 4, positive=True, allowed="4 finite diagonal weights (f, w) > 0"
            ),
        )
        s(self, "c1", validate.number(f"{cls}.c1", self.c1, 0.0, lo_open=True))
        s(
            self,
            "integral_band",
            validate.number(f"{cls}.integral_band", self.integral_band, 0.0, unit="m"),
        )
        s(
            self,
            "integral_max",
            validate.number(
                f"{cls}.integral_max", self.integral_max, 0.0, 1e6, lo_open=True, unit="m"
            ),
        )
        s(self, "tol", validate.number(f"{cls}.tol", self.tol, 0.0, 1e-3, lo_open=True))
        s(self, "max_iter", validate.integer(f"{cls}.max_iter", self.max_iter, 1, 10000))

    @property
    def nx(self) -> int:
        return error.NXI_AUG if self.integral else error.NXI

    def replace(self, **changes: Any) -> MPCConfig:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): the form hashed by codegen."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))


def paper_config() -> MPCConfig:
    """The paper's MPC (Section IV-A): N = 10, h = 0.002 s, 9 states, no terminal cost.

    Q = diag(1e5 I, 5e6 I, 1e9 diag(7, 9, 4)), R = diag(1e3, 10, 10, 10).
    """
    return MPCConfig(
        horizon=10,
        step=0.002,
        Q=(1e5,) * 3 + (5e6,) * 3 + (7e9, 9e9, 4e9),
        R=(1e3, 10.0, 10.0, 10.0),
        terminal="none",
        integral=False,
    )


#: The project's ``mpc`` weights: the LQR's, with a 1000x stronger, faster integral.
DEFAULT_MPC_Q = (10.0,) * 3 + (10.0,) * 3 + (100.0,) * 3 + (100.0,) * 3
DEFAULT_MPC_C1 = 1.0
#: Conditional-integration band of the project's ``mpc`` (m).
DEFAULT_MPC_INTEGRAL_BAND = 0.2


def default_config() -> MPCConfig:
    """The project's ``mpc``: the LQR's weights, an offset-free integral, hover-DARE terminal.

    Q = diag(10 I, 10 I, 100 I, 100 I), R = diag(0.05, 2.5, 2.5, 2.5), c1 = 1,
    N = 10, h = 0.002 s (= the control period).  Chosen by measurement (30 s
    circle, seed 0, ``se23gen.runs.run_named``): with the paper's LQR
    integral (Q_int = 0.1, c1 = 0.01) the integral mode has a time constant of
    about an hour, so the plant's drag (``paper``) and the unknown +5 % mass
    (``realistic``) leave 8 mm and 15 mm of steady-state error; with
    Q_int = 100, c1 = 1 both drop to 2 mm, with no bound violation.
    Unconstrained, on a stationary hover reference, this is the
    infinite-horizon LQR of the same weights.

    Terminal cost ``"dare-hover"``: the DARE solution of the hover-stage model,
    computed once (:func:`hover_terminal_cost`) and baked into the generated C
    as data.  Measured against the per-step DARE of the stage-N model
    (``"dare"``) on the same 30 s circle runs: steady-state position error
    1.9612 vs 1.9612 mm (``paper``) and 1.9977 vs 1.9977 mm (``realistic``),
    identical maxima, no bound violations, and ~0.7 ms less per Python step.
    """
    return MPCConfig(
        Q=DEFAULT_MPC_Q,
        c1=DEFAULT_MPC_C1,
        terminal="dare-hover",
        integral_band=DEFAULT_MPC_INTEGRAL_BAND,
    )


# --------------------------------------------------------------------------------------
# Terminal cost of the hover stage (deterministic: baked into the generated C)
# --------------------------------------------------------------------------------------


def hover_terminal_cost(config: MPCConfig, params: QuadrotorParams) -> np.ndarray:
    """P of the DARE of the hover-stage model (``terminal="dare-hover"``), (nx, nx).

    The model is the controller's own (``config``'s integral state, c1, step,
    discretisation and ``model_drag``) at the stationary hover stage of
    ``params`` (R_r = I, v_r = 0, f_r = m g, w_r = 0; at hover A, B do not
    depend on position or yaw).  Solved by the structured doubling algorithm
    of :func:`se23gen.controllers.lqr.dare` in pure Python arithmetic with
    exactly rounded dot products (``math.fsum``), so the result is the same to
    the last bit on every machine and Python version (numpy's BLAS kernels
    differ per CPU): codegen bakes it into C, and a regeneration must be byte
    identical.  Cached per (model, weights, params); returns a copy.
    """
    if not isinstance(config, MPCConfig):
        raise ConfigError("hover_terminal_cost.config", "an MPCConfig", config)
    if not isinstance(params, QuadrotorParams):
        raise ConfigError("hover_terminal_cost.params", "a QuadrotorParams", params)
    key = (
        config.integral,
        config.c1,
        config.step,
        config.discretization,
        config.model_drag,
        config.Q,
        config.R,
    )
    return _hover_terminal_cost(key, params).copy()


@lru_cache(maxsize=16)
def _hover_terminal_cost(key, params: QuadrotorParams) -> np.ndarray:
    integral, c1, h, method, model_drag, Q, R = key
    As, Bs = stage_models(
        hover_stage(params),
        params,
        model_drag=model_drag,
        integral=integral,
        c1=c1,
        h=h,
        method=method,
    )
    P = _sda_exact(As[0], Bs[0], Q, R)
    if P is None:
        raise Se23genError(
            "hover_terminal_cost: no stabilising DARE solution for the hover-stage model"
        )
    P.setflags(write=False)
    return P


def _sda_exact(A, B, q_diag, r_diag, tol: float = 1e-13, max_iter: int = 100):
    """:func:`~se23gen.controllers.lqr.dare`'s doubling iteration in deterministic
    pure-Python arithmetic (Q, R diagonal); the converged P (checked with numpy:
    Riccati residual, Schur-stable closed loop), or None."""
    fsum = math.fsum
    n, m = A.shape[0], B.shape[1]
    Bm = [[float(x) for x in row] for row in B]
    rinv = [1.0 / float(r) for r in r_diag]

    def mm(X, Y):  # X (a, b) @ Y (b, c), exactly rounded dot products
        Yt = list(zip(*Y))
        return [[fsum(x * y for x, y in zip(row, col)) for col in Yt] for row in X]

    def tr(X):
        return [list(r) for r in zip(*X)]

    def add_sym(X, Y):  # (X + Y + (X + Y)') / 2
        S = [[a + b for a, b in zip(rx, ry)] for rx, ry in zip(X, Y)]
        return [[0.5 * (S[i][j] + S[j][i]) for j in range(n)] for i in range(n)]

    def solve(W, RHS):  # W X = RHS by Gaussian elimination with partial pivoting
        k = len(RHS[0])
        M = [W[i][:] + RHS[i][:] for i in range(n)]
        for c in range(n):
            piv = max(range(c, n), key=lambda i: abs(M[i][c]))
            if M[piv][c] == 0.0:
                return None
            M[c], M[piv] = M[piv], M[c]
            rowc = M[c]
            for i in range(c + 1, n):
                f = M[i][c] / rowc[c]
                if f != 0.0:
                    rowi = M[i]
                    for j in range(c, n + k):
                        rowi[j] -= f * rowc[j]
        X = [[0.0] * k for _ in range(n)]
        for i in range(n - 1, -1, -1):
            for j in range(k):
                s = fsum([M[i][n + j]] + [-M[i][l] * X[l][j] for l in range(i + 1, n)])
                X[i][j] = s / M[i][i]
        return X

    G0 = [
        [fsum(Bm[i][c] * rinv[c] * Bm[j][c] for c in range(m)) for j in range(n)] for i in range(n)
    ]
    G = add_sym(G0, [[0.0] * n for _ in range(n)])
    H = [[float(q_diag[i]) if i == j else 0.0 for j in range(n)] for i in range(n)]
    Ak = [[float(x) for x in row] for row in A]
    converged = False
    for _ in range(max_iter):
        GH = mm(G, H)
        W = [[(1.0 if i == j else 0.0) + GH[i][j] for j in range(n)] for i in range(n)]
        X = solve(W, [Ak[i] + G[i] for i in range(n)])
        if X is None:
            return None
        WA = [row[:n] for row in X]
        WG = [row[n:] for row in X]
        AkT = tr(Ak)
        H_new = add_sym(H, mm(mm(AkT, H), WA))
        G = add_sym(G, mm(mm(Ak, WG), AkT))
        Ak = mm(Ak, WA)
        if not all(math.isfinite(x) for row in H_new for x in row):
            return None
        delta = math.sqrt(fsum((a - b) ** 2 for r1, r2 in zip(H_new, H) for a, b in zip(r1, r2)))
        norm = math.sqrt(fsum(a * a for row in H_new for a in row))
        H = H_new
        if delta <= tol * norm:
            converged = True
            break
    if not converged:
        return None
    P = np.array(H, dtype=float)
    Qm = np.diag(np.asarray(q_diag, float))
    Rm = np.diag(np.asarray(r_diag, float))
    PB = P @ B
    K = np.linalg.solve(Rm + B.T @ PB, PB.T @ A)
    resid = A.T @ P @ A - A.T @ PB @ K + Qm - P
    rho = np.max(np.abs(np.linalg.eigvals(A - B @ K)))
    if np.linalg.norm(resid) <= 1e-8 * max(1.0, np.linalg.norm(P)) and rho < 1.0:
        return P
    return None


# --------------------------------------------------------------------------------------
# Condensing and bounds
# --------------------------------------------------------------------------------------


def condense(As, Bs, Q, R, P_terminal, xi0):
    """(H, g, Abar, Bbar) of the condensed MPC QP (eq:mpc-matrix-rep).

    ``As`` (N, n, n), ``Bs`` (N, n, m) are A_0..A_{N-1}, B_0..B_{N-1}; Q (n values
    or (n, n)), R (m values or (m, m)); ``P_terminal`` replaces Q at k = N (None:
    Q); ``xi0`` (n,).  Row block k - 1 of Abar and Bbar predicts xi_k, k = 1..N::

        Abar_k = Phi(k, 0),   Bbar_{k, j} = Phi(k, j + 1) B_j  (j < k),  0 otherwise

    built by the recursion Abar_k = A_{k-1} Abar_{k-1}, Bbar_{k, j} = A_{k-1}
    Bbar_{k-1, j} (j < k - 1), Bbar_{k, k-1} = B_{k-1} (O(N^2) blocks), and
    H = 2 (Bbar' Qbar Bbar + Rbar), g = 2 Bbar' Qbar Abar xi0.
    """
    As = np.asarray(As, dtype=float)
    Bs = np.asarray(Bs, dtype=float)
    if As.ndim == 2:
        As = As[None]
    if Bs.ndim == 2:
        Bs = Bs[None]
    N, n, _ = As.shape
    m = Bs.shape[2]
    if As.shape != (N, n, n) or Bs.shape != (N, n, m):
        raise ConfigError("condense.As/Bs", "As (N, n, n) and Bs (N, n, m)", (As.shape, Bs.shape))
    Qm = _weight("condense.Q", Q, n)
    Rm = _weight("condense.R", R, m)
    Pm = Qm if P_terminal is None else _weight("condense.P_terminal", P_terminal, n)
    x0 = np.asarray(xi0, dtype=float).reshape(n)
    return _condense(As, Bs, Qm, Rm, Pm, x0)


def _condense(As, Bs, Qm, Rm, Pm, x0):
    """:func:`condense` on validated arrays (the controller's per-step path)."""
    N, n, _ = As.shape
    m = Bs.shape[2]
    Abar = np.empty((N * n, n))
    Bbar = np.zeros((N * n, N * m))
    Phi = np.eye(n)
    for k in range(1, N + 1):
        row = slice((k - 1) * n, k * n)
        A = As[k - 1]
        Phi = A @ Phi
        Abar[row] = Phi
        if k > 1:
            prev = slice((k - 2) * n, (k - 1) * n)
            Bbar[row, : (k - 1) * m] = A @ Bbar[prev, : (k - 1) * m]
        Bbar[row, (k - 1) * m : k * m] = Bs[k - 1]

    QBbar = np.empty_like(Bbar)
    QAbar = np.empty_like(Abar)
    for k in range(1, N + 1):
        row = slice((k - 1) * n, k * n)
        W = Pm if k == N else Qm
        QBbar[row] = W @ Bbar[row]
        QAbar[row] = W @ Abar[row]
    H = 2.0 * (Bbar.T @ QBbar + np.kron(np.eye(N), Rm))
    H = 0.5 * (H + H.T)
    g = 2.0 * (Bbar.T @ (QAbar @ x0))
    return H, g, Abar, Bbar


def qp_bounds(window, dR, params: QuadrotorParams, horizon: int | None = None):
    """(lb, ub) (4 N,) on U = (du_0, ..., du_{N-1}) from the vehicle limits.

    ``window`` holds the stages k = 0..N (the controller's N + 1; ``horizon``
    overrides N, default ``len(window) - 1``, at least 1).  With f = f_r - du_f
    and w = dR w_r - du_w::

        du_f,k in [f_r,k - thrust_max, f_r,k - thrust_min]
        du_w,k in [c_k - rate_max, c_k + rate_max],  c_0 = dR w_r,0, c_k = w_r,k (k >= 1)

    Stage 0 is exact (the applied u then respects the limits); later stages take
    dR ~ I, as on the nominal trajectory.
    """
    W = np.asarray(window, dtype=float).reshape(-1, STAGE_SIZE)
    N = max(1, W.shape[0] - 1) if horizon is None else int(horizon)
    if N < 1 or W.shape[0] < N:
        raise ConfigError("qp_bounds.window", f"at least {N} stages", W.shape)
    dR = np.asarray(dR, dtype=float).reshape(3, 3)
    rm = np.asarray(params.rate_max, dtype=float)
    f_r = W[:N, 15]
    c = W[:N, 16:19].copy()
    c[0] = dR @ W[0, 16:19]
    lb = np.empty((N, 4))
    ub = np.empty((N, 4))
    lb[:, 0] = f_r - params.thrust_max
    ub[:, 0] = f_r - params.thrust_min
    lb[:, 1:4] = c - rm
    ub[:, 1:4] = c + rm
    return lb.reshape(-1), ub.reshape(-1)


# --------------------------------------------------------------------------------------
# Box-constrained QP
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoxQPResult:
    """Result of :func:`solve_box_qp`.

    ``U`` is finite when ``usable``; ``status`` is Clarabel's status name (or
    "Exception"); ``kkt_certified`` says the polished solution satisfies the KKT
    conditions (then it is the exact minimiser up to round-off).
    """

    U: np.ndarray
    usable: bool
    status: str
    iterations: int
    kkt_certified: bool
    polish_iterations: int
    solve_time_s: float


_CLARABEL_OK = {"Solved", "AlmostSolved"}
_CLARABEL_ITER = {"MaxIterations", "MaxTime"}


def _clarabel_settings(tight: bool, tol: float, max_iter: int):
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.max_iter = int(max_iter)
    t = 1e-12 if tight else float(tol)
    st.tol_gap_abs = t
    st.tol_gap_rel = t
    st.tol_feas = t
    if tight:
        st.tol_ktratio = 1e-10
    return st


@lru_cache(maxsize=32)
def _box_structure(n: int):
    """Cached Clarabel data of an n-variable box QP: A = [I; -I] and the CSC pattern
    of a dense upper triangle (column j holds rows 0..j)."""
    I = sp.identity(n, format="csc")
    A = sp.vstack([I, -I], format="csc")
    ci = np.concatenate([np.full(j + 1, j) for j in range(n)]).astype(np.int64)
    ri = np.concatenate([np.arange(j + 1) for j in range(n)]).astype(np.int64)
    indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))]).astype(np.int64)
    return A, ri, indptr, (ri, ci)


def _clarabel_solve(P, q, A, b, cones, settings):
    """One Clarabel solve (a seam for tests: they replace it to inject failures)."""
    return clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()


def kkt_residuals(H, g, lb, ub, U) -> dict:
    """KKT residuals of min 1/2 U'HU + g'U, lb <= U <= ub at U (all >= 0; 0 at the optimum).

    ``projected_gradient``: |U - clip(U - grad, lb, ub)|_inf; ``bound_violation``;
    ``complementarity``: max over i of |grad_i| min(U_i - lb_i, ub_i - U_i)
    restricted to the sign-correct side; ``wrong_sign``: the largest multiplier
    of the wrong sign at a bound.
    """
    H = np.asarray(H, float)
    g = np.asarray(g, float)
    U = np.asarray(U, float)
    grad = H @ U + g
    pg = np.max(np.abs(U - np.clip(U - grad, lb, ub)))
    viol = float(np.max(np.maximum(lb - U, 0.0) + np.maximum(U - ub, 0.0)))
    lam_lo = np.maximum(grad, 0.0)  # multiplier of U >= lb
    lam_up = np.maximum(-grad, 0.0)  # multiplier of U <= ub
    comp = float(np.max(np.maximum(lam_lo * (U - lb), lam_up * (ub - U))))
    return {"projected_gradient": float(pg), "bound_violation": viol, "complementarity": comp}


def _polish(H, g, lb, ub, act_lo, act_up, max_iter: int = 50):
    """Primal-dual active-set iteration from a guessed active set; (U, ok, iterations).

    Each pass fixes the active bounds, solves the reduced system
    H_FF U_F = -(g_F + H_FA U_A) and recomputes lam = H U + g; the sets are
    updated by the rule A_lo = {lam + (lb - U) > 0}, A_up = {lam + (ub - U) < 0}
    until they repeat.  ``ok`` only if the result passes the KKT check: bounds
    respected, gradient zero on the free set, lam >= 0 at lower and <= 0 at
    upper bounds (to round-off).
    """
    fixed_eq = lb >= ub
    act_lo = act_lo | fixed_eq
    act_up = act_up & ~act_lo
    scale_g = max(1.0, float(np.max(np.abs(g))), float(np.max(np.abs(H))))
    for it in range(1, max_iter + 1):
        free = ~(act_lo | act_up)
        U = np.where(act_lo, lb, np.where(act_up, ub, 0.0))
        if np.any(free):
            fi = np.flatnonzero(free)
            rhs = -g[fi]
            if np.any(~free):
                fx = np.flatnonzero(~free)
                rhs = rhs - H[np.ix_(fi, fx)] @ U[fx]
            try:
                U[fi] = np.linalg.solve(H[np.ix_(fi, fi)], rhs)
            except np.linalg.LinAlgError:
                return U, False, it
        lam = H @ U + g
        new_lo = ((lam + (lb - U)) > 0) | fixed_eq
        new_up = ((lam + (ub - U)) < 0) & ~new_lo
        if np.array_equal(new_lo, act_lo) and np.array_equal(new_up, act_up):
            break
        act_lo, act_up = new_lo, new_up
    else:
        return U, False, max_iter
    span = np.maximum(ub - lb, 1e-300)
    free = ~(act_lo | act_up)
    eps_g = 1e-9 * scale_g * max(1.0, float(np.max(np.abs(U))))
    ok = (
        np.all(np.isfinite(U))
        and np.all(U >= lb - 1e-12 * span)
        and np.all(U <= ub + 1e-12 * span)
        and np.all(np.abs(lam[free]) <= eps_g)
        and np.all(lam[act_lo & ~fixed_eq] >= -eps_g)
        and np.all(lam[act_up] <= eps_g)
    )
    return np.clip(U, lb, ub), bool(ok), it


def solve_box_qp(
    H,
    g,
    lb,
    ub,
    *,
    tight: bool = False,
    polish: bool = True,
    tol: float = 1e-8,
    max_iter: int = 200,
) -> BoxQPResult:
    """min 1/2 U'HU + g'U s.t. lb <= U <= ub by Clarabel (+ optional active-set polish).

    The objective is scaled by 1 / max(diag H) (same minimiser) before Clarabel
    sees it; the box is the cone constraint [I; -I] U + s = [ub; -lb], s >= 0.
    ``tight``: tol_gap_abs = tol_gap_rel = tol_feas = 1e-12.  With ``polish``,
    the active set read from Clarabel's primal and dual solution (bound i active
    when its multiplier exceeds its slack) seeds :func:`_polish`; its answer
    replaces Clarabel's when the KKT conditions certify it.
    """
    t0 = time.perf_counter()
    H = np.asarray(H, dtype=float)
    g = np.asarray(g, dtype=float).reshape(-1)
    lb = np.asarray(lb, dtype=float).reshape(-1)
    ub = np.asarray(ub, dtype=float).reshape(-1)
    n = g.size
    s = float(np.max(np.abs(np.diag(H)))) if n else 1.0
    s = s if (math.isfinite(s) and s > 0) else 1.0
    Hs = H / s
    gs = g / s
    status, iters = "Exception", 0
    U = np.full(n, np.nan)
    z = None
    try:
        A, indices, indptr, (ri, ci) = _box_structure(n)
        P = sp.csc_matrix((Hs[ri, ci], indices, indptr), shape=(n, n))
        b = np.concatenate([ub, -lb])
        sol = _clarabel_solve(
            P,
            gs,
            A,
            b,
            [clarabel.NonnegativeConeT(2 * n)],
            _clarabel_settings(tight, tol, max_iter),
        )
        status = str(sol.status).split(".")[-1]
        iters = int(sol.iterations)
        U = np.asarray(sol.x, dtype=float)
        z = np.asarray(sol.z, dtype=float)
    except Exception:  # noqa: BLE001 - any solver failure becomes a status
        status = "Exception"
    clarabel_ok = status in _CLARABEL_OK | _CLARABEL_ITER and np.all(np.isfinite(U))
    certified = False
    pol_it = 0
    if polish:
        if clarabel_ok and z is not None and z.size == 2 * n and np.all(np.isfinite(z)):
            z_up, z_lo = z[:n], z[n:]
            act_lo = z_lo > (U - lb)
            act_up = (z_up > (ub - U)) & ~act_lo
        else:
            try:
                U0 = np.clip(np.linalg.solve(Hs, -gs), lb, ub)
            except np.linalg.LinAlgError:
                U0 = np.clip(np.zeros(n), lb, ub)
            act_lo = U0 <= lb
            act_up = (U0 >= ub) & ~act_lo
        Up, certified, pol_it = _polish(Hs, gs, lb, ub, act_lo, act_up)
        if certified:
            U = Up
    usable = certified or bool(clarabel_ok)
    if usable and not certified:
        U = np.clip(U, lb, ub)
    return BoxQPResult(
        U=U if usable else np.full(n, np.nan),
        usable=bool(usable),
        status=status,
        iterations=iters,
        kkt_certified=bool(certified),
        polish_iterations=pol_it,
        solve_time_s=time.perf_counter() - t0,
    )


def sparse_qp(
    As, Bs, Q, R, P, xi0, lb, ub, *, tol: float = 1e-12, refine: bool = True
) -> np.ndarray:
    """U of the same MPC problem in the sparse (non-condensed) form, by Clarabel.

    Variables z = (xi_1, ..., xi_N, du_0, ..., du_{N-1}); cost
    sum_k xi_k' Q_k xi_k + du_k' R du_k (Q_N = P, or Q when P is None); equality
    constraints xi_{k+1} - A_k xi_k - B_k du_k = 0 with xi_0 given; the box on du.
    The independent check of :func:`condense`.  With ``refine`` the active
    input bounds read from Clarabel's duals are fixed and the equality-constrained
    KKT system of this sparse form is solved directly; the refined point is
    returned when its bound multipliers have the right signs.
    """
    As = np.asarray(As, dtype=float)
    Bs = np.asarray(Bs, dtype=float)
    N, n, _ = As.shape
    m = Bs.shape[2]
    Qm = _weight("sparse_qp.Q", Q, n)
    Rm = _weight("sparse_qp.R", R, m)
    Pm = Qm if P is None else _weight("sparse_qp.P", P, n)
    x0 = np.asarray(xi0, dtype=float).reshape(n)
    lb = np.asarray(lb, dtype=float).reshape(-1)
    ub = np.asarray(ub, dtype=float).reshape(-1)
    nX, nU = N * n, N * m
    blocks = [Qm] * (N - 1) + [Pm] + [Rm] * N
    Hfull = 2.0 * sp.block_diag(blocks, format="csc")
    scale = float(np.max(np.abs(Hfull.diagonal())))
    Pobj = sp.triu(Hfull / scale, format="csc")
    q = np.zeros(nX + nU)
    # equality rows: xi_{k+1} - A_k xi_k - B_k du_k = (A_0 xi_0 for k = 0, else 0)
    Aeq = sp.lil_matrix((nX, nX + nU))
    beq = np.zeros(nX)
    for k in range(N):
        r = slice(k * n, (k + 1) * n)
        Aeq[r, k * n : (k + 1) * n] = np.eye(n)
        if k > 0:
            Aeq[r, (k - 1) * n : k * n] = -As[k]
        else:
            beq[r] = As[0] @ x0
        Aeq[r, nX + k * m : nX + (k + 1) * m] = -Bs[k]
    Sel = sp.hstack([sp.csc_matrix((nU, nX)), sp.identity(nU, format="csc")], format="csc")
    A = sp.vstack([Aeq.tocsc(), Sel, -Sel], format="csc")
    b = np.concatenate([beq, ub, -lb])
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = tol
    st.tol_gap_rel = tol
    st.tol_feas = tol
    st.tol_ktratio = min(1e-6, 100 * tol)
    st.max_iter = 500
    sol = clarabel.DefaultSolver(
        Pobj, q, A, b, [clarabel.ZeroConeT(nX), clarabel.NonnegativeConeT(2 * nU)], st
    ).solve()
    status = str(sol.status).split(".")[-1]
    if status not in _CLARABEL_OK:
        raise Se23genError(f"sparse_qp: Clarabel status {status}")
    zsol = np.asarray(sol.x, dtype=float)
    if refine:
        dual = np.asarray(sol.z, dtype=float)
        Uc = zsol[nX:]
        act_up = dual[nX : nX + nU] > (ub - Uc)
        act_lo = (dual[nX + nU :] > (Uc - lb)) & ~act_up
        zr = _sparse_refine(Pobj, Aeq.tocsc(), beq, nX, nU, lb, ub, act_lo, act_up)
        if zr is not None:
            zsol = zr
    return zsol[nX:]


def _sparse_refine(Pobj, Aeq, beq, nX, nU, lb, ub, act_lo, act_up):
    """Equality-constrained KKT solve of the sparse form with the active input bounds
    fixed; the refined z if its bound multipliers have the right signs, else None."""
    Hs = Pobj.toarray()
    Hs = Hs + np.triu(Hs, 1).T
    nz = nX + nU
    act = np.flatnonzero(act_lo | act_up)
    C = np.zeros((act.size, nz))
    C[np.arange(act.size), nX + act] = 1.0
    d = np.where(act_lo, lb, ub)[act]
    E = np.vstack([Aeq.toarray(), C])
    K = np.block([[Hs, E.T], [E, np.zeros((E.shape[0], E.shape[0]))]])
    rhs = np.concatenate([np.zeros(nz), beq, d])
    try:
        sol = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:
        return None
    z = sol[:nz]
    nu_b = sol[nz + beq.size :]
    U = z[nX:]
    span = ub - lb
    scale = max(1.0, float(np.max(np.abs(sol))))
    lo_act = act_lo[act]
    ok = (
        np.all(np.isfinite(sol))
        and np.all(U >= lb - 1e-12 * span)
        and np.all(U <= ub + 1e-12 * span)
        and np.all(nu_b[lo_act] <= 1e-9 * scale)
        and np.all(nu_b[~lo_act] >= -1e-9 * scale)
    )
    return z if ok else None


# --------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------


def _status_of(res: BoxQPResult) -> Status:
    if res.kkt_certified or res.status in _CLARABEL_OK:
        return Status.OK
    if res.status in _CLARABEL_ITER:
        return Status.MAX_ITER
    if "Infeasible" in res.status:
        return Status.INFEASIBLE
    return Status.SOLVER_FAILED


class SE23MPC:
    """The SE_2(3) error MPC behind the one controller interface.

    ``n_stages = N + 1`` stages at spacing ``window_step = h``: stages 0..N-1
    give A_k, B_k (and the bounds), stage N the terminal DARE model when
    ``terminal="dare"`` (with ``"dare-hover"`` the terminal cost is the
    constant :func:`hover_terminal_cost`, computed at construction).  The
    integral state (when ``config.integral``) accumulates with the control
    period ``dt`` as in the LQR: ``xi_int += dt (c1 xi_p + xi_v)`` after each
    step unless ``freeze_integral``.

    Status: OK when Clarabel solved (or the polished solution is KKT-certified);
    MAX_ITER when Clarabel hit its cap (u from its last iterate, clipped to the
    box); otherwise SOLVER_FAILED (or INFEASIBLE) with a safe fallback u: the
    previous solution shifted by the elapsed time, else du = 0 (u = (f_r, dR
    w_r)).  A non-finite, malformed or implausible state/window
    (:class:`~se23gen.controllers.base.InputLimits`: |v|, |p|, f_r within the
    thrust limits, R_r a rotation, the window's thrust flyable by the
    controller's mass) gives INVALID_INPUT and u = (f_r, w_r) clamped (or
    hover), and changes nothing in the controller.  u is always finite and
    within the limits.

    Integral and recovery: the integral advances only after an OK / MAX_ITER
    step and is clamped to ``|xi_int_i| <= config.integral_max``; after
    :data:`~se23gen.controllers.base.RESET_AFTER_FAILS` failed steps in a row
    (SOLVER_FAILED / INFEASIBLE) the controller resets itself (integral 0, no
    previous solution; ``auto_resets`` counts it), so it recovers by itself
    once the inputs are sane again.
    ``StepInfo.solve_time_s`` is the whole step (model, condensing, QP).

    Attributes after a step: ``saturated`` (a bound on du_0 is active, i.e.
    the applied input sits at a vehicle limit), ``last_qp`` (H, g, lb, ub, xi0,
    dR of the QP) and ``last_result`` (:class:`BoxQPResult`).
    """

    def __init__(
        self,
        config: MPCConfig | None = None,
        params: QuadrotorParams | None = None,
        dt: float = 0.002,
        *,
        name: str = "mpc",
        limits: InputLimits | None = None,
    ) -> None:
        self.config = default_config() if config is None else config
        if not isinstance(self.config, MPCConfig):
            raise ConfigError("SE23MPC.config", "an MPCConfig", config)
        self.params = QuadrotorParams() if params is None else params
        if not isinstance(self.params, QuadrotorParams):
            raise ConfigError("SE23MPC.params", "a QuadrotorParams", params)
        self.dt = validate.number("SE23MPC.dt", dt, 0.0, lo_open=True, unit="s")
        self.limits = InputLimits() if limits is None else limits
        if not isinstance(self.limits, InputLimits):
            raise ConfigError("SE23MPC.limits", "an InputLimits", limits)
        self.name = name
        c = self.config
        self.N = c.horizon
        self.n_stages = c.horizon + 1
        self.window_step = c.step
        self.nx = c.nx
        self.Q = np.diag(c.Q)
        self.R = np.diag(c.R)
        self.freeze_integral = False
        self.last_qp: dict | None = None
        self.last_result: BoxQPResult | None = None
        self._terminal_key = None
        self._terminal_P = None
        if self.config.terminal == "dare-hover":
            self._terminal_P = hover_terminal_cost(self.config, self.params)
        self.reset()

    def reset(self) -> None:
        self.xi_int = np.zeros(3)
        self.saturated = False
        self._prev_U = None
        self._prev_t = None
        self.failures = 0  # consecutive SOLVER_FAILED / INFEASIBLE steps
        self.auto_resets = 0  # times the failure rule reset the controller

    # -- pieces, public for tests and the C comparison --------------------------------

    def models(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A_k, B_k) of stages 0..N-1 of a window (and stage N's appended when terminal)."""
        c = self.config
        n = self.n_stages if c.terminal == "dare" else self.N
        return stage_models(
            window[:n],
            self.params,
            model_drag=c.model_drag,
            integral=c.integral,
            c1=c.c1,
            h=c.step,
            method=c.discretization,
        )

    def terminal_cost(self, A_N=None, B_N=None) -> np.ndarray | None:
        """Q_N: the DARE P of the stage-N model (cached on the model) for "dare",
        the constant hover P for "dare-hover" (A_N, B_N unused), None for "none"."""
        if self.config.terminal == "dare-hover":
            return self._terminal_P
        if self.config.terminal != "dare":
            return None
        key = (A_N.tobytes(), B_N.tobytes())
        if key != self._terminal_key:
            P = _sda(A_N, B_N, self.Q, self.R)
            if P is None:
                raise Se23genError("SE23MPC: no stabilising DARE solution for the stage-N model")
            self._terminal_P = P
            self._terminal_key = key
        return self._terminal_P

    def _fallback(self, t, stage, dR) -> np.ndarray:
        du = np.zeros(4)
        if self._prev_U is not None and self._prev_t is not None:
            j = int(round((t - self._prev_t) / self.window_step))
            if 0 <= j < self.N:
                du = self._prev_U[4 * j : 4 * j + 4]
        u = error.input_from_error(du, stage[15], stage[16:19], dR)
        if not np.all(np.isfinite(u)):
            u = np.concatenate([[stage[15]], stage[16:19]])
        return saturate(u, self.params)

    def _integrating(self, xi: np.ndarray) -> bool:
        """Conditional integration: inside the band (squared, as the C compares it)."""
        band = self.config.integral_band
        xp = xi[6:9]
        return band == 0.0 or float(xp[0] * xp[0] + xp[1] * xp[1] + xp[2] * xp[2]) <= band * band

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        t_start = time.perf_counter()
        checked = check_step(
            t, state, window, self.n_stages, self.params, self.limits, self.window_step
        )
        if checked is None:
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        t, x, W = checked
        stage = W[0]
        xi, dR = error_and_rotation(x, stage)
        try:
            As, Bs = self.models(W)
            if self.config.terminal == "dare":
                P = self.terminal_cost(As[self.N], Bs[self.N])
            else:
                P = self._terminal_P  # None for "none"
            x0 = np.concatenate([xi, self.xi_int]) if self.config.integral else xi
            H, g, _, _ = _condense(
                As[: self.N], Bs[: self.N], self.Q, self.R, self.Q if P is None else P, x0
            )
            lb, ub = qp_bounds(W, dR, self.params, horizon=self.N)
        except (Se23genError, np.linalg.LinAlgError, ValueError):
            u = self._fallback(t, stage, dR)
            self._failed()
            return u, StepInfo(Status.SOLVER_FAILED, time.perf_counter() - t_start, 0)
        self.last_qp = {"H": H, "g": g, "lb": lb, "ub": ub, "xi0": x0, "dR": dR}
        c = self.config
        res = solve_box_qp(
            H, g, lb, ub, tight=c.tight, polish=c.polish, tol=c.tol, max_iter=c.max_iter
        )
        self.last_result = res
        status = (
            _status_of(res)
            if res.usable
            else (Status.INFEASIBLE if "Infeasible" in res.status else Status.SOLVER_FAILED)
        )
        if res.usable:
            u_raw = error.input_from_error(res.U[:4], stage[15], stage[16:19], dR)
            u = saturate(u_raw, self.params)
            self.saturated = bool(
                np.any(res.U[:4] <= lb[:4] + 1e-9 * (ub[:4] - lb[:4]))
                or np.any(res.U[:4] >= ub[:4] - 1e-9 * (ub[:4] - lb[:4]))
            )
            self._prev_U = res.U
            self._prev_t = t
        else:
            u = self._fallback(t, stage, dR)
        if status in (Status.OK, Status.MAX_ITER):
            self.failures = 0
            if c.integral and not self.freeze_integral and self._integrating(xi):
                lim = c.integral_max
                self.xi_int = np.clip(self.xi_int + self.dt * (c.c1 * xi[6:9] + xi[3:6]), -lim, lim)
        else:
            self._failed()  # a failed step never advances the integral
        return u, StepInfo(status, time.perf_counter() - t_start, res.iterations)

    def _failed(self) -> None:
        """Count a failed step; after RESET_AFTER_FAILS in a row, reset (the C's rule)."""
        self.failures += 1
        if self.failures >= RESET_AFTER_FAILS:
            n = self.auto_resets + 1
            frozen = self.freeze_integral
            self.reset()
            self.freeze_integral = frozen
            self.auto_resets = n
