"""The one simulated vehicle (se23gen.sim.vehicle) and the sensors and Lie helpers it uses."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from se23gen.lie import so3_exp, so3_exp_fast, so3_from_yaw, so3_yaw
from se23gen.sim import DelayLine, Gust, PlantStepper, Vehicle, paper, realistic
from se23gen.sim.sensors import DrawnNoise, PoseEstimate, StreamNoise, accelerometer

G = 9.81


# --------------------------------------------------------------------------------------
# Lie helpers
# --------------------------------------------------------------------------------------


def test_so3_exp_fast_agrees_with_so3_exp_to_round_off():
    rng = np.random.default_rng(1)
    for scale in (1e-6, 1e-3, 0.3, 2.5):
        for d in scale * rng.standard_normal((50, 3)):
            assert np.allclose(so3_exp_fast(d), so3_exp(d), rtol=0, atol=1e-15)


def test_yaw_rotation_and_its_yaw():
    for psi in (-3.0, -0.4, 0.0, 1.2, math.pi):
        R = so3_from_yaw(psi)
        assert np.allclose(R, so3_exp(np.array([0.0, 0.0, psi])), atol=1e-15)
        assert so3_yaw(R) == pytest.approx(psi, abs=1e-15)
        assert so3_yaw(R.reshape(9)) == so3_yaw(R)
    # the yaw of a tilted attitude is the heading of its x axis
    R = so3_from_yaw(0.7) @ so3_exp(np.array([0.3, -0.2, 0.0]))
    assert so3_yaw(R) == pytest.approx(math.atan2(R[1, 0], R[0, 0]))
    # CasADi
    psi = ca.SX.sym("psi")
    f = ca.Function("f", [psi], [so3_from_yaw(psi), so3_yaw(so3_from_yaw(psi))])
    R_ca, y_ca = f(0.9)
    assert np.allclose(np.asarray(R_ca), so3_from_yaw(0.9), atol=1e-15)
    assert float(y_ca) == pytest.approx(0.9)


# --------------------------------------------------------------------------------------
# Actuation
# --------------------------------------------------------------------------------------


def test_delay_line_returns_the_command_of_n_pushes_earlier():
    line = DelayLine(3, fill=[9.0, 0.0, 0.0, 0.0])
    out = np.zeros(4)
    got = [line.push(np.full(4, float(k)), out)[0] for k in range(6)]
    assert got == [9.0, 9.0, 9.0, 0.0, 1.0, 2.0]
    assert DelayLine(0).push(np.full(4, 5.0), out)[0] == 5.0
    assert np.all(DelayLine(2).push(np.ones(4), out) == 0.0)  # no fill: zeros


def test_actuate_saturates_and_motors_off_apply_nothing():
    v = Vehicle(paper(), 0)
    p = v.params
    u = v.actuate(np.array([100.0, 9.0, -9.0, 0.1]))
    assert u is v.u and u is v.stepper.u
    assert np.array_equal(u, [p.thrust_max, p.rate_max[0], -p.rate_max[1], 0.1])
    assert np.array_equal(v.actuate(np.array([0.0, 0.0, 0.0, 0.0])), [p.thrust_min, 0, 0, 0])
    assert np.all(v.actuate(np.array([5.0, 1.0, 1.0, 1.0]), motors_on=False) == 0.0)


def test_delayed_vehicle_applies_the_command_delay_steps_later():
    sc = paper(actuation_delay_s=0.006)
    v = Vehicle(sc, 0, delay_fill=[1.0, 0.0, 0.0, 0.0])
    applied = [v.actuate(np.array([2.0 + k, 0.0, 0.0, 0.0]))[0] for k in range(5)]
    assert applied == [1.0, 1.0, 1.0, 2.0, 3.0]


# --------------------------------------------------------------------------------------
# Gust
# --------------------------------------------------------------------------------------


def test_gust_window_in_steps_and_from_times():
    g = Gust((1.0, 2.0, 3.0), 2, 4)
    assert [bool(np.any(g.force_at(k))) for k in range(6)] == [0, 0, 1, 1, 0, 0]
    assert np.array_equal(g.over(5)[2:4], [[1.0, 2.0, 3.0]] * 2) and not np.any(
        g.over(5)[[0, 1, 4]]
    )
    dt = 0.002
    for t0, t1 in ((0.0, 0.01), (0.3, 1.3), (1.2345, 2.0), (7.0, 7.0)):
        g = Gust.between((1.0, 0.0, 0.0), t0, t1, dt)
        for k in range(max(0, g.k0 - 3), g.k1 + 3):
            assert bool(np.any(g.force_at(k))) == (t0 <= k * dt < t1), (t0, t1, k)


def test_gust_of_a_run_follows_the_scenario_after_the_hover_phase():
    sc = realistic()
    g = Gust.of_run(sc, 30.0, 1000, 15000)
    assert (g.k0, g.k1) == (1000 + 7500, 1000 + 8000)
    assert np.array_equal(g.force, sc.gust_force_n)
    v = Vehicle(sc.replace(hover_start_s=0.0), 0)
    v.gust = Gust((0.0, 0.0, 1.0), 1, 2)
    v.x[6:15] = np.eye(3).reshape(9)
    seen = []
    for _ in range(3):
        v.step()
        seen.append(v.f_ext[2])
    assert seen == [0.0, 1.0, 0.0] and v.k == 3


# --------------------------------------------------------------------------------------
# Ground
# --------------------------------------------------------------------------------------


def _grounded(sc=None):
    v = Vehicle(sc or paper(), 0, ground=True)
    v.place([1.0, 2.0, 0.0], so3_from_yaw(0.5))
    return v


def test_a_vehicle_below_its_weight_rests_on_the_ground():
    v = _grounded()
    before = v.x.copy()
    v.actuate(np.array([0.9 * v.params.mass * G, 0.0, 0.0, 0.4]))
    for _ in range(50):
        touch = v.step()
    assert touch is not None and touch.vz == 0.0
    assert np.array_equal(v.x, before)  # never stepped: rates zero, level, z = 0


def test_lift_off_then_touchdown_reports_the_impact_and_levels_the_vehicle():
    v = _grounded()
    v.actuate(np.array([1.5 * v.params.mass * G, 0.0, 0.0, 0.0]))
    for _ in range(100):
        assert v.step() is None
    assert v.x[2] > 0.05
    v.actuate(np.array([v.params.thrust_min, 0.3, 0.0, 0.0]))
    touch = None
    while touch is None:
        touch = v.step()
    assert touch.vz < -0.5 and touch.tilt_deg > 0.0
    assert v.x[2] == 0.0 and np.all(v.x[3:6] == 0.0) and np.all(v.x[15:18] == 0.0)
    R = v.x[6:15].reshape(3, 3)
    assert np.allclose(R, so3_from_yaw(so3_yaw(R)), atol=0)  # level, its yaw kept


def test_without_a_ground_the_vehicle_is_the_plant_stepper():
    sc = paper()
    v = Vehicle(sc, 0)
    v.place([0.0, 0.0, 0.0], np.eye(3))
    st = PlantStepper(sc.plant, sc.dt)
    x = v.x.copy()
    u = np.array([3.0, 0.1, 0.0, 0.0])
    for _ in range(20):
        v.actuate(u)
        assert v.step() is None
        x = st(x, u)
    assert np.array_equal(v.x, x) and v.x[2] < 0.0  # falls through z = 0


# --------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------


def _state(p=(1.0, 2.0, 3.0), v=(0.1, -0.2, 0.3), yaw=0.3, w=(0.01, 0.02, 0.03)):
    x = np.zeros(18)
    x[0:3], x[3:6], x[15:18] = p, v, w
    x[6:15] = so3_from_yaw(yaw).reshape(9)
    return x


def test_stream_noise_draws_position_attitude_velocity_in_that_order():
    sc = realistic(vel_estimator="sampled")
    x = _state()
    pose = PoseEstimate(sc, 0.01, StreamNoise(sc, 7), x)
    pose.sample(x)
    z = np.random.default_rng(7).standard_normal(9)
    assert np.array_equal(pose.p, x[0:3] + sc.pos_noise_m * z[0:3])
    att = math.radians(sc.att_noise_deg) * z[3:6]
    assert np.array_equal(pose.R, x[6:15].reshape(3, 3) @ so3_exp_fast(att))
    assert np.array_equal(pose.v, x[3:6] + sc.vel_noise_mps * z[6:9])


def test_drawn_noise_is_the_simulators_independent_streams():
    sc = realistic()
    a, b = DrawnNoise(sc, 100, 3), DrawnNoise(sc.replace(pos_noise_m=2e-3), 100, 3)
    assert np.array_equal(2.0 * a.pos(4), b.pos(4))  # one sigma changed, same draws
    assert np.array_equal(a.gyro(17), b.gyro(17)) and np.array_equal(a.att(2), b.att(2))


class _NoNoise:
    def pos(self, j=0):
        return np.zeros(3)

    att = vel = gyro = pos


def test_fd_lowpass_pose_estimate_starts_at_the_truth_then_filters():
    sc = realistic(pos_noise_m=1e-3)
    x = _state()
    pose = PoseEstimate(sc, 0.01, _NoNoise(), x)
    assert np.array_equal(pose.v, np.zeros(3)) and np.array_equal(pose.p, x[0:3])
    pose.sample(x)
    assert np.array_equal(pose.v, x[3:6])
    x2 = x.copy()
    x2[0] += 0.01  # 1 m/s along x over the 10 ms period
    pose.sample(x2)
    a = sc.velocity_filter_alpha
    assert pose.v[0] == pytest.approx(x[3] + a * (1.0 - x[3]))


def test_no_attitude_noise_reads_the_true_attitude_itself():
    sc = paper()
    v = Vehicle(sc, 0, pose_period_s=0.01)
    v.place([0.0, 0.0, 1.0], np.eye(3))
    pose = v.sample_pose()
    v.x[6:15] = so3_from_yaw(0.2).reshape(9)
    assert np.array_equal(pose.R, so3_from_yaw(0.2))  # a view of the state


def test_accelerometer_in_flight_and_at_rest():
    sc = paper()
    x = _state(yaw=0.0, v=(0.0, 0.0, 0.0))
    u = np.array([5.0, 0.0, 0.0, 0.0])
    assert np.allclose(accelerometer(x, u, sc.plant, False), [0.0, 0.0, 5.0 / sc.plant.mass])
    x[3] = 1.0
    f = accelerometer(x, u, sc.plant, False)
    assert f[0] == pytest.approx(-sc.plant.D[0, 0] / sc.plant.mass)
    x[6:15] = so3_exp(np.array([0.2, 0.0, 0.0])).reshape(9)
    R = x[6:15].reshape(3, 3)
    assert np.allclose(accelerometer(x, u, sc.plant, True), R.T @ [0.0, 0.0, sc.plant.g])


def test_the_simulators_vehicle_measures_through_its_sensor():
    sc = realistic(hover_start_s=0.0)
    v = Vehicle(sc, 4, n_steps=20)
    v.place([0.0, 0.0, 1.0], np.eye(3))
    out = np.zeros(18)
    v.measure(0, out)
    assert np.array_equal(out[0:3], v.x[0:3] + v.noise.pos(0))
    assert np.array_equal(out[15:18], v.x[15:18] + v.noise.gyro(0))
    assert np.array_equal(v.gyro(3), v.x[15:18] + v.noise.gyro(3))
