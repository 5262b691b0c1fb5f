"""The stage-wise OCP QP solver's numpy twin (se23gen.ocp_qp).

Checks, on seeded problems only: against a tight reference (Clarabel at 1e-12
on the sparse form, polished on its active set: tests/ocp_harness.py) to
max |u - u*| / (ubu - lbu) <= 1e-6, and against the existing condensed box-QP
solver (se23gen.qp on the condensed QP) for box-only problems; a direct KKT
certificate of every answer (dynamics, stationarity through the adjoint
recursion with the returned multipliers, feasibility, multiplier signs and
complementarity, the slack stationarity of soft rows); closed-loop MPC problems
of the project's model (se23gen.controllers.mpc stage models) with and without
active box bounds and state rows; warm starts (shift) that pay; infeasible hard
rows reported as INFEASIBLE, soft rows absorbing them and met exactly when they
can be; statuses and finite, in-box output on bad input and at the iteration cap.

Every test runs for both ways of holding the rows of E as equalities
(``solve(method=...)``): the Schur complement of their sweeps (the C's today)
and their stage-wise elimination in the recursion (se23gen.ocp_qp.eliminating).
"""

from __future__ import annotations

import functools

import numpy as np
import ocp_harness as hz
import pytest

from se23gen import ocp_qp as oq
from se23gen import qp as bqp
from se23gen.controllers.mpc import default_config, paper_config
from se23gen.exceptions import ConfigError

SEED = 20240612
ACC = 1e-6  # max |u - u*| / (ubu - lbu)
KKT = 1e-9  # relative KKT residuals (ocp_harness.kkt)


@pytest.fixture(autouse=True, params=["schur", "eliminate"])
def method(request, monkeypatch):
    """oq.solve (as the tests and ocp_harness call it) with one method of E."""
    monkeypatch.setattr(oq, "solve", functools.partial(oq.solver.solve, method=request.param))
    return request.param


def _rel_err(qp, u, v) -> float:
    span = qp.ubu - qp.lbu
    return float(np.max(np.abs(u - v) / np.where(span > 0, span, 1.0)))


def _small(rng, **kw):
    """A small random problem (the bulk of the random tests: fast, every path)."""
    dims = dict(
        N=int(rng.integers(1, 6)),
        nx=int(rng.integers(1, 5)),
        nu=int(rng.integers(1, 3)),
        nc=int(rng.integers(0, 3)),
        ncN=int(rng.integers(0, 2)),
    )
    dims.update(kw)
    return hz.random_ocp(rng, **dims)


def _assert_kkt(qp, res, tol=KKT):
    k = hz.kkt(qp, res)
    assert hz.kkt_ok(k, tol), k


# --------------------------------------------------------------------------------------
# Random problems
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_1000_random_problems_match_the_tight_reference_and_certify():
    """Random stage-wise problems (time-varying A, B, affine b, PSD Q with zero
    eigenvalues, linear terms, box, stage and terminal rows hard and soft, one-
    and two-sided, a few equalities and fixed inputs), cold starts."""
    rng = np.random.default_rng(SEED)
    worst = 0.0
    n_box = n_E = n_pen = n_ref = 0
    iters = []
    for _ in range(1000):
        qp = _small(rng)
        res = oq.solve(qp)
        assert res.status == oq.OK
        assert np.all(np.isfinite(res.u)) and np.all((res.u >= qp.lbu) & (res.u <= qp.ubu))
        _assert_kkt(qp, res)
        u_ref, x_ref, s_ref, st = hz.clarabel_ocp(qp)
        assert st.startswith(("Solved", "AlmostSolved")), st
        worst = max(worst, _rel_err(qp, res.u, u_ref))
        n_ref += st.endswith("+polished")  # the reference certified itself
        # never worse than the reference (which is feasible to 1e-9)
        f = oq.objective(qp, res.u, res.x, res.s)
        f_ref = oq.objective(qp, u_ref, x_ref, s_ref)
        assert f <= f_ref + 1e-9 * (1 + abs(f_ref))
        n_box += bool(np.any(res.ws.ustate != 0))
        n_E += bool(res.ws.E)
        n_pen += bool(np.any(np.abs(res.ws.cstate) == 2))
        iters.append(res.iterations)
    assert n_ref >= 960
    assert worst <= ACC
    # every part of the working set is exercised
    assert n_box >= 400 and n_E >= 300 and n_pen >= 80, (n_box, n_E, n_pen)
    assert max(iters) >= 10 and np.mean(np.array(iters) == 0) >= 0.05


