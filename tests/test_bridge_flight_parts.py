"""The companion's rooms on their own: its face, the estimator, the pose input, the mission
and the state machine's table.  Whole flights through them are in ``test_bridge_companion.py``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from firmware_bridge import engagement as eg
from firmware_bridge import mavlink_io as mio
from firmware_bridge import safety as sf
from firmware_bridge.mavlink_io import mavlink
from se23gen import lie
from se23gen.model import QuadrotorParams


def test_the_companion_module_is_still_the_face_of_a_flight():
    from firmware_bridge import companion as fc

    old_public = (
        "FlyConfig FlyError Companion make_flight_controller run_fly report_flight "
        "print_summary LOG_COLUMNS STATE_NAMES STREAMING TERMINAL PHASES Mission "
        "StateEstimator PREFLIGHT_STEP_FRAC PREDICT_MAX_STEPS"
    ).split()
    for name in old_public + [eg.STATE_NAMES[s].upper() for s in eg.STATE_NAMES]:
        assert hasattr(fc, name), name
    assert set(fc.__all__) <= set(dir(fc))


def test_importing_the_bridge_does_not_load_casadi():
    code = (
        "import sys, firmware_bridge.companion;"
        "print('casadi' in sys.modules, 'se23gen.sim.sensors' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


def test_every_state_but_the_terminal_ones_has_a_handler():
    machine = eg.Engagement(*[None] * 10)
    assert set(machine.handlers) == set(eg.STATE_NAMES) - eg.TERMINAL
    assert eg.STREAMING.isdisjoint(eg.TERMINAL)


# --------------------------------------------------------------------------------------
# the estimator
# --------------------------------------------------------------------------------------


def _estimator(period=0.002):
    from firmware_bridge.estimator import StateEstimator

    est = StateEstimator(QuadrotorParams(), period, 0.19)
    s = sf.PoseSample(t_rx=1.0, t_src=1.0, p=np.zeros(3), R=np.eye(3), q_norm=1.0)
    s.t_valid = 1.0
    est.gyro_sample(np.array([0.3, -0.2, 1.1]), 1.0)
    est.accept(s, 1.0)
    return est


def test_the_attitude_prediction_is_the_so3_exponential_of_the_rates():
    """A constant rate for T: R exp(skew(w T)), however T splits into steps (5 full
    steps of one period and a short one here, sharing one exponential)."""
    est = _estimator()
    w = est.gyro.copy()
    est.predict(1.0107)
    np.testing.assert_allclose(est.R, lie.so3_exp(w * 0.0107), atol=1e-14)
    np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-14)
    assert est.t == pytest.approx(1.0107, abs=1e-12)


def test_a_late_prediction_takes_a_bounded_number_of_steps():
    from firmware_bridge.estimator import PREDICT_MAX_STEPS

    est = _estimator()
    assert 0.5 / PREDICT_MAX_STEPS > est.max_step  # 250 periods late: longer steps
    calls = []
    exp = est._so3_exp
    est._so3_exp = lambda v: calls.append(1) or exp(v)
    est.gyro_sample(est.gyro, 1.5)  # keep the gyro fresh: the rates stay constant
    est.predict(1.5)
    assert len(calls) <= 2  # the steps of one length share one exponential
    np.testing.assert_allclose(est.R, lie.so3_exp(est.gyro * 0.5), atol=1e-13)


def test_the_model_kf_estimator_ignores_a_lagging_source_velocity():
    """Poses of a climb at 1 m/s (hover thrust plus what the climb's start needs is not
    modelled: the vehicle moves at constant velocity under hover thrust), each carrying
    a source velocity that lags: the filter's velocity is the truth's, fd_lowpass's the
    source's."""
    from firmware_bridge.estimator import StateEstimator

    p = QuadrotorParams(drag=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    ests = {e: StateEstimator(p, 0.002, 0.19, e) for e in ("fd_lowpass", "model_kf")}
    rng = np.random.default_rng(3)
    for est in ests.values():
        est.f_cmd = p.mass * p.g  # constant velocity: hover thrust
    v_kf = []
    for j in range(300):  # 3 s of 100 Hz poses
        t = 1.0 + 0.01 * j
        for est in ests.values():
            s = sf.PoseSample(
                t_rx=t, t_src=t, p=np.array([0.0, 0.0, t - 1.0]) + 1e-3 * rng.standard_normal(3),
                R=np.eye(3), q_norm=1.0, v=np.array([0.0, 0.0, 0.5]),
            )  # fmt: skip
            s.t_valid = t
            est.accept(s, t)
        v_kf.append(ests["model_kf"].v[2])
    assert ests["fd_lowpass"].v[2] == pytest.approx(0.5)
    assert np.mean(v_kf[-100:]) == pytest.approx(1.0, abs=0.01)  # its last second, unbiased
    with pytest.raises(ValueError, match="estimator"):
        StateEstimator(p, 0.002, 0.19, "ekf")


def test_a_scenario_with_constraints_sets_the_bridges_limits_and_estimator():
    from firmware_bridge.fly_config import FlyConfig, estimator_name
    from firmware_bridge.mission import flight_limits, track_reference
    from se23gen.sim import scenarios

    params = scenarios.aggressive().controller_params
    ref, note = track_reference("circle-fast", params, 12.0)  # a 6.9 s ramp, then full speed
    assert "entered from rest" in note and np.linalg.norm(ref.sample(0.0).v) == 0.0
    cfg = FlyConfig(scenario="aggressive", trajectory="circle-fast", duration=12.0)
    tilt, margin, note = flight_limits(cfg, ref, 0.002)
    c = scenarios.aggressive().constraints.derive(ref, 12.0, 0.002)
    assert (tilt, margin) == (c.tilt_max_deg, 0.3) and tilt > 56.0 and "61.5" in note
    assert estimator_name(cfg) == "model_kf"
    explicit = FlyConfig(scenario="aggressive", tilt_max_deg=40.0, estimator="fd_lowpass")
    assert flight_limits(explicit, ref, 0.002)[0] == 40.0
    assert estimator_name(explicit) == "fd_lowpass"
    plain = FlyConfig(trajectory="circle")
    circle, note = track_reference("circle", params, 4.0)
    assert note == "" and circle.name == "circle"
    assert flight_limits(plain, circle, 0.002) == (35.0, 1.0, "")
    assert estimator_name(plain) == "fd_lowpass"


# --------------------------------------------------------------------------------------
# the pose input: LOCAL_POSITION_NED pairs with the ATTITUDE_QUATERNION of its time
# --------------------------------------------------------------------------------------


class _Collect:
    def __init__(self) -> None:
        self.samples = []
        self.rejected: dict = {}

    def check(self, s, predicted=None):
        self.samples.append(s)
        return False, "collected"


def _received(msg, ids=(1, 1)):
    decoded = mavlink.MAVLink(None).decode(bytearray(mio.frame(mio.packer(*ids), msg)))
    return decoded, mio.Received(decoded, t_rx=5.0)


def test_a_local_position_pairs_only_with_its_own_attitude():
    from firmware_bridge.pose_input import AttitudeSample, PoseInput

    est = _estimator()
    val = _Collect()
    pose = PoseInput("local", (1, 1), val, est, lambda: 5.0)
    on = pose.handlers()
    q = [1.0, 0.0, 0.0, 0.0]
    att = mavlink.MAVLink_attitude_quaternion_message(1000, *q, 0.0, 0.0, 0.0, [0.0] * 4)
    on["ATTITUDE_QUATERNION"](*_received(att))
    assert isinstance(pose.attitude, AttitudeSample)
    assert pose.attitude.t_src == 1.0 and pose.attitude.source == (1, 1)
    assert pose.attitude.q_norm == pytest.approx(1.0)
    for t_ms, ids in ((1030, (1, 1)), (1010, (2, 1)), (1010, (1, 1))):
        lp = mavlink.MAVLink_local_position_ned_message(t_ms, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
        on["LOCAL_POSITION_NED"](*_received(lp, ids))
    (s,) = val.samples  # 30 ms apart and another sender: not paired
    assert s.kind == "local" and s.t_src == pytest.approx(1.01)
    np.testing.assert_allclose(s.p, mio.world_from_ned([1.0, 2.0, -3.0]))
    np.testing.assert_allclose(s.R, pose.attitude.R)


def test_an_odometry_in_an_unsupported_frame_is_counted_as_rejected():
    from firmware_bridge.pose_input import PoseInput

    val = sf.PoseValidator(source=(1, 1))
    pose = PoseInput("odometry", (1, 1), val, _estimator(), lambda: 5.0)
    nan21 = [float("nan")] + [0.0] * 20
    odo = mavlink.MAVLink_odometry_message(
        1, mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_FRD, 0, 0, 0, [1.0, 0, 0, 0],
        0, 0, 0, 0, 0, 0, nan21, nan21, 0, 0, 100,
    )  # fmt: skip
    pose.handlers()["ODOMETRY"](*_received(odo))
    assert val.rejected == {"unsupported_frame": 1} and val.accepted == 0


# --------------------------------------------------------------------------------------
# the mission: its moves and descents
# --------------------------------------------------------------------------------------


@pytest.fixture
def mission():
    from firmware_bridge.fly_config import FlyConfig
    from firmware_bridge.mission import Mission
    from se23gen import reference
    from se23gen.controllers import make_controller

    params = QuadrotorParams()
    cfg = FlyConfig(duration=2.0, takeoff_speed=0.6, land_speed=0.5)
    ref = reference.named("circle", params, cfg.duration)
    ctrl = make_controller("pid", ref, params, dt=1.0 / cfg.rate_hz)
    ground = np.array([*ref.sample(0.0).p[0:2], 0.0])
    return cfg, Mission(cfg, params, ref, ctrl, ground, 0.0)


def test_moves_peak_at_seven_sixths_of_the_nominal_speed(mission):
    """MOVE_TIME_PER_SPEED = 15/8 on minimum-snap moves: the peak speed is 35/16 / (15/8)."""
    from firmware_bridge.mission import MOVE_TIME_PER_SPEED

    cfg, mis = mission
    takeoff, land = mis.phases[0], mis.phases[3]
    for ph, v, T in ((takeoff, cfg.takeoff_speed, takeoff.t1), (land, cfg.land_speed, mis.T_land)):
        z = ph.ref.stages(np.linspace(0.0, T, 4001))
        assert T == pytest.approx(MOVE_TIME_PER_SPEED * abs(z[-1, 2] - z[0, 2]) / v)
        peak = np.abs(z[:, 5]).max()
        assert peak == pytest.approx(35 / 16 / MOVE_TIME_PER_SPEED * v, rel=1e-3)
        assert peak == pytest.approx(7 / 6 * v, rel=1e-3)


def test_a_landing_aims_below_the_ground_and_an_unplanned_one_descends_gently(mission):
    from firmware_bridge.mission import LAND_BELOW_GROUND_M, UNPLANNED_LAND_SPEED

    cfg, mis = mission
    end = mis.phases[3].ref.stages(np.array([mis.T_land]))[0]
    assert end[2] == pytest.approx(mis.z_ground - LAND_BELOW_GROUND_M, abs=1e-9)
    mis.land_now(np.array([0.5, 0.0, 3.0]), 1.0, yaw=0.0)
    assert [p.name for p in mis.phases] == ["takeoff", "land"] and mis.phases[0].t1 == 1.0
    ld = mis.phases[1]
    z = ld.ref.stages(np.array([0.0, mis.T_land]))[:, 2]
    assert z == pytest.approx([3.0, mis.z_ground - LAND_BELOW_GROUND_M], abs=1e-9)
    v = np.abs(ld.ref.stages(np.linspace(0.0, mis.T_land, 4001))[:, 5]).max()
    assert v == pytest.approx(7 / 6 * UNPLANNED_LAND_SPEED, rel=1e-3)
