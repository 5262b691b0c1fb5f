"""The dual active-set method on the Riccati recursion (:mod:`se23gen.ocp_qp`'s docstring)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from se23gen.exceptions import ConfigError
from se23gen.ocp_qp.problem import (
    DEP_FACTOR,
    EPS,
    INFEASIBLE,
    INVALID_INPUT,
    MAX_ITER,
    OCPQP,
    OK,
    PIVOT_FACTOR,
    SOLVER_FAILED,
    TOL_FACTOR,
    default_max_iter,
    lower_sym,
    simulate,
)
from se23gen.ocp_qp.working_set import OCPResult, WorkingSet, init_state

#: rounds of the penalty predictor at most (C: ..._OCP_PREDICT_ROUNDS; see _Solver.predict)
PREDICT_ROUNDS = 6
#: changes of one row's penalty state within a solve's predictor before it is frozen
PREDICT_FLIPS = 2

# --------------------------------------------------------------------------------------
# Small kernels (the C's, in numpy)
# --------------------------------------------------------------------------------------


class _Fail(Exception):
    """A Riccati pivot failed (SOLVER_FAILED)."""


def _chol(M: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor, column by column; _Fail on a pivot <= PIVOT_FACTOR eps M_jj."""
    n = M.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        piv = M[j, j] - L[j, :j] @ L[j, :j]
        if not piv > PIVOT_FACTOR * EPS * M[j, j]:
            raise _Fail
        L[j, j] = np.sqrt(piv)
        for i in range(j + 1, n):
            L[i, j] = (M[i, j] - L[i, :j] @ L[j, :j]) / L[j, j]
    return L


