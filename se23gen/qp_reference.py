"""The reference box QP: Clarabel, polished on its active set and certified by the KKT conditions.

Solves the condensed MPC QP of :mod:`se23gen.controllers.mpc` (eq:mpc-matrix-rep)::

    min 1/2 U' H U + g' U   s.t.   lb <= U <= ub

with the interior-point solver Clarabel (:func:`solve_box_qp`), optionally
tightened (tolerances 1e-12) and polished: a primal-dual active-set
iteration (:func:`active_set_polish`) seeded by Clarabel's primal and dual solution,
accepted only when the KKT conditions certify it (then the answer is the
exact minimiser up to round-off).  It is the Python MPC's solver and the
reference the generated C solver and its numpy twin (:mod:`se23gen.qp`) are
tested against.  :func:`kkt_residuals` measures any candidate U.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import clarabel
import numpy as np
import scipy.sparse as sp

__all__ = [
    "SOLVED",
    "STOPPED",
    "BoxQPResult",
    "active_set_polish",
    "clarabel_solve",
    "kkt_residuals",
    "solve_box_qp",
]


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


#: Clarabel statuses of a solved problem.
SOLVED = frozenset({"Solved", "AlmostSolved"})
#: Clarabel statuses of a solve stopped by its iteration or time cap (U: the last iterate).
STOPPED = frozenset({"MaxIterations", "MaxTime"})


def _clarabel_settings(tight: bool, tol: float, max_iter: int):
    st = clarabel.DefaultSettings()
    st.verbose = False
    # one thread: a multi-threaded factorisation starts a rayon pool, which a forked
    # process (the bench's reference workers) inherits without its threads and waits
    # on forever
    st.max_threads = 1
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


def clarabel_solve(P, q, A, b, cones, settings):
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


def active_set_polish(H, g, lb, ub, act_lo, act_up, max_iter: int = 50):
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
    when its multiplier exceeds its slack) seeds :func:`active_set_polish`; its answer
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
    status, iters, U, z = _clarabel_box_qp(Hs, gs, lb, ub, tight, tol, max_iter)
    clarabel_ok = status in SOLVED | STOPPED and np.all(np.isfinite(U))
    certified = False
    pol_it = 0
    if polish:
        act_lo, act_up = _active_set_guess(Hs, gs, lb, ub, U if clarabel_ok else None, z)
        Up, certified, pol_it = active_set_polish(Hs, gs, lb, ub, act_lo, act_up)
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


def _clarabel_box_qp(Hs, gs, lb, ub, tight: bool, tol: float, max_iter: int):
    """(status name, iterations, U, z) of Clarabel on the scaled box QP; a solver that
    raises gives status "Exception" (U all NaN, z None)."""
    n = gs.size
    status, iters = "Exception", 0
    U = np.full(n, np.nan)
    z = None
    try:
        A, indices, indptr, (ri, ci) = _box_structure(n)
        P = sp.csc_matrix((Hs[ri, ci], indices, indptr), shape=(n, n))
        b = np.concatenate([ub, -lb])
        sol = clarabel_solve(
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
    return status, iters, U, z


def _active_set_guess(Hs, gs, lb, ub, U, z):
    """(act_lo, act_up) seeding the polish: from Clarabel's answer U (None when unusable)
    and duals z (bound i active when its multiplier exceeds its slack), else from the
    unconstrained minimiser clipped to the box."""
    n = gs.size
    if U is not None and z is not None and z.size == 2 * n and np.all(np.isfinite(z)):
        z_up, z_lo = z[:n], z[n:]
        act_lo = z_lo > (U - lb)
        act_up = (z_up > (ub - U)) & ~act_lo
        return act_lo, act_up
    try:
        U0 = np.clip(np.linalg.solve(Hs, -gs), lb, ub)
    except np.linalg.LinAlgError:
        U0 = np.clip(np.zeros(n), lb, ub)
    act_lo = U0 <= lb
    act_up = (U0 >= ub) & ~act_lo
    return act_lo, act_up
