"""What differs between the PX4 and the ArduCopter SITL: one profile object each.

A :class:`Profile` holds everything the two autopilots do differently, so the
autopilot (:mod:`firmware_bridge.sitl.autopilot`) selects one at start-up
(:func:`profile`) and never asks which it is:

* identity: ``MAV_AUTOPILOT_*``, the AUTOPILOT_VERSION word, the parameter
  encoding (PX4 bytewise, ArduPilot C cast; see ``mavlink_io.encode_param``),
  SYS_STATUS health bits;
* the parameter table (:func:`px4_params`, :func:`apm_params`: name ->
  (default, MAV_PARAM_TYPE)) and which parameter plays which role (landing
  speed, disarm delays, setpoint timeout, ...);
* mode numbers: the start-up mode, the offboard mode (PX4 OFFBOARD, ArduCopter
  GUIDED), LAND, RTL, what the autopilot's own controller flies in each mode,
  how a mode request is read and when it is refused;
* commands that differ: OFFBOARD without a setpoint stream (PX4 refuses to
  enter it or to arm in it; GUIDED needs none),
  NAV_TAKEOFF (PX4: AUTO.TAKEOFF; ArduCopter: in GUIDED, to param7 m);
* the offboard loop: PX4's offboard-loss failsafe after COM_OF_LOSS_T (to the
  mode of COM_OBL_RC_ACT); ArduCopter's GUID_TIMEOUT (level, hold altitude,
  stay GUIDED) and its thrust read as a climb rate unless GUID_OPTIONS bit 3;
* landing: ArduCopter's LAND disarms on touchdown.

The profiles act on a :class:`~firmware_bridge.sitl.autopilot.Sitl` passed
in (its modes, setpoint, controllers and events).
"""

from __future__ import annotations

import math

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.sitl.control import level_command

__all__ = ["ArduCopter", "Profile", "Px4", "apm_params", "profile", "px4_params"]

P_REAL = mavlink.MAV_PARAM_TYPE_REAL32
P_INT32 = mavlink.MAV_PARAM_TYPE_INT32
P_INT16 = mavlink.MAV_PARAM_TYPE_INT16
P_INT8 = mavlink.MAV_PARAM_TYPE_INT8

#: GUID_OPTIONS bit: SET_ATTITUDE_TARGET's thrust is thrust, not a climb rate.
GUIDED_THRUST_IS_THRUST = 8


def px4_params(hover_norm: float) -> dict:
    """PX4 profile parameters: name -> (value, MAV_PARAM_TYPE)."""
    return {
        "COM_OF_LOSS_T": (1.0, P_REAL),
        "COM_OBL_RC_ACT": (0, P_INT32),
        "COM_DISARM_LAND": (2.0, P_REAL),
        "COM_DISARM_PRFLT": (10.0, P_REAL),
        "COM_RC_IN_MODE": (4, P_INT32),
        "COM_RCL_EXCEPT": (4, P_INT32),
        "MPC_THR_HOVER": (round(hover_norm, 5), P_REAL),
        "MPC_USE_HTE": (0, P_INT32),
        "MPC_LAND_SPEED": (0.7, P_REAL),
        "MPC_TKO_SPEED": (1.0, P_REAL),
        "MPC_XY_VEL_MAX": (2.0, P_REAL),
        "MPC_TILTMAX_AIR": (45.0, P_REAL),
        "MC_ROLLRATE_MAX": (220.0, P_REAL),
        "MC_PITCHRATE_MAX": (220.0, P_REAL),
        "MC_YAWRATE_MAX": (200.0, P_REAL),
        "MIS_TAKEOFF_ALT": (1.0, P_REAL),
        "RTL_RETURN_ALT": (1.5, P_REAL),
        "NAV_DLL_ACT": (0, P_INT32),
        "NAV_RCL_ACT": (0, P_INT32),
        "GF_ACTION": (1, P_INT32),
        "EKF2_EV_CTRL": (15, P_INT32),
        "MAV_SYS_ID": (1, P_INT32),
        "SYS_AUTOSTART": (4001, P_INT32),
        "THR_MDL_FAC": (0.0, P_REAL),
    }


