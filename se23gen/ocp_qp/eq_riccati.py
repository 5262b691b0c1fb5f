"""The Riccati recursion with rows held as equalities, stage by stage (O(N)).

The building block that is to replace the Schur complement of
:mod:`se23gen.ocp_qp.solver` for the rows of the working set held as
equalities (the set E): there, every change of the factors re-sweeps the m
rows and rebuilds S_EE, O(m N + m^2 N) per iteration, so rows that bind over
most of the horizon (m ~ N) cost O(N^3).  Here they are eliminated inside the
recursion, in the manner of a *constraint-to-go*: at stage k the rows of the
stage (C_k x + D_k u = e_k) and the rows handed down from stage k + 1
(H_{k+1} x_{k+1} = h_{k+1}, with x_{k+1} = A x + B u + b) are stacked into

    Gamma x + Delta u = gamma,

``Delta`` is factored by Householder QR with column pivoting (Delta' Pi = Q
[R11 R12; 0 0], rank rho): the rho rows it selects fix the input's component
in range(Q_1) (u = Q_1 R11'^-1 (gamma_sel - Gamma_sel x) + Q_2 w), the other
rows, less their combination of the selected ones, are constraints on x_k
alone: the constraint-to-go H_k = Gamma_dep - T Gamma_sel, T = R12' R11^-1'
... handed to stage k - 1.  The cost is minimised over w (the reduced Hessian
Q_2' Quu Q_2 by Cholesky), which gives u = K x + k and the value function
V_k = 1/2 x' P_k x + p_k' x.  At stage 0, x_0 is given: a row left over there
depends on the others (the rows of E are independent exactly when none is).

Multipliers (the dual active-set method needs one per row of E): the costate
is lambda_k = P_k x_k + p_k + H_k' mu_k (mu_k the multipliers of the rows
handed down to stage k), and the stationarity in u_k, Quu u + Qux x + qu +
Delta' mu~ = 0, fixes the selected rows' multipliers from the handed-down
ones: R11 mu_sel = -(Q_1' g_u + R12 mu_dep).  So a forward sweep from stage 0
(where nothing is handed down) recovers them all: the stage's own rows' nu_k
and mu_{k+1} for the next stage.  Each stage costs a few nu x nx products and
a QR of a nu x m_k matrix (m_k <= nu rows can be absorbed per stage).

Status: the reference of the recursion, tested against the dense KKT system
(tests/test_ocp_eq_riccati.py); :mod:`se23gen.ocp_qp.eliminating` runs the same
recursion inside the active-set method, with box rows, penalised soft rows,
scaled pivoting and iterative refinement added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from se23gen.ocp_qp.problem import EPS

#: a pivot column of Delta' below RANK_FACTOR eps times the largest column norm
#: of the stage is taken as zero (the row depends on the rows selected before it)
RANK_FACTOR = 1024.0


class DependentRows(Exception):
    """Rows of E that stage 0 cannot absorb: they depend on each other."""


def pivoted_qr(M: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Householder QR with column pivoting: M[:, perm] = Q R; returns (Q, R, perm, rank).

    The rank is the number of pivots taken before the largest remaining column
    norm falls to ``tol`` (the columns after it are combinations of the first)."""
    n, m = M.shape
    R = np.array(M, dtype=float)
    Q = np.eye(n)
    perm = np.arange(m)
    rank = 0
    for j in range(min(n, m)):
        norms = np.sum(R[j:, j:] ** 2, axis=0)
        c = j + int(np.argmax(norms))
        if not np.sqrt(norms[c - j]) > tol:
            break
        if c != j:
            R[:, [j, c]] = R[:, [c, j]]
            perm[[j, c]] = perm[[c, j]]
        x = R[j:, j]
        alpha = -np.copysign(np.linalg.norm(x), x[0])
        v = x.copy()
        v[0] -= alpha
        vv = float(v @ v)
        if vv > 0.0:
            R[j:, j:] -= np.outer(v, (2.0 / vv) * (v @ R[j:, j:]))
            Q[:, j:] -= np.outer(Q[:, j:] @ v, (2.0 / vv) * v)
        R[j + 1 :, j] = 0.0
        rank += 1
    return Q, R, perm, rank


