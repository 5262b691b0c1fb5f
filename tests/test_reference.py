"""Tests of se23gen.reference: flat-output references are exact control-model trajectories."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from se23gen import reference as ref_mod
from se23gen.exceptions import TrajectoryError
from se23gen.lie import skew, so3_vee
from se23gen.model import QuadrotorParams, control_model, state_vector
from se23gen.reference import (
    TRAJECTORIES,
    Reference,
    circle,
    helix,
    hover,
    lemniscate,
    minimum_snap_coefficients,
    snap_cost,
    waypoints,
)

G = 9.81
WP_POINTS = [[0.0, 0.0, 1.0], [1.0, 0.5, 1.5], [2.0, -0.5, 1.2], [1.5, 1.0, 0.8]]
WP_TIMES = [0.0, 1.5, 3.0, 4.5]
WP_YAWS = [0.0, 0.5, 1.0, 0.2]

# Reasonably aggressive versions of each trajectory (the defaults are very gentle).
FACTORIES = {
    "circle": lambda d: circle(radius=1.0, period=4.0, height=1.0, yaw="tangent", drag_aware=d),
    "lemniscate": lambda d: lemniscate(half_width=1.5, period=6.0, yaw=0.3, drag_aware=d),
    "helix": lambda d: helix(
        radius=0.8, period=5.0, climb_rate=0.3, center=(0.5, -0.2), yaw="tangent", drag_aware=d
    ),
    "waypoints": lambda d: waypoints(WP_POINTS, WP_TIMES, yaw=WP_YAWS, drag_aware=d),
}
CASES = [(k, d) for k in FACTORIES for d in (False, True)]
_CACHE: dict = {}


def get(kind: str, drag_aware: bool) -> Reference:
    key = (kind, drag_aware)
    if key not in _CACHE:
        _CACHE[key] = FACTORIES[kind](drag_aware)
    return _CACHE[key]


def random_times(ref: Reference, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return ref.start + ref.duration * rng.uniform(0.0, 1.0, n)


# --------------------------------------------------------------------------------------
# Exactness against the control model
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind,drag_aware", CASES)
def test_reference_is_exact_trajectory_of_control_model(kind, drag_aware):
    ref = get(kind, drag_aware)
    P = ref.params
    D = P.D if drag_aware else np.zeros((3, 3))
    np.testing.assert_array_equal(ref.drag, D)
    for s in ref.samples(random_times(ref, 40, seed=1)):
        xdot = control_model(s.state(), s.input(), P, drag=D)
        np.testing.assert_allclose(xdot[0:3], s.v, rtol=0, atol=1e-9)
        np.testing.assert_allclose(xdot[3:6], s.a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(xdot[6:15].reshape(3, 3), s.R @ skew(s.w), rtol=0, atol=1e-9)


def test_drag_matters_for_drag_aware_reference():
    # The drag-aware reference is a trajectory of the drag model, the drag-free one is not.
    free, aware = get("circle", False), get("circle", True)
    P = free.params
    s_free, s_aware = free.sample(1.3), aware.sample(1.3)
    err_free = control_model(s_free.state(), s_free.input(), P, drag=P.D)[3:6] - s_free.a
    err_aware = control_model(s_aware.state(), s_aware.input(), P, drag=P.D)[3:6] - s_aware.a
    assert np.linalg.norm(err_free) > 1e-2
    assert np.linalg.norm(err_aware) < 1e-9
    assert abs(s_free.f - s_aware.f) > 1e-3


def rk4(ref: Reference, t0: float, t1: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    n = int(round((t1 - t0) / h))
    half = ref.stages(t0 + 0.5 * h * np.arange(2 * n + 1))
    u = np.column_stack([half[:, 15], half[:, 16:19]])
    P, D = ref.params, ref.drag
    x = ref.sample(t0).state()
    for k in range(n):
        u0, um, u1 = u[2 * k], u[2 * k + 1], u[2 * k + 2]
        k1 = control_model(x, u0, P, drag=D)
        k2 = control_model(x + 0.5 * h * k1, um, P, drag=D)
        k3 = control_model(x + 0.5 * h * k2, um, P, drag=D)
        k4 = control_model(x + h * k3, u1, P, drag=D)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x, ref.sample(t0 + n * h).state()


@pytest.mark.parametrize("kind,drag_aware", CASES)
def test_open_loop_integration_follows_reference(kind, drag_aware):
    ref = get(kind, drag_aware)
    t0 = ref.start + 0.5
    x, x_ref = rk4(ref, t0, t0 + 2.0, 2e-3)
    np.testing.assert_allclose(x[0:3], x_ref[0:3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(x[3:6], x_ref[3:6], rtol=0, atol=1e-6)
    np.testing.assert_allclose(x[6:15], x_ref[6:15], rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------
# Rates against finite differences (independent of AD)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind,drag_aware", CASES)
def test_body_rates_match_finite_differences(kind, drag_aware):
    ref = get(kind, drag_aware)
    h = 1e-5
    # keep away from the ends, where a waypoint reference switches to holding (snap jumps);
    # interior knots are C^6, so central differences straddling them stay O(h^2).
    ts = ref.start + 0.05 + (ref.duration - 0.1) * np.random.default_rng(2).uniform(0, 1, 12)
    for t in ts:
        sm, s0, sp = ref.sample(t - h), ref.sample(t), ref.sample(t + h)
        R_dot = (sp.R - sm.R) / (2 * h)
        w_fd = so3_vee(s0.R.T @ R_dot)
        np.testing.assert_allclose(s0.w, w_fd, rtol=0, atol=1e-6)
        np.testing.assert_allclose(s0.w_dot, (sp.w - sm.w) / (2 * h), rtol=0, atol=1e-6)
        np.testing.assert_allclose(s0.v, (sp.p - sm.p) / (2 * h), rtol=0, atol=1e-6)
        np.testing.assert_allclose(s0.snap, (sp.jerk - sm.jerk) / (2 * h), rtol=0, atol=1e-5)


@pytest.mark.parametrize("kind,drag_aware", CASES)
def test_attitude_orthonormal_and_yaw(kind, drag_aware):
    ref = get(kind, drag_aware)
    for s in ref.samples(random_times(ref, 50, seed=3)):
        np.testing.assert_allclose(s.R.T @ s.R, np.eye(3), rtol=0, atol=1e-12)
        assert np.linalg.det(s.R) == pytest.approx(1.0, abs=1e-12)
        heading = math.atan2(s.R[1, 0], s.R[0, 0])
        assert math.remainder(heading - s.psi, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        assert s.R[2, 2] > 0  # upright
        # body z is the thrust direction: f R e3 = m (a + g e3) + drag force
        thrust = s.f * s.R[:, 2]
        drag_force = s.R @ ref.drag @ s.R.T @ s.v
        np.testing.assert_allclose(
            thrust, ref.params.mass * (s.a + G * np.array([0, 0, 1])) + drag_force, atol=1e-9
        )


def test_drag_aware_reduces_to_drag_free_with_zero_drag():
    P0 = QuadrotorParams().replace(drag=(0.0, 0.0, 0.0))
    for make in (
        lambda d: circle(radius=1.0, period=4.0, yaw="tangent", params=P0, drag_aware=d),
        lambda d: waypoints(WP_POINTS, WP_TIMES, yaw=WP_YAWS, params=P0, drag_aware=d),
    ):
        a, b = make(True), make(False)
        ts = random_times(a, 30, seed=4)
        np.testing.assert_allclose(a.stages(ts), b.stages(ts), rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            [s.w_dot for s in a.samples(ts)], [s.w_dot for s in b.samples(ts)], atol=1e-10
        )


# --------------------------------------------------------------------------------------
# Individual trajectories
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("drag_aware", [False, True])
def test_hover(drag_aware):
    P = QuadrotorParams()
    ref = hover((0.3, -0.2, 1.5), yaw=0.7, drag_aware=drag_aware)
    assert ref.duration == 30.0
    c, s = math.cos(0.7), math.sin(0.7)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    for smp in ref.samples([0.0, 3.3, 29.0]):
        assert smp.f == pytest.approx(P.mass * P.g, abs=1e-12)
        np.testing.assert_allclose(smp.R, Rz, atol=1e-15)
        np.testing.assert_array_equal(smp.w, np.zeros(3))
        np.testing.assert_array_equal(smp.v, np.zeros(3))
        np.testing.assert_allclose(smp.p, [0.3, -0.2, 1.5])
    stage = ref.sample(1.0).stage()
    np.testing.assert_allclose(
        stage, np.r_[0.3, -0.2, 1.5, 0, 0, 0, Rz.reshape(9), P.mass * G, 0, 0, 0], atol=1e-15
    )


def test_circle_geometry():
    r, T, h, c = 1.3, 7.0, 1.7, np.array([0.4, -0.6])
    ref = circle(radius=r, period=T, height=h, center=tuple(c), yaw="tangent", phase=0.3)
    assert ref.duration == T
    ts = random_times(ref, 40, seed=5)
    for s in ref.samples(ts):
        assert np.linalg.norm(s.p[:2] - c) == pytest.approx(r, abs=1e-12)
        assert s.p[2] == pytest.approx(h, abs=1e-12)
        rel = s.p[:2] - c
        omega = (rel[0] * s.v[1] - rel[1] * s.v[0]) / r**2
        assert omega == pytest.approx(2 * math.pi / T, rel=1e-12)
        # tangent yaw: heading along the velocity
        heading = math.atan2(s.v[1], s.v[0])
        assert math.remainder(heading - s.psi, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    # phase and periodicity
    np.testing.assert_allclose(
        ref.sample(0.0).p, [c[0] + r * math.cos(0.3), c[1] + r * math.sin(0.3), h], atol=1e-12
    )
    np.testing.assert_allclose(ref.stages([0.3]), ref.stages([0.3 + T]), atol=1e-9)
    # tangent yaw is continuous (not wrapped): psi grows by 2 pi per period
    assert ref.sample(T).psi - ref.sample(0.0).psi == pytest.approx(2 * math.pi)
    # constant yaw
    ref0 = circle(radius=r, period=T, yaw=0.4)
    assert all(s.psi == 0.4 for s in ref0.samples([0.0, 1.0, 2.0]))
    assert circle(radius=r, period=T, yaw="constant").sample(1.0).psi == 0.0


def test_lemniscate_and_helix_shapes():
    a, T = 1.2, 9.0
    ref = lemniscate(half_width=a, period=T, height=0.9, center=(0.1, 0.2))
    for s in ref.samples(random_times(ref, 20, seed=6)):
        th = 2 * math.pi * s.t / T
        np.testing.assert_allclose(
            s.p, [0.1 + a * math.sin(th), 0.2 + 0.5 * a * math.sin(2 * th), 0.9], atol=1e-12
        )
    xs = ref.stages(np.linspace(0, T, 401))[:, 0]
    assert xs.max() == pytest.approx(0.1 + a, abs=1e-9)
    hx = helix(radius=0.5, period=6.0, height=0.5, climb_rate=0.2, duration=9.0)
    assert hx.duration == 9.0
    assert hx.sample(5.0).p[2] == pytest.approx(0.5 + 0.2 * 5.0)
    assert hx.sample(5.0).v[2] == pytest.approx(0.2)
    assert helix().duration == 30.0


def test_trajectories_registry_and_defaults():
    slow = {"hover", "circle", "lemniscate", "helix"}
    assert set(TRAJECTORIES) == slow | {"circle-fast", "lemniscate-fast"}
    for name, make in TRAJECTORIES.items():
        ref = make()
        assert ref.name == name
        assert ref.drag_aware is False
        assert ref.duration == (30.0 if name in slow else {"circle-fast": 2.0}.get(name, 5.5))
        assert np.all(np.isfinite(ref.stages(np.linspace(0, ref.duration, 7))))


@pytest.mark.parametrize("name", ["circle-fast", "lemniscate-fast"])
def test_the_aggressive_trajectories_need_70_percent_thrust_and_35_degrees_of_tilt(name):
    """The flights the preview MPC is compared on: the reference itself asks for at
    least 70 % of thrust_max and 35 deg of tilt (and stays inside rate_max, which
    the construction checks), for the default vehicle and a 5 % heavier one."""
    for params in (QuadrotorParams(), QuadrotorParams(mass=1.05)):
        ref = TRAJECTORIES[name](params=params)
        S = ref.stages(np.linspace(0.0, ref.duration, 4001))
        assert S[:, 15].max() >= 0.70 * params.thrust_max
        tilt = np.degrees(np.arccos(np.clip(S[:, 14], -1.0, 1.0)))  # R_33
        assert tilt.max() >= 35.0
        assert np.all(np.abs(S[:, 16:19]) <= np.asarray(params.rate_max) + 1e-9)


def test_stages_window_function_and_expressions_agree():
    ref = get("helix", True)
    ts = np.array([0.1, 0.7, 2.2, 4.9])
    st = ref.stages(ts)
    assert st.shape == (4, 19) and st.dtype == np.float64
    for k, t in enumerate(ts):
        np.testing.assert_array_equal(st[k], ref.sample(t).stage())
    w = ref.window(0.5, 6, 0.1)
    np.testing.assert_allclose(w, ref.stages(0.5 + 0.1 * np.arange(6)), atol=0)
    fn = ref.function()
    assert isinstance(fn, ca.Function)
    assert fn.name_out() == ["p", "v", "a", "jerk", "snap", "R", "f", "w", "w_dot", "psi"]
    out = fn(t=0.7)
    s = ref.sample(0.7)
    np.testing.assert_allclose(np.asarray(out["R"]).reshape(3, 3), s.R, atol=0)
    np.testing.assert_allclose(np.asarray(out["w_dot"]).ravel(), s.w_dot, atol=0)
    t_sym, ex = ref.expressions()
    subs = ca.Function("check", [t_sym], [ex["R"], ex["f"], ex["w"]])(0.7)
    np.testing.assert_allclose(np.asarray(subs[0]), s.R, atol=1e-14)
    assert float(subs[1]) == pytest.approx(s.f, abs=1e-12)
    assert ex["R"].shape == (3, 3)
    assert ref.stages([]).shape == (0, 19)


# --------------------------------------------------------------------------------------
# Minimum snap
# --------------------------------------------------------------------------------------


def test_waypoints_interpolate_and_rest_at_ends():
    ref = get("waypoints", False)
    assert ref.start == 0.0 and ref.duration == 4.5
    for p, t, yaw in zip(WP_POINTS, WP_TIMES, WP_YAWS, strict=True):
        s = ref.sample(t)
        np.testing.assert_allclose(s.p, p, rtol=0, atol=1e-9)
        assert s.psi == pytest.approx(yaw, abs=1e-9)
    for t in (WP_TIMES[0], WP_TIMES[-1]):
        s = ref.sample(t)
        for d in (s.v, s.a, s.jerk):
            np.testing.assert_allclose(d, 0.0, atol=1e-9)
    # held before and after
    np.testing.assert_allclose(ref.sample(-1.0).p, WP_POINTS[0], atol=1e-12)
    np.testing.assert_allclose(ref.sample(9.0).p, WP_POINTS[-1], atol=1e-12)
    np.testing.assert_array_equal(ref.sample(9.0).v, np.zeros(3))
    assert ref.sample(9.0).f == pytest.approx(ref.params.mass * G)


def test_waypoints_continuity_at_interior_knots():
    ref = get("waypoints", True)
    eps = 1e-9
    for t in WP_TIMES[1:-1]:
        left, right = ref.sample(t - eps), ref.sample(t)
        for name, tol in (
            ("p", 1e-8),
            ("v", 1e-8),
            ("a", 1e-7),
            ("jerk", 1e-7),
            ("snap", 1e-6),
            ("w", 1e-7),
            ("w_dot", 1e-6),
        ):
            np.testing.assert_allclose(getattr(left, name), getattr(right, name), atol=tol)
    # derivatives 1..6 of the fitted coefficients match at the knots (in t units)
    ts = np.array(WP_TIMES)
    T = np.diff(ts)
    for axis in range(3):
        c = minimum_snap_coefficients(ts, np.array(WP_POINTS)[:, axis])
        for i in range(1, len(T)):
            for r in range(1, 7):
                left = np.polyval(np.polyder(c[i - 1][::-1], r), 1.0) / T[i - 1] ** r
                right = np.polyval(np.polyder(c[i][::-1], r), 0.0) / T[i] ** r
                assert left == pytest.approx(right, rel=1e-8, abs=1e-8)


def test_two_point_minimum_snap_is_the_classic_septic():
    T, x0, x1 = 2.5, 0.3, 1.8
    c = minimum_snap_coefficients([1.0, 1.0 + T], [x0, x1])
    expect = np.r_[x0, (x1 - x0) * np.array([0, 0, 0, 35, -84, 70, -20.0])]
    np.testing.assert_allclose(c[0], expect, rtol=0, atol=1e-10)
    ref = waypoints([[0, 0, x0], [0.5, -0.5, x1]], [1.0, 1.0 + T])
    assert ref.start == 1.0 and ref.duration == T
    for t in np.random.default_rng(7).uniform(1.0, 1.0 + T, 10):
        s = (t - 1.0) / T
        z = x0 + (x1 - x0) * (35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7)
        assert ref.sample(t).p[2] == pytest.approx(z, abs=1e-12)


def _hermite_septic(d0, d1, T):
    """Septic in tau on one segment with t-derivatives 0..3 d0 at tau=0 and d1 at tau=1."""
    A, b = [], []
    for tau, d in ((0.0, d0), (1.0, d1)):
        for r in range(4):
            A.append(
                [
                    math.factorial(k) / math.factorial(k - r) * tau ** (k - r) if k >= r else 0.0
                    for k in range(8)
                ]
            )
            b.append(d[r] * T**r)
    return np.linalg.solve(np.array(A), np.array(b))


def _snap_integral_by_quadrature(ref: Reference, axis: int, ts, other=None) -> float:
    """int (snap_ref - other)^2 dt by 8-point Gauss-Legendre per segment (exact here)."""
    x, wq = np.polynomial.legendre.leggauss(8)
    total = 0.0
    for i in range(len(ts) - 1):
        a, b = ts[i], ts[i + 1]
        tq = 0.5 * (a + b) + 0.5 * (b - a) * x
        snap = np.array([s.snap[axis] for s in ref.samples(tq)])
        if other is not None:
            snap = snap - other(i, tq)
        total += 0.5 * (b - a) * float(np.sum(wq * snap**2))
    return total


def test_minimum_snap_is_optimal_against_feasible_alternatives():
    ref = get("waypoints", False)
    ts = np.array(WP_TIMES)
    T = np.diff(ts)
    pts = np.array(WP_POINTS)
    rng = np.random.default_rng(8)
    for axis in range(3):
        c = minimum_snap_coefficients(ts, pts[:, axis])
        J_fit = snap_cost(ts, c)
        J_ref = _snap_integral_by_quadrature(ref, axis, ts)
        assert J_ref == pytest.approx(J_fit, rel=1e-9)
        for _ in range(3):
            # a different C^3 interpolant: random derivatives 1..3 at interior knots
            derivs = [np.r_[pts[k, axis], rng.normal(0, 1, 3)] for k in range(len(ts))]
            derivs[0][1:] = 0.0
            derivs[-1][1:] = 0.0
            q = np.array([_hermite_septic(derivs[i], derivs[i + 1], T[i]) for i in range(len(T))])
            J_alt = snap_cost(ts, q)

            def q_snap(i, tq, q=q):
                tau = (tq - ts[i]) / T[i]
                return np.polyval(np.polyder(q[i][::-1], 4), tau) / T[i] ** 4

            J_diff = _snap_integral_by_quadrature(ref, axis, ts, other=q_snap)
            assert J_alt > J_fit
            # first-order optimality: the cross term vanishes, J_alt = J_fit + J(q - p)
            assert J_alt == pytest.approx(J_fit + J_diff, rel=1e-8)
    # rest-to-rest at every knot is feasible too, and costs more
    rest = np.array(
        [
            _hermite_septic(np.r_[pts[i, 0], 0, 0, 0], np.r_[pts[i + 1, 0], 0, 0, 0], T[i])
            for i in range(len(T))
        ]
    )
    assert snap_cost(ts, rest) > snap_cost(ts, minimum_snap_coefficients(ts, pts[:, 0]))


def test_waypoints_constant_yaw_and_uneven_segments():
    pts = [[0, 0, 1], [0.2, 0.1, 1.1], [2.0, 1.0, 1.5]]
    ref = waypoints(pts, [0.0, 0.4, 5.0], yaw=0.25)
    assert all(s.psi == 0.25 for s in ref.samples([0.0, 0.2, 3.0]))
    for p, t in zip(pts, [0.0, 0.4, 5.0], strict=True):
        np.testing.assert_allclose(ref.sample(t).p, p, atol=1e-9)


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------

t_ = ca.SX.sym("t")

BAD = [
    (lambda: circle(period=0.0), "circle.period", "> 0 s"),
    (lambda: circle(radius=-1.0), "circle.radius", "> 0 m"),
    (lambda: circle(height=float("nan")), "circle.height", "finite"),
    (lambda: circle(center=(0.0, float("inf"))), "circle.center", "finite"),
    (lambda: circle(yaw="sideways"), "circle.yaw", "tangent"),
    (lambda: lemniscate(half_width=0.0), "lemniscate.half_width", "> 0 m"),
    (lambda: lemniscate(period=float("inf")), "lemniscate.period", "> 0 s"),
    (lambda: lemniscate(yaw="tangent"), "lemniscate.yaw", "constant"),
    (lambda: helix(duration=-1.0), "helix.duration", "> 0 s"),
    (lambda: helix(period=-3.0), "helix.period", "> 0 s"),
    (lambda: hover(duration=0.0), "hover.duration", "> 0 s"),
    (lambda: hover(position=(0, 0)), "hover.position", "3 finite"),
    (
        lambda: waypoints([[0, 0, 1], [1, 0, 1], [2, 0, 1]], [0, 1, 1]),
        "waypoints.times[2]",
        "strictly increasing",
    ),
    (
        lambda: waypoints([[0, 0, 1], [1, 0, 1], [2, 0, 1]], [0, 2, 1]),
        "waypoints.times[2]",
        "> times[1]",
    ),
    (lambda: waypoints([[0, 0], [1, 0]], [0, 1]), "waypoints.points", "(K, 3)"),
    (lambda: waypoints([[0, 0, 1]], [0]), "waypoints.points", "K >= 2"),
    (lambda: waypoints([[0, 0, 1], [1, 0, 1]], [0, 1, 2]), "waypoints.times", "one per point"),
    (lambda: waypoints([[0, 0, 1], [1, 0, 1]], [0, 2], yaw=[0, 1, 2]), "waypoints.yaw", "2"),
    (
        lambda: Reference.from_flat_outputs("x", t_, ca.vertcat(t_, 0, 1), 0.0, duration=0.0),
        "x.duration",
        "> 0 s",
    ),
    (
        lambda: Reference.from_flat_outputs("x", t_, ca.vertcat(t_, 0), 0.0, duration=1.0),
        "x.p_expr",
        "3x1",
    ),
    (
        lambda: Reference.from_flat_outputs(
            "x", t_, ca.vertcat(t_, ca.SX.sym("q"), 1), 0.0, duration=1.0
        ),
        "x.p_expr",
        "of t only",
    ),
]


@pytest.mark.parametrize("make,field,allowed", BAD)
def test_invalid_inputs_raise_trajectory_error(make, field, allowed):
    with pytest.raises(TrajectoryError) as info:
        make()
    assert info.value.field == field
    assert field in str(info.value)
    assert allowed in str(info.value)


def test_negative_thrust_is_refused():
    # aggressive vertical descent: 2 m in 0.5 s from rest needs a_z ~ -60 m/s^2 < -g
    with pytest.raises(TrajectoryError) as info:
        waypoints([[0, 0, 2.0], [0, 0, 0.0]], [0.0, 0.5])
    assert info.value.field == "waypoints.times"
    assert "thrust would be negative" in str(info.value)
    assert "t = " in str(info.value)
    # a vertical bounce with |a_z| up to 50 m/s^2, drag-aware too
    for d in (False, True):
        with pytest.raises(TrajectoryError, match="thrust would be negative") as info:
            Reference.from_flat_outputs(
                "bounce",
                t_,
                ca.vertcat(0, 0, 1 + 0.5 * ca.sin(10 * t_)),
                0.0,
                duration=2.0,
                drag_aware=d,
            )
        assert info.value.field == "bounce"


def test_thrust_above_max_is_refused():
    with pytest.raises(TrajectoryError) as info:
        circle(radius=5.0, period=2.0)
    assert info.value.field == "circle.period"
    assert info.value.value == 2.0
    assert "thrust_max" in str(info.value) and "24" in str(info.value)
    # the same circle is fine for a stronger vehicle with faster rates
    strong = QuadrotorParams().replace(thrust_max=100.0, rate_max=(20.0, 20.0, 20.0))
    assert circle(radius=5.0, period=2.0, params=strong).sample(0.0).f > 24.0


def test_rate_above_max_is_refused():
    with pytest.raises(TrajectoryError) as info:
        circle(radius=0.1, period=1.5, yaw="tangent")
    assert info.value.field == "circle.period"
    assert "rate_max[2]" in str(info.value)
    # with check=False the reference is still built
    t = ca.SX.sym("t")
    th = 2 * math.pi * t / 1.5
    ref = Reference.from_flat_outputs(
        "fast",
        t,
        ca.vertcat(0.1 * ca.cos(th), 0.1 * ca.sin(th), 1),
        th + math.pi / 2,
        duration=1.5,
        check=False,
    )
    # tangent yaw on a circle: the attitude turns uniformly about world z (R w = omega e3)
    s = ref.sample(0.3)
    np.testing.assert_allclose(s.R @ s.w, [0, 0, 2 * math.pi / 1.5], rtol=0, atol=1e-12)


def test_non_finite_reference_is_refused():
    # free fall: a + g e3 = 0, the thrust axis is undefined
    fall = ca.vertcat(0, 0, 10 - 0.5 * G * t_**2)
    with pytest.raises(TrajectoryError, match="non-finite") as info:
        Reference.from_flat_outputs("fall", t_, fall, 0.0, duration=1.0)
    assert info.value.field == "fall"
    ref = Reference.from_flat_outputs("fall", t_, fall, 0.0, duration=1.0, check=False)
    assert not np.all(np.isfinite(ref.sample(0.5).R))


def test_a_ramped_reference_starts_at_rest_and_joins_the_original_smoothly():
    fast = ref_mod.circle_fast()
    T = 4.0
    ramp = ref_mod.ramped(fast, T)
    s0 = ramp.sample(0.0)
    assert np.all(s0.v == 0.0) and np.all(s0.a == 0.0) and np.all(s0.w == 0.0)
    np.testing.assert_allclose(s0.p, fast.sample(0.0).p, atol=1e-12)
    assert s0.f == pytest.approx(fast.params.mass * G)
    # from T on it is the original, whose clock reads T / 2 behind
    t = np.array([T, T + 0.37, T + 1.9])
    np.testing.assert_allclose(ramp.stages(t), fast.stages(t - T / 2), atol=1e-9)
    # continuous through T: thrust and rates a hair before and after
    a, b = ramp.stages([T - 1e-6, T + 1e-6])
    assert np.max(np.abs(a[15:19] - b[15:19])) < 1e-4
    assert ramp.duration == pytest.approx(T / 2 + fast.duration) and ramp.start == 0.0
    with pytest.raises(TrajectoryError, match="ramped.ramp_s"):
        ref_mod.ramped(fast, 0.0)
    with pytest.raises(TrajectoryError, match="ramp_s"):  # too short: past rate_max / thrust
        ref_mod.ramped(fast, 0.05)


def test_module_exports():
    for name in ref_mod.__all__:
        assert hasattr(ref_mod, name)
    assert ref_mod.STAGE_SIZE == 19
    # state_vector agrees with RefSample.state (shared layout)
    s = get("circle", False).sample(0.4)
    np.testing.assert_array_equal(state_vector(s.p, s.v, s.R), s.state())
