"""The MPC problem in its sparse (non-condensed) form, solved by Clarabel: the
independent check of the condensing in tests/test_controllers.py.

Not a test module (no ``test_`` prefix).
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from se23gen.controllers.common import weight_matrix
from se23gen.exceptions import Se23genError
from se23gen.qp_reference import SOLVED


def sparse_qp(
    As, Bs, Q, R, P, xi0, lb, ub, *, tol: float = 1e-12, refine: bool = True
) -> np.ndarray:
    """U of the same MPC problem in the sparse (non-condensed) form, by Clarabel.

    Variables z = (xi_1, ..., xi_N, du_0, ..., du_{N-1}); cost
    sum_k xi_k' Q_k xi_k + du_k' R du_k (Q_N = P, or Q when P is None); equality
    constraints xi_{k+1} - A_k xi_k - B_k du_k = 0 with xi_0 given; the box on du.
    The independent check of :func:`se23gen.controllers.mpc.condense`.  With ``refine`` the active
    input bounds read from Clarabel's duals are fixed and the equality-constrained
    KKT system of this sparse form is solved directly; the refined point is
    returned when its bound multipliers have the right signs.
    """
    As = np.asarray(As, dtype=float)
    Bs = np.asarray(Bs, dtype=float)
    N, n, _ = As.shape
    m = Bs.shape[2]
    Qm = weight_matrix("sparse_qp.Q", Q, n)
    Rm = weight_matrix("sparse_qp.R", R, m)
    Pm = Qm if P is None else weight_matrix("sparse_qp.P", P, n)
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
    if status not in SOLVED:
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