def _box_kkt_ok(H, g, lb, ub, U, tol=1e-9) -> bool:
    """The box QP's KKT conditions at U (Jacobi-scaled gradient signs)."""
    grad = H @ U + g
    d = np.sqrt(np.diag(H))
    sc = tol * (np.abs(H) @ np.abs(U) + np.abs(g)) / d
    gs = grad / d
    at_lo, at_up = U <= lb, U >= ub
    free = ~(at_lo | at_up)
    return bool(
        np.all(np.abs(gs[free]) <= sc[free])
        and np.all(gs[at_lo & ~at_up] >= -sc[at_lo & ~at_up])
        and np.all(gs[at_up & ~at_lo] <= sc[at_up & ~at_lo])
    )


@pytest.mark.slow
def test_300_box_only_problems_equal_the_condensed_box_qp_solver():
    """Without general rows the OCP QP condenses to the box QP of se23gen.qp: the
    Riccati twin and the condensed active-set solver give the same U.

    (se23gen.qp from a cold start whose clip(0) lies on bounds can return OK
    with a held bound of the wrong-signed multiplier -- bounds held by a zero
    step skip its final multiplier test; 2 of these 300 problems.  There the
    condensed answer fails its own KKT test and the twin's is strictly better;
    elsewhere the two agree.)"""
    rng = np.random.default_rng(SEED + 1)
    worst = 0.0
    active = n_cmp = 0
    for _ in range(300):
        qp = _small(rng, nc=0, ncN=0, nx=int(rng.integers(1, 7)), nu=int(rng.integers(1, 4)))
        res = oq.solve(qp)
        assert res.status == oq.OK
        _assert_kkt(qp, res)
        H, g = hz.condense(qp)
        lb, ub = qp.lbu.reshape(-1), qp.ubu.reshape(-1)
        U, status, _, _ = bqp.solve(H, g, lb, ub)
        assert status == bqp.OK
        u = res.u.reshape(-1)
        assert _box_kkt_ok(H, g, lb, ub, u)
        f, f_c = 0.5 * u @ H @ u + g @ u, 0.5 * U @ H @ U + g @ U
        assert f <= f_c + 1e-12 * (1 + abs(f_c))
        if _box_kkt_ok(H, g, lb, ub, U):
            worst = max(worst, _rel_err(qp, res.u, U.reshape(qp.N, qp.nu)))
            n_cmp += 1
        active += int(np.sum(res.ws.ustate != 0))
    assert worst <= 1e-9
    assert n_cmp >= 290 and active >= 300


def test_unconstrained_first_is_one_riccati_pass():
    """A cold problem whose unconstrained minimiser meets every row (the box and
    rows widened around it): 0 iterations, the working set stays empty, and the
    answer is the unconstrained one; one row pulled past it costs iterations."""
    rng = np.random.default_rng(SEED + 2)
    for _ in range(40):
        qp = _small(rng, nc=int(rng.integers(1, 3)))
        u_free = hz.unconstrained(qp)
        x_free = oq.simulate(qp, u_free)
        stage, C, D, *_ = qp.rows()
        c = np.array([C[g] @ x_free[stage[g]] + (D[g] @ u_free[stage[g]] if stage[g] < qp.N else 0)
                      for g in range(stage.size)])  # fmt: skip
        m = 1.0 + np.abs(c)
        f = _fields(qp)
        f.update(lbu=u_free - 1.0, ubu=u_free + 1.0)
        f.update(
            lc=(c - m)[: qp.N * qp.nc].reshape(qp.N, qp.nc),
            uc=(c + m)[: qp.N * qp.nc].reshape(qp.N, qp.nc),
        )
        f.update(lcN=(c - m)[qp.N * qp.nc :], ucN=(c + m)[qp.N * qp.nc :])  # fmt: skip
        wide = oq.OCPQP(**f)
        res = oq.solve(wide)
        assert res.status == oq.OK and res.iterations == 0
        assert not np.any(res.ws.ustate) and not np.any(res.ws.cstate) and not res.ws.E
        assert np.allclose(res.u, u_free, rtol=1e-8, atol=1e-10 * (1 + np.abs(u_free).max()))
        uc = np.array(f["uc"])
        uc[-1, 0] = c[(qp.N - 1) * qp.nc] - 0.5 * m[(qp.N - 1) * qp.nc]  # now it binds
        tight = oq.OCPQP(**{**f, "uc": uc, "lc": np.minimum(f["lc"], uc)})
        rt = oq.solve(tight)
        assert rt.status in (oq.OK, oq.INFEASIBLE) and rt.iterations >= 1


