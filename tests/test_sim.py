"""Tests of the simulator (se23gen.sim): plant stepper, scenarios, sensors, runner, metrics.

Controllers here are small stand-ins defined in this file (feedforward, constant,
recorders); the real controllers are not needed.
"""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from se23gen import reference
from se23gen.controllers.base import Status, StepInfo
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp, so3_log
from se23gen.model import QuadrotorParams, plant_function
from se23gen.sim import (
    METRIC_FIELDS,
    PlantStepper,
    Scenario,
    SimResult,
    default_substeps,
    fd_lowpass_alpha,
    fd_lowpass_noise,
    make_stepper,
    montecarlo_sample,
    orthonormality_error,
    paper,
    realistic,
    simulate,
)

G = 9.81


# --------------------------------------------------------------------------------------
# Stand-in controllers
# --------------------------------------------------------------------------------------


class Feedforward:
    """u = (f_r, w_r) of the window's first stage."""

    name = "feedforward"

    def __init__(self, n_stages: int = 1, window_step: float = 0.002):
        self.n_stages = n_stages
        self.window_step = window_step
        self.info = StepInfo(Status.OK, 1e-5, 1)
        self.resets = 0

    def reset(self):
        self.resets += 1

    def step(self, t, state, window):
        return window[0, 15:19].copy(), self.info


class Constant(Feedforward):
    name = "constant"

    def __init__(self, u, n_stages: int = 1):
        super().__init__(n_stages)
        self.u = np.asarray(u, dtype=float)

    def step(self, t, state, window):
        return self.u, self.info


class StepAt(Feedforward):
    """Feedforward until call k0, then thrust f1 (a step in the command)."""

    name = "step"

    def __init__(self, k0: int, f1: float):
        super().__init__()
        self.k0, self.f1, self.calls = k0, f1, 0

    def step(self, t, state, window):
        u = window[0, 15:19].copy()
        if self.calls >= self.k0:
            u[0] = self.f1
        self.calls += 1
        return u, self.info


class Recorder(Feedforward):
    """Feedforward that logs every call and reset (shared event log)."""

    def __init__(self, name, log, n_stages=1, window_step=0.002):
        super().__init__(n_stages, window_step)
        self.name = name
        self.log = log

    def reset(self):
        self.log.append((self.name, "reset", None, None, None))

    def step(self, t, state, window):
        self.log.append((self.name, "step", t, state.copy(), window.copy()))
        return window[0, 15:19].copy(), self.info


def hover_state(p=(0.0, 0.0, 1.0), yaw=0.0):
    x = np.zeros(18)
    x[0:3] = p
    x[6:15] = so3_exp(np.array([0.0, 0.0, yaw])).reshape(9)
    return x


# --------------------------------------------------------------------------------------
# Plant stepper against analytic solutions
# --------------------------------------------------------------------------------------


def test_stepper_is_one_sx_function_with_the_documented_signature():
    p = QuadrotorParams()
    f = make_stepper(p, 0.002)
    assert isinstance(f, ca.Function)
    assert [f.name_in(i) for i in range(3)] == ["x", "u", "f_ext"]
    assert [f.size1_in(i) for i in range(3)] == [18, 4, 3] and f.size1_out(0) == 18
    assert f.is_a("SXFunction")
    assert default_substeps(p, 0.002) == 2  # h = 1 ms, h / tau = 0.2
    assert default_substeps(p.replace(rate_time_constant=0.03), 0.002) == 2
    assert default_substeps(p, 0.01) == 10
    assert default_substeps(p.replace(rate_time_constant=0.001), 0.002) == 4  # h = tau / 2
    x = hover_state()
    x[3:6] = [0.3, -0.1, 0.2]
    x[15:18] = [0.2, -0.4, 0.1]
    u = np.array([10.0, 0.5, 0.2, -0.3])
    fe = np.array([0.1, 0.0, -0.2])
    direct = np.asarray(f(x, u, fe)).reshape(18)
    assert np.array_equal(PlantStepper(p)(x, u, fe), direct)


def test_stepper_refuses_an_unstable_rk4_step():
    p = QuadrotorParams()  # |lambda| ~ 200 1/s from the 5 ms rate loop
    with pytest.raises(ConfigError) as e:
        make_stepper(p, dt=0.02, substeps=1)  # h |lambda| = 4 > 2.7
    assert e.value.field == "make_stepper.substeps" and "2.7" in e.value.allowed
    with pytest.raises(ConfigError):
        make_stepper(p, dt=0.002, substeps=0)
    make_stepper(p, dt=0.02, substeps=2)  # h |lambda| = 2.0: allowed


