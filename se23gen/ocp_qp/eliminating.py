"""The dual active-set method with the rows of E eliminated inside the recursion.

The same method as :mod:`se23gen.ocp_qp.solver` (the same working sets, scan,
steps and statuses), with one change of machinery: the rows of the working
set held as equalities (E) are not imposed through the Schur complement of
their sweeps but eliminated stage by stage inside the Riccati factorisation
(:mod:`se23gen.ocp_qp.eq_riccati`: a stage absorbs the rows it can with its
free inputs and hands the rest down to the stage before it as constraints on
its state).  The factors then depend on E too, so a row joining or leaving E at
stage k refactors the stages <= k, like a box row does; every pass is O(N)
whatever the size of E, and the multipliers of E come out of a forward sweep.

* the pending row's direction is one homogeneous pass with the row's gradient
  as its only forcing: it gives the primal direction and, as the multipliers of
  that pass, the rates of the multipliers of E; the pivot is -a_p' d (plus
  1 / Z for a transient soft row);
* whether the pending row depends on W is decided by the factorisation of
  W + p (rows left over at stage 0, where x_0 is given, are dependent); when
  the full step is taken, that factorisation is the next one;
* a dependent set on entry (a shifted warm start) drops the newest row of E
  that the stage-0 leftover combines.

Status: tested against the Schur method and the tight references
(tests/test_ocp_qp.py); the C (templates/se23_ocp_elim.c.j2, render(method="eliminate"))
takes the same steps (tests/test_ocp_codegen.py).  No refinement when E is empty
(the plain Riccati pass, its gradient from the adjoints).  Known limitation: the
dependence test (rows left at stage 0) misses a numerically dependent set that
the Schur pivot test catches (a shifted warm start of the N = 100 closed loop
with xi_v rows: 844 iterations against 10; see the package docstring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from se23gen.ocp_qp.eq_riccati import RANK_FACTOR, pivoted_qr
from se23gen.ocp_qp.problem import DEP_FACTOR, EPS, lower_sym
from se23gen.ocp_qp.solver import _chol, _Fail, _Sol, _Solver

#: the relative strength below which a row's coupling to a stage's free inputs is
#: not used to absorb it there (it is handed down; iterative refinement restores
#: exactness); absorbing a coupling of 1e-9 gave gains of 5e8 and lost 8 digits
WEAK_FACTOR = 1e-6
#: refinement passes at most, and the residual (relative, in units of eps) they stop at
#: (C: ..._OCP_REFINE_MAX, ..._OCP_REFINE_FACTOR; 450 eps = 1e-13 in double)
REFINE_MAX = 4
REFINE_FACTOR = 450.0
REFINE_TOL = REFINE_FACTOR * EPS


@dataclass
class _EStage:
    """What stage k keeps: the box split, the Q-function, the rows' split and the feedback."""

    F: np.ndarray  # free inputs
    X: np.ndarray  # fixed inputs
    ub: np.ndarray  # (nX,) their values
    Pn: np.ndarray  # (nx, nx) P_{k+1}
    M: np.ndarray  # (nu, nu) R~ + B'P B
    G: np.ndarray  # (nu, nx) S~ + B'P A
    qt: np.ndarray  # (nx,) q + penalty + S~_X' ub
    rt: np.ndarray  # (nu,) r + penalty + R~_:X ub
    r0: np.ndarray  # (nu,) r + penalty
    cB: np.ndarray  # (nx,) B_X ub
    own: list  # E rows of the stage (flat indices, index order)
    sig: np.ndarray  # their sides
    Gamma: np.ndarray  # (m, nx) stacked rows' x part: [sigma C_own; H_{k+1} A]
    Delta: np.ndarray  # (m, nu) u part (all inputs): [sigma D_own; H_{k+1} B]
    Qf: np.ndarray  # (nf, nf)
    R11: np.ndarray
    R12: np.ndarray
    perm: np.ndarray
    rho: int
    Zproj: np.ndarray  # (nf, nf) Z (Z' M_FF Z)^-1 Z'
    K: np.ndarray  # (nf, nx)
    H: np.ndarray  # (mh, nx) handed down to stage k - 1
    T: np.ndarray  # (mh, rho)
    origin: np.ndarray  # (mh,) the newest row of E (flat index) each handed-down row combines
    P: np.ndarray  # P_k
    inexact: bool  # a weak coupling was handed down here