# --------------------------------------------------------------------------------------
# Infeasibility and soft rows
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_infeasible_hard_rows_are_reported_and_soft_rows_absorb_them():
    rng = np.random.default_rng(SEED + 3)
    n_inf = 0
    for _ in range(80):
        qp = _small(
            rng,
            infeasible=True,
            soft_frac=0.0,
            nc=int(rng.integers(1, 3)),
            nx=int(rng.integers(2, 5)),
        )
        res = oq.solve(qp)
        _, _, _, st = hz.clarabel_ocp(qp, polish=False)
        assert np.all(np.isfinite(res.u)) and np.all((res.u >= qp.lbu) & (res.u <= qp.ubu))
        assert np.all(np.isfinite(res.x))
        if st == "PrimalInfeasible":
            assert res.status == oq.INFEASIBLE
            n_inf += 1
            # the same rows soft: solved, the slack carries the violation
            soft = oq.OCPQP(**{**_fields(qp), "soft": np.ones_like(qp.soft), "z": 10.0, "Z": 1.0,
                               "softN": np.ones_like(qp.softN), "zN": 10.0, "ZN": 1.0})  # fmt: skip
            rs = oq.solve(soft)
            assert rs.status == oq.OK
            assert np.max(rs.s) > 1e-6
            _assert_kkt(soft, rs)
            u_ref, x_ref, s_ref, st2 = hz.clarabel_ocp(soft)
            f, f_ref = (
                oq.objective(soft, rs.u, rs.x, rs.s),
                oq.objective(soft, u_ref, x_ref, s_ref),
            )
            assert f <= f_ref + 1e-9 * (1 + abs(f_ref))
        else:
            assert res.status == oq.OK
            _assert_kkt(qp, res)
    assert n_inf >= 50


def _fields(qp):
    names = ["A", "B", "x0", "lbu", "ubu", "R", "b", "Q", "q", "r", "P", "p", "C", "D", "lc", "uc"]
    names += ["soft", "z", "Z", "CN", "lcN", "ucN", "softN", "zN", "ZN"]
    return {n: getattr(qp, n) for n in names}


@pytest.mark.slow
def test_exact_penalty_soft_rows_are_met_exactly_when_they_can_be():
    """Soft rows with z above the hard problem's multipliers give the hard
    solution with zero slack; with z below, the slack opens and the cost drops."""
    rng = np.random.default_rng(SEED + 4)
    n_exact = n_open = 0
    for _ in range(100):
        qp = _small(rng, soft_frac=0.0, nc=int(rng.integers(1, 3)), active=0.8)
        hard = oq.solve(qp)
        assert hard.status == oq.OK
        lam = np.max(np.abs(hard.lam_c), initial=0.0)
        if lam == 0.0:
            continue
        f = _fields(qp)
        big = oq.OCPQP(**{**f, "soft": True, "z": 2 * lam + 1.0, "Z": 1.0,
                          "softN": True, "zN": 2 * lam + 1.0, "ZN": 1.0})  # fmt: skip
        rb = oq.solve(big)
        assert rb.status == oq.OK
        assert np.max(np.abs(rb.s)) == 0.0  # exactly met: the slack bound stays in W
        assert _rel_err(qp, rb.u, hard.u) <= 1e-9
        _assert_kkt(big, rb)
        n_exact += 1
        small = oq.OCPQP(**{**f, "soft": True, "z": 0.25 * lam, "Z": 1e-3 * (1 + lam),
                            "softN": True, "zN": 0.25 * lam, "ZN": 1e-3 * (1 + lam)})  # fmt: skip
        rs = oq.solve(small)
        assert rs.status == oq.OK
        _assert_kkt(small, rs)
        if np.max(rs.s) > 0:
            n_open += 1
            assert oq.objective(qp, rs.u, rs.x) < oq.objective(qp, hard.u, hard.x)
    assert n_exact >= 50 and n_open >= 40