def test_hover_is_an_exact_equilibrium():
    p = QuadrotorParams()
    st = PlantStepper(p)
    x0 = hover_state((0.3, -0.2, 1.5), yaw=0.7)
    st.x[:] = x0
    st.u[:] = [p.mass * p.g, 0.0, 0.0, 0.0]
    for _ in range(1000):
        st.advance()
    assert np.max(np.abs(st.x - x0)) < 1e-12


def test_free_fall_without_drag():
    p = QuadrotorParams(drag=(0.0, 0.0, 0.0))
    st = PlantStepper(p)
    x = hover_state((1.0, 2.0, 10.0))
    x[3:6] = [0.5, -0.3, 1.0]
    p0, v0 = x[0:3].copy(), x[3:6].copy()
    dt = 0.002
    for k in range(1, 501):
        x = st(x, np.zeros(4))
        t = k * dt
        expect_p = p0 + v0 * t - 0.5 * G * t * t * np.array([0, 0, 1.0])
        assert np.max(np.abs(x[0:3] - expect_p)) < 1e-9
        assert np.max(np.abs(x[3:6] - (v0 - G * t * np.array([0, 0, 1.0])))) < 1e-9


def test_constant_thrust_gives_constant_vertical_acceleration():
    p = QuadrotorParams(drag=(0.0, 0.0, 0.0), mass=1.2)
    st = PlantStepper(p)
    x = hover_state((0.0, 0.0, 1.0))
    f = 15.0
    a = f / p.mass - G
    for k in range(1, 501):
        x = st(x, [f, 0.0, 0.0, 0.0])
        t = k * 0.002
        assert abs(x[5] - a * t) < 1e-9
        assert abs(x[2] - (1.0 + 0.5 * a * t * t)) < 1e-9
    assert np.max(np.abs(x[0:2])) < 1e-12 and np.max(np.abs(x[3:5])) < 1e-12


@pytest.mark.parametrize(
    "tau, substeps, tol",
    [
        (0.030, None, 1e-6),  # h / tau = 1/30: RK4 far below 1e-6
        (0.005, 4, 1e-6),  # h / tau = 0.1
        (0.005, None, 1e-5),  # default h / tau = 0.2: RK4 error ~6e-6 of the step (documented)
    ],
)
def test_body_rate_step_is_a_first_order_lag(tau, substeps, tol):
    p = QuadrotorParams(rate_time_constant=tau, rot_drag_E=np.zeros(3), rot_drag_F=np.zeros(3))
    st = PlantStepper(p, substeps=substeps)
    w_cmd = np.array([1.0, -0.8, 0.6])
    x = hover_state()
    worst = 0.0
    for k in range(1, 201):
        x = st(x, [p.mass * G, *w_cmd])
        expect = w_cmd * (1.0 - math.exp(-k * 0.002 / tau))
        worst = max(worst, float(np.max(np.abs(x[15:18] - expect))))
    assert worst < tol
    if substeps is None and tau == 0.005:
        assert worst > 1e-6  # the bound above is tight: this is RK4's real error here


def test_constant_body_rate_rotates_as_the_exponential():
    p = QuadrotorParams(rot_drag_E=np.zeros(3), rot_drag_F=np.zeros(3))
    st = PlantStepper(p)
    w0 = np.array([0.8, -1.2, 2.0])
    R0 = so3_exp(np.array([0.3, 0.2, -0.5]))
    x = hover_state()
    x[6:15] = R0.reshape(9)
    x[15:18] = w0
    for k in range(1, 1001):
        x = st(x, [p.mass * G, *w0])
        if k % 50 == 0:
            expect = R0 @ so3_exp(w0 * (k * 0.002))
            assert np.max(np.abs(x[6:15].reshape(3, 3) - expect)) < 1e-9
    assert np.max(np.abs(x[15:18] - w0)) < 1e-12