class _EliminatingSolver(_Solver):
    def __init__(self, *args, max_handed: int | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        #: the capacity of the rows handed down to one stage (the C's
        #: ..._OCP_MAX_HANDED; None: unlimited); more is _Fail (SOLVER_FAILED)
        self.max_handed = max_handed
        self._term = None
        self._dependent = -1
        self._trial = None  # (key, stages, dependent origin) of W + pending

    # -- factorisation ---------------------------------------------------------------
    def _own(self, k: int, cstate, Epos):
        own = [g for g in self.rows_at(k) if abs(int(cstate[g])) == 1]
        sig = np.array([1 if cstate[g] > 0 else -1 for g in own], dtype=float)
        return own, sig, np.array(own, dtype=int)

    def _terminal(self, cstate, Epos):
        dQN, _, _, dqN, _ = self.penalty(self.N, cstate)
        own, sig, org = self._own(self.N, cstate, Epos)
        HN = sig[:, None] * self.gC[own] if own else np.zeros((0, self.nx))
        if self.max_handed is not None and HN.shape[0] > self.max_handed:
            raise _Fail
        return self.qp.P + dQN, self.qp.p + dqN, own, sig, HN, org

    def _build(self, kd: int, ustate, cstate, E, stages):
        """Stages kd..0 of the factorisation for (ustate, cstate, E), the stages above
        kd taken from ``stages``; returns (new stage list, terminal, dependent origin or -1)."""
        qp, N, nx, nu = self.qp, self.N, self.nx, self.nu
        Epos = {g: j for j, g in enumerate(E)}
        out = list(stages)
        term = self._term if kd < N and self._term is not None else None
        if kd >= N or term is None:
            term = self._terminal(cstate, Epos)
            kd = N - 1
        if kd == N - 1:
            P, H, Horg = term[0], term[4], term[5]
        else:
            nxt = out[kd + 1]
            P, H, Horg = nxt.P, nxt.H, nxt.origin
        for k in range(kd, -1, -1):
            A, B = qp.A[k], qp.B[k]
            dQ, S, dR, dq, dr = self.penalty(k, cstate)
            PB = P @ B
            Rt = qp.R[k] + dR
            M = Rt + B.T @ PB
            G = S + PB.T @ A
            st_k = ustate[k]
            F = np.flatnonzero(st_k == 0)
            X = np.flatnonzero(st_k != 0)
            ub = np.where(st_k < 0, qp.lbu[k], np.where(st_k > 0, qp.ubu[k], 0.0))[X]
            own, sig, org = self._own(k, cstate, Epos)
            Gamma = np.vstack([sig[:, None] * self.gC[own], H @ A]) if own else H @ A
            Dfull = np.vstack([sig[:, None] * self.gD[own], H @ B]) if own else H @ B
            Gamma = Gamma.reshape(-1, nx)
            Dfull = Dfull.reshape(-1, nu)
            origin = np.concatenate([org, Horg]).astype(int)
            DF = Dfull[:, F]
            # the rank test's scale: the size each row's u-part would have without
            # cancellation (a handed-down row's H B can cancel to round-off: then it
            # is a state row, not one the inputs can absorb)
            bnorm = float(np.linalg.norm(B))
            sizes = np.concatenate([
                np.linalg.norm(Dfull[: len(own)], axis=1),
                np.linalg.norm(H, axis=1) * bnorm,
            ])  # fmt: skip
            # scaled pivoting: a row is absorbed only where its u-part, orthogonal to
            # the rows absorbed before it, keeps WEAK_FACTOR of its uncancelled size;
            # a weaker coupling is handed down (the refinement makes up the rest)
            safe = np.where(sizes > 0.0, sizes, 1.0)
            Ds = np.where(sizes > 0.0, 1.0, 0.0)[None, :] * (DF.T / safe[None, :])
            Qf, Rs, perm, rho = pivoted_qr(Ds, WEAK_FACTOR)
            Rf = Rs * safe[perm][None, :]
            # a coupling handed down that was not round-off: the passes need refinement
            rest = Rs[rho:, rho:]
            inexact = bool(rest.size) and float(np.max(np.abs(rest))) > RANK_FACTOR * EPS
            R11, R12 = Rf[:rho, :rho], Rf[:rho, rho:]
            sel, dep = perm[:rho], perm[rho:]
            Y, Z = Qf[:, :rho], Qf[:, rho:]
            MFF = M[np.ix_(F, F)]
            Kp = -Y @ np.linalg.solve(R11.T, Gamma[sel]) if rho else np.zeros((F.size, nx))
            if Z.shape[1]:
                Lz = _chol(Z.T @ MFF @ Z)  # _Fail: not positive definite on the free space
                Zi = np.linalg.solve(Lz, Z.T)
                Zproj = Zi.T @ Zi
            else:
                Zproj = np.zeros((F.size, F.size))
            GF = G[F]
            K = Kp - Zproj @ (MFF @ Kp + GF)
            T = np.linalg.solve(R11, R12).T if rho else np.zeros((dep.size, 0))
            Hk = Gamma[dep] - T @ Gamma[sel]
            if self.max_handed is not None and Hk.shape[0] > self.max_handed:
                raise _Fail
            horg = origin[dep].copy()
            for i in range(dep.size):  # the newest row of E each combination takes in
                for j in np.flatnonzero(np.abs(T[i]) > 0):
                    if Epos[int(origin[sel[j]])] > Epos[int(horg[i])]:
                        horg[i] = origin[sel[j]]
            Pk = np.zeros((nx, nx))
            if k > 0:
                Pk = qp.Q[k] + dQ + A.T @ P @ A + GF.T @ K + K.T @ GF + K.T @ MFF @ K
                Pk = lower_sym(np.tril(0.5 * (Pk + Pk.T)))
            qt = qp.q[k] + dq + S[X].T @ ub
            rt = qp.r[k] + dr + Rt[:, X] @ ub
            out[k] = _EStage(
                F, X, ub, P, M, G, qt, rt, qp.r[k] + dr, B[:, X] @ ub, own, sig, Gamma, Dfull,
                Qf, R11, R12, perm, rho, Zproj, K, Hk, T, horg, Pk, inexact,
            )  # fmt: skip
            P, H, Horg = Pk, Hk, horg
        dependent = -1
        if out[0].H.shape[0]:  # rows left at stage 0: drop the newest they combine
            dependent = max(Epos[int(g)] for g in out[0].origin)
        return out, term, dependent

    def factor(self) -> None:
        kd = self.kdirty
        if kd < 0:
            return
        self.version += 1
        self.kdirty = -1
        if kd >= self.N:
            self._term = None
        self.stages, self._term, self._dependent = self._build(
            kd, self.ws.ustate, self.ws.cstate, self.ws.E, self.stages
        )

    # -- passes --------------------------------------------------------------------------
    def run_pass(self, eq, er, hom: bool, rrhs=None):
        """(x, u, grad, nu_E by flat row) of EQP(W) with extra gradients eq, er, made
        exact by iterative refinement (see :meth:`_pass`)."""
        x, u, nus, grad = self._pass(eq, er, hom, rrhs)
        if not self.ws.E:  # no rows held: the plain Riccati pass, exact as it stands
            return x, u, grad, nus
        # refined whenever the exact residuals are not small: after a weak coupling
        # was handed down, and where a strong but ill-conditioned absorption (gains
        # of 1e6 on the xi_v rows) cost digits
        for _ in range(REFINE_MAX):
            lam, ru, rrow, grad, small = self._residuals(x, u, nus, eq, er, hom, rrhs)
            if small:
                break
            dx, du, dnu, _ = self._pass(np.zeros_like(eq), ru, True, rrow)
            x, u = x + dx, u + du
            nus = {g: nus.get(g, 0.0) + dnu.get(g, 0.0) for g in set(nus) | set(dnu)}
        else:
            lam, ru, rrow, grad, small = self._residuals(x, u, nus, eq, er, hom, rrhs)
        return x, u, grad, nus

    def _residuals(self, x, u, nus, eq, er, hom, rrhs):
        """The costates from x-stationarity (exact by construction), then the residuals
        left: u-stationarity on the free inputs, the rows of E; the box multipliers."""
        qp, N, nx, nu = self.qp, self.N, self.nx, self.nu
        stages, term = self.stages, self._term
        lam = np.zeros((N + 1, nx))
        ru = np.zeros((N, nu))
        grad = np.zeros((N, nu))
        rrow = {}
        # the residuals against the largest term of their kind over the horizon (a
        # component whose own terms all vanish is judged on that scale, not its own)
        worst = {"u": 0.0, "u_size": 0.0, "row": 0.0, "row_size": 0.0}

        def row_res(g, s, k, xk, uk):
            val = s * (self.gC[g] @ xk + (self.gD[g] @ uk if k < N else 0.0))
            rhs = (0.0 if hom else s * self.beta(g, int(s))) + (rrhs.get(g, 0.0) if rrhs else 0.0)
            size = abs(s) * (
                np.abs(self.gC[g]) @ np.abs(xk)
                + (np.abs(self.gD[g]) @ np.abs(uk) if k < N else 0.0)
            ) + abs(rhs)
            r = rhs - val
            rrow[g] = r
            worst["row"] = max(worst["row"], abs(r))
            worst["row_size"] = max(worst["row_size"], size)

        PN, pN, ownN, sigN = term[0], term[1], term[2], term[3]
        lamN = PN @ x[N] + (eq[N] if hom else eq[N] + pN)
        for g, s in zip(ownN, sigN):
            lamN = lamN + s * self.gC[g] * nus.get(g, 0.0)
            row_res(g, s, N, x[N], None)
        lam[N] = lamN
        for k in range(N - 1, -1, -1):
            st = stages[k]
            A, B = qp.A[k], qp.B[k]
            dQ, S, dR, dq, dr = self.penalty(k, self.ws.cstate)
            Rt = qp.R[k] + dR
            gu = Rt @ u[k] + S @ x[k] + er[k] + B.T @ lam[k + 1]
            gx = (qp.Q[k] + dQ) @ x[k] + S.T @ u[k] + eq[k] + A.T @ lam[k + 1]
            # the size of the terms, a penalised row's counted as Z |d| (|c||x| + |d||u|)
            size = np.abs(qp.R[k]) @ np.abs(u[k]) + np.abs(er[k])
            size = size + np.abs(B.T) @ np.abs(lam[k + 1])
            for g in self.rows_at(k):
                if abs(int(self.ws.cstate[g])) == 2:
                    ad = np.abs(self.gD[g])
                    hs = self._aC[g] @ np.abs(x[k]) + ad @ np.abs(u[k])
                    size = size + self.gZ[g] * ad * hs
            if not hom:
                gu = gu + qp.r[k] + dr
                gx = gx + qp.q[k] + dq
                size = size + np.abs(qp.r[k] + dr)
            for g, s in zip(st.own, st.sig):
                v = nus.get(g, 0.0)
                gu = gu + s * self.gD[g] * v
                gx = gx + s * self.gC[g] * v
                size = size + np.abs(self.gD[g] * v)
                row_res(g, s, k, x[k], u[k])
            lam[k] = gx
            ru[k, st.F] = gu[st.F]
            grad[k, st.X] = gu[st.X]
            if st.F.size:
                worst["u"] = max(worst["u"], float(np.max(np.abs(gu[st.F]))))
                worst["u_size"] = max(worst["u_size"], float(np.max(size[st.F])))
        small = (
            worst["u"] <= REFINE_TOL * worst["u_size"]
            and worst["row"] <= REFINE_TOL * worst["row_size"]
        )
        return lam, ru, rrow, grad, small

    def _pass(self, eq, er, hom: bool, rrhs=None):
        """(x, u, nu_E by flat row, grad): one backward and forward sweep of the factors,
        with extra gradients eq, er; ``rrhs`` (hom only) adds right-hand sides to the rows
        of E.  Exact unless a weak coupling was handed down (WEAK_FACTOR).  ``grad`` (the
        Lagrangian's gradient on the fixed inputs, M u + G x + q_u from the adjoints) is
        that of the pass when E is empty (else the residuals' is used)."""
        qp, N, nx, nu = self.qp, self.N, self.nx, self.nu
        stages = self.stages
        term = self._term
        pN, ownN, sigN = term[1], term[2], term[3]
        p = eq[N] if hom else eq[N] + pN
        if hom:
            h = np.array([rrhs.get(g, 0.0) if rrhs else 0.0 for g in ownN], dtype=float)
        else:
            h = self._betas(ownN, sigN)
        ps = [None] * (N + 1)
        ps[N] = p
        kks, qus, qfull = [None] * N, [None] * N, [None] * N
        for k in range(N - 1, -1, -1):
            st = stages[k]
            A, B = qp.A[k], qp.B[k]
            c = np.zeros(nx) if hom else qp.b[k] + st.cB
            w = p + st.Pn @ c
            qx = (eq[k] if hom else eq[k] + st.qt) + A.T @ w
            quf = (er[k] if hom else er[k] + st.rt) + B.T @ w
            Hn = self._handed(k, stages, term)
            if st.own:
                if hom:
                    g_own = np.array([rrhs.get(g, 0.0) if rrhs else 0.0 for g in st.own])
                else:
                    g_own = self._own_rhs(st)
                gamma = np.concatenate([g_own, h - Hn @ c])
            else:
                gamma = h - Hn @ c
            sel, dep = st.perm[: st.rho], st.perm[st.rho :]
            Y = st.Qf[:, : st.rho]
            qu = quf[st.F]
            MFF = st.M[np.ix_(st.F, st.F)]
            kp = Y @ np.linalg.solve(st.R11.T, gamma[sel]) if st.rho else np.zeros(st.F.size)
            kk = kp - st.Zproj @ (MFF @ kp + qu)
            GF = st.G[st.F]
            p = qx + st.K.T @ qu + GF.T @ kk + st.K.T @ MFF @ kk
            h = gamma[dep] - st.T @ gamma[sel]
            ps[k], kks[k], qus[k], qfull[k] = p, kk, qu, quf
        x = np.zeros((N + 1, nx))
        u = np.zeros((N, nu))
        if not hom:
            x[0] = qp.x0
        for k in range(N):
            st = stages[k]
            if not hom:
                u[k, st.X] = st.ub
            u[k, st.F] = st.K @ x[k] + kks[k]
            x[k + 1] = qp.A[k] @ x[k] + qp.B[k] @ u[k]
            if not hom:
                x[k + 1] += qp.b[k]
        grad = np.zeros((N, nu))
        for k in range(N):
            st = stages[k]
            if st.X.size:
                g_k = st.M[:, st.F] @ u[k, st.F] + st.G @ x[k] + qfull[k]
                grad[k, st.X] = g_k[st.X]
        # the multipliers, forward from stage 0 (nothing handed down to it)
        lam = {}
        mu_dep = np.zeros(0)
        for k in range(N):
            st = stages[k]
            F = st.F
            MFF = st.M[np.ix_(F, F)]
            gu = MFF @ u[k, F] + st.G[F] @ x[k] + qus[k]
            if st.rho:
                Y = st.Qf[:, : st.rho]
                mu_sel = -np.linalg.solve(st.R11, Y.T @ gu + st.R12 @ mu_dep)
            else:
                mu_sel = np.zeros(0)
            mu = np.zeros(st.perm.size)
            mu[st.perm[: st.rho]] = mu_sel
            mu[st.perm[st.rho :]] = mu_dep
            m_own = len(st.own)
            for g, v in zip(st.own, mu[:m_own]):
                lam[g] = float(v)
            mu_dep = mu[m_own:]
        for g, v in zip(term[2], mu_dep):
            lam[g] = float(v)
        return x, u, lam, grad

    def _betas(self, own, sig) -> np.ndarray:
        return np.array([s * self.beta(g, int(s)) for g, s in zip(own, sig)], dtype=float)

    def _own_rhs(self, st: _EStage) -> np.ndarray:
        """sigma beta - sigma D_X ub of the stage's own rows."""
        r = self._betas(st.own, st.sig)
        if st.X.size:
            r = r - st.sig * (self.gD[st.own][:, st.X] @ st.ub)
        return r

    def _handed(self, k: int, stages, term) -> np.ndarray:
        if k == self.N - 1:
            return term[4]
        return stages[k + 1].H

    # -- EQP(W) with a pending row --------------------------------------------------------
    def _lam_vec(self, lam: dict) -> np.ndarray:
        return np.array([lam.get(g, 0.0) for g in self.ws.E], dtype=float)

    def _joins_E(self, pend) -> bool:
        kind = pend[0]
        if kind == "box":
            return True
        cs = int(self.ws.cstate[pend[1]])
        if kind == "c":
            return cs == 0
        return abs(cs) == 2  # a slack bound joining a penalised row: the row is held

    def _trial_dependent(self, pend) -> bool:
        """Whether W + pend leaves rows at stage 0 (the pending row depends on W)."""
        key = (self.version, pend)
        if self._trial is not None and self._trial[0] == key:
            return self._trial[3] >= 0
        ustate, cstate = self.ws.ustate.copy(), self.ws.cstate.copy()
        E = list(self.ws.E)
        if pend[0] == "box":
            _, k, i, sg = pend
            ustate[k, i] = sg
        elif pend[0] == "c":
            _, g, sg = pend
            cstate[g] = sg
            E.append(g)
            k = int(self.gk[g])
        else:
            g = pend[1]
            cstate[g] = int(cstate[g]) // 2
            E.append(g)
            k = int(self.gk[g])
        try:
            stages, term, dep = self._build(min(k, self.N), ustate, cstate, E, self.stages)
        except _Fail:
            stages, term, dep = None, None, len(E) - 1
        self._trial = (key, stages, term, dep, ustate, cstate, E)
        return dep >= 0

    def add(self, pend) -> None:
        trial = self._trial
        super().add(pend)
        if pend[0] != "box":
            g = pend[1]
            self.kdirty = max(self.kdirty, int(self.gk[g]))
        if (
            trial is not None
            and trial[0] == (self.version, pend)
            and trial[1] is not None
            and trial[3] < 0
            and self._joins_E_done(trial)
        ):
            self.stages, self._term = trial[1], trial[2]
            self.version += 1
            self.kdirty = -1
            self._dependent = -1
        self._trial = None

    def _joins_E_done(self, trial) -> bool:
        return (
            np.array_equal(trial[4], self.ws.ustate)
            and np.array_equal(trial[5], self.ws.cstate)
            and list(trial[6]) == list(self.ws.E)
        )

    def penalise(self, g: int, cs: int) -> None:
        super().penalise(g, cs)
        self._trial = None

    def drop(self, kind, idx) -> None:
        super().drop(kind, idx)
        if kind != "box":
            self.kdirty = max(self.kdirty, int(self.gk[idx]))
        self._trial = None

    def eqp(self, pend=None, lam_p: float = 0.0) -> _Sol:
        self.factor()
        N, nx, nu = self.N, self.nx, self.nu
        E = self.ws.E
        m = len(E)
        if m > self.max_active:
            raise _Fail
        if self._dependent >= 0:
            xb = np.zeros((N + 1, nx))
            return _Sol(xb, np.zeros((N, nu)), np.zeros((N, nu)), np.zeros(m),
                        dependent=self._dependent)  # fmt: skip
        if self._base is None or self._base[0] != self.version:
            zq, zr = np.zeros((N + 1, nx)), np.zeros((N, nu))
            self._base = (self.version, self.run_pass(zq, zr, hom=False))
        xb, ub_, gb, lamb = self._base[1]
        lamE0 = self._lam_vec(lamb)
        if pend is None:
            return _Sol(xb, ub_, gb, lamE0)
        prow = self.pend_row(pend)
        kind = pend[0]
        g = pend[1] if kind != "box" else -1
        slack_piv = 0.0
        if kind in ("c", "sb") and int(self.ws.cstate[g]) == 3:
            slack_piv = 1.0 / self.gZ[g]
        if prow is not None:
            eq, er = self._extras([prow], [1.0])
            ddx, ddu, ddg, dlam = self.run_pass(eq, er, hom=True)
            kp, cp, dp = prow
            ad = float(cp @ ddx[kp] + (dp @ ddu[kp] if kp < N else 0.0))
            dlamE = self._lam_vec(dlam)
        else:
            ddx, ddu, ddg = np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N, nu))
            ad, dlamE = 0.0, np.zeros(m)
        pivot = -ad + slack_piv
        if prow is not None and self._joins_E(pend):
            dependent_p = self._trial_dependent(pend) or not pivot > 0.0
        else:
            dependent_p = not (pivot > DEP_FACTOR * EPS * (abs(ad) + slack_piv))
        lp = 0.0 if dependent_p else lam_p
        x, u, grad = xb + lp * ddx, ub_ + lp * ddu, gb + lam_p * ddg
        sol = _Sol(x, u, grad, lamE0 + lam_p * dlamE)
        sol.pivot = pivot
        sol.dependent_p = dependent_p
        sol.dlamE = dlamE
        sol.dx, sol.du, sol.dgrad = ddx, ddu, ddg
        sol.viol = self.pending_violation(pend, x, u, lam_p)
        return sol
