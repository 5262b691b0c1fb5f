"""The SITL's telemetry: one builder per message and the schedule that sends them.

:data:`BUILDERS` maps a message name to its builder ``f(sitl) -> MAVLink
message``; a builder reads the autopilot (:class:`~firmware_bridge.sitl.autopilot.Sitl`:
mode, arming, landed state) and its vehicle's sensors
(:class:`se23gen.sim.vehicle.Vehicle`: the latest pose sample, the gyro, the
accelerometer), converted to MAVLink's NED / FRD frames by
:mod:`firmware_bridge.mavlink_io` (docs/CONVENTIONS.md "MAVLink's frames").
Each gyro read draws its own noise, so a message carrying body rates draws one.

:class:`Schedule` sends each message at its rate (:data:`DEFAULT_RATES`,
overridden by ``SitlConfig.rates`` and by SET_MESSAGE_INTERVAL), the pose
messages (:data:`POSE_MESSAGES`) only at pose-sample instants, never repeated.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from se23gen.lie import so3_yaw

__all__ = [
    "BUILDERS",
    "DEFAULT_RATES",
    "MSG_IDS",
    "POSE_MESSAGES",
    "Schedule",
    "build",
    "name_of_id",
]

#: Telemetry rates (Hz), keyed by message name.
DEFAULT_RATES = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 2.0,
    "ATTITUDE": 10.0,
    "ATTITUDE_QUATERNION": 100.0,
    "LOCAL_POSITION_NED": 50.0,
    "ODOMETRY": 100.0,
    "HIGHRES_IMU": 100.0,
    "GLOBAL_POSITION_INT": 10.0,
    "GPS_RAW_INT": 2.0,
    "VFR_HUD": 4.0,
    "HOME_POSITION": 0.5,
    "GPS_GLOBAL_ORIGIN": 0.5,
    "ATT_POS_MOCAP": 0.0,  # off: as if the motion-capture system forwarded the pose (tests)
}
#: Messages carrying the pose estimate: sent only at pose-sample instants (never repeated).
POSE_MESSAGES = frozenset(
    {"ODOMETRY", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATT_POS_MOCAP"}
)
#: Message ids of the messages the SITL can send (streamed, and AUTOPILOT_VERSION on request).
MSG_IDS = {
    name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
    for name in list(DEFAULT_RATES) + ["AUTOPILOT_VERSION"]
}
_IDS_TO_NAME = {v: k for k, v in MSG_IDS.items()}
#: Earth radius (m) of the local tangent plane around home.
EARTH_RADIUS_M = 6378137.0
A = mavlink


def name_of_id(msg_id: int) -> str | None:
    return _IDS_TO_NAME.get(msg_id)


def _time_ms(sitl) -> int:
    return int(sitl.t_sim * 1000) & 0xFFFFFFFF


def _time_us(sitl) -> int:
    return int(sitl.t_sim * 1e6)


def _gyro_frd(sitl) -> np.ndarray:
    return mio.frd_from_body(sitl.vehicle.gyro())


def _global(sitl, p):
    """(lat 1e-7 deg, lon 1e-7 deg, alt mm) of world point p around home."""
    lat0, lon0, alt0 = sitl.cfg.home
    lat = lat0 + math.degrees(p[1] / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(p[0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return int(lat * 1e7), int(lon * 1e7), int((alt0 + p[2]) * 1000)


def _euler(R_ned: np.ndarray) -> tuple:
    """(roll, pitch, yaw) of a NED <- FRD rotation (ZYX)."""
    roll = math.atan2(R_ned[2, 1], R_ned[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, R_ned[2, 0])))
    yaw = math.atan2(R_ned[1, 0], R_ned[0, 0])
    return roll, pitch, yaw


# ---- status ---------------------------------------------------------------------------


def heartbeat(sitl):
    base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_STABILIZE_ENABLED
    if sitl.armed:
        base |= A.MAV_MODE_FLAG_SAFETY_ARMED
    if sitl.in_offboard():
        base |= A.MAV_MODE_FLAG_GUIDED_ENABLED
    if sitl.failsafe:
        status = A.MAV_STATE_CRITICAL
    elif sitl.armed:
        status = A.MAV_STATE_ACTIVE
    else:
        status = A.MAV_STATE_STANDBY
    return A.MAVLink_heartbeat_message(
        A.MAV_TYPE_QUADROTOR, sitl.profile.mav_autopilot, base, sitl.custom_mode, status, 3
    )


#: The sensors and controllers SYS_STATUS reports present, enabled and healthy.
SENSORS = (
    A.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | A.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | A.MAV_SYS_STATUS_SENSOR_GPS
    | A.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | A.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | A.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | A.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | A.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)


def sys_status(sitl):
    health = SENSORS | sitl.profile.extra_health
    current = 800 if sitl.armed else 50
    return A.MAVLink_sys_status_message(
        SENSORS, SENSORS, health, 250, 16200, current, 90, 0, 0, 0, 0, 0, 0
    )


def extended_sys_state(sitl):
    ls = A.MAV_LANDED_STATE_ON_GROUND if sitl.landed else A.MAV_LANDED_STATE_IN_AIR
    return A.MAVLink_extended_sys_state_message(A.MAV_VTOL_STATE_MC, ls)


def autopilot_version(sitl):
    caps = (
        A.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | A.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | A.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | A.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | (
            A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if sitl.profile.bytewise
            else A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
    )
    if sitl.cfg.signing_key:
        caps |= A.MAV_PROTOCOL_CAPABILITY_MAVLINK2  # signing rides on MAVLink 2
    return A.MAVLink_autopilot_version_message(
        caps, sitl.profile.version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5E23
    )


# ---- attitude -------------------------------------------------------------------------


def attitude(sitl):
    R_ned = mio.rot_ned_frd_from_world(sitl.vehicle.pose.R)
    wf = _gyro_frd(sitl)
    return A.MAVLink_attitude_message(_time_ms(sitl), *_euler(R_ned), *wf)


def attitude_quaternion(sitl):
    R_ned = mio.rot_ned_frd_from_world(sitl.vehicle.pose.R)
    wf = _gyro_frd(sitl)
    q = mio.quat_from_rot(R_ned)
    return A.MAVLink_attitude_quaternion_message(_time_ms(sitl), *q, *wf, [0.0, 0.0, 0.0, 0.0])


def vfr_hud(sitl):
    pose = sitl.vehicle.pose
    yaw = _euler(mio.rot_ned_frd_from_world(pose.R))[2]
    _gyro_frd(sitl)  # a gyro read it does not send: kept, the noise stream's draws stay put
    v = pose.v
    hdg = int(math.degrees(yaw)) % 360
    thr = int(100 * sitl.vehicle.u[0] / sitl.F_max)
    speed = float(np.hypot(v[0], v[1]))
    return A.MAVLink_vfr_hud_message(
        speed, speed, hdg, thr, float(sitl.cfg.home[2] + pose.p[2]), float(v[2])
    )


# ---- pose and position ----------------------------------------------------------------


def local_position_ned(sitl):
    pose = sitl.vehicle.pose
    pn = mio.ned_from_world(pose.p)
    vn = mio.ned_from_world(pose.v)
    return A.MAVLink_local_position_ned_message(_time_ms(sitl), *pn, *vn)


def _covariance(sigma: float) -> list:
    """A 21-entry covariance: the first variance (1e-8 when noise-free), the rest unknown."""
    c = [math.nan] + [0.0] * 20
    c[0] = sigma**2 if sigma > 0 else 1e-8
    return c


def odometry(sitl):
    pose = sitl.vehicle.pose
    pn = mio.ned_from_world(pose.p)
    R_ned = mio.rot_ned_frd_from_world(pose.R)
    q = mio.quat_from_rot(R_ned)
    v_frd = R_ned.T @ mio.ned_from_world(pose.v)
    wf = _gyro_frd(sitl)
    sc = sitl.scenario
    return A.MAVLink_odometry_message(
        _time_us(sitl),
        A.MAV_FRAME_LOCAL_NED,
        A.MAV_FRAME_BODY_FRD,
        *pn,
        list(q),
        *v_frd,
        *wf,
        _covariance(sc.pos_noise_m),
        _covariance(sc.vel_noise_mps),
        0,
        A.MAV_ESTIMATOR_TYPE_MOCAP,
        100,
    )


def att_pos_mocap(sitl):
    pose = sitl.vehicle.pose
    pn = mio.ned_from_world(pose.p)
    q = mio.quat_from_rot(mio.rot_ned_frd_from_world(pose.R))
    return A.MAVLink_att_pos_mocap_message(_time_us(sitl), list(q), *pn, [math.nan] + [0.0] * 20)


def highres_imu(sitl):
    x = sitl.x
    acc_frd = mio.frd_from_body(sitl.vehicle.accelerometer(resting=sitl.landed))
    wf = _gyro_frd(sitl)
    return A.MAVLink_highres_imu_message(
        _time_us(sitl),
        *acc_frd,
        *wf,
        0.2,
        0.0,
        0.4,
        1013.25 - 0.12 * x[2],
        0.0,
        float(x[2]),
        25.0,
        0x1FFF,
        0,
    )


def global_position_int(sitl):
    pose = sitl.vehicle.pose
    lat, lon, alt = _global(sitl, pose.p)
    vn = mio.ned_from_world(pose.v)
    yaw = so3_yaw(pose.R)  # world yaw, from x east
    hdg = int(((90.0 - math.degrees(yaw)) % 360.0) * 100)
    return A.MAVLink_global_position_int_message(
        _time_ms(sitl),
        lat,
        lon,
        alt,
        int(pose.p[2] * 1000),
        int(vn[0] * 100),
        int(vn[1] * 100),
        int(vn[2] * 100),
        hdg,
    )


def gps_raw_int(sitl):
    lat, lon, alt = _global(sitl, sitl.vehicle.pose.p)
    return A.MAVLink_gps_raw_int_message(
        _time_us(sitl), A.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, 0, 65535, 14
    )


def home_position(sitl):
    lat, lon, alt = _global(sitl, sitl.home_xyz)
    pn = mio.ned_from_world(sitl.home_xyz)
    return A.MAVLink_home_position_message(
        lat, lon, alt, *pn, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _time_us(sitl)
    )


def gps_global_origin(sitl):
    lat0, lon0, alt0 = sitl.cfg.home
    return A.MAVLink_gps_global_origin_message(
        int(lat0 * 1e7), int(lon0 * 1e7), int(alt0 * 1000), _time_us(sitl)
    )


#: Message name -> builder ``f(sitl) -> message``.
BUILDERS = {
    "HEARTBEAT": heartbeat,
    "SYS_STATUS": sys_status,
    "EXTENDED_SYS_STATE": extended_sys_state,
    "ATTITUDE": attitude,
    "ATTITUDE_QUATERNION": attitude_quaternion,
    "VFR_HUD": vfr_hud,
    "LOCAL_POSITION_NED": local_position_ned,
    "ODOMETRY": odometry,
    "ATT_POS_MOCAP": att_pos_mocap,
    "HIGHRES_IMU": highres_imu,
    "GLOBAL_POSITION_INT": global_position_int,
    "GPS_RAW_INT": gps_raw_int,
    "HOME_POSITION": home_position,
    "GPS_GLOBAL_ORIGIN": gps_global_origin,
    "AUTOPILOT_VERSION": autopilot_version,
}


def build(sitl, name: str):
    """Message ``name`` of ``sitl`` now (None for a name without a builder)."""
    builder = BUILDERS.get(name)
    return None if builder is None else builder(sitl)


class Schedule:
    """When each message is due: ``periods`` (s, None = off) and ``next_due`` (t_sim).

    ``rates`` override :data:`DEFAULT_RATES` (Hz, 0 = off); the first instants
    are staggered by 0.5 ms in the order of the names.
    """

    def __init__(self, rates: dict | None = None) -> None:
        self.defaults = dict(DEFAULT_RATES)
        self.defaults.update(rates or {})
        self.periods = {k: (1.0 / v if v > 0 else None) for k, v in self.defaults.items()}
        self.next_due = {k: 0.0005 * i for i, k in enumerate(sorted(self.defaults))}

    def set_interval(self, name: str, us: float, t_sim: float, dt: float) -> None:
        """SET_MESSAGE_INTERVAL: ``us`` < 0 off, 0 the default rate, else that interval
        (at least one plant period); the next one is due now."""
        if us < 0:
            self.periods[name] = None
        elif us == 0:
            r = self.defaults.get(name, 0.0)
            self.periods[name] = 1.0 / r if r > 0 else None
        else:
            self.periods[name] = max(us * 1e-6, dt)
        self.next_due[name] = t_sim

    def send_due(self, sitl, pose_fresh: bool) -> None:
        """Send every message due at ``sitl.t_sim`` to every link (pose messages only
        when ``pose_fresh``)."""
        t = sitl.t_sim
        for name, period in self.periods.items():
            if period is None:
                continue
            if name in POSE_MESSAGES and not pose_fresh:
                continue  # pose-derived messages go out with a new pose sample only
            due = self.next_due[name]
            if t + 1e-9 >= due:
                sitl._send_all(build(sitl, name))
                due += period
                if due <= t:
                    due = t + period
                self.next_due[name] = due
