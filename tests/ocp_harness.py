"""Helpers of tests/test_ocp_qp.py and tests/test_ocp_codegen.py: seeded OCP QP
instances, a tight Clarabel reference of the sparse form, a direct KKT check,
and the closed-loop MPC problems of the project's model.

Not a test module (no ``test_`` prefix).  Everything is seeded.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from se23gen import ocp_qp as oq

# --------------------------------------------------------------------------------------
# Random problems
# --------------------------------------------------------------------------------------


def _spd(rng, n, lo=-2.0, hi=1.0, psd=False):
    Qm, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = 10.0 ** rng.uniform(lo, hi, n)
    if psd and n > 1:
        ev[rng.random(n) < 0.3] = 0.0
    return (Qm * ev) @ Qm.T


def random_ocp(
    rng: np.random.Generator,
    *,
    N=None,
    nx=None,
    nu=None,
    nc=None,
    ncN=None,
    soft_frac=0.3,
    active=0.5,
    infeasible=False,
    tight=1.0,
) -> oq.OCPQP:
    """A random OCP QP that is feasible by construction (unless ``infeasible``).

    A feasible input sequence u_f inside the box is drawn first and simulated;
    general rows get bounds that x_f, u_f meet, with ``active`` of the sides
    pulled in past the unconstrained minimiser (so they bind).  ``infeasible``:
    one hard row gets a bound no input can meet (a state row of stage 1 that
    the inputs cannot move, moved past x_f's value... made unreachable).
    """
    N = int(rng.integers(1, 9)) if N is None else N
    nx = int(rng.integers(1, 6)) if nx is None else nx
    nu = int(rng.integers(1, 4)) if nu is None else nu
    nc = int(rng.integers(0, 3)) if nc is None else nc
    ncN = int(rng.integers(0, 3)) if ncN is None else ncN
    A = np.empty((N, nx, nx))
    for k in range(N):
        M = rng.standard_normal((nx, nx))
        rho = max(1e-9, np.max(np.abs(np.linalg.eigvals(M))))
        A[k] = M / rho * rng.uniform(0.5, 1.1)
    B = rng.standard_normal((N, nx, nu))
    b = rng.standard_normal((N, nx)) * (rng.random() < 0.5) * 0.3
    Q = np.array([_spd(rng, nx, psd=True) for _ in range(N)])
    R = np.array([_spd(rng, nu) for _ in range(N)])
    P = _spd(rng, nx, psd=True)
    q = rng.standard_normal((N, nx)) * 0.5
    r = rng.standard_normal((N, nu)) * 0.5
    p = rng.standard_normal(nx) * 0.5
    x0 = rng.standard_normal(nx)
    # unconstrained minimiser (no box, no rows) to place the active bounds
    base = oq.OCPQP.unvalidated(
        A=A,
        B=B,
        b=b,
        Q=Q,
        q=q,
        R=R,
        r=r,
        P=P,
        p=p,
        x0=x0,
        lbu=-1e9 * np.ones((N, nu)),
        ubu=1e9 * np.ones((N, nu)),
    )
    uu = unconstrained(base)
    xu = oq.simulate(base, uu)
    span = rng.uniform(0.2, 2.0, (N, nu)) * (np.abs(uu).max() + 0.5)
    uf = uu + rng.uniform(-0.5, 0.5, (N, nu)) * span
    lbu = uf - rng.uniform(0.05, 1.0, (N, nu)) * span
    ubu = uf + rng.uniform(0.05, 1.0, (N, nu)) * span
    # bind some box sides: move a bound between u_f and the unconstrained u
    for (k, i), flip in np.ndenumerate(rng.random((N, nu)) < active * 0.5):
        if flip:
            if uu[k, i] > uf[k, i]:
                ubu[k, i] = uf[k, i] + rng.uniform(0, 1) * (uu[k, i] - uf[k, i])
            else:
                lbu[k, i] = uf[k, i] - rng.uniform(0, 1) * (uf[k, i] - uu[k, i])
    if rng.random() < 0.1:  # a fixed input
        k, i = int(rng.integers(N)), int(rng.integers(nu))
        lbu[k, i] = ubu[k, i] = uf[k, i]
    xf = oq.simulate(base, uf)
    C = rng.standard_normal((N, nc, nx))
    D = rng.standard_normal((N, nc, nu)) * (rng.random((N, nc, 1)) < 0.5)
    CN = rng.standard_normal((ncN, nx))
    cf = np.einsum("kjn,kn->kj", C, xf[:N]) + np.einsum("kjm,km->kj", D, uf)
    cu = np.einsum("kjn,kn->kj", C, xu[:N]) + np.einsum("kjm,km->kj", D, uu)
    cfN, cuN = CN @ xf[N], CN @ xu[N]

    def bounds(cf, cu, shape):
        sc = np.abs(cf - cu) + 0.1 * (np.abs(cf) + 0.1)
        lc = cf - rng.uniform(0.02, 1.5, shape) * sc
        uc = cf + rng.uniform(0.02, 1.5, shape) * sc
        bind = rng.random(shape) < active
        t = rng.uniform(0, tight, shape)
        up = bind & (cu > cf)
        lo = bind & (cu <= cf)
        uc = np.where(up, cf + t * (cu - cf), uc)
        lc = np.where(lo, cf - t * (cf - cu), lc)
        lc = np.where(rng.random(shape) < 0.2, -np.inf, lc)
        uc = np.where(rng.random(shape) < 0.2, np.inf, uc)
        eq = rng.random(shape) < 0.05
        lc = np.where(eq, cf, lc)
        uc = np.where(eq, cf, uc)
        soft = rng.random(shape) < soft_frac
        z = np.where(rng.random(shape) < 0.8, 10.0 ** rng.uniform(-1, 2, shape), 0.0)
        Z = 10.0 ** rng.uniform(-1, 2, shape)
        return lc, uc, soft, z, Z

    lc, uc, soft, z, Z = bounds(cf, cu, (N, nc))
    lcN, ucN, softN, zN, ZN = bounds(cfN, cuN, (ncN,))
    if infeasible:
        # a hard row on x_1 along a direction no input reaches (left null space of B_0)
        # pushed past its only value; if B_0 has full row rank, a contradicting box
        U, sv, _ = np.linalg.svd(B[0])
        if nx > nu and nc:
            c = U[:, -1]
            C[0, 0] = 0.0
            C[0, 0] = 0.0
            D[0, 0] = 0.0
            if N > 1:
                C[1, 0] = c
                D[1, 0] = 0.0
                val = c @ xf[1]
                lc[1, 0], uc[1, 0] = val + 1.0, np.inf
                soft[1, 0] = False
            else:
                CN[:] = 0.0
        else:
            # contradicting hard rows u_0,0 >= ubu + 1 as a general row
            if nc:
                C[0, 0] = 0.0
                D[0, 0] = 0.0
                D[0, 0, 0] = 1.0
                lc[0, 0], uc[0, 0] = ubu[0, 0] + 1.0, np.inf
                soft[0, 0] = False
    return oq.OCPQP(
        A=A,
        B=B,
        b=b,
        Q=Q,
        q=q,
        R=R,
        r=r,
        P=P,
        p=p,
        x0=x0,
        lbu=lbu,
        ubu=ubu,
        C=C,
        D=D,
        lc=lc,
        uc=uc,
        soft=soft,
        z=z,
        Z=Z,
        CN=CN,
        lcN=lcN,
        ucN=ucN,
        softN=softN,
        zN=zN,
        ZN=ZN,
    )


def condense(qp: oq.OCPQP):
    """(H, g) of the OCP QP over U = (u_0, .., u_{N-1}) (rows ignored): x = F U + f."""
    N, nx, nu = qp.N, qp.nx, qp.nu
    Fm = np.zeros((N + 1, nx, N * nu))
    f = np.zeros((N + 1, nx))
    f[0] = qp.x0
    for k in range(N):
        Fm[k + 1] = qp.A[k] @ Fm[k]
        Fm[k + 1][:, k * nu : (k + 1) * nu] += qp.B[k]
        f[k + 1] = qp.A[k] @ f[k] + qp.b[k]
    H = np.zeros((N * nu, N * nu))
    g = np.zeros(N * nu)
    for k in range(N + 1):
        W = qp.P if k == N else qp.Q[k]
        w = qp.p if k == N else qp.q[k]
        H += Fm[k].T @ W @ Fm[k]
        g += Fm[k].T @ (W @ f[k] + w)
        if k < N:
            sl = slice(k * nu, (k + 1) * nu)
            H[sl, sl] += qp.R[k]
            g[sl] += qp.r[k]
    return 0.5 * (H + H.T), g


def unconstrained(qp: oq.OCPQP) -> np.ndarray:
    """u (N, nu) minimising the cost without box and rows (a dense solve)."""
    H, g = condense(qp)
    return np.linalg.solve(H, -g).reshape(qp.N, qp.nu)


# --------------------------------------------------------------------------------------
# Reference: Clarabel on the sparse form
# --------------------------------------------------------------------------------------


def clarabel_ocp(qp: oq.OCPQP, tol: float = 1e-12, polish: bool = True):
    """(u (N, nu), x (N+1, nx), s (ng), status) of the sparse QP by Clarabel (tight).

    Variables (x_1..x_N, u_0..u_{N-1}, s of the soft rows); dynamics as equality
    rows; box, general sides and s >= 0 as nonnegative-cone rows.  The objective
    is scaled by its largest Hessian diagonal.  ``polish``: Clarabel's active set
    (rows whose dual exceeds their slack) seeds a primal-dual active-set
    refinement on the KKT system of the sparse form (as
    se23gen.controllers.mpc's reference does for the box QP); the refined point
    replaces Clarabel's when it passes the KKT test (status then ends in
    "+polished")."""
    N, nx, nu = qp.N, qp.nx, qp.nu
    stage, Cg, Dg, lcg, ucg, softg, zg, Zg = qp.rows()
    ng = stage.size
    soft_idx = np.flatnonzero(softg)
    ns = soft_idx.size
    nX, nU = N * nx, N * nu
    nz = nX + nU + ns
    X = lambda k: slice((k - 1) * nx, k * nx)  # noqa: E731  (k >= 1)
    U = lambda k: slice(nX + k * nu, nX + (k + 1) * nu)  # noqa: E731
    H = np.zeros((nz, nz))
    f = np.zeros(nz)
    for k in range(N):
        if k >= 1:
            H[X(k), X(k)] += qp.Q[k]
            f[X(k)] += qp.q[k]
        H[U(k), U(k)] += qp.R[k]
        f[U(k)] += qp.r[k]
    H[X(N), X(N)] += qp.P
    f[X(N)] += qp.p
    # x_0 terms: Q_0 is constant; there is no cross term
    for j, g in enumerate(soft_idx):
        H[nX + nU + j, nX + nU + j] = Zg[g]
        f[nX + nU + j] = zg[g]
    Aeq = np.zeros((nX, nz))
    beq = np.zeros(nX)
    for k in range(N):
        r = slice(k * nx, (k + 1) * nx)
        Aeq[r, X(k + 1)] = np.eye(nx)
        if k >= 1:
            Aeq[r, X(k)] = -qp.A[k]
        Aeq[r, U(k)] = -qp.B[k]
        beq[r] = qp.b[k] + (qp.A[0] @ qp.x0 if k == 0 else 0.0)
    Ain, bin_ = [], []
    Aeq2, beq2 = [], []  # equalities: fixed inputs and hard rows with lc == uc
    const_infeasible = False
    for k in range(N):
        for i in range(nu):
            row = np.zeros(nz)
            row[nX + k * nu + i] = 1.0
            if qp.lbu[k, i] == qp.ubu[k, i]:
                Aeq2.append(row)
                beq2.append(qp.lbu[k, i])
                continue
            Ain.append(row)
            bin_.append(qp.ubu[k, i])
            Ain.append(-row)
            bin_.append(-qp.lbu[k, i])
    spos = {g: j for j, g in enumerate(soft_idx)}
    for g in range(ng):
        k = stage[g]
        row = np.zeros(nz)
        const = 0.0
        if k >= 1:
            row[X(k)] = Cg[g]
        else:
            const = Cg[g] @ qp.x0
        if k < N:
            row[U(k)] = Dg[g]
        srow = np.zeros(nz)
        if g in spos:
            srow[nX + nU + spos[g]] = 1.0
        elif not np.any(row):
            # a constant row (stage 0, no D): nothing to solve for; it is met or not
            tol = 1e-12 * (1.0 + abs(const))
            const_infeasible |= bool(lcg[g] > const + tol or const > ucg[g] + tol)
            continue
        elif lcg[g] == ucg[g]:
            Aeq2.append(row)
            beq2.append(lcg[g] - const)
            continue
        if np.isfinite(ucg[g]):
            Ain.append(row - srow)
            bin_.append(ucg[g] - const)
        if np.isfinite(lcg[g]):
            Ain.append(-row - srow)
            bin_.append(-(lcg[g] - const))
    for j in range(ns):
        row = np.zeros(nz)
        row[nX + nU + j] = -1.0
        Ain.append(row)
        bin_.append(0.0)
    Ain = np.array(Ain).reshape(-1, nz)
    bin_ = np.array(bin_)
    Aeq = np.vstack([Aeq, np.array(Aeq2).reshape(-1, nz)])
    beq = np.concatenate([beq, np.array(beq2)])
    nE = beq.size
    scale = max(1.0, float(np.max(np.abs(np.diag(H)))))
    Pm = sp.triu(sp.csc_matrix(H / scale), format="csc")
    Am = sp.csc_matrix(np.vstack([Aeq, Ain]))
    bm = np.concatenate([beq, bin_])
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = tol
    st.tol_gap_rel = tol
    st.tol_feas = tol
    st.tol_ktratio = 1e-10
    st.max_iter = 500
    sol = clarabel.DefaultSolver(
        Pm, f / scale, Am, bm, [clarabel.ZeroConeT(nE), clarabel.NonnegativeConeT(bin_.size)], st
    ).solve()
    status = str(sol.status).split(".")[-1]
    if const_infeasible:
        status = "PrimalInfeasible"
    zs = np.asarray(sol.x, float)
    if polish and status in ("Solved", "AlmostSolved"):
        zp = _polish(H, f, Aeq, beq, Ain, bin_, np.asarray(sol.z, float)[nE:], zs)
        if zp is not None:
            zs = zp
            status += "+polished"
    x = np.vstack([qp.x0, zs[:nX].reshape(N, nx)])
    u = zs[nX : nX + nU].reshape(N, nu)
    s = np.zeros(ng)
    s[soft_idx] = zs[nX + nU :]
    return u, x, s, status


def _polish(H, f, Aeq, beq, Ain, bin_, zdual, z0, max_iter: int = 30):
    """Active-set refinement of min 1/2 z'Hz + f'z, Aeq z = beq, Ain z <= bin from
    Clarabel's duals; the refined z, or None when it does not certify."""
    nz = H.shape[0]
    act = zdual > (bin_ - Ain @ z0)
    scale = 1.0 + np.abs(bin_) + np.abs(Ain) @ np.abs(z0)
    for _ in range(max_iter):
        Aa = Ain[act]
        E = np.vstack([Aeq, Aa])
        K = np.block([[H, E.T], [E, np.zeros((E.shape[0], E.shape[0]))]])
        rhs = np.concatenate([-f, beq, bin_[act]])
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:  # dependent active rows: a least-squares multiplier
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        z = sol[:nz]
        mu = np.zeros(Ain.shape[0])
        mu[act] = sol[nz + beq.size :]
        viol = Ain @ z - bin_
        msc = 1.0 + float(np.max(np.abs(mu), initial=0.0))
        new = (act & (mu > -1e-10 * msc)) | (~act & (viol > 1e-11 * scale))
        if np.array_equal(new, act):
            ok = (
                np.all(np.isfinite(z))
                and np.all(viol <= 1e-9 * scale)
                and np.all(mu >= -1e-9 * msc)
                and np.max(np.abs(H @ z + f + Aeq.T @ sol[nz : nz + beq.size] + Ain.T @ mu))
                <= 1e-8 * (1.0 + np.max(np.abs(f)) + np.max(np.abs(H)) * np.max(np.abs(z)))
            )
            return z if ok else None
        act = new
    return None


# --------------------------------------------------------------------------------------
# Direct KKT check of a result (multipliers included)
# --------------------------------------------------------------------------------------


def kkt(qp: oq.OCPQP, res: oq.OCPResult) -> dict:
    """Relative KKT residuals of ``res``: dynamics, stationarity in u and s (through
    the adjoint recursion with the returned multipliers), bound violations, sign and
    complementarity of the multipliers.  All 0 at an exact solution."""
    N, nx, nu = qp.N, qp.nx, qp.nu
    stage, Cg, Dg, lcg, ucg, softg, zg, Zg = qp.rows()
    u, x, s, lu, lc = res.u, res.x, res.s, res.lam_u, res.lam_c
    out = {}
    xs = oq.simulate(qp, u)
    out["dynamics"] = float(np.max(np.abs(xs - x)) / (1 + np.max(np.abs(xs))))
    # adjoint: lam_N = P x_N + p + C_N' lc_N;  lam_k = Q x + q + A' lam_{k+1} + C' lc
    cl = np.zeros((N + 1, nx))
    dl = np.zeros((N, nu))
    for g in range(stage.size):
        cl[stage[g]] += Cg[g] * lc[g]
        if stage[g] < N:
            dl[stage[g]] += Dg[g] * lc[g]
    lam = qp.P @ x[N] + qp.p + cl[N]
    gsc = np.abs(qp.P) @ np.abs(x[N]) + np.abs(qp.p) + np.abs(cl[N])
    stat = 0.0
    for k in range(N - 1, -1, -1):
        gu = qp.R[k] @ u[k] + qp.r[k] + qp.B[k].T @ lam + dl[k] + lu[k]
        sc = (
            np.abs(qp.R[k]) @ np.abs(u[k])
            + np.abs(qp.r[k])
            + np.abs(qp.B[k]).T @ gsc
            + np.abs(dl[k])
            + np.abs(lu[k])
        )
        stat = max(stat, float(np.max(np.abs(gu) / (sc + 1e-300))))
        gsc = (
            np.abs(qp.Q[k]) @ np.abs(x[k])
            + np.abs(qp.q[k])
            + np.abs(qp.A[k]).T @ gsc
            + np.abs(cl[k])
        )
        lam = qp.Q[k] @ x[k] + qp.q[k] + qp.A[k].T @ lam + cl[k]
    out["stationarity"] = stat
    span = qp.ubu - qp.lbu
    sp_ = np.where(span > 0, span, 1.0)
    out["box_violation"] = float(np.max(np.maximum(qp.lbu - u, 0) + np.maximum(u - qp.ubu, 0)))
    at_lo = u <= qp.lbu + 1e-9 * sp_
    at_up = u >= qp.ubu - 1e-9 * sp_
    lsc = 1.0 + float(np.max(np.abs(lu), initial=0.0))
    wrong = np.where(at_lo & ~at_up, np.maximum(lu, 0), 0) + np.where(
        at_up & ~at_lo, np.maximum(-lu, 0), 0
    )
    wrong += np.where(~at_lo & ~at_up, np.abs(lu), 0)
    out["box_mult"] = float(np.max(wrong) / lsc)
    c = np.array(
        [
            Cg[g] @ x[stage[g]] + (Dg[g] @ u[stage[g]] if stage[g] < N else 0.0)
            for g in range(stage.size)
        ]
    )
    csc = (
        np.array(
            [
                np.abs(Cg[g]) @ np.abs(x[stage[g]])
                + (np.abs(Dg[g]) @ np.abs(u[stage[g]]) if stage[g] < N else 0.0)
                for g in range(stage.size)
            ]
        )
        + 1.0
    )
    viol = np.maximum(lcg - s - c, 0) + np.maximum(c - ucg - s, 0)
    viol = np.where(np.isfinite(viol), viol, 0.0)
    out["row_violation"] = float(np.max(viol / csc, initial=0.0))
    out["slack_negative"] = float(np.max(-s, initial=0.0))
    # multiplier signs and complementarity of the rows
    csc_l = 1.0 + float(np.max(np.abs(lc), initial=0.0))
    bad = 0.0
    for g in range(stage.size):
        tol = 1e-9 * csc[g]
        on_lo = np.isfinite(lcg[g]) and abs(c[g] - (lcg[g] - s[g])) <= tol
        on_up = np.isfinite(ucg[g]) and abs(c[g] - (ucg[g] + s[g])) <= tol
        m = lc[g]
        if m < 0 and not on_lo:
            bad = max(bad, -m)
        if m > 0 and not on_up:
            bad = max(bad, m)
        if softg[g]:
            # stationarity in s: z + Z s - |m| - nu = 0, nu >= 0, nu s = 0
            if s[g] > 1e-12 * (1 + abs(c[g])):
                bad = max(bad, abs(zg[g] + Zg[g] * s[g] - abs(m)))
            else:
                bad = max(bad, abs(m) - zg[g])
    out["row_mult"] = float(bad / csc_l)
    return out


def kkt_ok(k: dict, tol: float = 1e-9) -> bool:
    return all(v <= tol for v in k.values())


# --------------------------------------------------------------------------------------
# Closed-loop MPC problems of the project's model
# --------------------------------------------------------------------------------------


def closed_loop_ocps(config, steps: int, *, offset=0.05, rotvec=0.1, velocity=0.0, period=5.0):
    """The MPC problems of an SE23MPC flying a circle from a perturbed state, as OCP QPs.

    The flight is qp_harness.closed_loop_flight (RK4 of the control model, 2 ms);
    each step's QP is rewritten in the stage-wise form: x_{k+1} = A_k x_k + B_k du_k,
    Q_k = 2 Q (k >= 1), R_k = 2 R, P = 2 Q_N, box = the MPC's (lb, ub); the
    condensed (H, g, lb, ub) of the controller rides along for comparison.
    Returns [(OCPQP, (H, g, lb, ub))]."""
    from qp_harness import closed_loop_flight

    out = []
    flight = {"offset": offset, "rotvec": rotvec, "velocity": velocity, "period": period}
    for c, W in closed_loop_flight(config, steps, **flight):
        N = c.N
        q = c.last_qp
        As, Bs = c.models(W)
        P = c.terminal_cost(As[N] if len(As) > N else None, Bs[N] if len(Bs) > N else None)
        P = c.Q if P is None else P
        qp = oq.OCPQP(
            A=As[:N],
            B=Bs[:N],
            x0=q["xi0"],
            Q=2.0 * c.Q,
            R=2.0 * c.R,
            P=2.0 * P,
            lbu=q["lb"].reshape(N, 4),
            ubu=q["ub"].reshape(N, 4),
        )
        out.append((qp, (q["H"].copy(), q["g"].copy(), q["lb"].copy(), q["ub"].copy())))
    return out


def with_rows(qp: oq.OCPQP, rng, *, comps, frac=0.5, soft=False, z=1e6, Z=1.0, terminal=True):
    """qp with state rows on the error components ``comps`` at stages 1..N that bind.

    Each row bounds one component between its value on the du = 0 trajectory
    (feasible: du = 0 is inside the MPC's box) and on the box-only optimum:
    ``frac`` of the way towards the optimum, on the side the optimum lies, so
    the box-only optimum violates it and du = 0 meets it.  Stage 0 rows are
    inactive (+-inf); the terminal stage gets the same rows when ``terminal``."""
    N, nx, nu = qp.N, qp.nx, qp.nu
    x_zero = oq.simulate(qp, np.zeros((N, nu)))
    x_opt = oq.solve(qp).x
    nc = len(comps)
    C = np.zeros((N, nc, nx))
    lc = np.full((N, nc), -np.inf)
    uc = np.full((N, nc), np.inf)
    for j, i in enumerate(comps):
        C[:, j, i] = 1.0
    for k in range(1, N):
        for j, i in enumerate(comps):
            a, b = x_zero[k, i], x_opt[k, i]
            if abs(b - a) <= 1e-9 * (1.0 + abs(a)):
                continue  # the inputs cannot move it (yet): no row
            t = frac * rng.uniform(0.5, 1.0)
            m = a + t * (b - a)
            if b > a:
                uc[k, j] = m
            else:
                lc[k, j] = m
    kw = {}
    if terminal:
        CN = np.zeros((nc, nx))
        lcN, ucN = np.full(nc, -np.inf), np.full(nc, np.inf)
        for j, i in enumerate(comps):
            CN[j, i] = 1.0
            a, b = x_zero[N, i], x_opt[N, i]
            if abs(b - a) <= 1e-9 * (1.0 + abs(a)):
                continue
            m = a + frac * (b - a)
            if b > a:
                ucN[j] = m
            else:
                lcN[j] = m
        kw = dict(CN=CN, lcN=lcN, ucN=ucN, softN=np.full(nc, soft), zN=z, ZN=Z)
    return oq.OCPQP(
        A=qp.A,
        B=qp.B,
        b=qp.b,
        Q=qp.Q,
        q=qp.q,
        R=qp.R,
        r=qp.r,
        P=qp.P,
        p=qp.p,
        x0=qp.x0,
        lbu=qp.lbu,
        ubu=qp.ubu,
        C=C,
        lc=lc,
        uc=uc,
        soft=np.full((N, nc), soft),
        z=z,
        Z=Z,
        **kw,
    )
