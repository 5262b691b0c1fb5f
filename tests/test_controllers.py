"""se23gen.controllers: DARE, TVLQR, condensing, the box QP (se23gen.qp_reference), bounds,
the controllers.

Every random draw is seeded.  The closed-loop checks integrate the 15-state
control model (no drag, no rate lag) with RK4 here, not the project's simulator.
"""

from __future__ import annotations

import json

import mpc_sparse
import numpy as np
import pytest
import scipy.linalg as sla

from se23gen import error, lie, qp_reference, reference
from se23gen.controllers import (
    CONTROLLERS,
    DARELQR,
    SE23MPC,
    TVLQR,
    MPCConfig,
    PIVController,
    PIVGains,
    Status,
    common,
    default_config,
    make_controller,
    mpc,
    paper_config,
    riccati,
)
from se23gen.controllers import lqr as lqr_mod
from se23gen.controllers import mpc_config as mpc_config_mod
from se23gen.exceptions import ConfigError
from se23gen.model import QuadrotorParams, control_model_function

SEED = 20240611
PARAMS = QuadrotorParams()
Q_LQR = np.diag(lqr_mod.PAPER_LQR_Q)
R_LQR = np.diag(lqr_mod.PAPER_LQR_R)
HOVER_P = np.array([0.0, 0.0, 1.0])


def _hover_model(integral=True, params=PARAMS):
    As, Bs = common.stage_models(common.hover_stage(params), params, integral=integral)
    return As[0], Bs[0]


def _riccati_residual(A, B, Q, R, P):
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return np.max(np.abs(A.T @ P @ A - A.T @ P @ B @ K + Q - P))


def _hover_state(offset=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)):
    R = lie.so3_exp(np.asarray(rotvec, float))
    return np.concatenate([HOVER_P + np.asarray(offset, float), np.asarray(v, float), R.reshape(9)])


# --------------------------------------------------------------------------------------
# Plumbing: stage models and the error of a measured state
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("model_drag", [False, True])
def test_stage_models_read_row_major_stages_and_match_error_linearize(model_drag):
    rng = np.random.default_rng(SEED + 11)
    ref = reference.circle(
        radius=1.5, period=5.0, yaw="tangent", params=PARAMS, drag_aware=model_drag
    )
    ts = rng.uniform(0, 5, 6)
    S = ref.stages(ts)
    D = PARAMS.D if model_drag else np.zeros((3, 3))
    h = 0.004
    for method in ("euler", "zoh"):
        As, Bs = common.stage_models(
            S, PARAMS, model_drag=model_drag, integral=True, c1=0.3, h=h, method=method
        )
        for k, s in enumerate(S):
            A, B = error.linearize(
                s[6:15].reshape(3, 3), s[3:6], s[0:3], s[15], s[16:19], PARAMS.mass, D
            )
            Aa, Ba = error.augment(A, B, 0.3)
            if method == "euler":
                Ad, Bd = np.eye(12) + h * Aa, h * Ba
            else:
                M = sla.expm(h * np.block([[Aa, Ba], [np.zeros((4, 16))]]))
                Ad, Bd = M[:12, :12], M[:12, 12:]
            np.testing.assert_allclose(As[k], Ad, rtol=0, atol=1e-13)
            np.testing.assert_allclose(Bs[k], Bd, rtol=0, atol=1e-13)


def test_error_and_rotation_match_error_state():
    rng = np.random.default_rng(SEED + 12)
    for _ in range(10):
        R_r = lie.so3_exp(rng.normal(size=3))
        R = lie.so3_exp(rng.normal(size=3))
        p, v, p_r, v_r = rng.normal(size=(4, 3))
        stage = np.concatenate([p_r, v_r, R_r.reshape(9), [9.0], rng.normal(size=3)])
        x = np.concatenate([p, v, R.reshape(9)])
        xi, dR = common.error_and_rotation(x, stage)
        np.testing.assert_allclose(xi, error.error_state(R, v, p, R_r, v_r, p_r), atol=1e-13)
        np.testing.assert_allclose(dR, R.T @ R_r, atol=1e-15)


# --------------------------------------------------------------------------------------
# DARE and the LQRs
# --------------------------------------------------------------------------------------


def test_dare_matches_scipy_on_the_paper_hover_model():
    """12-state Euler hover model with the paper's LQR weights.

    This DARE is ill-conditioned: the integral state with c1 = 0.01 leaves a
    closed-loop mode at c1 sqrt(Q_int / Q_p) = 3.2e-4 rad/s (a pole at
    1 - 6e-7 per step), and scipy's Schur-based solution has a Riccati residual
    of ~2e-7 there (ours ~3e-11), so the two differ by ~1e-6 relative.  scipy's
    answer refined by one Newton (Hewer) step, a Lyapunov solve, is as
    accurate as ours; the 1e-8 comparison is against that.
    """
    A, B = _hover_model()
    P = riccati.dare(A, B, Q_LQR, R_LQR)
    Ps = sla.solve_discrete_are(A, B, Q_LQR, R_LQR)
    np.testing.assert_allclose(P, Ps, rtol=1e-5, atol=1e-5 * np.max(np.abs(Ps)))
    assert _riccati_residual(A, B, Q_LQR, R_LQR, P) < 1e-9 * np.max(np.abs(P))
    assert _riccati_residual(A, B, Q_LQR, R_LQR, P) <= _riccati_residual(A, B, Q_LQR, R_LQR, Ps)
    K = np.linalg.solve(R_LQR + B.T @ Ps @ B, B.T @ Ps @ A)
    Acl = A - B @ K
    P_newton = sla.solve_discrete_lyapunov(Acl.T, Q_LQR + K.T @ R_LQR @ K)
    np.testing.assert_allclose(P, P_newton, rtol=1e-8, atol=1e-8 * np.max(np.abs(P)))
    # and the slow mode is really there
    rates = -np.log(np.abs(np.linalg.eigvals(A - B @ riccati.lqr_gain(A, B, P, R_LQR)))) / 0.002
    assert np.min(rates) == pytest.approx(0.01 * np.sqrt(0.1 / 100.0), rel=1e-3)


