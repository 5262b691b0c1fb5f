"""se23gen.error: symbolic verification of A, B; exact error dynamics; discretisation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla

from se23gen import error, lie, verify
from se23gen.exceptions import ConfigError
from se23gen.model import QuadrotorParams, control_model, state_vector

SEED = 424242
G = 9.81
E3 = np.array([0.0, 0.0, 1.0])


def _random_reference(rng, with_drag=True):
    """A model-consistent reference stage: a_r from the control model with drag D."""
    R_r = lie.so3_exp(rng.normal(size=3) * 1.5)
    v_r = rng.normal(size=3) * 2.0
    f_r = 2.0 + 15.0 * rng.random()
    w_r = rng.normal(size=3)
    mass = 0.5 + rng.random()
    D = np.diag(rng.random(3)) if with_drag else np.zeros((3, 3))
    a_r = -G * E3 + f_r * R_r @ E3 / mass - R_r @ D @ R_r.T @ v_r / mass
    return dict(R_r=R_r, v_r=v_r, a_r=a_r, f_r=f_r, w_r=w_r, mass=mass, D=D)


@pytest.fixture(scope="module")
def jacobian_of_exact_dynamics():
    """casadi.jacobian of the exact F w.r.t. xi and du, and F itself (the function
    ``se23gen verify`` evaluates)."""
    return verify.exact_dynamics_jacobians()


@pytest.mark.parametrize("with_drag", [True, False])
def test_closed_form_A_B_equal_casadi_jacobian_of_exact_dynamics(
    jacobian_of_exact_dynamics, with_drag
):
    rng = np.random.default_rng(SEED + with_drag)
    for _ in range(50):
        r = _random_reference(rng, with_drag)
        A_ad, B_ad, F0 = (
            np.asarray(m)
            for m in jacobian_of_exact_dynamics(
                np.zeros(9),
                np.zeros(4),
                r["R_r"],
                r["v_r"],
                r["a_r"],
                r["f_r"],
                r["w_r"],
                r["mass"],
                r["D"],
                G,
            )
        )
        A, B = error.linearize(
            r["R_r"], r["v_r"], np.zeros(3), r["f_r"], r["w_r"], r["mass"], r["D"]
        )
        assert A.shape == (9, 9) and B.shape == (9, 4)
        np.testing.assert_allclose(A, A_ad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(B, B_ad, rtol=0, atol=1e-9)
        # the reference is a trajectory of the model: F(0, 0) = 0
        np.testing.assert_allclose(F0.ravel(), 0.0, atol=1e-12)


def test_closed_form_A_B_agree_with_finite_differences():
    rng = np.random.default_rng(SEED + 5)
    eps = 1e-6
    for _ in range(10):
        r = _random_reference(rng)
        A, B = error.linearize(
            r["R_r"], r["v_r"], np.zeros(3), r["f_r"], r["w_r"], r["mass"], r["D"]
        )

        def F(xi, du):
            return error.error_dynamics(
                xi, du, r["R_r"], r["v_r"], r["a_r"], r["f_r"], r["w_r"], r["mass"], r["D"], G
            )

        A_fd = np.column_stack(
            [(F(eps * e, np.zeros(4)) - F(-eps * e, np.zeros(4))) / (2 * eps) for e in np.eye(9)]
        )
        B_fd = np.column_stack(
            [(F(np.zeros(9), eps * e) - F(np.zeros(9), -eps * e)) / (2 * eps) for e in np.eye(4)]
        )
        np.testing.assert_allclose(A, A_fd, atol=1e-7)
        np.testing.assert_allclose(B, B_fd, atol=1e-7)


def test_closed_form_pins_the_conventions_blocks():
    rng = np.random.default_rng(SEED + 9)
    r = _random_reference(rng)
    A, B = error.linearize(r["R_r"], r["v_r"], np.zeros(3), r["f_r"], r["w_r"], r["mass"], r["D"])
    m, D, u_r = r["mass"], r["D"], r["R_r"].T @ r["v_r"]
    S = lie.skew
    np.testing.assert_allclose(A[0:3], 0.0)
    np.testing.assert_allclose(A[3:6, 0:3], (-S(r["f_r"] * E3) + S(D @ u_r) - D @ S(u_r)) / m)
    np.testing.assert_allclose(A[3:6, 3:6], -S(r["w_r"]) - D / m)
    np.testing.assert_allclose(A[6:9, 3:6], np.eye(3))
    np.testing.assert_allclose(A[6:9, 6:9], -S(r["w_r"]))
    np.testing.assert_allclose(B[0:3, 1:4], np.eye(3))
    np.testing.assert_allclose(B[3:6, 0], E3 / m)
    np.testing.assert_allclose(np.delete(B.ravel(), [1 + 0, 4 * 1 + 2, 4 * 2 + 3, 4 * 5 + 0]), 0.0)


def test_exact_error_dynamics_is_the_time_derivative_of_the_error():
    """F(xi, du) equals d/dt xi(X(t), X_r(t)) along the control model, away from xi = 0."""
    rng = np.random.default_rng(SEED + 11)
    params = QuadrotorParams()
    h = 1e-6
    for _ in range(10):
        r = _random_reference(rng)
        p_r = rng.normal(size=3)
        # vehicle state: a finite error from the reference
        xi_true = np.concatenate([rng.normal(size=3) * 0.8, rng.normal(size=6)])
        dR, dv, dp = lie.se23_split(lie.exp(xi_true))
        R = r["R_r"] @ dR.T
        v = r["v_r"] - R @ dv
        p = p_r - R @ dp
        du = rng.normal(size=4)
        u = error.input_from_error(du, r["f_r"], r["w_r"], dR)
        u_r = np.concatenate([[r["f_r"]], r["w_r"]])
        prm = params.replace(mass=r["mass"])
        x = state_vector(p, v, R)
        x_r = state_vector(p_r, r["v_r"], r["R_r"])
        xd = control_model(x, u, prm, drag=r["D"])
        xd_r = control_model(x_r, u_r, prm, drag=r["D"])

        def xi_at(s):
            xs, xrs = x + s * xd, x_r + s * xd_r
            return error.error_state(
                xs[6:15].reshape(3, 3),
                xs[3:6],
                xs[0:3],
                xrs[6:15].reshape(3, 3),
                xrs[3:6],
                xrs[0:3],
            )

        np.testing.assert_allclose(xi_at(0.0), xi_true, atol=1e-10)
        fd = (xi_at(h) - xi_at(-h)) / (2 * h)
        F = error.error_dynamics(
            xi_true, du, r["R_r"], r["v_r"], r["a_r"], r["f_r"], r["w_r"], r["mass"], r["D"], G
        )
        np.testing.assert_allclose(F, fd, atol=2e-6 * max(1.0, np.abs(F).max()))


def test_error_convention_is_X_inverse_X_r():
    rng = np.random.default_rng(SEED + 13)
    R, R_r = lie.so3_exp(rng.normal(size=3)), lie.so3_exp(rng.normal(size=3))
    v, v_r, p, p_r = (rng.normal(size=3) for _ in range(4))
    dR, dv, dp = error.left_invariant_error(R, v, p, R_r, v_r, p_r)
    dX = lie.inverse(lie.se23_from(R, v, p)) @ lie.se23_from(R_r, v_r, p_r)
    np.testing.assert_allclose(dR, R.T @ R_r, atol=1e-15)
    np.testing.assert_allclose(dX[0:3, 0:3], dR, atol=1e-15)
    np.testing.assert_allclose(dX[0:3, 3], dv, atol=1e-14)
    np.testing.assert_allclose(dX[0:3, 4], dp, atol=1e-14)
    np.testing.assert_allclose(dv, R.T @ (v_r - v), atol=1e-15)
    xi = error.error_state(R, v, p, R_r, v_r, p_r)
    np.testing.assert_allclose(lie.exp(xi), dX, atol=1e-12)
    # left invariance: the same group element applied to both leaves the error unchanged
    G_ = lie.exp(rng.normal(size=9))
    X2, Xr2 = G_ @ lie.se23_from(R, v, p), G_ @ lie.se23_from(R_r, v_r, p_r)
    xi2 = error.error_state(
        X2[0:3, 0:3], X2[0:3, 3], X2[0:3, 4], Xr2[0:3, 0:3], Xr2[0:3, 3], Xr2[0:3, 4]
    )
    np.testing.assert_allclose(xi2, xi, atol=1e-10)


def test_input_error_signs_and_round_trip():
    rng = np.random.default_rng(SEED + 17)
    dR = lie.so3_exp(rng.normal(size=3))
    f_r, w_r = 9.0, rng.normal(size=3)
    u = np.array([8.5, 0.1, -0.2, 0.3])
    du = error.input_error(u, f_r, w_r, dR)
    assert du[0] == pytest.approx(f_r - u[0])  # du_f = f_r - f
    np.testing.assert_allclose(du[1:], dR @ w_r - u[1:])
    np.testing.assert_allclose(error.input_from_error(du, f_r, w_r, dR), u, atol=1e-15)


def test_integral_augmented_model():
    rng = np.random.default_rng(SEED + 19)
    r = _random_reference(rng)
    A, B = error.linearize(r["R_r"], r["v_r"], np.zeros(3), r["f_r"], r["w_r"], r["mass"], r["D"])
    Aa, Ba = error.augment(A, B, c1=0.01)
    assert Aa.shape == (12, 12) and Ba.shape == (12, 4)
    np.testing.assert_array_equal(Aa[0:9, 0:9], A)
    np.testing.assert_array_equal(Aa[0:9, 9:12], 0.0)
    np.testing.assert_array_equal(Aa[9:12, 3:6], np.eye(3))  # + xi_v
    np.testing.assert_array_equal(Aa[9:12, 6:9], 0.01 * np.eye(3))  # + c1 xi_p
    np.testing.assert_array_equal(Aa[9:12, 0:3], 0.0)
    np.testing.assert_array_equal(Aa[9:12, 9:12], 0.0)
    np.testing.assert_array_equal(Ba[0:9], B)
    np.testing.assert_array_equal(Ba[9:12], 0.0)
    # the same function builds the CasADi form
    Ac, Bc = error.augment(ca.DM(A), ca.DM(B), 0.01)
    np.testing.assert_array_equal(np.asarray(Ac), Aa)


@pytest.mark.parametrize("h", [0.002, 0.02])
def test_discretisation_euler_and_zoh(h):
    rng = np.random.default_rng(SEED + 23)
    r = _random_reference(rng)
    A, B = error.linearize(r["R_r"], r["v_r"], np.zeros(3), r["f_r"], r["w_r"], r["mass"], r["D"])
    Ad, Bd = error.discretize(A, B, h)
    np.testing.assert_array_equal(Ad, np.eye(9) + h * A)
    np.testing.assert_array_equal(Bd, h * B)
    Az, Bz = error.discretize(A, B, h, "zoh")
    M = np.zeros((13, 13))
    M[:9, :9], M[:9, 9:] = A, B
    E = sla.expm(h * M)
    np.testing.assert_allclose(Az, E[:9, :9], atol=1e-13)
    np.testing.assert_allclose(Bz, E[:9, 9:], atol=1e-13)
    # the CasADi form of zoh is the same graph
    As = ca.SX.sym("A", 9, 9)
    Bs = ca.SX.sym("B", 9, 4)
    f = ca.Function("zoh", [As, Bs], list(error.discretize(As, Bs, h, "zoh")))
    Azc, Bzc = f(A, B)
    np.testing.assert_allclose(np.asarray(Azc), Az, atol=1e-14)
    np.testing.assert_allclose(np.asarray(Bzc), Bz, atol=1e-14)


def test_discretisation_rejects_bad_input():
    A, B = np.zeros((9, 9)), np.zeros((9, 4))
    with pytest.raises(ConfigError, match=r"discretize\.h.*> 0"):
        error.discretize(A, B, 0.0)
    with pytest.raises(ConfigError, match=r"discretize\.h"):
        error.discretize(A, B, float("nan"))
    with pytest.raises(ConfigError, match=r"discretize\.method.*'euler' or 'zoh'"):
        error.discretize(A, B, 0.01, "rk4")


def test_linearize_rejects_bad_input():
    R, z = np.eye(3), np.zeros(3)
    with pytest.raises(ConfigError, match=r"linearize\.R_r"):
        error.linearize(np.eye(2), z, z, 9.81, z, 1.0, np.zeros((3, 3)))
    with pytest.raises(ConfigError, match=r"linearize\.drag"):
        error.linearize(R, z, z, 9.81, z, 1.0, np.zeros(3))
    with pytest.raises(ConfigError, match=r"linearize\.mass"):
        error.linearize(R, z, z, 9.81, z, 0.0, np.zeros((3, 3)))
    with pytest.raises(ConfigError, match=r"linearize\.v_r"):
        error.linearize(R, [np.nan, 0, 0], z, 9.81, z, 1.0, np.zeros((3, 3)))


# --------------------------------------------------------------------------------------
# The rate-lag states (the body-rate loop in the model)
# --------------------------------------------------------------------------------------


def _lag_F(r, tau):
    f = error.error_dynamics_lag_function()

    def F(xi, xi_w, du):
        xd, wd = f(xi, xi_w, du, r["R_r"], r["v_r"], r["a_r"], r["f_r"], r["w_r"],
                   r["mass"], r["D"], G, tau)  # fmt: skip
        return np.concatenate([np.asarray(xd).ravel(), np.asarray(wd).ravel()])

    return F


def test_rate_lag_closed_form_equals_casadi_jacobian_and_finite_differences():
    """with_rate_lag(A, B) is the Jacobian of the exact lagged error dynamics at the
    reference (casadi.jacobian and central differences); F(0, 0, 0) = 0 there."""
    rng = np.random.default_rng(SEED + 21)
    xi, xi_w, du = ca.SX.sym("xi", 9), ca.SX.sym("xi_w", 3), ca.SX.sym("du", 4)
    R_r, v_r, a_r, w_r = (
        ca.SX.sym("R_r", 3, 3),
        ca.SX.sym("v_r", 3),
        ca.SX.sym("a_r", 3),
        ca.SX.sym("w_r", 3),
    )
    f_r, m, tau = ca.SX.sym("f_r"), ca.SX.sym("m"), ca.SX.sym("tau")
    D = ca.SX.sym("D", 3, 3)
    xd, wd = error.error_dynamics_lag_expr(xi, xi_w, du, R_r, v_r, a_r, f_r, w_r, m, D, G, tau)
    state, F = ca.vertcat(xi, xi_w), ca.vertcat(xd, wd)
    jac = ca.Function("lag_jacobians", [xi, xi_w, du, R_r, v_r, a_r, f_r, w_r, m, D, tau],
                      [ca.jacobian(F, state), ca.jacobian(F, du), F])  # fmt: skip
    eps = 1e-6
    for _ in range(30):
        r = _random_reference(rng)
        t = 0.01 + 0.09 * rng.random()
        args = (r["R_r"], r["v_r"], r["a_r"], r["f_r"], r["w_r"], r["mass"], r["D"], t)
        A_ad, B_ad, F0 = (np.asarray(x) for x in jac(np.zeros(9), np.zeros(3), np.zeros(4), *args))
        A, B = error.linearize_lag(r["R_r"], r["v_r"], np.zeros(3), r["f_r"], r["w_r"],
                                   r["mass"], r["D"], t)  # fmt: skip
        assert A.shape == (12, 12) and B.shape == (12, 4)
        np.testing.assert_allclose(A, A_ad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(B, B_ad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(F0.ravel(), 0.0, atol=1e-12)
        Fn = _lag_F(r, t)
        z9, z3, z4 = np.zeros(9), np.zeros(3), np.zeros(4)
        cols = [(Fn(eps * e[:9], eps * e[9:], z4) - Fn(-eps * e[:9], -eps * e[9:], z4)) / (2 * eps)
                for e in np.eye(12)]  # fmt: skip
        np.testing.assert_allclose(A, np.column_stack(cols), atol=1e-6 / t)
        cols = [(Fn(z9, z3, eps * e) - Fn(z9, z3, -eps * e)) / (2 * eps) for e in np.eye(4)]
        np.testing.assert_allclose(B, np.column_stack(cols), atol=1e-6 / t)
        # the blocks: theta driven by xi_w, xi_w' = (-skew(w_r) - I / tau) xi_w + du_w / tau
        np.testing.assert_allclose(A[0:3, 9:12], np.eye(3))
        np.testing.assert_allclose(A[9:12, 9:12], -lie.skew(r["w_r"]) - np.eye(3) / t)
        np.testing.assert_allclose(B[9:12, 1:4], np.eye(3) / t)
        np.testing.assert_allclose(B[0:9, 1:4], 0.0)


def test_rate_lag_dynamics_reduce_to_the_base_model_when_the_rate_is_the_command():
    """With xi_w = du_w (the rate equals its command), the SE_2(3) part of the lagged
    dynamics is the base model's F(xi, du) exactly."""
    rng = np.random.default_rng(SEED + 22)
    for _ in range(10):
        r = _random_reference(rng)
        xi, du = rng.normal(size=9) * 0.5, rng.normal(size=4)
        lag = _lag_F(r, 0.03)(xi, du[1:4], du)[:9]
        base = error.error_dynamics(
            xi, du, r["R_r"], r["v_r"], r["a_r"], r["f_r"], r["w_r"], r["mass"], r["D"], G
        )
        np.testing.assert_allclose(lag, base, atol=1e-12 * max(1.0, np.abs(base).max()))