def _fwd(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L^-1 b (forward substitution; b a vector or a matrix of columns)."""
    z = np.array(b, dtype=float)
    for i in range(L.shape[0]):
        z[i] = (z[i] - L[i, :i] @ z[:i]) / L[i, i]
    return z


def _bwd(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L'^-1 b."""
    z = np.array(b, dtype=float)
    for i in range(L.shape[0] - 1, -1, -1):
        z[i] = (z[i] - L[i + 1 :, i] @ z[i + 1 :]) / L[i, i]
    return z


# --------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------


@dataclass
class _Stage:
    """Riccati factors of one stage (the C keeps the same arrays) and what a pass needs."""

    PB: np.ndarray  # (nx, nu) P_{k+1} B_k
    Pb: np.ndarray  # (nx,) P_{k+1} b_k
    M: np.ndarray  # (nu, nu) R~ + B'P B
    G: np.ndarray  # (nu, nx) S~ + B'P A
    F: np.ndarray  # free inputs
    X: np.ndarray  # fixed inputs
    Ls: np.ndarray  # (nf, nf) chol(M_FF)
    Kt: np.ndarray  # (nf, nx) Ls^-1 G_F
    P: np.ndarray  # (nx, nx) P_k (k >= 1)
    bn: float  # ||B_k||_F
    dmin: float  # min_i (Ls)_ii^2 (1 when no input is free)
    # pass data: fixed values, penalty linear terms, the blocks a pass multiplies by
    ub: np.ndarray  # (nfix,) the fixed inputs' values
    qt: np.ndarray  # (nx,) q~ = q + penalty, plus S~_X' ubar
    rt: np.ndarray  # (nu,) r~ = r + penalty, plus R~_:X ubar
    w0: np.ndarray  # (nx,) P b + P B_X ubar
    Linv: np.ndarray  # Ls^-1
    BFt: np.ndarray  # (nf, nx) B_F'
    r0: np.ndarray  # (nu,) r + penalty (no fixed-input term)
    # the same recursions, multiplied out (the twin's speed; the C keeps the factors)
    LB: np.ndarray  # (nf, nx) Ls^-1 B_F'
    AclT: np.ndarray  # (nx, nx) A' - Kt' Ls^-1 B_F'
    KL: np.ndarray  # (nx, nf) Kt' Ls^-1
    KF: np.ndarray  # (nf, nx) Ls^-T Kt (the feedback gain)
    LinvT: np.ndarray  # (nf, nf)


@dataclass
class _Sol:
    """One EQP(W) solve with an optional pending row."""

    x: np.ndarray
    u: np.ndarray
    grad: np.ndarray  # (N, nu) gradient of the Lagrangian (box terms excluded)
    lamE: np.ndarray
    dependent: int = -1  # position in E of a dependent Schur row (warm start), else -1
    # pending
    viol: float = 0.0
    pivot: float = 0.0
    dependent_p: bool = False
    dlamE: np.ndarray | None = None
    dx: np.ndarray | None = None
    du: np.ndarray | None = None
    dgrad: np.ndarray | None = None


class _Solver:
    def __init__(self, qp: OCPQP, ws: WorkingSet, max_iter: int, max_active: int) -> None:
        self.qp = qp
        self.N, self.nx, self.nu = qp.N, qp.nx, qp.nu
        (self.gk, self.gC, self.gD, self.glc, self.guc, self.gsoft, self.gz, self.gZ) = qp.rows()
        self.ng = self.gk.size
        self.geq = (self.glc == self.guc) & ~self.gsoft  # hard equalities: never leave W
        self.gnorm = np.sqrt(np.sum(self.gC**2, axis=1) + np.sum(self.gD**2, axis=1))
        self.gnorm = np.where(self.gnorm > 0, self.gnorm, 1.0)
        self.ueq = qp.lbu == qp.ubu
        # constants of the violation scan
        self._ku = np.minimum(self.gk, self.N - 1)
        self._aC, self._aD = np.abs(self.gC), np.abs(self.gD)
        self._flc, self._fuc = np.isfinite(self.glc), np.isfinite(self.guc)
        self._lc0 = np.where(self._flc, self.glc, 0.0)
        self._uc0 = np.where(self._fuc, self.guc, 0.0)
        self._alc, self._auc = np.abs(self._lc0), np.abs(self._uc0)
        Zs = np.where(self.gZ > 0, self.gZ, 1.0)
        self._s3 = np.where(self.gsoft, -self.gz / Zs, 0.0)  # the transient slack -z/Z
        self.max_iter = max_iter
        self.max_active = max_active
        self.ws = ws
        self.stages: list[_Stage | None] = [None] * self.N
        self.it = 0
        # caches (the twin's speed only; keyed by the factor version)
        self.version = 0
        self.kdirty = self.N  # the highest stage whose factors are stale (-1: none)
        self._sweeps: dict = {}
        self._base = None
        self._corr = None

    # -- the working set -------------------------------------------------------------
    def ubar(self, k: int) -> np.ndarray:
        st = self.ws.ustate[k]
        return np.where(st < 0, self.qp.lbu[k], np.where(st > 0, self.qp.ubu[k], 0.0))

    def beta(self, g: int, sigma: int) -> float:
        return float(self.glc[g] if sigma < 0 else self.guc[g])

    def rows_at(self, k: int):
        qp = self.qp
        if k < self.N:
            return range(k * qp.nc, (k + 1) * qp.nc)
        return range(self.N * qp.nc, self.ng)

    def penalty(self, k: int, cstate=None):
        """(Q~ - Q, S~, R~ - R, q~ - q, r~ - r) of the penalised rows at stage k (under the
        working set's row states, or ``cstate``'s)."""
        cstate = self.ws.cstate if cstate is None else cstate
        nx, nu = self.nx, self.nu
        dQ, S, dR = np.zeros((nx, nx)), np.zeros((nu, nx)), np.zeros((nu, nu))
        dq, dr = np.zeros(nx), np.zeros(nu)
        for g in self.rows_at(k):
            cs = int(cstate[g])
            if abs(cs) != 2:
                continue
            sg = 1 if cs > 0 else -1
            c, d, Zg = self.gC[g], self.gD[g], self.gZ[g]
            ell = sg * self.gz[g] - Zg * self.beta(g, sg)
            dQ += Zg * np.outer(c, c)
            S += Zg * np.outer(d, c)
            dR += Zg * np.outer(d, d)
            dq += ell * c
            dr += ell * d
        return dQ, S, dR, dq, dr

    # -- Riccati factorisation (cached per stage) --------------------------------------
    def factor(self) -> None:
        """Recompute the factors of the stages <= kdirty (all when it is N: the
        terminal cost changed); a change at stage k leaves stages > k alone."""
        qp = self.qp
        N = self.N
        kd = self.kdirty
        if kd < 0:
            return
        self.version += 1
        self.kdirty = -1
        if kd >= N:
            dQN, _, _, dqN, _ = self.penalty(N)
            self._PN = qp.P + dQN
            self._pN = qp.p + dqN
            kd = N - 1
        P = self._PN if kd == N - 1 else self.stages[kd + 1].P
        for k in range(kd, -1, -1):
            A, B, b = qp.A[k], qp.B[k], qp.b[k]
            dQ, S, dR, dq, dr = self.penalty(k)
            PB = P @ B
            Rt = qp.R[k] + dR
            M = Rt + B.T @ PB
            G = S + PB.T @ A
            F = np.flatnonzero(self.ws.ustate[k] == 0)
            X = np.flatnonzero(self.ws.ustate[k] != 0)
            Ls = _chol(M[np.ix_(F, F)])
            Linv = _fwd(Ls, np.eye(F.size))
            Kt = Linv @ G[F]
            Pb = P @ b
            Pk = np.zeros((self.nx, self.nx))
            if k > 0:
                Pk = lower_sym(qp.Q[k] + dQ + A.T @ P @ A - Kt.T @ Kt)
            bn = float(np.sqrt(np.sum(B * B)))
            dmin = float(np.min(np.diag(Ls)) ** 2) if F.size else 1.0
            ub = self.ubar(k)[X]
            qt = qp.q[k] + dq + S[X].T @ ub
            rt = qp.r[k] + dr + Rt[:, X] @ ub
            w0 = Pb + PB[:, X] @ ub
            BFt = B[:, F].T
            LB = Linv @ BFt
            self.stages[k] = _Stage(
                PB, Pb, M, G, F, X, Ls, Kt, Pk, bn, dmin, ub, qt, rt, w0, Linv, BFt,
                qp.r[k] + dr, LB, A.T - Kt.T @ LB, Kt.T @ Linv, Linv.T @ Kt, Linv.T,
            )  # fmt: skip
            P = Pk

    # -- passes --------------------------------------------------------------------------
    def run_pass(self, eq: np.ndarray, er: np.ndarray, hom: bool):
        """Backward (linear terms) + forward sweep: (x, u, grad) with extra gradients
        eq (N+1, nx), er (N, nu); ``hom``: the homogeneous problem (no data terms).
        ``grad`` is the Lagrangian's gradient in u without the box multipliers (0 on
        the free inputs)."""
        qp, N, nx, nu = self.qp, self.N, self.nx, self.nu
        p = eq[N] if hom else eq[N] + self._pN
        ps = [None] * (N + 1)
        ps[N] = p
        lts = [None] * N
        for k in range(N - 1, -1, -1):
            st = self.stages[k]
            w = p if hom else p + st.w0
            rhF = (er[k] if hom else er[k] + st.rt)[st.F]
            lts[k] = st.Linv @ rhF + st.LB @ w
            p = (eq[k] if hom else eq[k] + st.qt) + st.AclT @ w - st.KL @ rhF
            ps[k] = p
        x = np.zeros((N + 1, nx))
        u = np.zeros((N, nu))
        grad = np.zeros((N, nu))
        if not hom:
            x[0] = qp.x0
        for k in range(N):
            st = self.stages[k]
            uk = u[k]
            if not hom:
                uk[st.X] = st.ub
            uk[st.F] = -(st.KF @ x[k] + st.LinvT @ lts[k])
            x[k + 1] = qp.A[k] @ x[k] + qp.B[k] @ uk
            if not hom:
                x[k + 1] += qp.b[k]
            if st.X.size:
                if hom:
                    grad[k] = st.M @ uk + st.G @ x[k] + er[k] + qp.B[k].T @ ps[k + 1]
                else:
                    rh = er[k] + st.r0
                    grad[k] = st.M @ uk + st.G @ x[k] + rh + qp.B[k].T @ (ps[k + 1] + st.Pb)
        return x, u, grad

    def sweep(self, ke: int, c: np.ndarray, d: np.ndarray):
        """(l~_k for k <= ke, ref) of the homogeneous problem with gradient (c, d) at
        stage ke.  ``ref`` = sum_k (||B_k|| ||p_k+1|| (or ||d_F|| at ke))^2 / min Ls_ii^2,
        the size S_pp would have without cancellation: the scale of the dependency test."""
        qp, N = self.qp, self.N
        out = {}
        ref = 0.0
        if ke == N:
            p, start = c, N - 1
        else:
            p, start = None, ke
        for k in range(start, -1, -1):
            st = self.stages[k]
            if k == ke:
                lt = _fwd(st.Ls, d[st.F])
                lhat = float(np.sqrt(d[st.F] @ d[st.F]))
                nxt = c - st.Kt.T @ lt
            else:
                lt = _fwd(st.Ls, qp.B[k][:, st.F].T @ p)
                lhat = st.bn * float(np.sqrt(p @ p))
                nxt = qp.A[k].T @ p - st.Kt.T @ lt
            if st.F.size:
                ref += lhat * lhat / st.dmin
            out[k] = lt
            p = nxt
        return out, ref

    # -- rows ----------------------------------------------------------------------------
    def row_of(self, g: int, sigma: int):
        """(stage, C row, D row) of sigma (C_g, D_g)."""
        return int(self.gk[g]), sigma * self.gC[g], sigma * self.gD[g]

    def pend_row(self, pend):
        """(stage, c, d) of the pending row's (x, u) part, or None (slack-only)."""
        kind = pend[0]
        if kind == "box":
            _, k, i, sg = pend
            d = np.zeros(self.nu)
            d[i] = sg
            return k, np.zeros(self.nx), d
        if kind == "c":
            _, g, sg = pend
            return self.row_of(g, sg)
        _, g = pend  # slack bound
        cs = int(self.ws.cstate[g])
        if abs(cs) == 2:
            return self.row_of(g, -(1 if cs > 0 else -1))
        return None

    def h(self, g: int, sigma: int, x, u) -> float:
        """sigma (c_g - beta) at (x, u)."""
        k = int(self.gk[g])
        c = self.gC[g] @ x[k] + (self.gD[g] @ u[k] if k < self.N else 0.0)
        return float(sigma * (c - self.beta(g, sigma)))

    def gval(self, g: int, x, u) -> float:
        k = int(self.gk[g])
        return float(self.gC[g] @ x[k] + (self.gD[g] @ u[k] if k < self.N else 0.0))

    def row_values(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        """(c, scale) of every general row at (x, u): C_g x_k + D_g u_k and |C_g| |x_k| +
        |D_g| |u_k| (the C's gval and gscale; terminal rows have D = 0)."""
        xg, ug = x[self.gk], u[self._ku]
        cval = np.einsum("ij,ij->i", self.gC, xg) + np.einsum("ij,ij->i", self.gD, ug)
        sc = np.einsum("ij,ij->i", self._aC, np.abs(xg))
        sc += np.einsum("ij,ij->i", self._aD, np.abs(ug))
        return cval, sc

    def gscale(self, g: int, x, u) -> float:
        k = int(self.gk[g])
        s = float(np.abs(self.gC[g]) @ np.abs(x[k]))
        if k < self.N:
            s += float(np.abs(self.gD[g]) @ np.abs(u[k]))
        return s

    # -- EQP(W) with a pending row --------------------------------------------------------
    def _sweep_cached(self, key, row):
        hit = self._sweeps.get(key)
        if hit is None or hit[0] != self.version:
            hit = (self.version, self.sweep(*row))
            self._sweeps[key] = hit
        return hit[1]

    def _extras(self, rows, lams):
        N = self.N
        eq, er = np.zeros((N + 1, self.nx)), np.zeros((N, self.nu))
        for (k, c, d), lam in zip(rows, lams):
            eq[k] += lam * c
            if k < N:
                er[k] += lam * d
        return eq, er

    def eqp(self, pend=None, lam_p: float = 0.0) -> _Sol:
        """EQP(W) with the pending row's multiplier fixed at lam_p.

        The solution is affine in the multipliers, so it is assembled from passes
        that depend only on the factors and E: y = y_base + y_E + lam_p dy, with
        y_base the pass without multipliers, y_E the homogeneous pass of lam_E^0 =
        S_EE^-1 r_E and dy the direction (the homogeneous pass of a_p + A_E' dlam_E)."""
        self.factor()
        N, nx, nu = self.N, self.nx, self.nu
        E = self.ws.E
        m = len(E)
        if m > self.max_active:
            raise _Fail
        sig = [1 if self.ws.cstate[g] > 0 else -1 for g in E]
        rows = [self.row_of(g, sg) for g, sg in zip(E, sig)]
        sws = [self._sweep_cached(("g", g, sg), r) for g, sg, r in zip(E, sig, rows)]
        sw = [a for a, _ in sws]
        refs = [max(b, 0.0) for _, b in sws]
        prow = self.pend_row(pend) if pend is not None else None
        swp, refp = self.sweep(*prow) if prow is not None else ({}, 0.0)

        def dot(a: dict, b: dict) -> float:
            return float(sum(a[k] @ b[k] for k in a if k in b))

        if self._base is None or self._base[0] != self.version:
            zq, zr = np.zeros((N + 1, nx)), np.zeros((N, nu))
            self._base = (self.version, self.run_pass(zq, zr, hom=False))
        xb, ubase, gb = self._base[1]
        if m == 0:
            L = np.zeros((0, 0))
            lamE0 = np.zeros(0)
            xc, uc, gc = xb, ubase, gb
        else:
            ckey = (self.version, tuple(E), tuple(sig))
            if self._corr is None or self._corr[0] != ckey:
                S = np.array([[dot(a, b) for b in sw] for a in sw]).reshape(m, m)
                rE = np.array([self.h(g, sg, xb, ubase) for g, sg in zip(E, sig)], dtype=float)
                # Cholesky of S_EE in E order; a dependent row is reported
                L = np.zeros((m, m))
                for j in range(m):
                    piv = S[j, j] - L[j, :j] @ L[j, :j]
                    if not piv > DEP_FACTOR * EPS * max(S[j, j], refs[j]):
                        return _Sol(xb, ubase, np.zeros((N, nu)), np.zeros(m), dependent=j)
                    L[j, j] = np.sqrt(piv)
                    for i in range(j + 1, m):
                        L[i, j] = (S[i, j] - L[i, :j] @ L[j, :j]) / L[j, j]
                lamE0 = _bwd(L, _fwd(L, rE))
                dx, du, dg = self.run_pass(*self._extras(rows, lamE0), hom=True)
                self._corr = (ckey, L, lamE0, (xb + dx, ubase + du, gb + dg))
            _, L, lamE0, (xc, uc, gc) = self._corr
        if pend is None:
            return _Sol(xc, uc, gc, lamE0)
        # the pending row: Schur pivot, multiplier rates, direction, violation
        SEp = np.array([dot(a, swp) for a in sw]) if m else np.zeros(0)
        v = _fwd(L, SEp) if m else np.zeros(0)
        dlamE = -_bwd(L, v) if m else np.zeros(0)
        spp = dot(swp, swp)
        kind = pend[0]
        g = pend[1] if kind != "box" else -1
        slack_piv = 0.0
        if kind in ("c", "sb") and int(self.ws.cstate[g]) == 3:
            slack_piv = 1.0 / self.gZ[g]
        if prow is not None:
            eq, er = self._extras(rows + [prow], list(dlamE) + [1.0])
            ddx, ddu, ddg = self.run_pass(eq, er, hom=True)
        else:
            ddx, ddu, ddg = np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N, nu))
        pivot = spp - float(v @ v) + slack_piv
        dependent_p = not (pivot > DEP_FACTOR * EPS * (max(spp, refp) + slack_piv))
        # a dependent pending row does not move the primal iterate (its direction is
        # zero up to round-off, which lam_p would amplify); the multipliers move
        lp = 0.0 if dependent_p else lam_p
        x, u, grad = xc + lp * ddx, uc + lp * ddu, gc + lam_p * ddg
        sol = _Sol(x, u, grad, lamE0 + lam_p * dlamE)
        sol.pivot = pivot
        sol.dependent_p = dependent_p
        sol.dlamE = dlamE
        sol.dx, sol.du, sol.dgrad = ddx, ddu, ddg
        sol.viol = self.pending_violation(pend, x, u, lam_p)
        return sol

    def pending_violation(self, pend, x, u, lam_p: float) -> float:
        """How far the pending row is from met at (x, u) with its multiplier lam_p."""
        qp = self.qp
        kind = pend[0]
        if kind == "box":
            _, k, i, sg = pend
            bound = qp.lbu[k, i] if sg < 0 else qp.ubu[k, i]
            return float(sg * (u[k, i] - bound))
        g = pend[1]
        cs = int(self.ws.cstate[g])
        if kind == "c":
            viol = self.h(g, pend[2], x, u)
            if cs == 3:
                viol -= (lam_p - self.gz[g]) / self.gZ[g]
            return viol
        if abs(cs) == 2:
            return -self.h(g, 1 if cs > 0 else -1, x, u)
        return (self.gz[g] - lam_p) / self.gZ[g]

    # -- members of W: multipliers, rates -------------------------------------------------
    def members(self, sol: _Sol, pend=None, lam_p: float = 0.0):
        """[(kind, index, lam, rate)] of the rows of W that may leave it, in scan order.

        kind: "box" (index (k, i)), "c" (a Schur row or a penalised row, index g),
        "sb" (the slack bound of soft row g)."""
        N = self.N
        out = []
        posE = {g: j for j, g in enumerate(self.ws.E)}
        have_dir = pend is not None
        for k in range(N + 1):
            if k < N:
                for i in range(self.nu):
                    st = int(self.ws.ustate[k, i])
                    if st == 0 or self.ueq[k, i]:
                        continue
                    lam = -st * sol.grad[k, i]
                    rate = -st * sol.dgrad[k, i] if have_dir else 0.0
                    out.append(("box", (k, i), float(lam), float(rate)))
            for g in self.rows_at(k):
                cs = int(self.ws.cstate[g])
                soft = bool(self.gsoft[g])
                own_c = have_dir and pend[0] == "c" and pend[1] == g
                own_sb = have_dir and pend[0] == "sb" and pend[1] == g
                if abs(cs) == 1:
                    j = posE[g]
                    lam = float(sol.lamE[j])
                    rate = float(sol.dlamE[j]) if have_dir else 0.0
                    if not self.geq[g]:
                        out.append(("c", g, lam, rate))
                    if soft:
                        out.append(("sb", g, float(self.gz[g]) - lam, -rate))
                elif abs(cs) == 2:
                    sg = 1 if cs > 0 else -1
                    hv = self.h(g, sg, sol.x, sol.u)
                    lam = float(self.gz[g] + self.gZ[g] * hv - (lam_p if own_sb else 0.0))
                    rate = 0.0
                    if have_dir:
                        kk = int(self.gk[g])
                        dh = sg * (self.gC[g] @ sol.dx[kk])
                        if kk < N:
                            dh += sg * (self.gD[g] @ sol.du[kk])
                        rate = float(self.gZ[g] * dh - (1.0 if own_sb else 0.0))
                    out.append(("c", g, lam, rate))
                elif cs == 0 and soft:
                    lam = float(self.gz[g] - (lam_p if own_c else 0.0))
                    out.append(("sb", g, lam, -1.0 if own_c else 0.0))
        return out

    def _touch(self, g: int) -> None:
        self.kdirty = max(self.kdirty, int(self.gk[g]))

    def drop(self, kind, idx) -> None:
        ws = self.ws
        if kind == "box":
            ws.ustate[idx] = 0
            self.kdirty = max(self.kdirty, idx[0])
            return
        g = idx
        cs = int(ws.cstate[g])
        if kind == "c":
            if abs(cs) == 1:
                ws.cstate[g] = 0
                ws.E.remove(g)
            else:  # penalised -> transient
                ws.cstate[g] = 3
                self._touch(g)
        else:  # slack bound leaves
            if abs(cs) == 1:
                ws.cstate[g] = 2 * cs
                ws.E.remove(g)
                self._touch(g)
            else:  # 0 with its c-side pending
                ws.cstate[g] = 3

    def add(self, pend) -> None:
        ws = self.ws
        if pend[0] == "box":
            _, k, i, sg = pend
            ws.ustate[k, i] = sg
            self.kdirty = max(self.kdirty, k)
            return
        if pend[0] == "c":
            _, g, sg = pend
            if int(ws.cstate[g]) == 3:
                ws.cstate[g] = 2 * sg
                self._touch(g)
            else:
                ws.cstate[g] = sg
                ws.E.append(g)
            return
        _, g = pend
        cs = int(ws.cstate[g])
        if abs(cs) == 2:
            ws.cstate[g] = cs // 2
            ws.E.append(g)
            self._touch(g)
        else:
            ws.cstate[g] = 0

    def forcing(self, pend, sol: _Sol) -> float:
        """The size of the direction's forcing, ||a_p|| + sum_e |dlam_e| ||a_e||: the
        scale of the multiplier rates (the blocking test ignores rates below
        TOL_FACTOR eps of it, round-off of a zero rate)."""
        f = 1.0 if pend[0] == "box" else float(self.gnorm[pend[1]])
        for j, g in enumerate(self.ws.E):
            f += abs(float(sol.dlamE[j])) * float(self.gnorm[g])
        return f

    def penalise(self, g: int, cs: int) -> None:
        """A soft row outside E to the penalty state cs (0 inactive, +-2 penalised)."""
        self.ws.cstate[g] = cs
        self._touch(g)

    # -- the penalty predictor -------------------------------------------------------------
    def predicted_penalties(self, sol: _Sol, flips: np.ndarray) -> list:
        """[(g, new state)] of the predictor's round at the iterate ``sol``: every soft
        row outside E (state 0 or +-2, fewer than PREDICT_FLIPS changes so far) whose
        penalty state disagrees with the iterate -- a side violated (beyond the scan's
        tolerance) where the row is inactive, or the penalised side met with room
        (again beyond it) -- takes the state the iterate asks for, in row order; none
        when a hard row outside W is violated at the iterate."""
        tolf = TOL_FACTOR * EPS
        cs = self.ws.cstate.astype(int)
        cval, sc = self.row_values(sol.x, sol.u)
        vl = np.where(self._flc, self._lc0 - cval, -np.inf)
        vu = np.where(self._fuc, cval - self._uc0, -np.inf)
        out_l = vl > tolf * (sc + self._alc)
        out_u = vu > tolf * (sc + self._auc)
        want = np.where(out_u, 2, np.where(out_l, -2, 0))
        # a penalised row stays while its side is not met with room
        keep_u = (cs == 2) & ~(-vu > tolf * (sc + self._auc))
        keep_l = (cs == -2) & ~(-vl > tolf * (sc + self._alc))
        want = np.where(keep_u, 2, np.where(keep_l, -2, want))
        if np.any(~self.gsoft & (cs == 0) & (out_l | out_u)):
            return []  # a violated hard row is left to the dual method (see predict)
        cand = self.gsoft & ((cs == 0) | (np.abs(cs) == 2)) & (flips < PREDICT_FLIPS)
        idx = np.flatnonzero(cand & (want != cs))
        return [(int(g), int(want[g])) for g in idx]

    def predict(self) -> None:
        """The penalty predictor: before the dual method, rounds of EQP(W) that set the
        penalty state of every soft row outside E at once from the iterate (an inactive
        row with a violated side is penalised on it, a penalised row whose side is met
        with room becomes inactive; :meth:`predicted_penalties`).  It stops when a round
        changes nothing, after PREDICT_ROUNDS rounds, at the cap, or at a round whose
        iterate violates a hard row outside W: that row is left to the dual method from
        the working set as it is (on the infeasible hard row of
        tests/test_mpc_riccati.py the dual method proved infeasibility in 74 iterations
        without the penalties and ran into the cap, 666, from them).  Each round that
        changes states is an iteration.  The dual method then starts from that working
        set (its warm start makes it dual feasible), so the solution and the statuses
        are the method's; the predictor only saves the two iterations a row that binds
        with a positive slack costs the dual method (0 -> +-1 -> +-2), which, for a
        tube bound along the horizon, were most of the step (tests/tube_profile.py)."""
        if not self.gsoft.any():
            return
        flips = np.zeros(self.ng, int)
        for _ in range(PREDICT_ROUNDS):
            if self.it >= self.max_iter:
                return
            sol = self.eqp()
            if sol.dependent >= 0:
                return
            changes = self.predicted_penalties(sol, flips)
            if not changes:
                return
            for g, cs in changes:
                self.penalise(g, cs)
                flips[g] += 1
            self.it += 1

    # -- the most violated row -------------------------------------------------------------
    def most_violated(self, sol: _Sol):
        """The pending row: the largest violation / ||(C_j, D_j)|| (box rows: the
        violation), over the rows outside W, first in scan order on ties.  Scan
        order: stage by stage, the stage's inputs, then its rows (each: slack
        bound, lower side, upper side); the terminal rows last."""
        qp, N, nu = self.qp, self.N, self.nu
        tolf = TOL_FACTOR * EPS
        x, u = sol.x, sol.u
        ws = self.ws
        # box rows
        lo, hi = qp.lbu, qp.ubu
        free = ws.ustate == 0
        vlo = np.where(free & (u < lo), lo - u, 0.0)
        vhi = np.where(free & (u > hi), u - hi, 0.0)
        blo = vlo > tolf * (np.abs(lo) + np.abs(u))
        bhi = vhi > tolf * (np.abs(hi) + np.abs(u))
        vbox = np.where(blo, vlo, np.where(bhi, vhi, 0.0))
        # general rows
        cval, sc = self.row_values(x, u)
        cs = ws.cstate
        nrm = self.gnorm
        pen = (cs == 2) | (cs == -2)
        tr = cs == 3
        s = np.where(tr, self._s3, 0.0)
        vsb = np.zeros(self.ng)
        if pen.any():
            up = cs > 0
            bet = np.where(up, self._uc0, self._lc0)
            hp = np.where(up, cval - bet, bet - cval)
            ok = pen & (-hp > tolf * (sc + np.abs(bet)))
            vsb = np.where(ok, -hp / nrm, vsb)
        if tr.any():
            vsb = np.where(tr & (-s > tolf * np.abs(s)), -s / nrm, vsb)
        cand = (cs == 0) | tr
        vl = np.where(cand & self._flc, (self._lc0 - cval) - s, 0.0)
        vu = np.where(cand & self._fuc, (cval - self._uc0) - s, 0.0)
        vl = np.where(vl > tolf * (sc + self._alc + np.abs(s)), vl / nrm, 0.0)
        vu = np.where(vu > tolf * (sc + self._auc + np.abs(s)), vu / nrm, 0.0)
        nc = qp.nc
        rows3 = np.stack([vsb, vl, vu], axis=1)  # (ng, 3)
        stage_part = rows3[: N * nc].reshape(N, nc * 3)
        scan = np.concatenate(
            [np.concatenate([vbox, stage_part], axis=1).reshape(-1), rows3[N * nc :].reshape(-1)]
        )
        j = int(np.argmax(scan)) if scan.size else 0
        if scan.size == 0 or not scan[j] > 0.0:
            return None
        width = nu + 3 * nc
        if j < N * width:
            k, r = divmod(j, width)
            if r < nu:
                return ("box", k, r, -1 if blo[k, r] else 1)
            g, slot = divmod(r - nu, 3)
            g += k * nc
        else:
            g, slot = divmod(j - N * width, 3)
            g += N * nc
        if slot == 0:
            return ("sb", g)
        return ("c", g, -1 if slot == 1 else 1)

    # -- outputs --------------------------------------------------------------------------
    def result(self, sol: _Sol | None, status: int) -> OCPResult:
        qp, N = self.qp, self.N
        ws = self.ws
        u = np.zeros((N, self.nu)) if sol is None else sol.u.copy()
        if not np.all(np.isfinite(u)):
            u = np.zeros((N, self.nu))
        u = np.minimum(np.maximum(u, qp.lbu), qp.ubu)
        if status == OK:
            x = sol.x.copy()
            u[ws.ustate < 0] = qp.lbu[ws.ustate < 0]
            u[ws.ustate > 0] = qp.ubu[ws.ustate > 0]
        else:
            x = simulate(qp, u)
        if not np.all(np.isfinite(x)):
            x = np.zeros_like(x)
        s = np.zeros(self.ng)
        lam_u = np.zeros((N, self.nu))
        lam_c = np.zeros(self.ng)
        if sol is not None and status == OK:
            for k in range(N):
                for i in range(self.nu):
                    if ws.ustate[k, i] != 0:
                        lam_u[k, i] = -sol.grad[k, i]
            for j, g in enumerate(ws.E):
                lam_c[g] = (1 if ws.cstate[g] > 0 else -1) * sol.lamE[j]
            for g in range(self.ng):
                cs = int(ws.cstate[g])
                if abs(cs) == 2:
                    sg = 1 if cs > 0 else -1
                    s[g] = self.h(g, sg, x, u)
                    lam_c[g] = sg * (self.gz[g] + self.gZ[g] * s[g])
        out_ws = ws.copy()
        out_ws.u = u.copy()
        out_ws.x = x.copy()
        out_ws.warm = status != SOLVER_FAILED
        if status == SOLVER_FAILED:
            out_ws = init_state(N, self.nx, self.nu, qp.nc, qp.ncN)
        return OCPResult(u, x, s, lam_u, lam_c, status, self.it, out_ws)

    # -- the method ------------------------------------------------------------------------
    def run(self) -> OCPResult:
        tolf = TOL_FACTOR * EPS
        sol = None
        try:
            self.predict()
            # warm start: dual feasibility by rounds of drops
            while True:
                sol = self.eqp()
                if sol.dependent >= 0:
                    if self.it >= self.max_iter:
                        return self.result(sol, MAX_ITER)
                    self.drop("c", self.ws.E[sol.dependent])
                    self.it += 1
                    continue
                mem = self.members(sol)
                scale = max([abs(m[2]) for m in mem], default=0.0)
                wrong = [m for m in mem if m[2] < -tolf * scale]
                if not wrong:
                    break
                if self.it >= self.max_iter:
                    return self.result(sol, MAX_ITER)
                for kind, idx, _, _ in wrong:
                    if kind == "sb" and abs(int(self.ws.cstate[idx])) == 0:
                        continue  # cannot happen (lam = z >= 0)
                    self.drop(kind, idx)
                self.it += 1
            # Goldfarb-Idnani
            while True:
                pend = self.most_violated(sol)
                if pend is None:
                    return self.result(sol, OK)
                lam_p = 0.0
                while True:
                    psol = self.eqp(pend, lam_p)
                    if psol.dependent >= 0:
                        # numerically dependent Schur rows: drop one (a safeguard)
                        if self.it >= self.max_iter:
                            return self.result(psol, MAX_ITER)
                        self.drop("c", self.ws.E[psol.dependent])
                        self.it += 1
                        continue
                    if self.it >= self.max_iter:
                        return self.result(psol, MAX_ITER)
                    self.it += 1
                    mem = self.members(psol, pend, lam_p)
                    # rates below TOL_FACTOR eps of the forcing's size are round-off
                    rscale = max([abs(m[3]) for m in mem], default=0.0)
                    rscale = max(rscale, self.forcing(pend, psol))
                    t_d, block = np.inf, None
                    for kind, idx, lam, rate in mem:
                        if rate < -tolf * rscale:
                            t = max(lam, 0.0) / -rate
                            if t < t_d:
                                t_d, block = t, (kind, idx)
                    t_f = np.inf
                    if not psol.dependent_p:
                        t_f = max(psol.viol, 0.0) / psol.pivot
                    if block is None and not np.isfinite(t_f):
                        return self.result(psol, INFEASIBLE)
                    if t_f <= t_d:
                        self.add(pend)
                        break
                    lam_p += t_d
                    self.drop(*block)
                sol = self.eqp()
                while sol.dependent >= 0:  # (a safeguard against round-off)
                    if self.it >= self.max_iter:
                        return self.result(sol, MAX_ITER)
                    self.drop("c", self.ws.E[sol.dependent])
                    self.it += 1
                    sol = self.eqp()
        except _Fail:
            return self.result(None, SOLVER_FAILED)