def test_dare_matches_scipy_on_well_conditioned_problems():
    A, B = _hover_model(integral=False)
    P = riccati.dare(A, B, Q_LQR[:9, :9], R_LQR)
    Ps = sla.solve_discrete_are(A, B, Q_LQR[:9, :9], R_LQR)
    np.testing.assert_allclose(P, Ps, rtol=1e-8, atol=1e-8 * np.max(np.abs(Ps)))
    rng = np.random.default_rng(SEED)
    for _ in range(10):
        n, m = 6, 2
        A = rng.normal(size=(n, n)) * 0.6
        B = rng.normal(size=(n, m))
        Q = np.diag(rng.uniform(0.5, 5.0, n))
        R = np.diag(rng.uniform(0.1, 2.0, m))
        np.testing.assert_allclose(
            riccati.dare(A, B, Q, R), sla.solve_discrete_are(A, B, Q, R), rtol=1e-8, atol=1e-10
        )


def test_dare_refuses_an_unstabilisable_pair():
    A = np.diag([1.5, 0.5])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(Exception, match="stabilising"):
        riccati.dare(A, B, np.eye(2), np.eye(1))


def test_tvlqr_on_stationary_hover_keeps_the_dare_gain_and_dare_lqr_equals_it():
    ref = reference.hover(position=HOVER_P, duration=10.0)
    tv = TVLQR(ref, PARAMS)
    dl = DARELQR(PARAMS)
    A, B = _hover_model()
    K = riccati.lqr_gain(A, B, riccati.dare(A, B, Q_LQR, R_LQR), R_LQR)
    assert tv.gains.shape == (5001, 4, 12)
    np.testing.assert_allclose(dl.gain, K, rtol=0, atol=1e-10 * np.max(np.abs(K)))
    # P_N = DARE is a fixed point of the recursion: every gain is the DARE gain
    err = np.max(np.abs(tv.gains - K[None]), axis=(1, 2)) / np.max(np.abs(K))
    assert np.max(err) < 1e-8