# --------------------------------------------------------------------------------------
# Closed-loop MPC problems
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def closed_loop():
    """{(name, N): [(OCPQP, (H, g, lb, ub)), ...]} of SE23MPC flying a circle.

    The default MPC from 1 m / 0.8 rad / 1 m/s (thrust and rates saturate); the
    paper's MPC (Q up to 9e9) from 2 cm / 0.05 rad (rates saturated)."""
    runs = {
        "default": (default_config(), {"offset": 1.0, "rotvec": 0.8, "velocity": 1.0}),
        "paper": (paper_config(), {"offset": 0.02, "rotvec": 0.05}),
    }
    steps = {("default", 10): 20, ("default", 20): 6, ("paper", 10): 20}
    return {
        (name, N): hz.closed_loop_ocps(runs[name][0].replace(horizon=N), k, **runs[name][1])
        for (name, N), k in steps.items()
    }


@pytest.mark.slow
@pytest.mark.parametrize("key", [("default", 10), ("default", 20), ("paper", 10)])
def test_closed_loop_box_only_equals_the_mpc_qp_and_warm_starts_pay(closed_loop, key):
    """The MPC's own QP (the controller's condensed H, g, lb, ub) solved by the
    condensed box-QP solver equals the OCP twin on the stage-wise form, warm
    (shift between steps) and cold; the warm starts take fewer iterations."""
    probs = closed_loop[key]
    ws = None
    it_warm = it_cold = n_active = 0
    for qp, (H, g, lb, ub) in probs:
        res = oq.solve(qp, ws)
        cold = oq.solve(qp)
        assert res.status == cold.status == oq.OK
        U, status, _, _ = bqp.solve(H, g, lb, ub)
        assert status == bqp.OK
        Un = U.reshape(qp.N, qp.nu)
        assert _rel_err(qp, res.u, Un) <= 1e-9
        assert _rel_err(qp, cold.u, Un) <= 1e-9
        _assert_kkt(qp, res, 1e-12)
        ws = oq.shift(res.ws, qp.nc)
        it_warm += res.iterations
        it_cold += cold.iterations
        n_active += int(np.sum(res.ws.ustate != 0))
    assert n_active > 0
    assert it_warm < 0.5 * it_cold