def _checks(qp: OCPQP) -> bool:
    """The C's input checks (True = valid)."""
    fin = [qp.A, qp.B, qp.b, qp.Q, qp.q, qp.R, qp.r, qp.P, qp.p, qp.x0, qp.lbu, qp.ubu]
    fin += [qp.C, qp.D, qp.CN, qp.z, qp.Z, qp.zN, qp.ZN]
    if not all(np.all(np.isfinite(a)) for a in fin):
        return False
    if np.any(qp.lbu > qp.ubu):
        return False
    for lc, uc, soft, z, Z in (
        (qp.lc, qp.uc, qp.soft, qp.z, qp.Z),
        (qp.lcN, qp.ucN, qp.softN, qp.zN, qp.ZN),
    ):
        if np.any(np.isnan(lc)) or np.any(np.isnan(uc)):
            return False
        if np.any(lc > uc) or np.any(lc == np.inf) or np.any(uc == -np.inf):
            return False
        if np.any(soft & ((z < 0) | ~(Z > 0))):
            return False
    return True


def _safe_u(lbu: np.ndarray, ubu: np.ndarray) -> np.ndarray:
    lo, hi = np.asarray(lbu, float), np.asarray(ubu, float)
    flo, fhi = np.isfinite(lo), np.isfinite(hi)
    u = np.zeros(lo.shape)
    ok = flo & fhi & (lo <= hi)
    u[ok] = np.minimum(np.maximum(0.0, lo[ok]), hi[ok])
    u[~ok & flo] = lo[~ok & flo]
    u[~ok & ~flo & fhi] = hi[~ok & ~flo & fhi]
    return u


