"""The discrete algebraic Riccati equation and the LQR gains (no scipy at runtime).

* :func:`dare` -- the stabilising solution of
  ``P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q`` by the structured doubling
  algorithm (Chu, Fan, Lin 2005), validated inputs and a certified answer; the
  TV-LQR's terminal cost and the DARE-LQR's gain (:mod:`se23gen.controllers.lqr`);
* :func:`sda` -- the same iteration on validated arrays, None on failure (the
  MPC's per-step terminal cost, ``terminal="dare"``);
* :func:`sda_exact` -- the same iteration in deterministic pure-Python
  arithmetic, for the hover terminal cost the generated C bakes in
  (:func:`se23gen.controllers.mpc.hover_terminal_cost`);
* :func:`lqr_gain` and :func:`riccati_recursion` -- ``K = (R + B'PB)^-1 B'PA``,
  and the backward recursion of the finite-horizon time-varying LQR.
"""

from __future__ import annotations

import math

import numpy as np

from se23gen.controllers.common import weight_matrix
from se23gen.exceptions import ConfigError, Se23genError

__all__ = ["dare", "lqr_gain", "riccati_recursion", "sda", "sda_exact"]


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
    Q = weight_matrix("dare.Q", Q, n)
    R = weight_matrix("dare.R", R, m)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ConfigError("dare.A/B", "finite matrices", "non-finite entries")
    if np.min(np.linalg.eigvalsh(R)) <= 0:
        raise ConfigError("dare.R", "a positive definite matrix", R)
    if np.min(np.linalg.eigvalsh(Q)) < -1e-12 * max(1.0, float(np.max(np.abs(Q)))):
        raise ConfigError("dare.Q", "a positive semidefinite matrix", Q)
    with np.errstate(over="ignore", invalid="ignore"):
        P = sda(A, B, Q, R, float(tol), int(max_iter))
    if P is None:
        raise Se23genError(
            "dare: no stabilising solution found (is (A, B) stabilisable and (A, Q) detectable?)"
        )
    return P


def sda(A, B, Q, R, tol: float = 1e-12, max_iter: int = 100):
    """The doubling iteration of :func:`dare` on validated arrays (Q, R matrices); the
    stabilising P, or None on failure (the MPC's per-step terminal cost)."""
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
    return H if _stabilising(A, B, Q, R, H) else None


def _stabilising(A, B, Q, R, P) -> bool:
    """P solves the DARE (relative residual <= 1e-8) and A - B K is Schur stable."""
    PB = P @ B
    K = np.linalg.solve(R + B.T @ PB, PB.T @ A)
    resid = A.T @ P @ A - A.T @ PB @ K + Q - P
    rho = np.max(np.abs(np.linalg.eigvals(A - B @ K)))
    return bool(np.linalg.norm(resid) <= 1e-8 * max(1.0, np.linalg.norm(P)) and rho < 1.0)


def lqr_gain(A, B, P, R) -> np.ndarray:
    """K = (R + B'PB)^-1 B'PA."""
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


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


def sda_exact(A, B, q_diag, r_diag, tol: float = 1e-13, max_iter: int = 100):
    """:func:`sda` in deterministic pure-Python arithmetic (Q, R diagonal); the
    converged P (checked with numpy: Riccati residual, Schur-stable closed loop), or None.

    Exactly rounded dot products (``math.fsum``) and Gaussian elimination
    written out, so the result is the same to the last bit on every machine and
    Python version (numpy's BLAS kernels differ per CPU): the MPC's hover
    terminal cost is baked into the generated C from it, and a regeneration
    must be byte identical.
    """
    fsum = math.fsum
    n, m = A.shape[0], B.shape[1]
    Bm = [[float(x) for x in row] for row in B]
    rinv = [1.0 / float(r) for r in r_diag]
    G0 = [
        [fsum(Bm[i][c] * rinv[c] * Bm[j][c] for c in range(m)) for j in range(n)] for i in range(n)
    ]
    G = _sym_sum(G0, [[0.0] * n for _ in range(n)])
    H = [[float(q_diag[i]) if i == j else 0.0 for j in range(n)] for i in range(n)]
    Ak = [[float(x) for x in row] for row in A]
    converged = False
    for _ in range(max_iter):
        GH = _matmul_exact(G, H)
        W = [[(1.0 if i == j else 0.0) + GH[i][j] for j in range(n)] for i in range(n)]
        X = _solve_exact(W, [Ak[i] + G[i] for i in range(n)])
        if X is None:
            return None
        WA = [row[:n] for row in X]
        WG = [row[n:] for row in X]
        AkT = _transpose(Ak)
        H_new = _sym_sum(H, _matmul_exact(_matmul_exact(AkT, H), WA))
        G = _sym_sum(G, _matmul_exact(_matmul_exact(Ak, WG), AkT))
        Ak = _matmul_exact(Ak, WA)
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
    return P if _stabilising(A, B, Qm, Rm, P) else None


# Pure-Python matrix kernels of sda_exact on lists of rows: exactly rounded dot products
# (math.fsum), the same result on every machine.


def _matmul_exact(X, Y):
    """X (a, b) @ Y (b, c), each entry an exactly rounded dot product."""
    Yt = list(zip(*Y))
    return [[math.fsum(x * y for x, y in zip(row, col)) for col in Yt] for row in X]


def _transpose(X):
    return [list(r) for r in zip(*X)]


def _sym_sum(X, Y):
    """(X + Y + (X + Y)') / 2 of two n x n matrices."""
    n = len(X)
    S = [[a + b for a, b in zip(rx, ry)] for rx, ry in zip(X, Y)]
    return [[0.5 * (S[i][j] + S[j][i]) for j in range(n)] for i in range(n)]


def _solve_exact(W, RHS):
    """X with W X = RHS (n x n, n x k) by Gaussian elimination with partial pivoting and
    exactly rounded back substitution; None for a singular W."""
    n = len(W)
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
            s = math.fsum([M[i][n + j]] + [-M[i][l] * X[l][j] for l in range(i + 1, n)])
            X[i][j] = s / M[i][i]
    return X