@pytest.mark.parametrize(
    ("key", "comps", "soft"),
    [
        (("default", 10), (0, 1, 2), False),  # attitude error rows, hard
        (("default", 10), (3, 4, 5), False),  # velocity error rows, hard
        (("default", 10), (6, 7, 8), True),  # position error rows, soft
        (("default", 20), (3, 4, 5), False),
        (("paper", 10), (0, 1, 2), False),
        (("paper", 10), (6, 7, 8), True),
    ],
)
@pytest.mark.slow
def test_closed_loop_with_active_state_rows(closed_loop, key, comps, soft):
    """State rows on xi at stages 1..N (and terminal) placed between the du = 0
    trajectory (feasible) and the box-only optimum (so they bind), each step: the
    twin certifies, is no worse than the tight reference, and equals it where
    the reference certifies; warm starts (the shifted working set of the
    previous step's problem) give the same answer."""
    rng = np.random.default_rng(SEED + 5)
    probs = closed_loop[key][:: 5 if key[1] == 10 else 3]
    ws = None
    n_rows = n_pen = n_cmp = 0
    for qp, _ in probs:
        q2 = hz.with_rows(qp, rng, comps=comps, soft=soft, z=1e6 if not soft else 1.0, Z=1.0)
        res = oq.solve(q2)
        assert res.status == oq.OK
        _assert_kkt(q2, res)
        warm = oq.solve(q2, ws)
        assert warm.status == oq.OK
        assert _rel_err(q2, warm.u, res.u) <= 1e-9
        ws = oq.shift(warm.ws, q2.nc)
        u_ref, x_ref, s_ref, st = hz.clarabel_ocp(q2)
        f, f_ref = oq.objective(q2, res.u, res.x, res.s), oq.objective(q2, u_ref, x_ref, s_ref)
        assert f <= f_ref + 1e-9 * abs(f_ref)
        if st.endswith("+polished"):
            assert _rel_err(q2, res.u, u_ref) <= ACC
            n_cmp += 1
        n_rows += len(res.ws.E)
        n_pen += int(np.sum(np.abs(res.ws.cstate) == 2))
    assert n_rows + n_pen > 0
    if soft:
        assert n_pen > 0  # the soft rows are violated (penalised) somewhere
    if key[0] == "default":
        assert n_cmp >= len(probs) - 1


@pytest.mark.parametrize("key", [("default", 10), ("default", 20)])
def test_the_penalty_predictor_penalises_a_bound_soft_tube_at_once(closed_loop, key, monkeypatch):
    """Soft position rows with a small L1 weight, violated with a positive slack along
    the horizon: the dual method alone walks each row 0 -> +-1 -> +-2 (two iterations
    a row); with the penalty predictor the same solution (KKT-certified, equal to the
    predictor-less solve) takes a few rounds, cold and warm."""
    rng = np.random.default_rng(SEED + 11)
    probs = closed_loop[key][::3]
    it = {True: 0, False: 0}
    n_pen = 0
    for use in (True, False):
        monkeypatch.setattr(oq.solver, "PREDICT_ROUNDS", 6 if use else 0)
        ws = None
        for qp, _ in probs:
            q2 = hz.with_rows(qp, np.random.default_rng(rng.integers(1 << 30)), comps=(6, 7, 8),
                              frac=0.9, soft=True, z=1e-3, Z=1.0)  # fmt: skip
            cold = oq.solve(q2)
            warm = oq.solve(q2, ws)
            assert cold.status == warm.status == oq.OK
            _assert_kkt(q2, cold)
            _assert_kkt(q2, warm)
            assert _rel_err(q2, warm.u, cold.u) <= 1e-9
            ws = oq.shift(warm.ws, q2.nc)
            it[use] += cold.iterations + warm.iterations
            n_pen += int(np.sum(np.abs(cold.ws.cstate) == 2)) if use else 0
    assert n_pen >= 3 * len(probs)  # rows do bind with a slack
    assert it[True] <= 0.5 * it[False], it


# --------------------------------------------------------------------------------------
# The method's properties
# --------------------------------------------------------------------------------------