def test_rotor_drag_decelerates_a_level_vehicle_exponentially():
    p = QuadrotorParams(mass=1.3)
    st = PlantStepper(p)
    v0 = 2.0
    dx = p.D[0, 0]
    x = hover_state((0.0, 0.0, 1.0))
    x[3] = v0
    for k in range(1, 1001):
        x = st(x, [p.mass * G, 0.0, 0.0, 0.0])
        t = k * 0.002
        assert abs(x[3] - v0 * math.exp(-dx * t / p.mass)) < 1e-6
        assert abs(x[0] - v0 * p.mass / dx * (1.0 - math.exp(-dx * t / p.mass))) < 1e-6
    assert np.max(np.abs(x[4:6])) < 1e-12 and abs(x[2] - 1.0) < 1e-12


@pytest.mark.parametrize(
    "tau, substeps, tol_w",
    [(0.030, None, 1e-7), (0.005, 4, 1e-7), (0.005, None, 1e-6)],
)
@pytest.mark.slow
def test_fused_rk4_matches_a_reference_integration(tau, substeps, tol_w):
    """1 s of time-varying commands and a gust against solve_ivp (DOP853, rtol 1e-10).

    p, v, R match to 1e-7 in every configuration; the body rates of the 5 ms
    rate loop with the default 1 ms step are off by ~2e-7 (RK4 on the fast
    lag, see the plant module docstring), hence tol_w.
    """
    p = QuadrotorParams(rate_time_constant=tau, rot_drag_E=np.diag([1e-3, 1e-3, 0.0]))
    st = PlantStepper(p, substeps=substeps)
    f = plant_function(p)
    dt = 0.002
    x = hover_state((0.1, -0.2, 1.0))
    x[3:6] = [0.5, -0.3, 0.2]
    x[6:15] = so3_exp(np.array([0.2, -0.1, 0.4])).reshape(9)

    def u_of(t):
        return np.array(
            [
                10.5 + 0.5 * math.sin(3 * t),
                0.4 * math.sin(2 * math.pi * t),
                0.3 * math.cos(5 * t),
                -0.2 + 0.1 * t,
            ]
        )

    x[15:18] = u_of(0.0)[1:]
    fe = np.array([0.3, -0.2, 0.1])
    xr = x.copy()
    fd = ca.DM(fe)
    for k in range(500):
        u = u_of(k * dt)
        x = st(x, u, fe)
        ud = ca.DM(u)
        sol = solve_ivp(
            lambda _t, y, ud=ud: np.asarray(f(y, ud, fd)).reshape(18),
            (0.0, dt),
            xr,
            method="DOP853",
            rtol=1e-10,
            atol=1e-12,
        )
        xr = sol.y[:, -1]
    assert np.max(np.abs(x[0:15] - xr[0:15])) < 1e-7
    assert np.max(np.abs(x[15:18] - xr[15:18])) < tol_w


def test_orthonormality_drift_stays_below_1e12():
    p = QuadrotorParams()
    st = PlantStepper(p)
    st.x[:] = hover_state()
    st.x[15:18] = [1.0, -2.0, 0.5]
    st.u[:] = [p.mass * G, 1.0, -2.0, 0.5]
    worst = 0.0
    for k in range(15000):
        st.advance()
        if k % 100 == 0:
            worst = max(worst, orthonormality_error(st.x[6:15]))
    assert worst < 1e-12
    # The correction acts: an R off by 1e-6 is back to round-off within two periods.
    x = hover_state()
    x[6:15] = (so3_exp(np.array([0.4, 0.1, -0.3])) * (1.0 + 1e-6)).reshape(9)
    x = st(x, [p.mass * G, 0.0, 0.0, 0.0])
    assert orthonormality_error(x[6:15]) < 1e-11
    x = st(x, [p.mass * G, 0.0, 0.0, 0.0])
    assert orthonormality_error(x[6:15]) < 1e-14


# --------------------------------------------------------------------------------------
# Runner: delay, sensing, gust, mass error, hover phase
# --------------------------------------------------------------------------------------


def _hover_ref(params, p=(0.0, 0.0, 1.0)):
    return reference.hover(position=p, params=params)