def test_rate_lag_dynamics_are_the_time_derivative_of_the_errors():
    """Along the control model with a first-order rate loop (w' = (w_cmd - w) / tau)
    for the vehicle and for the reference (commanded w_r + tau w_r'), d/dt of
    (xi, dR w_r - w) is the exact lagged error dynamics, away from zero error."""
    rng = np.random.default_rng(SEED + 23)
    params = QuadrotorParams()
    h, tau = 1e-6, 0.03
    for _ in range(10):
        r = _random_reference(rng)
        p_r = rng.normal(size=3)
        w_r_dot = rng.normal(size=3)
        xi_true = np.concatenate([rng.normal(size=3) * 0.8, rng.normal(size=6)])
        dR, dv, dp = lie.se23_split(lie.exp(xi_true))
        R = r["R_r"] @ dR.T
        v = r["v_r"] - R @ dv
        p = p_r - R @ dp
        xi_w = rng.normal(size=3)
        w = dR @ r["w_r"] - xi_w
        du = rng.normal(size=4)
        w_cmd_r = error.reference_rate_command(r["w_r"], w_r_dot, tau)
        u_cmd = error.rate_input_from_error(du, r["f_r"], w_cmd_r, dR)
        prm = params.replace(mass=r["mass"])
        x = state_vector(p, v, R)
        x_r = state_vector(p_r, r["v_r"], r["R_r"])
        # the models' derivatives at the current rates (f from the command, w the state)
        xd = control_model(x, np.concatenate([[u_cmd[0]], w]), prm, drag=r["D"])
        xd_r = control_model(x_r, np.concatenate([[r["f_r"]], r["w_r"]]), prm, drag=r["D"])
        wd = (u_cmd[1:4] - w) / tau
        wd_r = (w_cmd_r - r["w_r"]) / tau
        np.testing.assert_allclose(wd_r, w_r_dot, atol=1e-12)

        def errors_at(s):
            xs, xrs = x + s * xd, x_r + s * xd_r
            Rs, Rrs = xs[6:15].reshape(3, 3), xrs[6:15].reshape(3, 3)
            xi_s = error.error_state(Rs, xs[3:6], xs[0:3], Rrs, xrs[3:6], xrs[0:3])
            xw_s = (Rs.T @ Rrs) @ (r["w_r"] + s * wd_r) - (w + s * wd)
            return np.concatenate([xi_s, xw_s])

        fd = (errors_at(h) - errors_at(-h)) / (2 * h)
        F = _lag_F(r, tau)(xi_true, xi_w, du)
        np.testing.assert_allclose(F, fd, atol=2e-6 * max(1.0, np.abs(F).max()))