def test_tvlqr_gains_converge_to_the_dare_gain_far_from_the_end():
    """From P_N = Q (not the DARE), on the 9-state model whose modes are all fast.

    (On the 12-state model the 3e-4 rad/s mode makes this take hours of horizon.)
    """
    ref = reference.hover(position=HOVER_P, duration=20.0)
    Q9 = Q_LQR[:9, :9]
    tv = TVLQR(ref, PARAMS, Q=Q9, integral=False, terminal_cost=Q9)
    K = DARELQR(PARAMS, Q=Q9, integral=False).gain
    rel = np.max(np.abs(tv.gains - K[None]), axis=(1, 2)) / np.max(np.abs(K))
    n = tv.gains.shape[0]
    assert np.max(rel[: n // 2]) < 1e-8
    assert rel[-1] > 1e-2  # near the end the finite horizon shows


def test_tvlqr_gain_lookup_uses_the_reference_clock():
    ref = reference.waypoints([[0, 0, 1], [1, 0, 1]], [2.0, 6.0])
    tv = TVLQR(ref, PARAMS)
    assert tv.times[0] == 2.0 and tv.times[-1] == pytest.approx(6.0)
    np.testing.assert_array_equal(tv._gain(0.0), tv.gains[0])
    np.testing.assert_array_equal(tv._gain(100.0), tv.gains[-1])
    np.testing.assert_array_equal(tv._gain(4.0), tv.gains[1000])


# --------------------------------------------------------------------------------------
# Condensing and the QP
# --------------------------------------------------------------------------------------


def _random_problem(rng, N, n, m=4, terminal=True):
    As = np.eye(n) + 0.02 * rng.normal(size=(N, n, n))
    Bs = 0.1 * rng.normal(size=(N, n, m))
    Q = rng.uniform(0.1, 10.0, n)
    R = rng.uniform(0.01, 1.0, m)
    P = np.diag(rng.uniform(1.0, 20.0, n)) if terminal else None
    x0 = rng.normal(size=n) * 0.7
    return As, Bs, Q, R, P, x0


def _simulate(As, Bs, x0, U):
    N, n, m = Bs.shape
    xs, x = [], x0
    for k in range(N):
        x = As[k] @ x + Bs[k] @ U[k * m : (k + 1) * m]
        xs.append(x)
    return np.array(xs)


def _cost(As, Bs, Q, R, P, x0, U):
    N, n, m = Bs.shape
    xs = _simulate(As, Bs, x0, U)
    W = [np.diag(Q)] * N
    if P is not None:
        W[-1] = P
    J = sum(xs[k] @ W[k] @ xs[k] for k in range(N))
    return J + sum(U[k * m : (k + 1) * m] @ np.diag(R) @ U[k * m : (k + 1) * m] for k in range(N))


@pytest.mark.parametrize("N", [1, 10, 20])
@pytest.mark.parametrize("n", [9, 12])
def test_condense_matches_impulse_responses_and_the_explicit_cost(N, n):
    rng = np.random.default_rng(SEED + 7 * N + n)
    As, Bs, Q, R, P, x0 = _random_problem(rng, N, n, terminal=(N % 2 == 0))
    m = 4
    H, g, Abar, Bbar = mpc.condense(As, Bs, Q, R, P, x0)
    assert H.shape == (N * m, N * m) and g.shape == (N * m,)
    # Abar column i = free response to xi_0 = e_i; Bbar column = response to a unit input
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        np.testing.assert_allclose(
            Abar[:, i], _simulate(As, Bs, e, np.zeros(N * m)).reshape(-1), rtol=0, atol=1e-13
        )
    for j in range(N * m):
        U = np.zeros(N * m)
        U[j] = 1.0
        np.testing.assert_allclose(
            Bbar[:, j], _simulate(As, Bs, np.zeros(n), U).reshape(-1), rtol=0, atol=1e-13
        )
    # J(U) = 1/2 U'HU + g'U + J(0) for any U (the cost is exactly quadratic)
    J0 = _cost(As, Bs, Q, R, P, x0, np.zeros(N * m))
    for _ in range(5):
        U = rng.normal(size=N * m)
        J = _cost(As, Bs, Q, R, P, x0, U)
        assert 0.5 * U @ H @ U + g @ U + J0 == pytest.approx(J, rel=1e-11, abs=1e-11)
    np.testing.assert_array_equal(H, H.T)
    assert np.min(np.linalg.eigvalsh(H)) > 0


def test_condensed_tight_qp_matches_the_sparse_formulation_with_active_bounds():
    rng = np.random.default_rng(SEED + 1)
    n_active = 0
    for trial in range(16):
        N = (1, 5, 10, 20)[trial % 4]
        n = 12 if trial % 2 else 9
        As, Bs, Q, R, P, x0 = _random_problem(rng, N, n, terminal=bool(trial % 3))
        lb = -rng.uniform(0.1, 1.0, 4 * N)
        ub = rng.uniform(0.1, 1.0, 4 * N)
        H, g, _, _ = mpc.condense(As, Bs, Q, R, P, x0)
        res = qp_reference.solve_box_qp(H, g, lb, ub, tight=True)
        assert res.usable and res.kkt_certified and res.status in ("Solved", "AlmostSolved")
        U_star = mpc_sparse.sparse_qp(As, Bs, Q, R, P, x0, lb, ub)
        span = ub - lb
        assert np.max(np.abs(res.U - U_star) / span) <= 1e-6
        # KKT residuals directly
        grad = H @ res.U + g
        at_lo = res.U <= lb + 1e-12 * span
        at_up = res.U >= ub - 1e-12 * span
        free = ~(at_lo | at_up)
        scale = np.max(np.abs(g)) + np.max(np.abs(H))
        assert np.all(res.U >= lb) and np.all(res.U <= ub)
        assert np.max(np.abs(grad[free]), initial=0.0) <= 1e-9 * scale
        assert np.all(grad[at_lo] >= -1e-9 * scale) and np.all(grad[at_up] <= 1e-9 * scale)
        pg = np.max(np.abs(res.U - np.clip(res.U - grad, lb, ub)))
        assert pg <= 1e-9 * scale
        kkt = qp_reference.kkt_residuals(H, g, lb, ub, res.U)
        assert kkt["complementarity"] <= 1e-9 * scale * np.max(span)
        n_active += int(np.sum(at_lo | at_up))
    assert n_active > 50  # the bounds really were active


def test_polish_certifies_and_plain_clarabel_is_close():
    rng = np.random.default_rng(SEED + 2)
    As, Bs, Q, R, P, x0 = _random_problem(rng, 10, 12)
    lb, ub = -0.3 * np.ones(40), 0.3 * np.ones(40)
    H, g, _, _ = mpc.condense(As, Bs, Q, R, P, x0)
    tight = qp_reference.solve_box_qp(H, g, lb, ub, tight=True)
    loose = qp_reference.solve_box_qp(H, g, lb, ub, polish=False)
    assert tight.kkt_certified and not loose.kkt_certified
    assert np.max(np.abs(tight.U - loose.U)) / 0.6 < 1e-4
    # loose tolerances + polish: the same active set, so the same exact solution
    assert np.max(np.abs(qp_reference.solve_box_qp(H, g, lb, ub).U - tight.U)) < 1e-12


def test_qp_bounds_are_the_box_rule_about_the_rates_or_the_rate_commands():
    """qp_bounds (the CasADi box evaluated): du_f in [f_r - f_max, f_r - f_min], du_w about
    dR w_r,0 at stage 0 and w_r,k later; with ``steps`` (the rate lag) about the commands
    w_r,k + tau (w_r,k+1 - w_r,k) / h_k, stage 0 rotated by dR."""
    rng = np.random.default_rng(SEED + 4)
    ref = reference.named("lemniscate-fast", PARAMS, 20.0)  # its rates vary
    rm, tau = np.asarray(PARAMS.rate_max), PARAMS.rate_time_constant
    steps = 0.002 * 1.25 ** np.arange(10)
    W = ref.stages(5.0 + np.concatenate([[0.0], np.cumsum(steps)]))
    dR = lie.so3_exp(rng.normal(size=3) * 0.3)
    for st in (None, steps):
        lb, ub = mpc.qp_bounds(W, dR, PARAMS, horizon=10, steps=st)
        w = W[:10, 16:19].copy()
        if st is not None:
            w = w + tau * (W[1:11, 16:19] - w) / st[:, None]
            assert np.max(np.abs(w - W[:10, 16:19])) > 1e-3  # the commands are not w_r
        w[0] = dR @ w[0]
        lb, ub = lb.reshape(10, 4), ub.reshape(10, 4)
        np.testing.assert_allclose(lb[:, 0], W[:10, 15] - PARAMS.thrust_max, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ub[:, 0], W[:10, 15] - PARAMS.thrust_min, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lb[:, 1:], w - rm, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ub[:, 1:], w + rm, rtol=0, atol=1e-12)
    with pytest.raises(ConfigError, match="qp_bounds.window"):
        mpc.qp_bounds(W[:10], dR, PARAMS, horizon=10, steps=steps)  # stage N is needed


def test_qp_bounds_keep_the_applied_input_within_the_limits():
    rng = np.random.default_rng(SEED + 3)
    ref = reference.circle(radius=1.0, period=6.0, params=PARAMS)
    rm = np.asarray(PARAMS.rate_max)
    for _ in range(30):
        W = ref.window(rng.uniform(0, 6), 11, 0.002)
        R_r = W[0, 6:15].reshape(3, 3)
        R = R_r @ lie.so3_exp(rng.normal(size=3) * 0.4)
        dR = R.T @ R_r
        lb, ub = mpc.qp_bounds(W, dR, PARAMS)
        assert lb.shape == (40,) and np.all(lb < ub)
        for U in (lb, ub, lb + rng.random(40) * (ub - lb)):
            u = error.input_from_error(U[:4], W[0, 15], W[0, 16:19], dR)
            assert PARAMS.thrust_min - 1e-12 <= u[0] <= PARAMS.thrust_max + 1e-12
            assert np.all(np.abs(u[1:]) <= rm + 1e-12)
            for k in range(1, 10):  # nominal stages: dR = I
                uk = error.input_from_error(U[4 * k : 4 * k + 4], W[k, 15], W[k, 16:19], np.eye(3))
                assert PARAMS.thrust_min - 1e-12 <= uk[0] <= PARAMS.thrust_max + 1e-12
                assert np.all(np.abs(uk[1:]) <= rm + 1e-12)
        u_lb = error.input_from_error(lb[:4], W[0, 15], W[0, 16:19], dR)
        assert u_lb[0] == pytest.approx(PARAMS.thrust_max)
        np.testing.assert_allclose(np.abs(u_lb[1:]), rm, rtol=1e-12)


# --------------------------------------------------------------------------------------
# The controllers
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hover_ref():
    return reference.hover(position=HOVER_P, duration=5.0, params=PARAMS)


def _window(ref, c, t=0.0):
    return ref.window(t, c.n_stages, c.window_step)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_each_controller_at_zero_error_on_hover_gives_hover_input(name, hover_ref):
    c = make_controller(name, hover_ref, PARAMS)
    for k in range(3):
        t = 0.002 * k
        u, info = c.step(t, _hover_state(), _window(hover_ref, c, t))
        assert info.status == Status.OK
        np.testing.assert_allclose(u, [PARAMS.mass * PARAMS.g, 0, 0, 0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("model_drag", [False, True])
@pytest.mark.parametrize("name", ["lqr", "mpc", "pid"])
def test_zero_error_on_a_circle_gives_the_reference_input(name, model_drag):
    ref = reference.circle(
        radius=1.0, period=8.0, yaw="tangent", params=PARAMS, drag_aware=model_drag
    )
    c = make_controller(name, ref, PARAMS, model_drag=model_drag)
    for t in (0.0, 1.234, 5.0):
        W = _window(ref, c, t)
        s = W[0]
        u, info = c.step(t, s[:15], W)
        assert info.status == Status.OK
        np.testing.assert_allclose(u, np.concatenate([[s[15]], s[16:19]]), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_inputs_are_finite_and_within_limits_for_bad_states(name, hover_ref):
    rng = np.random.default_rng(SEED + 4)
    c = make_controller(name, hover_ref, PARAMS)
    rm = np.asarray(PARAMS.rate_max)
    n_saturated = 0
    for k in range(25):
        x = _hover_state(
            rng.normal(size=3) * 1.5, rng.normal(size=3) * 3.0, rng.normal(size=3) * 1.2
        )
        t = 0.002 * k
        u, info = c.step(t, x, _window(hover_ref, c, t))
        assert info.status in (Status.OK, Status.MAX_ITER)
        assert isinstance(c.saturated, bool)
        n_saturated += c.saturated
        assert np.all(np.isfinite(u))
        assert PARAMS.thrust_min <= u[0] <= PARAMS.thrust_max
        assert np.all(np.abs(u[1:]) <= rm)
    assert n_saturated > 0  # these states do drive the inputs to the limits


@pytest.mark.parametrize("name", CONTROLLERS)
def test_invalid_input_gives_status_and_a_finite_fallback(name, hover_ref):
    c = make_controller(name, hover_ref, PARAMS)
    W = _window(hover_ref, c)
    bad_state = _hover_state()
    bad_state[4] = np.nan
    not_a_rotation = _hover_state()
    not_a_rotation[6] = 2.0
    for x, w in (
        (bad_state, W),
        (not_a_rotation, W),
        (_hover_state(), W[:-1] if len(W) > 1 else W[:0]),
    ):
        u, info = c.step(0.0, x, w)
        assert info.status == Status.INVALID_INPUT
        assert np.all(np.isfinite(u))
        np.testing.assert_allclose(u, [PARAMS.hover_thrust, 0, 0, 0], atol=1e-12)
    W_nan = W.copy()
    W_nan[0, 0] = np.inf
    u, info = c.step(0.0, _hover_state(), W_nan)
    assert info.status == Status.INVALID_INPUT and np.all(np.isfinite(u))


def test_mpc_nan_state_and_solver_failure_fallbacks(hover_ref, monkeypatch):
    c = SE23MPC(default_config().replace(polish=False), PARAMS)
    x = _hover_state((0.05, -0.02, 0.03))
    u0, info0 = c.step(0.0, x, _window(hover_ref, c))
    assert info0.status == Status.OK and info0.iterations > 0 and info0.solve_time_s > 0
    U_prev = c.last_result.U.copy()
    nan_state = x.copy()
    nan_state[0] = np.nan
    u, info = c.step(0.002, nan_state, _window(hover_ref, c, 0.002))
    assert info.status == Status.INVALID_INPUT and np.all(np.isfinite(u))

    def boom(*args, **kwargs):
        raise RuntimeError("injected")

    monkeypatch.setattr(qp_reference, "clarabel_solve", boom)
    W = _window(hover_ref, c, 0.002)
    u, info = c.step(0.002, x, W)
    assert info.status == Status.SOLVER_FAILED and np.all(np.isfinite(u))
    _, dR = common.error_and_rotation(x, W[0])
    expected = common.saturate(
        error.input_from_error(U_prev[4:8], W[0, 15], W[0, 16:19], dR), PARAMS
    )
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-12)  # the shifted solution
    c.reset()
    u, info = c.step(0.004, x, W)
    assert info.status == Status.SOLVER_FAILED
    np.testing.assert_allclose(u, [PARAMS.hover_thrust, 0, 0, 0], atol=1e-12)  # du = 0


def test_default_mpc_reproduces_the_infinite_horizon_lqr_unconstrained(hover_ref):
    """With P_N = DARE, N-step MPC = infinite-horizon LQR when no bound is active."""
    x = _hover_state((0.03, -0.02, 0.01), (0.05, 0.0, -0.02), (0.01, -0.02, 0.03))
    m = make_controller("mpc", hover_ref, PARAMS)
    same = dict(Q=mpc_config_mod.DEFAULT_MPC_Q, c1=mpc_config_mod.DEFAULT_MPC_C1)
    d = make_controller("lqr-dare", hover_ref, PARAMS, **same)
    t = make_controller("lqr", hover_ref, PARAMS, **same)
    for k in range(3):  # also with a non-zero integral state
        tk = 0.002 * k
        um, im = m.step(tk, x, _window(hover_ref, m, tk))
        ud, _ = d.step(tk, x, _window(hover_ref, d, tk))
        ut, _ = t.step(tk, x, _window(hover_ref, t, tk))
        assert im.status == Status.OK
        np.testing.assert_allclose(um, ud, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ut, ud, rtol=1e-9, atol=1e-9)
    assert np.any(m.xi_int != 0) and np.allclose(m.xi_int, d.xi_int, rtol=1e-12, atol=0)


def test_the_rate_lag_mpc_is_the_rate_lag_lqr_unconstrained_and_needs_the_rates(hover_ref):
    """rate_lag=True (the body-rate loop in the model, 15 states): on a stationary hover
    reference with no bound active the MPC (hover-DARE terminal) is the infinite-horizon
    LQR of the same lagged model and weights; both solvers agree; the measured rates
    are required (a 15-value state is refused)."""
    from se23gen.controllers.lqr import RATE_LAG_Q

    Q = mpc_config_mod.DEFAULT_MPC_Q + RATE_LAG_Q
    with pytest.raises(ConfigError, match=r"MPCConfig.Q = .* allowed 15 finite .*rate_lag=True"):
        make_controller("mpc", hover_ref, PARAMS, rate_lag=True)
    m = make_controller("mpc", hover_ref, PARAMS, rate_lag=True, Q=Q)
    r = make_controller("mpc", hover_ref, PARAMS, rate_lag=True, Q=Q, solver="riccati")
    d = make_controller("lqr-dare", hover_ref, PARAMS, Q=Q, c1=mpc_config_mod.DEFAULT_MPC_C1,
                        rate_lag=True)  # fmt: skip
    assert m.config.nx == 15
    x = np.concatenate([_hover_state((0.03, -0.02, 0.01), (0.05, 0.0, -0.02), (0.01, -0.02, 0.03)),
                        [0.05, -0.1, 0.02]])  # fmt: skip
    moved = 0.0
    for k in range(3):
        tk = 0.002 * k
        um, im = m.step(tk, x, _window(hover_ref, m, tk))
        ur, ir = r.step(tk, x, _window(hover_ref, r, tk))
        ud, _ = d.step(tk, x, _window(hover_ref, d, tk))
        assert im.status == ir.status == Status.OK
        np.testing.assert_allclose(um, ud, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ur, um, rtol=1e-9, atol=1e-9)
    # the measured rates matter: other rates, another input
    x2 = x.copy()
    x2[15:18] = 0.0
    m.reset()
    u2, _ = m.step(0.0, x2, _window(hover_ref, m))
    m.reset()
    u1, _ = m.step(0.0, x, _window(hover_ref, m))
    moved = float(np.max(np.abs(u2 - u1)))
    assert moved > 1e-3
    u, info = m.step(0.002, x[:15], _window(hover_ref, m, 0.002))
    assert info.status == Status.INVALID_INPUT and np.all(np.isfinite(u))


def test_freeze_integral_holds_the_integral_state(hover_ref):
    for name in ("lqr", "mpc", "pid"):
        c = make_controller(name, hover_ref, PARAMS)
        x = _hover_state((0.1, 0.0, 0.0))
        c.freeze_integral = True
        c.step(0.0, x, _window(hover_ref, c))
        held = np.copy(getattr(c, "xi_int", getattr(c, "integral", None)))
        assert np.all(held == 0)
        c.freeze_integral = False
        c.step(0.002, x, _window(hover_ref, c, 0.002))
        moved = np.copy(getattr(c, "xi_int", getattr(c, "integral", None)))
        assert np.any(moved != 0)
        c.reset()
        assert np.all(getattr(c, "xi_int", getattr(c, "integral", None)) == 0)


def test_piv_gain_rule():
    k = PIVGains.from_rate_time_constant(0.03)
    w_att = 1 / 0.03 / 4
    w_n = w_att / 4
    assert k.k_att == pytest.approx(w_att)
    assert (k.kp, k.kv, k.ki) == pytest.approx((w_n**2, 2 * w_n, w_n**3 / 10))
    assert PIVController(PARAMS).gains == k
    assert PIVController(PARAMS, tau=0.005).gains.kp == pytest.approx((50 / 4) ** 2)


@pytest.mark.slow
def test_piv_tilt_limit():
    ref = reference.hover(position=HOVER_P, params=PARAMS)
    c = PIVController(PARAMS)
    # 50 m to the side: the tilt would be ~88 deg without the limit
    x = _hover_state((-50.0, 0.0, 0.0))
    for _ in range(2000):  # let the attitude settle at the commanded (limited) tilt
        u, _ = c.step(0.0, x, ref.window(0.0, 1, 0.002))
        R = x[6:15].reshape(3, 3) @ lie.so3_exp(u[1:] * 0.002)
        x[6:15] = R.reshape(9)
    tilt = np.degrees(np.arccos(x[6:15].reshape(3, 3)[2, 2]))
    assert tilt == pytest.approx(35.0, abs=0.5)
    assert np.all(c.integral == 0)  # anti-windup: no integration while tilt-limited


# --------------------------------------------------------------------------------------
# Closed loop on the control model
# --------------------------------------------------------------------------------------


def _closed_loop(c, ref, x0, params, T=3.0, dt=0.002):
    f = control_model_function()
    D0 = np.zeros((3, 3))

    def rhs(x, u):
        return np.asarray(f(x, u, params.mass, D0, params.g)).reshape(15)

    x = x0.copy()
    for k in range(int(round(T / dt))):
        t = k * dt
        u, info = c.step(t, x, ref.window(t, c.n_stages, c.window_step))
        assert info.status == Status.OK
        k1 = rhs(x, u)
        k2 = rhs(x + 0.5 * dt * k1, u)
        k3 = rhs(x + 0.5 * dt * k2, u)
        k4 = rhs(x + dt * k3, u)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.linalg.norm(x[:3] - ref.sample(T).p)


OFFSET = 0.1 * np.array([0.6, 0.64, 0.48])  # 10 cm


@pytest.mark.slow
@pytest.mark.parametrize("name", ["lqr", "mpc", "mpc-paper", "pid"])
def test_closed_loop_on_the_control_model_reduces_a_10cm_offset(name):
    """Each controller cuts a 10 cm hover offset by >= 5x in 3 s (ideal rate tracking).

    mpc-paper flies a vehicle with 10 rad/s rate limits here: with the default
    (PX4 acro) 3.84 rad/s its 20 ms horizon and ~4500 rad/s/m position gain
    make it bang-bang and it diverges from 10 cm (next test).
    """
    params = PARAMS.replace(rate_max=(10.0, 10.0, 10.0)) if name == "mpc-paper" else PARAMS
    ref = reference.hover(position=HOVER_P, duration=5.0, params=params)
    c = make_controller(name, ref, params)
    e = _closed_loop(c, ref, _hover_state(OFFSET), params)
    assert e <= 0.1 / 5


@pytest.mark.slow
def test_paper_mpc_with_px4_rate_limits_converges_from_1cm_but_not_10cm():
    params = PARAMS.replace(rate_max=(3.84, 3.84, 3.49))
    ref = reference.hover(position=HOVER_P, duration=5.0, params=params)
    e_small = _closed_loop(
        make_controller("mpc-paper", ref, params), ref, _hover_state(0.1 * OFFSET), params, T=1.0
    )
    assert e_small < 1e-4  # 100x in 1 s
    e_big = _closed_loop(
        make_controller("mpc-paper", ref, params), ref, _hover_state(OFFSET), params, T=3.0
    )
    assert e_big > 0.1


# --------------------------------------------------------------------------------------
# Configuration and the factory
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"horizon": 0}, "MPCConfig.horizon"),
        ({"horizon": 201}, "MPCConfig.horizon"),
        ({"horizon": 2.5}, "MPCConfig.horizon"),
        ({"step": 0.0}, "MPCConfig.step"),
        ({"step": float("nan")}, "MPCConfig.step"),
        ({"Q": (1.0,) * 9}, "MPCConfig.Q"),  # integral=True needs 12
        ({"Q": (1.0,) * 11 + (-1.0,)}, "MPCConfig.Q"),
        ({"Q": (1.0,) * 11 + (0.0,)}, "MPCConfig.Q"),  # > 0 with terminal='dare'
        ({"R": (1.0, 1.0, 1.0)}, "MPCConfig.R"),
        ({"R": (1.0, 1.0, 1.0, 0.0)}, "MPCConfig.R"),
        ({"terminal": "lqr"}, "MPCConfig.terminal"),
        ({"integral": 1}, "MPCConfig.integral"),
        ({"c1": -0.1}, "MPCConfig.c1"),
        ({"discretization": "rk4"}, "MPCConfig.discretization"),
        ({"model_drag": "yes"}, "MPCConfig.model_drag"),
        ({"tol": 0.1}, "MPCConfig.tol"),
        ({"max_iter": 0}, "MPCConfig.max_iter"),
    ],
)
def test_mpc_config_validation_names_the_field(changes, field):
    with pytest.raises(ConfigError) as exc:
        default_config().replace(**changes)
    assert exc.value.field == field
    assert field in str(exc.value)


