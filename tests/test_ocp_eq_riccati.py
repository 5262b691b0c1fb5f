"""se23gen.ocp_qp.eq_riccati: the Riccati recursion with equality rows eliminated
stage by stage equals the dense KKT solution (primal, row multipliers, costates),
and reports rows that depend on each other; inside the active-set method
(``solve(method="eliminate")``) it takes the Schur method's steps."""

from __future__ import annotations

import numpy as np
import ocp_harness as hz
import pytest

from se23gen import ocp_qp as oq
from se23gen.controllers.mpc import default_config
from se23gen.ocp_qp import eq_riccati as er


def _random_problem(rng, N, nx, nu, row_counts, state_only_frac=0.5, terminal=1):
    A = np.eye(nx) + 0.1 * rng.standard_normal((N, nx, nx))
    B = 0.3 * rng.standard_normal((N, nx, nu))
    b = 0.1 * rng.standard_normal((N, nx))
    Q = np.zeros((N, nx, nx))
    R = np.zeros((N, nu, nu))
    S = 0.05 * rng.standard_normal((N, nu, nx))
    for k in range(N):
        M = rng.standard_normal((nx, nx))
        Q[k] = M @ M.T / nx + np.eye(nx)
        W = rng.standard_normal((nu, nu))
        R[k] = W @ W.T / nu + np.eye(nu)
    M = rng.standard_normal((nx, nx))
    P = M @ M.T / nx + np.eye(nx)
    q = rng.standard_normal((N, nx))
    r = rng.standard_normal((N, nu))
    p = rng.standard_normal(nx)
    x0 = rng.standard_normal(nx)
    C, D, e = [], [], []
    for k in range(N):
        m = row_counts[k]
        Ck = rng.standard_normal((m, nx))
        Dk = rng.standard_normal((m, nu))
        for i in range(m):
            if k > 0 and rng.random() < state_only_frac:
                Dk[i] = 0.0  # a pure state row: handed down to earlier stages
        if k == 0:
            Ck[:] = rng.standard_normal((m, nx))  # x_0 is given: only D matters
        C.append(Ck)
        D.append(Dk)
        e.append(rng.standard_normal(m))
    C.append(rng.standard_normal((terminal, nx)))
    e.append(rng.standard_normal(terminal))
    return dict(A=A, B=B, b=b, Q=Q, S=S, R=R, q=q, r=r, P=P, p=p, x0=x0, C=C, D=D, e=e)


def _dense_kkt(pb):
    """z = [u_0..u_{N-1}, x_1..x_N]; returns (u, x, row multipliers per stage,
    dynamics multipliers) or None when the equality rows are rank deficient."""
    A, B = pb["A"], pb["B"]
    N, nx, nu = B.shape
    nz = N * nu + N * nx
    iu = lambda k: slice(k * nu, (k + 1) * nu)  # noqa: E731
    ix = lambda k: slice(N * nu + (k - 1) * nx, N * nu + k * nx)  # noqa: E731
    H = np.zeros((nz, nz))
    h = np.zeros(nz)
    x0 = pb["x0"]
    for k in range(N):
        H[iu(k), iu(k)] += pb["R"][k]
        h[iu(k)] += pb["r"][k]
        if k == 0:
            h[iu(0)] += pb["S"][0] @ x0
        else:
            H[ix(k), ix(k)] += pb["Q"][k]
            H[iu(k), ix(k)] += pb["S"][k]
            H[ix(k), iu(k)] += pb["S"][k].T
            h[ix(k)] += pb["q"][k]
    H[ix(N), ix(N)] += pb["P"]
    h[ix(N)] += pb["p"]
    rows, rhs = [], []
    for k in range(N):  # x_{k+1} - A x_k - B u_k = b_k
        row = np.zeros((nx, nz))
        row[:, ix(k + 1)] = np.eye(nx)
        row[:, iu(k)] = -B[k]
        c = pb["b"][k].copy()
        if k == 0:
            c = c + A[0] @ x0
        else:
            row[:, ix(k)] = -A[k]
        rows.append(row)
        rhs.append(c)
    for k in range(N + 1):
        Ck = pb["C"][k]
        row = np.zeros((Ck.shape[0], nz))
        c = pb["e"][k].copy()
        if k < N:
            row[:, iu(k)] = pb["D"][k]
        if k == 0:
            c = c - Ck @ x0
        else:
            row[:, ix(k)] = Ck
        rows.append(row)
        rhs.append(c)
    Aeq = np.vstack(rows)
    beq = np.concatenate(rhs)
    if np.linalg.matrix_rank(Aeq) < Aeq.shape[0]:
        return None
    KKT = np.block([[H, Aeq.T], [Aeq, np.zeros((Aeq.shape[0],) * 2)]])
    sol = np.linalg.solve(KKT, np.concatenate([-h, beq]))
    z, y = sol[:nz], sol[nz:]
    u = np.array([z[iu(k)] for k in range(N)])
    x = np.vstack([x0] + [z[ix(k)] for k in range(1, N + 1)])
    lam_dyn = -y[: N * nx].reshape(N, nx)  # lambda_{k+1}
    ys = y[N * nx :]
    nus, i = [], 0
    for k in range(N + 1):
        m = pb["C"][k].shape[0]
        nus.append(ys[i : i + m])
        i += m
    return u, x, nus, lam_dyn