def test_actuation_delay_shifts_the_command_by_delay_over_dt_steps():
    sc = paper(actuation_delay_s=0.010)
    assert sc.delay_steps == 5
    ref = _hover_ref(sc.controller_params)
    k0 = 50
    res = simulate(StepAt(k0, 11.0), ref, sc, 0.3, seed=0)
    u0 = ref.sample(0.0).input()
    assert np.array_equal(res.u_applied[:5], np.tile(u0, (5, 1)))
    assert np.array_equal(res.u_applied[5:], res.u[:-5])
    first = int(np.argmax(res.u_applied[:, 0] > 10.0))
    assert first == k0 + 5
    # The plant's vertical velocity is exactly zero until the delayed step acts.
    vz = res.state[:, 5]
    assert np.all(vz[: k0 + 6] == 0.0) and vz[k0 + 6] > 0.0
    # Same run without delay and the step 5 steps later: identical states.
    res0 = simulate(StepAt(k0 + 5, 11.0), ref, paper(), 0.3, seed=0)
    assert np.array_equal(res.state, res0.state)
    # Each recorded transition is one stepper call on the applied command.
    st = PlantStepper(sc.plant)
    i = k0 + 7
    assert np.array_equal(st(res.state[i], res.u_applied[i], res.f_ext[i]), res.state[i + 1])


def test_plant_saturates_commands_and_violations_are_counted():
    sc = paper()
    ref = _hover_ref(sc.controller_params)
    res = simulate(Constant([30.0, 5.0, -5.0, 0.0]), ref, sc, 0.02, seed=0)
    assert np.allclose(res.u_applied[:, 0], 24.0) and np.allclose(res.u_applied[:, 1], 3.84)
    assert np.allclose(res.u_applied[:, 2], -3.84)
    assert res.metrics()["bound_violations"] == len(res)


def test_perfect_state_in_the_paper_scenario():
    sc = paper()
    assert sc.perfect_state
    res = simulate(Feedforward(), reference.circle(), sc, 0.2, seed=3)
    assert np.array_equal(res.measured, res.state)


def _noise_run(**overrides):
    believed = paper().plant
    sc = realistic(plant=believed, hover_start_s=0.0, gust_duration_s=0.0, **overrides)
    ref = _hover_ref(believed)
    res = simulate(Feedforward(), ref, sc, 20.0, seed=7)
    # The plant sits exactly at hover: all measurement error is noise.
    assert np.max(np.abs(res.state - res.state[0])) < 1e-12
    return sc, res


def test_measurement_noise_statistics_and_zero_order_hold():
    sc, res = _noise_run()
    m, x = res.measured, res.state
    idx = np.arange(0, len(res), sc.pose_period_steps)
    assert sc.pose_period_steps == 5 and len(idx) == 2000
    pos_std = np.std(m[idx, 0:3] - x[idx, 0:3])
    assert abs(pos_std / 1e-3 - 1.0) < 0.10
    att = np.array([so3_log(x[i, 6:15].reshape(3, 3).T @ m[i, 6:15].reshape(3, 3)) for i in idx])
    assert abs(np.std(att) / math.radians(0.5) - 1.0) < 0.10
    vel = m[idx[100:], 3:6] - x[idx[100:], 3:6]
    assert abs(np.std(vel) / 0.02 - 1.0) < 0.10
    assert abs(np.std(m[:, 15:18] - x[:, 15:18]) / 0.005 - 1.0) < 0.10
    # Held between samples, refreshed at each sample.
    between = np.setdiff1d(np.arange(1, len(res)), idx)
    assert np.array_equal(m[between, 0:15], m[between - 1, 0:15])
    assert np.all(np.any(m[idx[1:], 0:15] != m[idx[1:] - 1, 0:15], axis=1))
    # The gyro is fresh every step.
    assert np.all(np.any(m[1:, 15:18] != m[:-1, 15:18], axis=1))


def test_fd_lowpass_gain_gives_the_configured_noise():
    a = fd_lowpass_alpha(0.02, 1e-3, 0.01)
    assert 0.18 < a < 0.20
    assert abs(fd_lowpass_noise(a, 1e-3, 0.01) - 0.02) < 1e-15
    assert realistic().velocity_filter_alpha == pytest.approx(a, rel=1e-12)


def test_sampled_velocity_estimator_noise():
    sc, res = _noise_run(vel_estimator="sampled", vel_noise_mps=0.03)
    idx = np.arange(0, len(res), sc.pose_period_steps)
    vel = res.measured[idx, 3:6] - res.state[idx, 3:6]
    assert abs(np.std(vel) / 0.03 - 1.0) < 0.10


