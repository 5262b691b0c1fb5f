"""se23gen.estimation: the companion's model-aided Kalman filter (p, v, acceleration bias).

The filter is fed what a companion has -- noisy poses at 100 Hz, the commanded
thrust and the body rates -- along the aggressive circle (a trajectory of the
control model, so the reference's f_r and w_r are the inputs that fly it), and
judged against the truth and against the fd_lowpass estimator it replaces.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from se23gen import reference
from se23gen.estimation import ESTIMATORS, EstimatorConfig, ModelAidedKF
from se23gen.exceptions import ConfigError
from se23gen.model import QuadrotorParams
from se23gen.sim import scenarios

DT = 0.002
POSE_EVERY = 5  # 100 Hz poses at a 500 Hz loop
SIGMA = 1e-3
#: the vehicle of the truth: drag-free, so the drag-free reference is a trajectory of it
NO_DRAG = QuadrotorParams(drag=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))


def _fly_filter(params, thrust_scale=1.0, seconds=4.0, seed=7, config=None):
    """Truth, the filter's estimate and the fd_lowpass estimate along circle-fast.

    The truth flies the reference exactly (drag-free model, mass 1 kg); the filter is
    told a thrust ``thrust_scale`` times the one that flies it (a mass error)."""
    ref = reference.circle_fast(params=NO_DRAG)
    n = int(round(seconds / DT))
    st = ref.stages(np.arange(n + 1) * DT)
    rng = np.random.default_rng(seed)
    kf = ModelAidedKF(params, EstimatorConfig(pos_sigma_m=SIGMA) if config is None else config)
    x0 = np.concatenate([st[0, 0:15], st[0, 16:19]])
    kf.reset(x0)
    alpha = scenarios.fd_lowpass_alpha(0.02, SIGMA, POSE_EVERY * DT)
    v_fd, p_prev = st[0, 3:6].copy(), None
    est, fd = np.empty((n + 1, 3)), np.empty((n + 1, 3))
    for i in range(n + 1):
        if i > 0:
            kf.predict(DT, thrust_scale * st[i - 1, 15], st[i - 1, 16:19])
        if i % POSE_EVERY == 0:
            p = st[i, 0:3] + SIGMA * rng.standard_normal(3)
            if p_prev is not None:
                v_fd = v_fd + alpha * ((p - p_prev) / (POSE_EVERY * DT) - v_fd)
            p_prev = p
            kf.correct(p, st[i, 6:15].reshape(3, 3))
        est[i] = kf.state18()[3:6]
        fd[i] = v_fd
    settle = int(round(1.0 / DT))
    return st[settle:], est[settle:], fd[settle:], kf


def _rms(e):
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def _lag_s(est, truth):
    """The lag tau (s) that best explains the velocity error as -tau a (least squares)."""
    a = np.gradient(truth[:, 3:6], DT, axis=0)
    e = est - truth[:, 3:6]
    return float(-np.sum(e * a) / np.sum(a * a))


def test_the_filter_has_no_lag_where_the_low_pass_lags_48_ms():
    truth, est, fd, _ = _fly_filter(NO_DRAG)
    assert _lag_s(fd, truth) == pytest.approx(0.048, abs=0.004)  # the module docstring's figure
    assert abs(_lag_s(est, truth)) < 0.001
    err_kf, err_fd = _rms(est - truth[:, 3:6]), _rms(fd - truth[:, 3:6])
    assert err_fd > 0.5  # 48 ms at 4.7 m/s on a 1.5 m circle: ~0.7 m/s
    assert err_kf < 0.15 * err_fd  # what is left is the noise of 1 mm poses


def test_an_unmodelled_acceleration_is_learned_as_the_bias():
    # the filter is told 5 % more thrust than flies the circle: -5 % of f_r R e3 is
    # missing; its vertical part is constant (the bias learns it), its horizontal part
    # turns with the circle at 3.1 rad/s (faster than the bias's random walk follows)
    truth, est, fd, kf = _fly_filter(NO_DRAG, thrust_scale=1.05, seconds=6.0)
    st_end = truth[-1]
    R = st_end[6:15].reshape(3, 3)
    expected_bias = -0.05 * st_end[15] * R[:, 2]  # (m/s^2, world), mass 1 kg
    assert kf.bias[2] == pytest.approx(expected_bias[2], rel=0.1)
    assert abs(np.mean(est[:, 2] - truth[:, 5])) < 0.005  # no vertical velocity bias
    assert _rms(est - truth[:, 3:6]) < 0.3 * _rms(fd - truth[:, 3:6])


def test_the_noise_discretisation_is_the_integral_of_the_continuous_noise():
    kf = ModelAidedKF(QuadrotorParams(), EstimatorConfig(accel_psd=3.0, bias_psd=0.7))
    kf.reset(np.concatenate([np.zeros(6), np.eye(3).reshape(9), np.zeros(3)]))
    kf.P = np.zeros((3, 3))
    h = 0.01
    kf.predict(h, 9.81, np.zeros(3))
    # Q = int_0^h F(s) G W G' F(s)' ds, F(s) the chain's transition, by the midpoint rule
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    W = np.diag([0.0, 3.0, 0.7])
    m = 20000
    Q = np.zeros((3, 3))
    for j in range(m):
        s = (j + 0.5) * h / m
        F = np.eye(3) + A * s + A @ A * s * s / 2
        Q += F @ W @ F.T * (h / m)
    np.testing.assert_allclose(kf.P, Q, rtol=1e-6, atol=1e-18)


def test_a_correction_pulls_the_position_towards_the_pose_by_the_kalman_gain():
    kf = ModelAidedKF(QuadrotorParams(), EstimatorConfig(pos_sigma_m=0.01))
    kf.reset(np.concatenate([np.zeros(6), np.eye(3).reshape(9), np.zeros(3)]), vel_sigma=0.1)
    kf.P[0, 0] = 0.01**2  # prior position std = the pose's: the gain is 1/2
    kf.correct(np.array([0.02, 0.0, 0.0]), np.eye(3))
    assert kf.state18()[0] == pytest.approx(0.01)
    assert kf.P[0, 0] == pytest.approx(0.5 * 0.01**2)


@pytest.mark.parametrize(
    ("field", "value"),
    [("pos_sigma_m", 0.0), ("pos_sigma_m", 2.0), ("accel_psd", -1.0), ("bias_psd", math.nan)],
)
def test_bad_noise_figures_are_refused_by_name(field, value):
    with pytest.raises(ConfigError, match=f"EstimatorConfig.{field}"):
        EstimatorConfig(**{field: value})


def test_a_scenario_names_its_estimator_and_keeps_older_json():
    assert ESTIMATORS == ("none", "model_kf")
    base = scenarios.realistic()
    assert "estimator" not in base.to_dict()
    kf = scenarios.realistic(estimator="model_kf")
    assert kf.to_dict()["estimator"] == "model_kf"
    assert scenarios.Scenario.from_json(kf.to_json()) == kf
    with pytest.raises(ConfigError, match="Scenario.estimator"):
        scenarios.realistic(estimator="ekf")
    with pytest.raises(ConfigError, match=r"Scenario.estimator_psd .*accel_psd"):
        scenarios.realistic(estimator_psd=(0.0, 1.0))
    assert scenarios.realistic(estimator_psd=(2.0, 3.0)).estimator_config.bias_psd == 3.0


def test_the_simulator_feeds_the_filter_and_it_tracks_better_than_the_low_pass():
    from se23gen import runs

    sc = scenarios.aggressive(estimator="none")
    plain = runs.run_named("lqr", "circle-fast", sc, 3.0, 0).metrics()
    filt = runs.run_named("lqr", "circle-fast", sc.replace(estimator="model_kf"), 3.0, 0).metrics()
    assert not plain["diverged"] and not filt["diverged"]
    assert filt["pos_err_rms_m"] < 0.6 * plain["pos_err_rms_m"]