@dataclass
class EqStage:
    """What stage k keeps from the factorisation (depends on E only, not on the data's
    linear terms): the stacked rows' split and the feedback."""

    m_own: int  # rows of the stage itself (the first m_own of the stack)
    Q: np.ndarray  # (nu, nu) orthogonal factor of Delta'
    R11: np.ndarray  # (rho, rho) upper triangular
    R12: np.ndarray  # (rho, m - rho)
    perm: np.ndarray  # (m,) Delta's rows in pivot order
    rho: int
    Gamma: np.ndarray  # (m, nx) the stacked rows' x part
    Lz: np.ndarray  # (nu - rho, nu - rho) Cholesky factor of Q_2' Quu Q_2
    Quu: np.ndarray
    Qux: np.ndarray
    K: np.ndarray  # (nu, nx) u = K x + k
    H: np.ndarray  # (m - rho, nx) the rows handed down to stage k - 1
    T: np.ndarray  # (m - rho, rho) H = Gamma_dep - T Gamma_sel


@dataclass
class EqSolution:
    x: np.ndarray  # (N + 1, nx)
    u: np.ndarray  # (N, nu)
    nu: list  # per stage k = 0..N: (m_k,) multipliers of the stage's rows
    lam: np.ndarray  # (N + 1, nx) costates