def _solve(pb):
    return er.solve(
        pb["A"], pb["B"], pb["b"], pb["Q"], pb["S"], pb["R"], pb["q"], pb["r"],
        pb["P"], pb["p"], pb["x0"], pb["C"], pb["D"], pb["e"],
    )  # fmt: skip


@pytest.mark.parametrize("seed", range(40))
def test_the_stagewise_elimination_equals_the_dense_kkt(seed):
    rng = np.random.default_rng(seed)
    N, nx, nu = int(rng.integers(2, 9)), int(rng.integers(2, 7)), int(rng.integers(1, 4))
    counts = [int(rng.integers(0, nu + 1)) for _ in range(N)]
    counts[0] = min(counts[0], nu)
    pb = _random_problem(rng, N, nx, nu, counts, terminal=int(rng.integers(0, 2)))
    ref = _dense_kkt(pb)
    if ref is None:
        with pytest.raises(er.DependentRows):
            _solve(pb)
        return
    u, x, nus, lam_dyn = ref
    try:
        sol = _solve(pb)
    except er.DependentRows as exc:  # independent in the dense sense: must be absorbed
        pytest.fail(f"independent rows reported dependent: {exc}")
    scale = 1.0 + np.max(np.abs(np.concatenate([u.ravel(), x.ravel()])))
    np.testing.assert_allclose(sol.u, u, atol=1e-9 * scale)
    np.testing.assert_allclose(sol.x, x, atol=1e-9 * scale)
    for k in range(N + 1):
        np.testing.assert_allclose(sol.nu[k], nus[k], atol=1e-8 * scale, err_msg=f"stage {k}")
    np.testing.assert_allclose(sol.lam[1:], lam_dyn, atol=1e-8 * scale)


def test_rows_that_depend_on_each_other_are_reported():
    rng = np.random.default_rng(7)
    pb = _random_problem(rng, 5, 4, 2, [1, 1, 1, 0, 0], terminal=0)
    pb["C"][2] = np.vstack([pb["C"][2], 2.0 * pb["C"][2]])  # the same row twice
    pb["D"][2] = np.vstack([pb["D"][2], 2.0 * pb["D"][2]])
    pb["e"][2] = np.concatenate([pb["e"][2], 2.0 * pb["e"][2]])
    with pytest.raises(er.DependentRows):
        _solve(pb)


def test_pure_state_rows_of_relative_degree_two_are_absorbed_two_stages_back():
    """A position-like row on x_k with B's rows for it zero (the input reaches it
    through another state): absorbed by u_{k-2}, as the tilt and velocity rows of
    the SE_2(3) model are."""
    rng = np.random.default_rng(3)
    N, nx, nu = 6, 2, 1
    pb = _random_problem(rng, N, nx, nu, [0] * N, terminal=0)
    h = 0.1
    pb["A"][:] = np.array([[1.0, h], [0.0, 1.0]])  # position, velocity
    pb["B"][:] = np.array([[0.0], [h]])
    pb["C"][4] = np.array([[1.0, 0.0]])  # position at stage 4: reached through u_2
    pb["D"][4] = np.zeros((1, 1))
    pb["e"][4] = np.array([0.3])
    u, x, nus, _ = _dense_kkt(pb)
    sol = _solve(pb)
    np.testing.assert_allclose(sol.x[4, 0], 0.3, atol=1e-12)
    np.testing.assert_allclose(sol.u, u, atol=1e-10)
    np.testing.assert_allclose(sol.nu[4], nus[4], atol=1e-9)


def _rel_err(qp, u, v) -> float:
    span = qp.ubu - qp.lbu
    return float(np.max(np.abs(u - v) / np.where(span > 0, span, 1.0)))


@pytest.mark.slow
def test_the_two_methods_take_the_same_steps():
    """The Schur complement and the stage-wise elimination are two ways of solving
    the same EQP(W): on random problems (boxes, hard and soft rows, infeasible hard
    rows) and on the closed-loop xi_v rows (absorbed two stages back, through weak
    couplings where boxes fix the rates), the same status, the same number of steps,
    the same working set and the same u."""
    rng = np.random.default_rng(20240612 + 11)
    probs = [hz.random_ocp(rng, infeasible=bool(i % 7 == 3)) for i in range(200)]
    cl = hz.closed_loop_ocps(default_config().replace(horizon=10), 20, offset=1.0,
                             rotvec=0.8, velocity=1.0)  # fmt: skip
    probs += [hz.with_rows(qp, rng, comps=(3, 4, 5), z=1e6, Z=1.0) for qp, _ in cl[::4]]
    held = 0
    for qp in probs:
        a = oq.solver.solve(qp, method="schur")
        b = oq.solver.solve(qp, method="eliminate")
        assert (a.status, a.iterations) == (b.status, b.iterations)
        assert a.ws.E == b.ws.E
        assert np.array_equal(a.ws.ustate, b.ws.ustate)
        assert np.array_equal(a.ws.cstate, b.ws.cstate)
        if a.status == oq.OK:
            assert _rel_err(qp, a.u, b.u) <= 1e-9
            held += len(a.ws.E)
    assert held > 50  # the rows held as equalities were exercised
