"""Pose and rate messages to validated samples for the estimator (the loop's receive path).

Pose comes from one configured source: ODOMETRY (pose in its ``frame_id``,
velocity in its ``child_frame_id``: both read, never assumed), or
LOCAL_POSITION_NED paired with the ATTITUDE_QUATERNION of the same time, or
ATT_POS_MOCAP; body rates from HIGHRES_IMU / ODOMETRY / ATTITUDE_QUATERNION
(the autopilot's only).  NED / FRD are converted to the project's frames here,
through :mod:`firmware_bridge.mavlink_io` (``docs/CONVENTIONS.md``, "MAVLink's
frames").  Every sample goes through
:class:`~firmware_bridge.safety.PoseValidator` before it reaches the
:class:`~firmware_bridge.estimator.StateEstimator`; an unsupported frame is
counted as a rejection.  Handlers never raise past the loop's dispatch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge import safety as sf
from firmware_bridge.autopilot import ids_of
from firmware_bridge.mavlink_io import mavlink

__all__ = ["AttitudeSample", "PoseInput", "attitude_ned_frd"]

#: Gyro samples beyond this (rad/s, any axis) are dropped (the validator's rate limit too).
GYRO_MAX_RPS = 35.0
#: LOCAL_POSITION_NED pairs with the ATTITUDE_QUATERNION stamped within this of it (s).
PAIRING_TOL_S = 0.02
#: The prediction is offered to the validator's jump checks only from a sample this recent (s).
PREDICTION_HORIZON_S = 0.5


class AttitudeSample(NamedTuple):
    """The last ATTITUDE_QUATERNION, waiting for its LOCAL_POSITION_NED (pose source local)."""

    t_src: float  # the sender's time_boot_ms (s)
    R: np.ndarray  # world attitude (docs/CONVENTIONS.md)
    q_norm: float  # the quaternion's norm, for the validator
    source: tuple  # (system, component) of its sender


def attitude_ned_frd(q) -> tuple[np.ndarray, float]:
    """World attitude of a NED/FRD quaternion, and its norm for the validator
    (which rejects a quaternion that is not unit); NaN for a non-finite one."""
    qn = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
    R = mio.world_rot_from_quat_ned_frd(q) if qn > 0 else np.full((3, 3), math.nan)
    return R, qn


class PoseInput:
    """Pose messages of ``pose_source`` (odometry | local | mocap) into ``est`` through
    ``validator``; ``autopilot_ids``: whose rate messages count; ``now``: the loop's clock."""

    def __init__(self, pose_source: str, autopilot_ids: tuple, validator, est, now) -> None:
        self.pose_source = pose_source
        self.autopilot_ids = tuple(autopilot_ids)
        self.validator = validator
        self.est = est
        self.now = now
        self.attitude: AttitudeSample | None = None

    def handlers(self) -> dict:
        """{message type: handler(msg, rx)} for the loop's receive dispatch."""
        return {
            "ODOMETRY": self._on_odometry,
            "LOCAL_POSITION_NED": self._on_local_position,
            "ATTITUDE_QUATERNION": self._on_attitude_quaternion,
            "ATT_POS_MOCAP": self._on_mocap,
            "HIGHRES_IMU": self._on_highres_imu,
        }

    def _from_autopilot(self, msg) -> bool:
        return ids_of(msg) == self.autopilot_ids

    def _gyro(self, w_frd, rx) -> None:
        w = mio.body_from_frd(np.asarray(w_frd, float))
        if np.isfinite(w).all() and float(np.max(np.abs(w))) < GYRO_MAX_RPS:
            self.est.gyro_sample(w, rx.t_rx)

    def offer(self, s: sf.PoseSample) -> None:
        """Validate ``s`` against the prediction at its receipt; the estimator takes it if good."""
        est = self.est
        pred = None
        if est.valid and (s.t_rx - est.t_sample) < PREDICTION_HORIZON_S:
            est.predict(s.t_rx)
            pred = (est.p, est.v, est.R, est.t)
        ok, _ = self.validator.check(s, pred)
        if ok:
            est.accept(s, self.now())

    def _on_odometry(self, msg, rx) -> None:
        if self.pose_source != "odometry":
            if self._from_autopilot(msg) and msg.rollspeed == msg.rollspeed:
                self._gyro((msg.rollspeed, msg.pitchspeed, msg.yawspeed), rx)
            return
        q = np.array(msg.q, float)
        R_w, qn = attitude_ned_frd(q)
        pos = np.array([msg.x, msg.y, msg.z], float)
        if msg.frame_id == mavlink.MAV_FRAME_LOCAL_NED:
            p = mio.world_from_ned(pos)
        elif msg.frame_id == mavlink.MAV_FRAME_LOCAL_ENU:
            p = pos
            R_w = mio.rot_from_quat(q) if qn > 0 else R_w  # ENU / FLU pose
        else:
            self.validator.reject("unsupported_frame")
            return
        vel = np.array([msg.vx, msg.vy, msg.vz], float)
        cf = msg.child_frame_id
        if not np.isfinite(vel).all():
            v = None
        elif cf == mavlink.MAV_FRAME_BODY_FRD:
            v = R_w @ mio.body_from_frd(vel)
        elif cf in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            v = mio.world_from_ned(vel)
        elif cf == mavlink.MAV_FRAME_LOCAL_ENU:
            v = vel
        else:
            self.validator.reject("unsupported_frame")
            return
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], float)
        w = mio.body_from_frd(rates) if np.isfinite(rates).all() else None
        self.offer(
            sf.PoseSample(
                t_rx=rx.t_rx,
                t_src=msg.time_usec * 1e-6,
                p=p,
                R=R_w,
                q_norm=qn,
                v=v,
                w=w,
                source=ids_of(msg),
                kind="odometry",
            )
        )

    def _on_local_position(self, msg, rx) -> None:
        if self.pose_source != "local":
            return
        src = ids_of(msg)
        p = mio.world_from_ned([msg.x, msg.y, msg.z])
        v = mio.world_from_ned([msg.vx, msg.vy, msg.vz])
        att = self.attitude
        t_src = msg.time_boot_ms * 1e-3
        if att is None or abs(att.t_src - t_src) > PAIRING_TOL_S or att.source != src:
            return
        self.offer(
            sf.PoseSample(
                t_rx=rx.t_rx,
                t_src=t_src,
                p=p,
                R=att.R,
                q_norm=att.q_norm,
                v=v,
                w=None,
                source=src,
                kind="local",
            )
        )

    def _on_attitude_quaternion(self, msg, rx) -> None:
        if not self._from_autopilot(msg):
            return
        self._gyro((msg.rollspeed, msg.pitchspeed, msg.yawspeed), rx)
        if self.pose_source == "local":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], float)
            R, qn = attitude_ned_frd(q)
            self.attitude = AttitudeSample(msg.time_boot_ms * 1e-3, R, qn, ids_of(msg))

    def _on_mocap(self, msg, rx) -> None:
        if self.pose_source != "mocap":
            return
        R, qn = attitude_ned_frd(np.array(msg.q, float))
        self.offer(
            sf.PoseSample(
                t_rx=rx.t_rx,
                t_src=msg.time_usec * 1e-6,
                p=mio.world_from_ned([msg.x, msg.y, msg.z]),
                R=R,
                q_norm=qn,
                v=None,
                w=None,
                source=ids_of(msg),
                kind="mocap",
            )
        )

    def _on_highres_imu(self, msg, rx) -> None:
        if self._from_autopilot(msg):
            self._gyro((msg.xgyro, msg.ygyro, msg.zgyro), rx)