def _solve_lower(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.solve(L, b) if L.size else np.zeros((0,) + np.shape(b)[1:])


def factor(A, B, Q, S, R, P, C, D) -> list[EqStage]:
    """The stage factors for rows C[k] x_k + D[k] u_k = e_k (k < N) and C[N] x_N = e_N.

    A (N, nx, nx), B (N, nx, nu), Q (N, nx, nx), S (N, nu, nx), R (N, nu, nu),
    P (nx, nx); C, D lists of (m_k, nx), (m_k, nu) arrays (C has N + 1 entries,
    D has N).  DependentRows when stage 0 is left with rows it cannot absorb."""
    N, nx, nu = B.shape
    Pn = P
    H = np.asarray(C[N], dtype=float).reshape(-1, nx)
    stages: list[EqStage] = [None] * N  # type: ignore[list-item]
    for k in range(N - 1, -1, -1):
        Ak, Bk = A[k], B[k]
        PB = Pn @ Bk
        Quu = R[k] + Bk.T @ PB
        Qux = S[k] + PB.T @ Ak
        Qxx = Q[k] + Ak.T @ Pn @ Ak
        Ck = np.asarray(C[k], dtype=float).reshape(-1, nx)
        Dk = np.asarray(D[k], dtype=float).reshape(-1, nu)
        Gamma = np.vstack([Ck, H @ Ak])
        Delta = np.vstack([Dk, H @ Bk])
        m = Gamma.shape[0]
        scale = float(np.max(np.linalg.norm(Delta, axis=1))) if m else 0.0
        Qf, Rf, perm, rho = pivoted_qr(Delta.T, RANK_FACTOR * EPS * scale)
        R11 = Rf[:rho, :rho]
        R12 = Rf[:rho, rho:]
        sel, dep = perm[:rho], perm[rho:]
        # u = Y R11'^-1 (gamma_sel - Gamma_sel x) + Z w
        Y, Z = Qf[:, :rho], Qf[:, rho:]
        Kp = -Y @ _solve_lower(R11.T, Gamma[sel])
        Quu_z = Z.T @ Quu @ Z
        Lz = np.linalg.cholesky(Quu_z) if Z.shape[1] else np.zeros((0, 0))
        proj = Z @ np.linalg.solve(Quu_z, Z.T) if Z.shape[1] else np.zeros((nu, nu))
        K = Kp - proj @ (Quu @ Kp + Qux)
        T = np.linalg.solve(R11, R12).T if rho else np.zeros((dep.size, 0))
        Hk = Gamma[dep] - T @ Gamma[sel]
        stages[k] = EqStage(Ck.shape[0], Qf, R11, R12, perm, rho, Gamma, Lz, Quu, Qux, K, Hk, T)
        Pk = Qxx + Qux.T @ K + K.T @ Qux + K.T @ Quu @ K
        Pn = 0.5 * (Pk + Pk.T)
        H = Hk
    return stages


def solve(A, B, b, Q, S, R, q, r, P, p, x0, C, D, e, stages=None) -> EqSolution:
    """The EQP's solution and multipliers (see :func:`factor` for the shapes; b, q
    (N, nx), r (N, nu), p (nx,), e a list of N + 1 right-hand sides)."""
    N, nx, nu = B.shape
    if stages is None:
        stages = factor(A, B, Q, S, R, P, C, D)
    # backward: the linear terms
    Pn, pn = P, np.asarray(p, dtype=float)
    hn = np.asarray(e[N], dtype=float).reshape(-1)
    Hn = np.asarray(C[N], dtype=float).reshape(-1, nx)
    kk = np.zeros((N, nu))
    qus = np.zeros((N, nu))
    Ps = [None] * (N + 1)
    ps = [None] * (N + 1)
    Ps[N], ps[N] = Pn, pn
    for k in range(N - 1, -1, -1):
        st = stages[k]
        pb = pn + Pn @ b[k]
        qx = q[k] + A[k].T @ pb
        qu = r[k] + B[k].T @ pb
        gamma = np.concatenate([np.asarray(e[k], dtype=float).reshape(-1), hn - Hn @ b[k]])
        sel, dep = st.perm[: st.rho], st.perm[st.rho :]
        Y, Z = st.Q[:, : st.rho], st.Q[:, st.rho :]
        kp = Y @ _solve_lower(st.R11.T, gamma[sel])
        if Z.shape[1]:
            kk[k] = kp - Z @ np.linalg.solve(Z.T @ st.Quu @ Z, Z.T @ (st.Quu @ kp + qu))
        else:
            kk[k] = kp
        K = st.K
        qus[k] = qu
        pn = qx + K.T @ qu + st.Qux.T @ kk[k] + K.T @ st.Quu @ kk[k]
        hn = gamma[dep] - st.T @ gamma[sel]
        Hn = st.H
        # P_k for the costates: recomputed as in factor (kept here for the check)
        Pk = Q[k] + A[k].T @ Pn @ A[k] + st.Qux.T @ K + K.T @ st.Qux + K.T @ st.Quu @ K
        Pn = 0.5 * (Pk + Pk.T)
        Ps[k], ps[k] = Pn, pn
    x = np.zeros((N + 1, nx))
    x[0] = x0
    if stages[0].H.shape[0]:
        resid = hn - Hn @ x[0]
        raise DependentRows(f"{Hn.shape[0]} row(s) left at stage 0 (residual {resid})")
    u = np.zeros((N, nu))
    for k in range(N):
        u[k] = stages[k].K @ x[k] + kk[k]
        x[k + 1] = A[k] @ x[k] + B[k] @ u[k] + b[k]
    # forward: the multipliers
    nus = []
    mu_dep = np.zeros(0)
    lam = np.zeros((N + 1, nx))
    for k in range(N):
        st = stages[k]
        gu = st.Quu @ u[k] + st.Qux @ x[k] + qus[k]
        Y = st.Q[:, : st.rho]
        mu_sel = -np.linalg.solve(st.R11, Y.T @ gu + st.R12 @ mu_dep) if st.rho else np.zeros(0)
        mu = np.zeros(st.perm.size)
        mu[st.perm[: st.rho]] = mu_sel
        mu[st.perm[st.rho :]] = mu_dep
        lam[k] = Ps[k] @ x[k] + ps[k] + st.H.T @ mu_dep
        nus.append(mu[: st.m_own])
        mu_dep = mu[st.m_own :]
    nus.append(mu_dep)
    lam[N] = Ps[N] @ x[N] + ps[N] + np.asarray(C[N]).reshape(-1, nx).T @ mu_dep
    return EqSolution(x, u, nus, lam)
