"""Numpy twin of the generated box-QP solver (``templates/se23_qp.c.j2``).

Solves the condensed MPC QP::

    min 1/2 U' H U + g' U   s.t.   lb <= U <= ub

with H symmetric positive definite, by a **primal active-set method** on the
bounds with an updated Cholesky factor of the free block, warm-started from
the previous MPC step.  This module performs the C algorithm operation for
operation (same working sets, tie-breaking, tolerances, and the same floating
point operations in the same order), so on IEEE double without fused
multiply-add (x86-64, as the tests build it) it takes the same steps and
returns bitwise the same U (up to the sign of zeros) as the C code.

The algorithm
-------------
State: a feasible point ``x`` (lb <= x <= ub) and a working set W of bounds
held active (``state[i]`` = -1 at lb, +1 at ub, 0 free); x_i sits exactly on
its bound for i in W.  F is the free set, kept in *factor order* ``perm``
(the order in which the variables joined it), and ``L`` is the lower
Cholesky factor of H_FF in that order, ``L L' = H[perm][:, perm]``; the first
factor (free variables in index order) is computed column by column.

Each pass holds the gradient ``r = (H x + g)_F`` and

* if x is stationary on F (``|r_k| / d_i <= tau_i``, r computed afresh), the
  multipliers ``lam_i = (H x + g)_i`` of W are checked: a bound at lb needs
  ``lam_i >= 0``, at ub ``lam_i <= 0`` (up to ``tau_i``).  When all pass, x
  satisfies the KKT conditions: return OK.  Otherwise the most violated bound
  (largest ``|lam_i| / d_i`` of the wrong sign, lowest index on ties) leaves W
  and its variable is appended to the factor (one row, O(|F|^2));
* then one Newton step on F, ``p = -H_FF^{-1} r`` (two triangular solves), is
  taken as far as the box allows: ``alpha = min(1, ratio test)``.  A blocking
  variable (first in factor order on ties) is set exactly on its bound, joins
  W and is deleted from the factor (Givens rotations of the trailing block,
  O(|F|^2)); each step is one *iteration*.

After a blocked step the gradient on the remaining F is ``(1 - alpha) r``
exactly (``H_FF p = -r``), so it is not recomputed; only when that value
passes the stationarity test is the O(n |F|) product redone (and the test made
on it).  After a full step it is always recomputed: the step is in residual
form, so it also refines the previous solve.

Degenerate steps: a bound met by a step that moved no component of x is
*held* (``state`` = +-2 during the solve): it may not leave W again until x
moves, so a near-zero multiplier of the wrong sign cannot make the method
cycle (drop, zero step back onto the same bound, drop, ...).  A full step that
moves nothing counts as stationary (the correction is below the resolution of
x).  Both only matter at round-off level (degenerate problems).

Termination: every iterate is feasible and the objective never increases.  A
full step ends at the minimiser of the objective on the face W; dropping a
bound with a wrong-sign multiplier gives a strict descent direction, so the
face minimiser values strictly decrease and no working set recurs at a face
minimiser; between two of them at most |F| blocking steps occur, and a run of
steps that move nothing is finite (each bound can be dropped at most once in
it).  So the active set is identified in finitely many steps and the answer
is certified by the KKT test above.  ``max_iter`` caps the steps:
SE23_MAX_ITER returns the last (= best) feasible iterate.

Scaling: the tolerances are Jacobi scaled, ``d_i = sqrt(H_ii)``: in the
variables y = D x the Hessian has a unit diagonal, the gradient is
``grad_i / d_i`` and ``tau_i = TOL_FACTOR * eps * (sum_j d_j |x_j| + |g_i| / d_i)``
bounds the round-off of ``grad_i / d_i`` (since |H_ij| <= d_i d_j).  Cholesky
needs no explicit scaling (its error bounds are those of D H D).  A pivot
``L_jj^2 <= PIVOT_FACTOR * eps * H_jj`` means H_FF is not (numerically)
positive definite: SE23_SOLVER_FAILED.

Warm start: the workspace keeps the last working set and solution;
:func:`shift` moves both one MPC stage ahead (dropping the first stage,
repeating the last), and the next solve starts from W = that set and x = the
stored solution clipped to the new box (bounds of W exactly on the box).  A
cold start (:func:`init_state`, or ``ws_state=None``) starts from x = clip(0,
lb, ub).  A variable that starts on a bound (clipped, or exactly there) starts
in W at it, so its multiplier decides whether it leaves: left free, a Newton
step pushing it outward would meet the bound with a zero step and hold it (a
cold start on a vertex of the box held every bound and returned OK with a
wrong-signed multiplier).  Variables with lb == ub are always in W.

Statuses are the C codes (``se23_types.h``): OK = 0, MAX_ITER = 1,
INVALID_INPUT = 2 (a non-finite entry, lb > ub, a wrong shape, max_iter < 0),
SOLVER_FAILED = 3 (H_ii <= 0 or a non-positive pivot).  U is always finite and
within [lb, ub] (for INVALID_INPUT, where lb > ub or a bound is not finite, a
safe finite value: clip(0) where the box is valid, else the finite bound or 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAX_ITER",
    "OK",
    "EPS",
    "INVALID_INPUT",
    "PIVOT_FACTOR",
    "SOLVER_FAILED",
    "TOL_FACTOR",
    "default_max_iter",
    "WorkspaceState",
    "init_state",
    "shift",
    "solve",
]

OK = 0
MAX_ITER = 1
INVALID_INPUT = 2
SOLVER_FAILED = 3

#: tau_i = TOL_FACTOR * eps * (sum_j d_j |x_j| + |g_i| / d_i)  (C: SE23_QP_TOL_FACTOR)
TOL_FACTOR = 64.0
#: a pivot L_jj^2 <= PIVOT_FACTOR * eps * H_jj fails  (C: SE23_QP_PIVOT_FACTOR)
PIVOT_FACTOR = 64.0


def default_max_iter(n: int) -> int:
    """The generous iteration cap 10 n (C: SE23_QP_DEFAULT_MAX_ITER)."""
    return 10 * n


EPS = float(np.finfo(np.float64).eps)


@dataclass
class WorkspaceState:
    """What the C workspace remembers between solves.

    ``state`` (n,) int8: -1 bound at lb, +1 at ub, 0 free; ``U`` (n,) the last
    solution; ``warm``: whether they are meaningful (False = cold start).
    """

    state: np.ndarray
    U: np.ndarray
    warm: bool = False

    def copy(self) -> WorkspaceState:
        return WorkspaceState(self.state.copy(), self.U.copy(), self.warm)


def init_state(n: int) -> WorkspaceState:
    """A cold workspace (se23_qp_init)."""
    return WorkspaceState(np.zeros(n, dtype=np.int8), np.zeros(n), False)


def shift(ws_state: WorkspaceState, block: int) -> WorkspaceState:
    """se23_qp_shift: move state and U one stage of ``block`` variables ahead.

    Entry i takes entry i + block; the last stage repeats the old last stage.
    ``block`` outside [1, n) leaves the state unchanged (as in C).
    """
    out = ws_state.copy()
    n = out.state.size
    if not (0 < block < n) or not ws_state.warm:
        return out
    for arr in (out.state, out.U):
        arr[: n - block] = arr[block:].copy()  # the last stage keeps its old values
    return out


def _safe_point(lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """A finite U for invalid input: clip(0) where the box is valid, else a finite bound, else 0."""
    n = lb.size
    U = np.zeros(n)
    for i in range(n):
        lo, hi = lb[i], ub[i]
        flo, fhi = bool(np.isfinite(lo)), bool(np.isfinite(hi))
        if flo and fhi and lo <= hi:
            U[i] = min(max(0.0, lo), hi)
        elif flo:
            U[i] = lo
        elif fhi:
            U[i] = hi
    return U


# --------------------------------------------------------------------------------------
# The C kernels, operation for operation.  Every product, sum and quotient below
# is the one the C code evaluates, in the same order, so on IEEE double without
# fused multiply-add (x86-64 SSE2, the test build) the twin is bitwise equal to C.
# ``np.add.accumulate`` sums strictly left to right (a C loop ``s += p``); numpy's
# ``sum`` / ``dot`` (pairwise, BLAS) would not.
# --------------------------------------------------------------------------------------


def _seq(P: np.ndarray) -> np.ndarray:
    """C ``s = 0; for k: s += P[..., k]``: a left-to-right sum along the last axis."""
    if P.shape[-1] == 0:
        return np.zeros(P.shape[:-1])
    R = np.array(P, dtype=float)
    R[..., 0] += 0.0  # 0 + p0 (turns -0.0 into +0.0 as C does)
    return np.add.accumulate(R, axis=-1)[..., -1]


def _dot(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C ``se23_qp_dot(a, b, len)`` for each row a of A: four partial sums over
    k = 0, 1, 2, 3 (mod 4) up to len - len % 4, the tail into the first, then
    (s0 + s1) + (s2 + s3)."""
    n = b.shape[-1]
    n4 = n - n % 4
    P = A[..., :n] * b
    if n4:
        R = P[..., :n4].reshape(P.shape[:-1] + (n4 // 4, 4))
        R[..., 0, :] += 0.0
        s = np.add.accumulate(R, axis=-2)[..., -1, :]
        s0, s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    else:
        s0 = s1 = s2 = s3 = np.zeros(P.shape[:-1])
    for k in range(n4, n):
        s0 = s0 + P[..., k]
    return (s0 + s1) + (s2 + s3)


class _Factor:
    """L L' = H[perm][:, perm], with 1 / L_kk in ``dinv``; the C functions
    se23_qp_factor, _append, _delete and _chol_solve."""

    def __init__(self, H: np.ndarray, Hdiag: np.ndarray, n: int) -> None:
        self.H = H
        self.Hdiag = Hdiag
        self.n = n
        self.L = np.zeros((n, n))
        self.dinv = np.zeros(n)
        self.perm = np.zeros(n, dtype=np.int64)
        self.m = 0

    def _pivot_ok(self, piv: float, hjj: float) -> bool:
        return bool(piv > PIVOT_FACTOR * EPS * hjj)

    def factor(self, free: np.ndarray) -> bool:
        """The first factor of the free variables in index order, column by
        column (rows j+1.. in groups of four with one sequential sum each, the
        remainder with the four-partial-sum dot); False at a bad pivot."""
        H, L = self.H, self.L
        m = free.size
        self.perm[:m] = free
        perm = self.perm
        for j in range(m):
            vj = perm[j]
            Lj = L[j, :j]
            hjj = H[vj, vj]
            piv = hjj - float(_dot(Lj, Lj))
            if not self._pivot_ok(piv, hjj):
                self.m = j
                return False
            L[j, j] = np.sqrt(piv)
            inv = 1.0 / L[j, j]
            self.dinv[j] = inv
            i4 = j + 1 + 4 * ((m - j - 1) // 4)
            if i4 > j + 1:
                rows = slice(j + 1, i4)
                L[rows, j] = (H[perm[rows], vj] - _seq(L[rows, :j] * Lj)) * inv
            if m > i4:
                rows = slice(i4, m)
                L[rows, j] = (H[perm[rows], vj] - _dot(L[rows, :j], Lj)) * inv
        self.m = m
        return True

    def append(self, j: int) -> bool:
        """Variable j joins F at position m (forward substitution of row j of H);
        False if the new pivot is not positive."""
        m = self.m
        L = self.L
        Hj = self.H[j]
        row = L[m]
        for k in range(m):
            row[k] = (Hj[self.perm[k]] - float(_dot(L[k, :k], row[:k]))) * self.dinv[k]
        piv = Hj[j] - float(_dot(row[:m], row[:m]))
        if not self._pivot_ok(piv, Hj[j]):
            return False
        row[m] = np.sqrt(piv)
        self.dinv[m] = 1.0 / row[m]
        self.perm[m] = j
        self.m = m + 1
        return True

    def delete(self, k: int) -> None:
        """Remove factor position k: Givens rotations of the trailing block,
        L22 L22' + t t' with t = L[k+1.., k]; rows move up, columns left."""
        m = self.m
        L = self.L
        t = L[k + 1 : m, k].copy()
        # C runs this row by row; column by column here, the same operations on
        # every entry in the same order (row j sees columns k+1..j-1 in turn).
        for i in range(k + 1, m):
            a = i - k - 1
            lii = L[i, i]
            ti = t[a]
            rr = np.sqrt(lii * lii + ti * ti)
            inv = 1.0 / rr
            cs = lii * inv
            sn = ti * inv
            L[i, i] = rr
            self.dinv[i] = inv  # moves to position i - 1 below
            col = L[i + 1 : m, i].copy()
            L[i + 1 : m, i] = cs * col + sn * t[a + 1 :]
            t[a + 1 :] = cs * t[a + 1 :] - sn * col
        L[k : m - 1, :] = L[k + 1 : m, :]
        L[:, k : m - 1] = L[:, k + 1 : m]
        L[m - 1, :] = 0.0
        L[:, m - 1] = 0.0
        self.dinv[k : m - 1] = self.dinv[k + 1 : m]
        self.perm[k : m - 1] = self.perm[k + 1 : m]
        self.m = m - 1

    def solve(self, b: np.ndarray) -> np.ndarray:
        """(L L')^{-1} b, b in factor order (forward by rows, backward by saxpy)."""
        m = self.m
        L = self.L
        dinv = self.dinv
        z = np.array(b, dtype=float)
        for i in range(m):
            z[i] = (z[i] - float(_dot(L[i, :i], z[:i]))) * dinv[i]
        for i in range(m - 1, -1, -1):
            bi = z[i] * dinv[i]
            z[i] = bi
            z[:i] -= L[i, :i] * bi
        return z


def solve(
    H,
    g,
    lb,
    ub,
    ws_state: WorkspaceState | None = None,
    max_iter: int | None = None,
):
    """(U, status, iterations, ws_state) of min 1/2 U'HU + g'U, lb <= U <= ub.

    ``ws_state``: a :class:`WorkspaceState` (warm when ``.warm``), or None for a
    cold start; it is not modified (the returned one is new).  ``max_iter``
    defaults to :func:`default_max_iter`.  The arguments
    mirror ``se23_qp_solve``; see the module docstring for the algorithm.
    """
    H, g, lb, ub, ws, max_iter, refused = _checked(H, g, lb, ub, ws_state, max_iter)
    if refused is not None:
        return refused
    n = g.size

    state, x = _start(ws, lb, ub)
    Hdiag = np.diag(H).copy()
    if not np.all(Hdiag > 0):
        return _finish(x, state, SOLVER_FAILED, 0)
    d = np.sqrt(Hdiag)
    fac = _Factor(H, Hdiag, n)
    if not fac.factor(np.flatnonzero(state == 0)):
        return _finish(x, state, SOLVER_FAILED, 0)

    scale = TOL_FACTOR * EPS
    it = 0
    fresh, stuck, held = True, False, 0
    r = np.zeros(0)
    while True:
        m = fac.m
        perm = fac.perm[:m]
        S = float(_seq(d * np.abs(x)))
        if not fresh:
            # r came from the recurrence: it says whether a fresh test is worth it
            fresh = not np.any(np.abs(r) / d[perm] > scale * (S + np.abs(g[perm]) / d[perm]))
        if fresh:
            # the gradient on F afresh, and the stationarity test
            r = _dot(H[perm], x) + g[perm]
            stationary = not np.any(np.abs(r) / d[perm] > scale * (S + np.abs(g[perm]) / d[perm]))
            if stationary or stuck:
                # x minimises over F (or the last Newton step could not move it):
                # check the multipliers of the working set
                jbest = _most_violated_bound(H, g, lb, ub, x, d, state, S, scale)
                if jbest < 0:
                    return _finish(x, state, OK, it)
                if it >= max_iter:
                    return _finish(x, state, MAX_ITER, it)
                state[jbest] = 0
                if not fac.append(jbest):
                    return _finish(x, state, SOLVER_FAILED, it)
                m = fac.m
                perm = fac.perm[:m]
                r = np.append(r, float(_dot(H[jbest], x)) + g[jbest])
        if it >= max_iter:
            return _finish(x, state, MAX_ITER, it)
        it += 1

        # Newton step on F, as far as the box allows
        p = fac.solve(-r)
        if not np.all(np.isfinite(p)):
            return _finish(x, state, SOLVER_FAILED, it)
        alpha, kblock, side = _ratio_test(x, p, perm, lb, ub)
        xc = np.minimum(np.maximum(x[perm] + alpha * p, lb[perm]), ub[perm])
        moved = bool(np.any(xc != x[perm]))
        x[perm] = xc
        if moved and held:
            state[np.abs(state) == 2] //= 2  # progress: held bounds may leave W again
            held = 0
        if kblock >= 0:
            # the blocking variable joins W; on the rest of F the gradient follows
            # the step exactly, r + alpha H_FF p = (1 - alpha) r
            j = perm[kblock]
            x[j] = lb[j] if side < 0 else ub[j]
            # a bound met by a step that moved nothing is held (+-2) until x moves
            state[j] = side if moved else 2 * side
            held += not moved
            r = np.delete(r, kblock) * (1.0 - alpha)
            fac.delete(kblock)
            fresh, stuck = False, False
        else:
            fresh, stuck = True, not moved


def _checked(H, g, lb, ub, ws_state, max_iter):
    """The arrays as float64, the workspace state and the cap, and the INVALID_INPUT
    result se23_qp_solve returns for a wrong shape, a non-finite entry, lb > ub or a
    negative cap (None when the input is valid)."""
    g = np.asarray(g, dtype=float).reshape(-1)
    n = g.size
    lb = np.asarray(lb, dtype=float).reshape(-1)
    ub = np.asarray(ub, dtype=float).reshape(-1)
    H = np.asarray(H, dtype=float)
    ws = init_state(n) if ws_state is None else ws_state.copy()
    refused = None
    if not (H.shape == (n, n) and lb.size == n and ub.size == n and ws.state.size == n):
        refused = (np.zeros(n), INVALID_INPUT, 0, ws)
    else:
        max_iter = default_max_iter(n) if max_iter is None else max_iter
        if (
            not (np.all(np.isfinite(H)) and np.all(np.isfinite(g)))
            or not (np.all(np.isfinite(lb)) and np.all(np.isfinite(ub)))
            or np.any(lb > ub)
            or int(max_iter) < 0
        ):
            refused = (_safe_point(lb, ub), INVALID_INPUT, 0, ws)
    return H, g, lb, ub, ws, None if refused else int(max_iter), refused


def _start(ws: WorkspaceState, lb: np.ndarray, ub: np.ndarray):
    """(state, x) to start from: the (shifted) working set and solution when warm, the
    bounds of W exactly on the box, the rest clipped (a clipped one, or one exactly on a
    bound, joins W there); fixed variables (lb == ub) in W."""
    n = lb.size
    state = np.zeros(n, dtype=np.int8)
    x = np.empty(n)
    for i in range(n):
        st = int(np.sign(ws.state[i])) if ws.warm else 0
        if lb[i] == ub[i]:
            st = -1
        state[i] = st
        if st < 0:
            x[i] = lb[i]
        elif st > 0:
            x[i] = ub[i]
        else:
            u0 = float(ws.U[i]) if ws.warm else 0.0
            if not np.isfinite(u0):
                u0 = 0.0
            # a free variable that starts on a bound starts in W there: its multiplier,
            # not a zero-length step that would hold it, decides whether it leaves
            if u0 <= lb[i]:
                x[i], state[i] = lb[i], -1
            elif u0 >= ub[i]:
                x[i], state[i] = ub[i], 1
            else:
                x[i] = u0
    return state, x


def _most_violated_bound(H, g, lb, ub, x, d, state, S: float, scale: float) -> int:
    """The bound of W whose multiplier has the wrong sign by the most (Jacobi scaled,
    beyond tau_i = scale (S + |g_i| / d_i), S = sum_j d_j |x_j|; lowest index on ties),
    or -1 if none: free, held (+-2) and fixed variables are skipped."""
    best, jbest = 0.0, -1
    for i in range(lb.size):
        if abs(int(state[i])) != 1 or lb[i] == ub[i]:
            continue  # free, held (+-2) or fixed
        gi = (float(_dot(H[i], x)) + g[i]) / d[i]
        viol = -gi if state[i] < 0 else gi
        if viol > scale * (S + abs(g[i]) / d[i]) and viol > best:
            best, jbest = viol, i
    return jbest


def _ratio_test(x, p, perm, lb, ub):
    """(alpha, k, side): the longest step <= 1 along p (factor order) that stays in the box,
    the first blocking position k in factor order (-1 if none) and its bound (-1 lb, +1 ub)."""
    alpha, kblock, side = 1.0, -1, 0
    for k in range(perm.size):
        i = perm[k]
        xt = x[i] + p[k]
        if xt < lb[i]:
            a = (lb[i] - x[i]) / p[k]
            if a < alpha:
                alpha, kblock, side = a, k, -1
        elif xt > ub[i]:
            a = (ub[i] - x[i]) / p[k]
            if a < alpha:
                alpha, kblock, side = a, k, 1
    return alpha, kblock, side


def _finish(x, state, status: int, it: int):
    """(U, status, iterations, ws_state) as se23_qp_finish leaves them: a failure turns cold."""
    st = state.copy()
    st[np.abs(st) == 2] //= 2
    out = WorkspaceState(st, x.copy(), status != SOLVER_FAILED)
    return x.copy(), status, it, out