def test_mpc_config_presets_and_json():
    p = paper_config()
    assert (p.horizon, p.step, p.terminal, p.integral) == (10, 0.002, "none", False)
    assert p.Q == (1e5,) * 3 + (5e6,) * 3 + (7e9, 9e9, 4e9) and p.R == (1e3, 10, 10, 10)
    MPCConfig(Q=(1.0,) * 9, integral=False, terminal="none")  # 9 states without integral
    d = default_config()
    assert (d.horizon, d.step, d.terminal, d.integral, d.c1) == (10, 0.002, "dare-hover", True, 1.0)
    assert d.Q == (10.0,) * 6 + (100.0,) * 6 and d.R == lqr_mod.PAPER_LQR_R
    js = d.to_json()
    data = json.loads(js)
    assert list(data) == sorted(data) and " " not in js
    assert MPCConfig(**data) == d
    assert paper_config().to_json() != js


def test_make_controller_names_and_options(hover_ref):
    c = make_controller("mpc", hover_ref, PARAMS, horizon=5)
    assert isinstance(c, SE23MPC) and c.n_stages == 6 and c.window_step == 0.002
    c = make_controller("mpc-paper", hover_ref, PARAMS, dt=0.004)
    assert c.window_step == 0.004 and c.config.terminal == "none"
    assert make_controller("pid", hover_ref, PARAMS).name == "pid"
    assert isinstance(make_controller("lqr-dare", hover_ref, PARAMS), DARELQR)
    for name in CONTROLLERS:
        c = make_controller(name, hover_ref, PARAMS, dt=0.002, duration=7.0)
        assert c.name == name
        assert c.n_stages >= 1 and c.window_step > 0
    assert make_controller("lqr", hover_ref, PARAMS, duration=7.0).gains.shape[0] == 3501
    with pytest.raises(ConfigError) as exc:
        make_controller("ppo", hover_ref, PARAMS)
    assert exc.value.field == "controller"
    with pytest.raises(ConfigError):
        make_controller("mpc", hover_ref, PARAMS, horizont=5)
    with pytest.raises(ConfigError):
        make_controller("pid", hover_ref, PARAMS, kp=5)