def test_noise_is_reproducible_from_the_seed():
    sc = realistic(plant=paper().plant, hover_start_s=0.0, gust_duration_s=0.0)
    ref = _hover_ref(sc.plant)
    a = simulate(Feedforward(), ref, sc, 0.1, seed=11)
    b = simulate(Feedforward(), ref, sc, 0.1, seed=11)
    c = simulate(Feedforward(), ref, sc, 0.1, seed=12)
    assert np.array_equal(a.measured, b.measured)
    assert not np.array_equal(a.measured, c.measured)


def test_gust_acts_exactly_on_its_interval_with_its_force():
    params = QuadrotorParams(drag=(0.0, 0.0, 0.0))
    sc = paper(
        plant=params,
        controller_params=params,
        gust_force_n=(1.0, 0.0, 0.0),
        gust_start_frac=0.5,
        gust_duration_s=1.0,
    )
    res = simulate(Feedforward(), _hover_ref(params), sc, 2.0, seed=0)
    k = np.arange(len(res))
    on = (k >= 500) & (k < 1000)
    assert sc.gust_steps(2.0) == (500, 1000)
    assert np.array_equal(res.f_ext[on], np.tile([1.0, 0.0, 0.0], (on.sum(), 1)))
    assert np.all(res.f_ext[~on] == 0.0)
    assert np.all(res.state[:501, 3] == 0.0)
    assert abs(res.state[750, 3] - 0.5) < 1e-9
    assert abs(res.final_state[3] - 1.0) < 1e-9 and abs(res.final_state[0] - 0.5) < 1e-9
    assert realistic().gust_steps(30.0) == (7500, 8000)


def test_mass_error_in_the_realistic_scenario():
    sc = realistic()
    assert sc.plant.mass == 1.05 and sc.controller_params.mass == 1.0
    assert sc.plant.rate_time_constant == 0.03 and sc.controller_params.rate_time_constant == 0.005
    sc = sc.replace(hover_start_s=0.0, gust_duration_s=0.0)
    ref = _hover_ref(sc.controller_params)
    res = simulate(Feedforward(), ref, sc, 0.2, seed=0)
    assert res.u_applied[0, 0] == pytest.approx(1.0 * G)  # what the controller believes
    a_expect = G / 1.05 - G  # the heavier plant sinks
    assert res.state[50, 5] == pytest.approx(a_expect * 0.1, rel=0.02)


def test_hover_phase_then_tracking_with_fresh_windows():
    log = []
    ref = reference.circle(radius=1.0, period=10.0)
    sc = paper(hover_start_s=0.1)
    hover_c = Recorder("piv", log)
    test_c = Recorder("test", log, n_stages=3, window_step=0.01)
    res = simulate(test_c, ref, sc, 0.1, seed=0, hover_controller=hover_c)
    events = [(e[0], e[1]) for e in log]
    assert events[0] == ("piv", "reset")
    assert events[1:51] == [("piv", "step")] * 50
    assert events[51] == ("test", "reset")
    assert events[52:] == [("test", "step")] * 50
    s0 = ref.sample(0.0)
    hover_ts = [e[2] for e in log[1:51]]
    assert np.allclose(hover_ts, 0.002 * np.arange(50), rtol=0, atol=1e-15)
    for e in log[1:51]:
        assert np.array_equal(e[4][0, 0:3], s0.p) and np.all(e[4][:, 3:6] == 0.0)
    assert np.allclose(res.state[0, 0:3], s0.p, atol=1e-15)
    assert np.allclose(res.state[0, 6:15].reshape(3, 3), so3_exp(np.array([0, 0, s0.psi])))
    assert np.all(res.t[:50] < 0) and res.t[50] == 0.0 and not res.tracking[:50].any()
    for e in log[52:]:
        assert np.array_equal(e[4], ref.window(e[2], 3, 0.01))
    assert [e[2] for e in log[52:]] == [k * 0.002 for k in range(50)]
    assert np.array_equal(res.ref[50:], ref.stages(res.t[50:]))
    with pytest.raises(ConfigError) as err:
        simulate(Feedforward(), ref, sc, 0.1, seed=0)
    assert err.value.field == "simulate.hover_controller"