def test_iteration_cap_returns_finite_inputs_in_the_box():
    rng = np.random.default_rng(SEED + 6)
    done = 0
    for _ in range(30):
        qp = _small(rng, N=5, nx=4, nu=2, nc=2, ncN=1, active=0.9)
        full = oq.solve(qp)
        if full.status != oq.OK or full.iterations < 4:
            continue
        n = full.iterations
        for cap in sorted({0, 1, n // 2, n - 1}):
            res = oq.solve(qp, max_iter=cap)
            assert res.status == oq.MAX_ITER and res.iterations == cap
            assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
            assert np.all((res.u >= qp.lbu) & (res.u <= qp.ubu))
            assert np.allclose(res.x, oq.simulate(qp, res.u))
        res = oq.solve(qp, max_iter=n)
        assert res.status == oq.OK and np.array_equal(res.u, full.u)
        done += 1
        if done == 8:
            break
    assert done == 8


def test_warm_start_on_the_same_problem_takes_no_step():
    rng = np.random.default_rng(SEED + 7)
    n = 0
    for _ in range(60):
        qp = _small(rng, active=0.8)
        r1 = oq.solve(qp)
        if r1.status != oq.OK or r1.iterations == 0:
            continue
        r2 = oq.solve(qp, r1.ws)
        assert r2.status == oq.OK and r2.iterations == 0
        assert _rel_err(qp, r2.u, r1.u) <= 1e-12
        n += 1
    assert n >= 30


def test_a_wrong_warm_start_is_repaired():
    """A warm start from another problem's working set (wrong-signed multipliers,
    rows that no longer bind or depend on each other) still gives the optimum."""
    rng = np.random.default_rng(SEED + 8)
    n_iter = 0
    for _ in range(40):
        dims = dict(N=4, nx=3, nu=2, nc=2, ncN=1)
        qa, qb = hz.random_ocp(rng, **dims, active=0.9), hz.random_ocp(rng, **dims, active=0.9)
        ra = oq.solve(qa)
        if ra.status != oq.OK:
            continue
        res = oq.solve(qb, ra.ws)
        cold = oq.solve(qb)
        assert res.status == cold.status
        if cold.status == oq.OK:
            assert _rel_err(qb, res.u, cold.u) <= 1e-8
            _assert_kkt(qb, res)
            n_iter += res.iterations
    assert n_iter > 0


def test_shift_moves_the_working_set_one_stage():
    rng = np.random.default_rng(SEED + 9)
    qp = hz.random_ocp(rng, N=5, nx=3, nu=2, nc=2, ncN=1, active=0.9)
    res = oq.solve(qp)
    ws = res.ws
    assert ws.warm
    s = oq.shift(ws, qp.nc)
    assert np.array_equal(s.ustate[:-1], ws.ustate[1:]) and np.array_equal(
        s.ustate[-1], ws.ustate[-1]
    )
    cs, cs0 = s.cstate[:10].reshape(5, 2), ws.cstate[:10].reshape(5, 2)
    assert np.array_equal(cs[:-1], cs0[1:]) and np.array_equal(cs[-1], cs0[-1])
    assert s.cstate[10] == ws.cstate[10]  # the terminal row keeps its state
    assert np.array_equal(s.u[:-1], ws.u[1:]) and np.array_equal(s.x[:-1], ws.x[1:])
    assert sorted(s.E) == sorted(int(g) for g in np.flatnonzero(np.abs(s.cstate) == 1))
    cold = oq.init_state(5, 3, 2, 2, 1)
    assert not oq.shift(cold, 2).warm


def test_fixed_inputs_and_equality_rows():
    rng = np.random.default_rng(SEED + 10)
    for _ in range(30):
        qp = _small(rng, N=4, nx=3, nu=2, nc=1, ncN=1)
        f = _fields(qp)
        lbu, ubu = qp.lbu.copy(), qp.ubu.copy()
        lbu[1, 0] = ubu[1, 0] = 0.5 * (lbu[1, 0] + ubu[1, 0])
        x_feas = oq.simulate(qp, np.clip(0.5 * (lbu + ubu), lbu, ubu))
        lc, uc = qp.lc.copy(), qp.uc.copy()
        val = qp.C[2, 0] @ x_feas[2] + qp.D[2, 0] @ (0.5 * (lbu + ubu))[2]
        lc[2, 0] = uc[2, 0] = val  # a hard equality row
        soft = qp.soft.copy()
        soft[2, 0] = False
        q2 = oq.OCPQP(**{**f, "lbu": lbu, "ubu": ubu, "lc": lc, "uc": uc, "soft": soft})
        res = oq.solve(q2)
        assert res.status == oq.OK
        assert res.u[1, 0] == lbu[1, 0]
        c = q2.C[2, 0] @ res.x[2] + q2.D[2, 0] @ res.u[2]
        assert abs(c - val) <= 1e-9 * (1 + abs(val))
        _assert_kkt(q2, res)
        u_ref, *_ = hz.clarabel_ocp(q2)
        assert _rel_err(q2, res.u, u_ref) <= ACC


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


def test_validation_names_the_field():
    rng = np.random.default_rng(SEED + 11)
    qp = _small(rng, N=3, nx=2, nu=2, nc=1, ncN=1)
    f = _fields(qp)
    cases = [
        ({"A": np.zeros((3, 2, 3))}, "OCPQP.A"),
        ({"B": np.zeros((2, 2, 2))}, "OCPQP.B"),
        ({"x0": np.zeros(3)}, "OCPQP.x0"),
        ({"Q": np.full((2, 2), np.nan)}, "OCPQP.Q"),
        ({"lbu": qp.ubu + 1.0}, "OCPQP.lbu/ubu"),
        ({"lc": np.full((3, 1), np.inf)}, "OCPQP.lc/uc"),
        ({"lc": np.full((3, 1), 1.0), "uc": np.full((3, 1), 0.0)}, "OCPQP.lc/uc"),
        ({"soft": True, "Z": 0.0}, "OCPQP.Z"),
        ({"soft": True, "Z": 1.0, "z": -1.0}, "OCPQP.z"),
        ({"softN": True, "ZN": -1.0}, "OCPQP.ZN"),
        ({"uc": np.full((3, 1), np.nan)}, "OCPQP.uc"),
    ]
    for change, field in cases:
        with pytest.raises(ConfigError) as exc:
            oq.OCPQP(**{**f, **change})
        assert exc.value.field == field, (change, exc.value)


def test_bad_values_give_invalid_input_and_a_safe_point():
    rng = np.random.default_rng(SEED + 12)
    qp = _small(rng, N=3, nx=2, nu=2, nc=1, ncN=1)
    f = _fields(qp)
    good = oq.solve(qp)
    bad = [
        {"A": np.where(np.arange(12).reshape(3, 2, 2) == 5, np.nan, qp.A)},
        {"x0": np.array([np.inf, 0.0])},
        {"lbu": qp.ubu + 1.0},
        {"lc": np.full((3, 1), np.inf)},
        {"soft": True, "z": 1.0, "Z": 0.0},
        {"q": np.full((3, 2), np.nan)},
    ]
    for change in bad:
        q = oq.OCPQP.unvalidated(**{**f, **change})
        for ws in (None, good.ws):
            res = oq.solve(q, ws)
            assert res.status == oq.INVALID_INPUT and res.iterations == 0
            assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
            ok = q.lbu <= q.ubu
            assert np.all((res.u >= q.lbu)[ok] & (res.u <= q.ubu)[ok])
            if ws is not None:  # the working set is left alone
                assert np.array_equal(res.ws.ustate, ws.ustate)
                assert np.array_equal(res.ws.cstate, ws.cstate)
    res = oq.solve(qp, max_iter=-1)
    assert res.status == oq.INVALID_INPUT


def test_indefinite_input_weight_fails_safely():
    rng = np.random.default_rng(SEED + 13)
    qp = _small(rng, N=3, nx=2, nu=2, nc=0, ncN=0)
    R = np.array(qp.R)
    R[1] = np.array([[1.0, 0.0], [0.0, -50.0]])
    q = oq.OCPQP(**{**_fields(qp), "R": R, "Q": np.zeros((3, 2, 2)), "P": np.zeros((2, 2))})
    res = oq.solve(q)
    assert res.status == oq.SOLVER_FAILED
    assert np.all(np.isfinite(res.u)) and np.all((res.u >= q.lbu) & (res.u <= q.ubu))
    assert not res.ws.warm


def test_schur_capacity_is_reported():
    rng = np.random.default_rng(SEED + 14)
    for _ in range(50):
        qp = _small(rng, N=4, nx=3, nu=2, nc=2, ncN=1, soft_frac=0.0, active=0.9)
        res = oq.solve(qp)
        if res.status == oq.OK and len(res.ws.E) >= 2:
            capped = oq.solve(qp, max_active=len(res.ws.E) - 1)
            assert capped.status == oq.SOLVER_FAILED
            assert np.all((capped.u >= qp.lbu) & (capped.u <= qp.ubu))
            return
    pytest.fail("no problem with two Schur rows in the sample")