def test_mpc_conditional_integration_band(hover_ref):
    """The default mpc's integral advances only while |xi_p| <= integral_band."""
    c = make_controller("mpc", hover_ref, PARAMS)
    band = c.config.integral_band
    assert band == mpc_config_mod.DEFAULT_MPC_INTEGRAL_BAND > 0
    far = _hover_state((band * 1.5, 0.0, 0.0))
    c.step(0.0, far, _window(hover_ref, c))
    assert np.all(c.xi_int == 0)
    near = _hover_state((band * 0.5, 0.0, 0.0))
    c.step(0.002, near, _window(hover_ref, c, 0.002))
    assert np.all(np.isfinite(c.xi_int)) and np.linalg.norm(c.xi_int) > 0
    with pytest.raises(ConfigError, match="integral_band"):
        mpc_config_mod.MPCConfig(integral_band=-0.1)


def test_mpc_integral_leak_decays_the_integral_outside_the_band(hover_ref):
    """integral_leak: outside the band the integral decays by 1 - leak dt a step (0 holds
    it); inside the band it integrates as without the leak."""
    base = mpc_config_mod.default_config()
    band = base.integral_band
    near = _hover_state((band * 0.5, 0.0, 0.0))
    far = _hover_state((band * 1.5, 0.0, 0.0))
    runs = {}
    for leak in (0.0, 0.5):
        c = SE23MPC(base.replace(integral_leak=leak), PARAMS, 0.002)
        hist = []
        for k, x in enumerate((near, near, far, far, far)):
            c.step(0.002 * k, x, _window(hover_ref, c, 0.002 * k))
            hist.append(c.xi_int.copy())
        runs[leak] = np.array(hist)
    held, leaked = runs[0.0], runs[0.5]
    np.testing.assert_array_equal(leaked[:2], held[:2])  # in the band: the same integral
    assert np.linalg.norm(held[1]) > 0
    np.testing.assert_array_equal(held[2:], np.repeat(held[1:2], 3, axis=0))  # held
    for k in (2, 3, 4):
        np.testing.assert_allclose(leaked[k], (1 - 0.5 * 0.002) * leaked[k - 1], rtol=1e-15)


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"integral_leak": -0.1}, r"MPCConfig.integral_leak"),
        ({"integral_leak": 1.5}, r"MPCConfig.integral_leak.*\[0.0, 1.0\] 1/s"),
        ({"integral_leak": float("nan")}, r"MPCConfig.integral_leak"),
        ({"integral_leak": 0.5, "integral_band": 0.0}, r"integral_leak.*integral_band = 0"),
    ],
)
def test_mpc_integral_leak_is_validated(fields, match):
    with pytest.raises(ConfigError, match=match):
        mpc_config_mod.MPCConfig(**fields)