def test_initial_error_is_applied_to_the_reference_start():
    ref = reference.circle()
    sc = paper(
        init_pos_offset_m=(0.3, -0.2, 0.1),
        init_vel_offset_mps=(0.05, 0.0, -0.1),
        init_att_offset_rad=(0.0, 0.5, 0.2),
    )
    res = simulate(Feedforward(), ref, sc, 0.01, seed=0)
    s = ref.sample(0.0)
    assert np.allclose(res.state[0, 0:3], s.p + [0.3, -0.2, 0.1], atol=1e-15)
    assert np.allclose(res.state[0, 3:6], s.v + [0.05, 0.0, -0.1], atol=1e-15)
    assert np.allclose(res.state[0, 6:15].reshape(3, 3), s.R @ so3_exp(np.array([0, 0.5, 0.2])))
    assert np.array_equal(res.state[0, 15:18], s.w)


def test_zero_thrust_diverges_and_stops_early():
    params = QuadrotorParams(drag=(0.0, 0.0, 0.0))
    sc = paper(plant=params, controller_params=params)
    ref = _hover_ref(sc.controller_params)
    res = simulate(Constant([0.0, 0.0, 0.0, 0.0]), ref, sc, 5.0, seed=0)
    assert res.diverged and len(res) < 2500
    assert res.status[-1] == -1 and np.all(np.isnan(res.u[-1]))
    assert res.pos_err[-1] > 2.0 and np.all(res.pos_err[:-1] <= 2.0)
    # Applied thrust is the vehicle's minimum; it falls 2 m in sqrt(2 * 2 / (g - f_min / m)).
    t_fall = math.sqrt(4.0 / (G - sc.plant.thrust_min / sc.plant.mass))
    assert 0.0 <= res.t[-1] - t_fall < 0.002  # first step past the 2 m bound
    m = res.metrics()
    assert m["diverged"] is True and m["bound_violations"] == len(res) - 1


def test_runner_records_one_row_and_one_step_time_per_step():
    """A 2 s run at dt = 2 ms: 1000 rows, each with the controller's own step time.

    (The runner's speed is the bench's business -- ``se23gen bench`` prints the
    simulator's real-time factor -- not a timed unit test's.)"""
    sc = paper()
    ref = reference.circle()
    c = Constant([G, 0.0, 0.0, 0.0], n_stages=11)
    res = simulate(c, ref, sc, 2.0, seed=0)
    assert len(res) == 1000
    assert res.step_time_s.shape == (1000,)
    assert np.all(np.isfinite(res.step_time_s)) and np.all(res.step_time_s >= 0.0)


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------


def _synthetic(pos_err_last=None, nan_row=None):
    n_h, n_t = 3, 9
    n = n_h + n_t
    ref = np.zeros((n, 19))
    ref[:, 6:15] = np.eye(3).reshape(9)
    ref[:, 15] = G
    state = np.zeros((n, 18))
    state[:, 6:15] = np.eye(3).reshape(9)
    state[:n_h, 0] = 1.5  # hover rows: large errors that must not count
    state[:n_h, 3] = 1.0
    for k in range(n_t):
        i = n_h + k
        state[i, 0] = 0.1 * (k + 1)
        state[i, 4] = 0.01 * (k + 1)
        state[i, 6:15] = so3_exp(np.array([0.0, 0.0, math.radians(k + 1)])).reshape(9)
    if pos_err_last is not None:
        state[-1, 0] = pos_err_last
    if nan_row is not None:
        state[nan_row] = np.nan
    u = np.tile([G, 0.0, 0.0, 0.0], (n, 1))
    u[0, 0] = 0.0  # hover-phase violation: not counted
    u[n_h + 2, 0] = 0.4  # below thrust_min
    u[n_h + 5, 1] = 3.85  # above rate_max
    u[n_h + 7, 0] = 24.0 + 1e-10  # within the 1e-9 slack
    solve = np.r_[[1.0, 1.0, 1.0], 1e-6 * np.arange(10, 100, 10)]
    return SimResult(
        t=0.002 * (np.arange(n) - n_h),
        state=state,
        ref=ref,
        u=u,
        status=np.zeros(n, dtype=int),
        solve_time_s=solve,
        iterations=np.ones(n, dtype=int),
        tracking=np.arange(n) >= n_h,
        controller="c",
        trajectory="traj",
        scenario="sc",
        dt=0.002,
        duration=0.018,
        limits=(0.5, 24.0, (3.84, 3.84, 3.49)),
        backend="python",
    )