def apm_params(hover_norm: float) -> dict:
    """ArduCopter profile parameters (C-cast encoding)."""
    return {
        "GUID_TIMEOUT": (3.0, P_REAL),
        "GUID_OPTIONS": (0, P_INT32),
        "MOT_THST_HOVER": (round(hover_norm, 5), P_REAL),
        "MOT_HOVER_LEARN": (0, P_INT8),
        "PILOT_SPEED_UP": (250, P_INT16),
        "PILOT_SPEED_DN": (0, P_INT16),
        "LAND_SPEED": (50, P_INT16),
        "WPNAV_SPEED_UP": (250.0, P_REAL),
        "ANGLE_MAX": (3000, P_INT16),
        "DISARM_DELAY": (10, P_INT8),
        "FS_GCS_ENABLE": (0, P_INT8),
        "FRAME_CLASS": (1, P_INT8),
        "SYSID_THISMAV": (1, P_INT16),
        "RTL_ALT": (150, P_INT32),
        "PILOT_TKOFF_ALT": (100.0, P_REAL),
    }


class Profile:
    """The autopilot-specific part of the SITL (module docstring); subclasses fill it in."""

    name: str
    mav_autopilot: int
    #: PARAM_VALUE / PARAM_SET encoding: True bytewise (PX4), False C cast (ArduPilot).
    bytewise: bool
    version: int
    #: SYS_STATUS health bits set beyond the sensors present.
    extra_health: int = 0
    initial_mode: int
    land_mode: int
    rtl_mode: int
    #: The parameter of the setpoint-stream timeout.
    loss_timeout_param: str
    #: The offboard mode needs an active setpoint stream, to enter it and to arm in it.
    offboard_needs_stream: bool = False
    #: LAND disarms on touchdown (not after the landed disarm delay).
    disarms_on_touchdown: bool = False

    def params(self, hover_norm: float) -> dict:
        raise NotImplementedError

    def mode_name(self, custom_mode: int) -> str:
        return mio.mode_name(self.mav_autopilot, custom_mode)

    def is_offboard(self, custom_mode: int) -> bool:
        raise NotImplementedError

    def flight_kind(self, custom_mode: int) -> str:
        """What the autopilot's own controller flies in a mode: land, rtl, takeoff or hold."""
        raise NotImplementedError

    def mode_fields(self, custom_mode: int) -> tuple:
        """SET_MODE's custom_mode as DO_SET_MODE's (param2, param3)."""
        raise NotImplementedError

    def requested_mode(self, p2: float, p3: float) -> int | None:
        """The custom mode DO_SET_MODE's param2 / param3 ask for, None if there is none."""
        raise NotImplementedError

    def takeoff(self, sitl, msg, now: float) -> int:
        """MAV_CMD_NAV_TAKEOFF; returns the MAV_RESULT."""
        raise NotImplementedError

    def offboard_command(self, sitl, now: float) -> np.ndarray:
        """(f N, w FLU) in the offboard mode, armed."""
        raise NotImplementedError

    def setpoint_thrust(self, sitl, thrust: float) -> float:
        """SET_ATTITUDE_TARGET's thrust in [0, 1] as newtons."""
        return thrust * sitl.F_max

    # parameter roles ----------------------------------------------------------------

    def land_speed(self, p: dict) -> float:
        raise NotImplementedError

    def takeoff_speed(self, p: dict) -> float:
        return 1.0

    def takeoff_alt(self, p: dict) -> float:
        return 1.0

    def rtl_alt(self, p: dict) -> float:
        return 1.5

    def disarm_landed_s(self, p: dict) -> float:
        raise NotImplementedError

    def disarm_preflight_s(self, p: dict) -> float:
        raise NotImplementedError


#: What the autopilot flies in PX4's AUTO sub modes (hold in the others).
_PX4_AUTO_KINDS = {
    mio.PX4_AUTO_LAND: "land",
    mio.PX4_AUTO_RTL: "rtl",
    mio.PX4_AUTO_TAKEOFF: "takeoff",
}