def test_mpc_integral_leak_of_zero_leaves_the_hash():
    """Absent from the config's dict at 0, so the configs without it keep their hashes."""
    base = mpc_config_mod.default_config()
    assert "integral_leak" not in base.to_dict()
    assert base.replace(integral_leak=0.25).to_dict()["integral_leak"] == 0.25


# --------------------------------------------------------------------------------------
# The rate loop in the LQR's model (rate_lag)
# --------------------------------------------------------------------------------------


def test_rate_lag_lqr_states_gains_and_rate_commands():
    """With rate_lag the LQR has 15 states (the rate errors of the measured rates last),
    needs the measured rates (INVALID_INPUT and the fallback without them), and at
    zero error on the reference (measured rates = w_r) commands w_r + tau w_r'."""
    params = QuadrotorParams(rate_time_constant=0.03)
    ref = reference.circle(radius=1.0, period=4.0, params=params)
    c = TVLQR(ref, params, 0.002, duration=1.0, rate_lag=True)
    assert c.nx == 15 and c.gains.shape[1:] == (4, 15) and c.n_stages == 2
    t = 0.3
    s0, s1 = ref.sample(t), ref.sample(t + 0.002)
    window = np.stack([s0.stage(), s1.stage()])
    state = np.concatenate([s0.p, s0.v, s0.R.reshape(9), s0.w])
    u, info = c.step(t, state, window)
    assert info.status == Status.OK
    w_dot = (s1.w - s0.w) / 0.002
    np.testing.assert_allclose(u[1:4], s0.w + 0.03 * w_dot, atol=1e-9)
    np.testing.assert_allclose(u[0], s0.f, atol=1e-9)
    u, info = c.step(t, state[:15], window)  # no measured rates
    assert info.status == Status.INVALID_INPUT and np.all(np.isfinite(u))