def test_metrics_match_hand_computation():
    m = _synthetic().metrics()
    assert tuple(m) == METRIC_FIELDS
    e = 0.1 * np.arange(1, 10)
    assert m["pos_err_rms_m"] == pytest.approx(math.sqrt(np.mean(e**2)), abs=1e-12)
    assert m["pos_err_ss_m"] == pytest.approx(0.8, abs=1e-12)
    assert m["pos_err_max_m"] == pytest.approx(0.9, abs=1e-12)
    assert m["vel_err_ss_mps"] == pytest.approx(0.08, abs=1e-12)
    assert m["att_err_ss_deg"] == pytest.approx(8.0, abs=1e-9)
    assert m["solve_time_us_median"] == pytest.approx(50.0)
    assert m["solve_time_us_p99"] == pytest.approx(89.2)
    assert m["bound_violations"] == 2
    assert m["diverged"] is False
    assert (m["controller"], m["trajectory"], m["scenario"], m["backend"]) == (
        "c",
        "traj",
        "sc",
        "python",
    )
    assert m["dt"] == 0.002 and m["duration"] == 0.018
    json.dumps(m)


def test_metrics_detect_divergence():
    m = _synthetic(pos_err_last=2.5).metrics()
    assert m["diverged"] is True and m["pos_err_max_m"] == pytest.approx(2.5)
    m = _synthetic(nan_row=8).metrics()
    assert m["diverged"] is True and math.isfinite(m["pos_err_rms_m"])


def test_metrics_of_a_run_use_ground_truth():
    sc = realistic(hover_start_s=0.0, gust_duration_s=0.0, plant=paper().plant)
    ref = _hover_ref(sc.plant)
    res = simulate(Feedforward(), ref, sc, 0.5, seed=1, backend="c", trajectory="hover-1m")
    m = res.metrics()
    assert m["pos_err_max_m"] < 1e-12 and m["att_err_ss_deg"] < 1e-9  # truth sits still
    assert (m["backend"], m["trajectory"], m["scenario"]) == ("c", "hover-1m", "realistic")
    assert m["solve_time_us_median"] == pytest.approx(10.0)


# --------------------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------------------


def test_paper_scenario():
    sc = paper()
    assert sc.dt == 0.002 and sc.plant.mass == 1.0
    assert np.array_equal(np.diag(sc.plant.D), [0.26, 0.28, 0.42])
    assert sc.plant.rate_time_constant == 0.005
    assert sc.controller_params == sc.plant
    assert sc.pose_rate_hz is None and sc.actuation_delay_s == 0.0
    assert sc.gust_steps(30.0) == (0, 0) and sc.hover_start_s == 0.0


def test_realistic_defaults_and_overrides():
    sc = realistic()
    assert sc.pose_rate_hz == 100.0 and sc.pose_period_steps == 5
    assert (sc.pos_noise_m, sc.att_noise_deg, sc.vel_noise_mps) == (1e-3, 0.5, 0.02)
    assert sc.vel_estimator == "fd_lowpass" and sc.gyro_noise_rps == 0.005
    assert sc.delay_steps == 5 and sc.hover_start_s == 2.0 and sc.hover_steps == 1000
    assert sc.gust_force_n == (1.0, 0.0, 0.0) and sc.gust_duration_s == 1.0
    assert sc.gust_start_frac == 0.5
    o = realistic(pos_noise_m=2e-3)
    assert o.pos_noise_m == 2e-3 and o.replace(pos_noise_m=1e-3) == sc


def test_scenario_json_round_trip_is_canonical():
    for sc in (paper(), realistic(), montecarlo_sample(np.random.default_rng(0))):
        text = sc.to_json()
        assert " " not in text
        assert text == json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"))
        assert Scenario.from_json(text) == sc
    assert '"mass":1.05' in realistic().to_json()