class Px4(Profile):
    """PX4: custom modes (main mode in bits 16-23, sub mode in bits 24-31), OFFBOARD."""

    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    bytewise = True
    version = (1 << 24) | (14 << 16) | (0 << 8) | 255
    initial_mode = mio.px4_custom_mode(mio.PX4_MAIN_POSCTL)
    land_mode = mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_LAND)
    rtl_mode = mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_RTL)
    takeoff_mode = mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_TAKEOFF)
    loss_timeout_param = "COM_OF_LOSS_T"
    offboard_needs_stream = True

    def params(self, hover_norm: float) -> dict:
        return px4_params(hover_norm)

    def is_offboard(self, custom_mode: int) -> bool:
        return mio.px4_mode_of(custom_mode)[0] == mio.PX4_MAIN_OFFBOARD

    def flight_kind(self, custom_mode: int) -> str:
        main, sub = mio.px4_mode_of(custom_mode)
        if main != mio.PX4_MAIN_AUTO:
            return "hold"
        return _PX4_AUTO_KINDS.get(sub, "hold")

    def mode_fields(self, custom_mode: int) -> tuple:
        return mio.px4_mode_of(custom_mode)

    def requested_mode(self, p2: float, p3: float) -> int | None:
        main, sub = int(round(p2)), int(round(p3))
        if main != mio.PX4_MAIN_AUTO:
            sub = 0
        if (main, sub) not in mio.PX4_MODE_NAMES:
            return None
        return mio.px4_custom_mode(main, sub)

    def takeoff(self, sitl, msg, now: float) -> int:
        if not sitl.armed:
            return mavlink.MAV_RESULT_DENIED
        sitl._set_mode(self.takeoff_mode, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def offboard_command(self, sitl, now: float) -> np.ndarray:
        age = now - sitl.sp[0] if sitl.sp is not None else math.inf
        if age > sitl.params["COM_OF_LOSS_T"]:
            self._offboard_loss(sitl, age)
            return sitl._command(now) if sitl.armed else np.zeros(4)
        u = sitl._setpoint_command()
        return u if u is not None else np.zeros(4)

    def _offboard_loss(self, sitl, age: float) -> None:
        """The offboard-loss failsafe: to the mode of COM_OBL_RC_ACT (or disarm)."""
        posctl = mio.px4_custom_mode(mio.PX4_MAIN_POSCTL)
        t_last = sitl.sp[0] if sitl.sp is not None else None
        if not sitl.armed:
            sitl._set_mode(posctl, "offboard_lost_disarmed")
            return
        action = int(sitl.params["COM_OBL_RC_ACT"])
        target = mio.PX4_OFFBOARD_LOSS_ACTIONS.get(action, (mio.PX4_MAIN_POSCTL, 0))
        sitl.failsafe = True
        sitl._event(
            "offboard_loss_failsafe",
            t_last_setpoint=t_last,
            age=age,
            action=action,
            timeout=sitl.params["COM_OF_LOSS_T"],
        )
        if target is None:
            sitl._set_mode(posctl, "failsafe")
            sitl._disarm("failsafe_terminate" if action == 6 else "failsafe_disarm")
            return
        sitl._set_mode(mio.px4_custom_mode(*target), "failsafe")

    def land_speed(self, p: dict) -> float:
        return p["MPC_LAND_SPEED"]

    def takeoff_speed(self, p: dict) -> float:
        return p["MPC_TKO_SPEED"]

    def takeoff_alt(self, p: dict) -> float:
        return p["MIS_TAKEOFF_ALT"]

    def rtl_alt(self, p: dict) -> float:
        return p["RTL_RETURN_ALT"]

    def disarm_landed_s(self, p: dict) -> float:
        return p["COM_DISARM_LAND"]

    def disarm_preflight_s(self, p: dict) -> float:
        return p["COM_DISARM_PRFLT"]


class ArduCopter(Profile):
    """ArduCopter: mode numbers (GUIDED = 4), GUIDED for the setpoints."""

    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise = False
    version = (4 << 24) | (5 << 16)
    # ArduPilot reports the fence healthy whenever it is not breached, present or
    # not; its ground station (MAVProxy) reads a missing bit as a breach.
    extra_health = mavlink.MAV_SYS_STATUS_GEOFENCE
    initial_mode = mio.APM_STABILIZE
    land_mode = mio.APM_LAND
    rtl_mode = mio.APM_RTL
    loss_timeout_param = "GUID_TIMEOUT"
    disarms_on_touchdown = True

    def params(self, hover_norm: float) -> dict:
        return apm_params(hover_norm)

    def is_offboard(self, custom_mode: int) -> bool:
        return custom_mode == mio.APM_GUIDED

    def flight_kind(self, custom_mode: int) -> str:
        return {mio.APM_LAND: "land", mio.APM_RTL: "rtl"}.get(custom_mode, "hold")

    def mode_fields(self, custom_mode: int) -> tuple:
        return custom_mode, 0

    def requested_mode(self, p2: float, p3: float) -> int | None:
        mode = int(round(p2))
        return mode if mode in mio.APM_MODE_NAMES else None

    def takeoff(self, sitl, msg, now: float) -> int:
        """In GUIDED, armed, landed: take off to param7 m and stay in GUIDED; the
        autopilot's controller flies it until the next guided setpoint."""
        if not (sitl.armed and sitl.custom_mode == mio.APM_GUIDED and sitl.landed):
            return mavlink.MAV_RESULT_DENIED
        alt = float(msg.param7)  # required: the spec gives NaN no meaning here
        if not math.isfinite(alt) or alt <= 0.0 or alt > 100.0:
            raise ValueError(f"takeoff altitude {alt}: allowed (0, 100] m")
        sitl._enter_internal_mode(takeoff_alt=alt)
        sitl.guided_takeoff_t = now
        sitl._event("guided_takeoff", alt=alt)
        return mavlink.MAV_RESULT_ACCEPTED

    def offboard_command(self, sitl, now: float) -> np.ndarray:
        if sitl.guided_takeoff_t is not None:
            if sitl.sp is None or sitl.sp[0] < sitl.guided_takeoff_t:
                return sitl.own.command()  # the take-off, until a new setpoint
            sitl.guided_takeoff_t = None
        age = now - sitl.sp[0] if sitl.sp is not None else math.inf
        if age > sitl.params["GUID_TIMEOUT"]:
            if not sitl.guided_timed_out:
                sitl.guided_timed_out = True
                sitl._event("guided_timeout", t_last_setpoint=sitl.sp and sitl.sp[0])
            # level and hold the altitude
            return level_command(sitl.x, sitl.climb.thrust(sitl.x, 0.0, sitl.landed))
        u = sitl._setpoint_command()
        return u if u is not None else np.zeros(4)

    def setpoint_thrust(self, sitl, thrust: float) -> float:
        if int(sitl.params["GUID_OPTIONS"]) & GUIDED_THRUST_IS_THRUST:
            return thrust * sitl.F_max
        climb = (thrust - 0.5) * 2.0 * sitl.params["PILOT_SPEED_UP"] / 100
        return sitl.climb.thrust(sitl.x, climb, sitl.landed)

    def land_speed(self, p: dict) -> float:
        return p["LAND_SPEED"] / 100

    def disarm_landed_s(self, p: dict) -> float:
        return p["DISARM_DELAY"]

    def disarm_preflight_s(self, p: dict) -> float:
        return p["DISARM_DELAY"]


#: The profiles by ``SitlConfig.autopilot``.
PROFILES = {"px4": Px4, "ardupilot": ArduCopter}


def profile(autopilot: str) -> Profile:
    """The profile of ``autopilot`` ("px4" | "ardupilot"); ValueError otherwise."""
    if autopilot not in PROFILES:
        raise ValueError(f"autopilot = {autopilot!r}: allowed 'px4' | 'ardupilot'")
    return PROFILES[autopilot]()