@pytest.mark.slow
def test_rate_lag_keeps_the_lqr_on_the_fast_circle_of_the_realistic_scenario():
    """The realistic chain (delay, noise, mass error, gust) with its 30 ms rate loop
    known to the controller, on circle-fast: the LQR without the rate loop in its model
    diverges, with it it tracks (seeded, deterministic)."""
    from se23gen.sim import scenarios, simulate

    sc = scenarios.realistic()
    believed = sc.controller_params.replace(rate_time_constant=0.030)
    sc = sc.replace(controller_params=believed)
    ref = reference.named("circle-fast", believed, 6.0)
    start = ref.sample(0.0)
    hover = reference.hover(position=tuple(start.p), yaw=float(start.psi), params=believed)
    out = {}
    for lag in (False, True):
        c = make_controller("lqr", ref, believed, dt=sc.dt, duration=6.0, rate_lag=lag)
        pid = make_controller("pid", hover, believed, dt=sc.dt)
        out[lag] = simulate(c, ref, sc, 6.0, 0, pid).metrics()
    assert out[False]["diverged"]
    assert not out[True]["diverged"] and out[True]["pos_err_rms_m"] < 0.6


def test_mpc_solver_choice_is_validated(hover_ref):
    with pytest.raises(ConfigError, match="SE23MPC.solver"):
        make_controller("mpc", hover_ref, PARAMS, solver="qpoases")


@pytest.mark.slow
def test_mpc_stagewise_solver_flies_the_condensed_qps_answer():
    """solver="riccati" (the OCP twin on the stage-wise QP, warm-started) and the
    Clarabel reference on the condensed QP give the same inputs, step by step, on a
    closed loop that saturates the rates (circle-fast from a 0.3 m / 0.3 rad offset)."""
    from se23gen.sim import scenarios, simulate

    sc = scenarios.paper(init_pos_offset_m=(0.3, 0.0, 0.0), init_att_offset_rad=(0.3, 0.0, 0.0))
    ref = reference.named("circle-fast", sc.controller_params, 2.0)
    runs = {}
    for solver in ("clarabel", "riccati"):
        c = make_controller("mpc", ref, sc.controller_params, dt=sc.dt, solver=solver)
        runs[solver] = simulate(c, ref, sc, 1.0, 0)
    a, b = runs["clarabel"], runs["riccati"]
    saturated = np.any(
        np.abs(a.u[:, 1:]) >= 0.99 * np.asarray(sc.controller_params.rate_max), axis=1
    )
    assert saturated.sum() >= 10
    np.testing.assert_allclose(b.u, a.u, atol=1e-8)
    assert b.metrics()["diverged"] is False