@pytest.mark.parametrize(
    "changes, field, allowed",
    [
        ({"pos_noise_m": -1e-3}, "Scenario.pos_noise_m", ">= 0 m"),
        ({"att_noise_deg": float("nan")}, "Scenario.att_noise_deg", ">= 0 deg"),
        ({"vel_noise_mps": -0.1}, "Scenario.vel_noise_mps", ">= 0 m/s"),
        ({"gyro_noise_rps": -1.0}, "Scenario.gyro_noise_rps", ">= 0 rad/s"),
        ({"actuation_delay_s": 0.003}, "Scenario.actuation_delay_s", "multiple of dt"),
        ({"actuation_delay_s": -0.002}, "Scenario.actuation_delay_s", ">= 0 s"),
        ({"pose_rate_hz": 300.0}, "Scenario.pose_rate_hz", "dividing 1 / dt"),
        ({"pose_rate_hz": 1000.0}, "Scenario.pose_rate_hz", "(0, 1 / dt = 500] Hz"),
        ({"pose_rate_hz": 0.0}, "Scenario.pose_rate_hz", "Hz"),
        ({"gust_start_frac": 1.5}, "Scenario.gust_start_frac", "[0, 1]"),
        ({"gust_force_n": (1.0, 0.0)}, "Scenario.gust_force_n", "3 finite numbers"),
        ({"gust_duration_s": -1.0}, "Scenario.gust_duration_s", ">= 0 s"),
        ({"hover_start_s": 0.001}, "Scenario.hover_start_s", "multiple of dt"),
        ({"vel_estimator": "kalman"}, "Scenario.vel_estimator", '"fd_lowpass"'),
        ({"vel_estimator": "fd_lowpass"}, "Scenario.vel_noise_mps", "pos_noise_m > 0"),
        ({"plant": "heavy"}, "Scenario.plant", "QuadrotorParams"),
        ({"dt": 0.0}, "Scenario.dt", "(0, 0.1] s"),
        ({"init_att_offset_rad": (4.0, 0.0, 0.0)}, "Scenario.init_att_offset_rad", "<= pi"),
        ({"name": ""}, "Scenario.name", "non-empty"),
    ],
)
def test_scenario_validation_names_field_and_range(changes, field, allowed):
    with pytest.raises(ConfigError) as e:
        paper(**changes)
    assert e.value.field == field
    assert allowed in e.value.allowed


def test_scenario_validation_of_fd_lowpass_range_and_unknown_fields():
    with pytest.raises(ConfigError) as e:
        realistic(vel_noise_mps=1.0)  # above sqrt(2) * 1 mm / 10 ms = 0.141 m/s
    assert e.value.field == "Scenario.vel_noise_mps" and "0.1414" in e.value.allowed
    with pytest.raises(ConfigError) as e:
        Scenario.from_dict({**paper().to_dict(), "wind": 3})
    assert e.value.field == "Scenario.wind"


def test_montecarlo_samples_cover_the_documented_ranges():
    rng = np.random.default_rng(42)
    base = paper()
    draws = [montecarlo_sample(rng, base) for _ in range(300)]
    dp = np.array([d.init_pos_offset_m for d in draws])
    dth = np.linalg.norm([d.init_att_offset_rad for d in draws], axis=1)
    dv = np.linalg.norm([d.init_vel_offset_mps for d in draws], axis=1)
    mass = np.array([d.plant.mass for d in draws])
    drag = np.array([np.diag(d.plant.D) / np.diag(base.plant.D) for d in draws])
    assert np.max(np.linalg.norm(dp, axis=1)) <= 1.0 and np.max(np.linalg.norm(dp, axis=1)) > 0.9
    assert np.all(dth <= math.pi / 2) and np.max(dth) > math.radians(80)
    yaw_part = np.abs(np.array([d.init_att_offset_rad[2] for d in draws]))
    assert np.max(yaw_part) > math.radians(45)
    assert np.all(dv <= 0.2)
    assert np.all((mass >= 0.9) & (mass <= 1.1)) and np.ptp(mass) > 0.15
    assert np.all((drag >= 0.5) & (drag <= 1.5)) and np.ptp(drag) > 0.8
    assert all(d.controller_params == base.controller_params for d in draws)
    r = realistic()
    assert all(
        (
            d.pose_rate_hz,
            d.pos_noise_m,
            d.att_noise_deg,
            d.vel_noise_mps,
            d.vel_estimator,
            d.gyro_noise_rps,
        )
        == (
            r.pose_rate_hz,
            r.pos_noise_m,
            r.att_noise_deg,
            r.vel_noise_mps,
            r.vel_estimator,
            r.gyro_noise_rps,
        )
        for d in draws
    )
    again = [montecarlo_sample(np.random.default_rng(42), base)]
    assert again[0] == draws[0]