def solve(
    qp: OCPQP,
    ws: WorkingSet | None = None,
    max_iter: int | None = None,
    max_active: int | None = None,
    method: str = "schur",
    max_handed: int | None = None,
) -> OCPResult:
    """Solve the OCP QP (see the module docstring); the arguments mirror ``..._ocp_solve``.

    ``ws``: a :class:`WorkingSet` (warm when ``.warm``; not modified) or None
    (cold).  ``max_iter`` defaults to :func:`default_max_iter`; ``max_active``
    (the C's SE23_OCP_MAX_ACTIVE, the capacity of the set E) to N nu;
    ``max_handed`` (method "eliminate", the C's SE23_OCP_MAX_HANDED) caps the rows
    handed down to one stage (None: unlimited; more is SOLVER_FAILED).
    """
    if not isinstance(qp, OCPQP):
        raise ConfigError("solve.qp", "an OCPQP", type(qp).__name__)
    N, nx, nu, nc, ncN = qp.N, qp.nx, qp.nu, qp.nc, qp.ncN
    if max_iter is None:
        max_iter = default_max_iter(N, nu, nc, ncN)
    if max_active is None:
        max_active = N * nu
    cold = init_state(N, nx, nu, nc, ncN)
    if ws is not None and (
        ws.ustate.shape != (N, nu) or ws.cstate.shape != (N * nc + ncN,) or not ws.warm
    ):
        ws = None
    if not _checks(qp) or int(max_iter) < 0:
        u = _safe_u(qp.lbu, qp.ubu)
        keep = cold if ws is None else ws.copy()
        return OCPResult(
            u, np.zeros((N + 1, nx)), np.zeros(qp.ng), np.zeros((N, nu)), np.zeros(qp.ng),
            INVALID_INPUT, 0, keep,
        )  # fmt: skip
    w = cold if ws is None else ws.copy()
    # sanitise: fixed inputs sit at lbu; transient rows start inactive; E = the +-1 rows
    w.ustate[(qp.lbu == qp.ubu)] = -1
    w.cstate[w.cstate == 3] = 0
    _, _, _, lcg, ucg, softg, _, _ = qp.rows()
    bad = ((w.cstate < 0) & ~np.isfinite(lcg)) | ((w.cstate > 0) & ~np.isfinite(ucg))
    bad |= (np.abs(w.cstate) == 2) & ~softg
    w.cstate[bad] = 0
    E = [g for g in w.E if abs(int(w.cstate[g])) == 1]
    E += [g for g in range(w.cstate.size) if abs(int(w.cstate[g])) == 1 and g not in E]
    w.E = E
    if method == "eliminate":
        from se23gen.ocp_qp.eliminating import _EliminatingSolver

        cap = None if max_handed is None else int(max_handed)
        return _EliminatingSolver(qp, w, int(max_iter), int(max_active), max_handed=cap).run()
    if method != "schur":
        raise ConfigError("solve.method", '"schur" | "eliminate"', method)
    return _Solver(qp, w, int(max_iter), int(max_active)).run()
