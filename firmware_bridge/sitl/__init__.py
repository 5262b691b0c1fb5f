"""A MAVLink 2 SITL vehicle backed by the project's simulator (``se23gen sitl``).

What it is: the one simulated vehicle of :mod:`se23gen.sim.vehicle` (the plant
of a :mod:`se23gen.sim.scenarios` scenario, default ``realistic``: 1.05 kg,
30 ms rate loop, 10 ms actuation delay, motion-capture noise; stepped at the
scenario's dt, 2 ms, with ground contact) behind an autopilot that speaks
MAVLink like PX4 (default) or ArduCopter (``autopilot="ardupilot"``), the split
ArduPilot makes between its SITL physics and its MAVLink layer.  It starts
landed and disarmed at the ground point under the trajectory's start, and
logs ground truth for evaluation.

The rooms:

* :mod:`~firmware_bridge.sitl.autopilot` -- :class:`Sitl` and
  :class:`SitlConfig`: modes, arming, setpoints, the autopilot's own
  controllers, the step;
* :mod:`~firmware_bridge.sitl.profiles` -- what differs between PX4 and
  ArduCopter, one profile object each (parameters, mode numbers, commands,
  the offboard loop and its failsafes);
* :mod:`~firmware_bridge.sitl.protocol` -- what each received message does
  (message name -> handler, MAV_CMD -> handler);
* :mod:`~firmware_bridge.sitl.telemetry` -- message name -> builder, and the
  schedule of the streams;
* :mod:`~firmware_bridge.sitl.log` -- the ground-truth CSV and events file;
* :mod:`~firmware_bridge.sitl.lockstep` -- :class:`Lockstep` (SITL and
  companion on one manual clock, for ``firmware_bridge/harness.py`` and the
  tests) and :class:`SitlActor`;
* :mod:`~firmware_bridge.sitl.realtime` -- the real-time loop and
  :func:`main_sitl` (``se23gen sitl``).

Autopilot semantics (PX4 profile):

* HEARTBEAT as ``MAV_AUTOPILOT_PX4`` / ``MAV_TYPE_QUADROTOR`` with
  ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` and PX4 custom modes (main mode in
  bits 16-23, sub mode in bits 24-31; OFFBOARD = 6); ``system_status`` is
  STANDBY disarmed, ACTIVE armed and CRITICAL while a failsafe holds.
* SET_ATTITUDE_TARGET consumed with offboard semantics: OFFBOARD is granted
  only while a setpoint stream is active (at least 2 setpoints in the last
  second and the last one younger than COM_OF_LOSS_T); in OFFBOARD, armed, the
  latest setpoint drives the vehicle (type_mask 128: body rates in FRD and
  normalised thrust; attitude targets are also understood); when no setpoint
  arrives for longer than ``COM_OF_LOSS_T`` (1.0 s) the offboard-loss failsafe
  switches to the mode of ``COM_OBL_RC_ACT`` (0 position hold, 1 altitude, 2
  manual, 3 return, 4 land, 5 hold, 6 terminate, 7 disarm), visible in
  HEARTBEAT.  The event (times of the last setpoint and of the switch, on the
  injectable monotonic clock) is logged.
* Normalised thrust u in [0, 1] becomes ``u * thrust_max`` newtons (a
  linearised thrust curve).  ``MPC_THR_HOVER`` is the hover thrust of the
  *nominal* vehicle (the scenario's controller params), so the scenario's
  unknown extra mass stays unknown to the companion, as in the simulation.
* COMMAND_LONG / COMMAND_INT: arm / disarm (400; disarm in the air only with
  the force magic 21196), DO_SET_MODE (176), NAV_LAND (21), NAV_TAKEOFF (22;
  PX4: AUTO.TAKEOFF; ArduPilot: in GUIDED to param7 m until the next setpoint),
  NAV_RETURN_TO_LAUNCH (20), SET_MESSAGE_INTERVAL (511), REQUEST_MESSAGE (512),
  GET_HOME_POSITION (410), REQUEST_AUTOPILOT_CAPABILITIES (520), each answered
  by COMMAND_ACK; others UNSUPPORTED.  SET_MODE is also understood.  A NaN in
  a float parameter the command lets a sender omit means "default / unused",
  as in PX4 and ArduPilot (MAVSDK sends NaN for them): arm's force flag
  (param2), DO_SET_MODE's custom sub mode (param3), and every parameter a
  command ignores (NAV_LAND's, the reserved ones); a NaN where the spec
  requires a value (arm's param1, the mode, take-off's altitude, a message id
  or interval), or an infinity, is DENIED.
* Parameter protocol with PX4's bytewise INT32 encoding: the full list on
  PARAM_REQUEST_LIST, PARAM_REQUEST_READ by name or index, PARAM_SET (echoed
  on every link).  Missions: an empty list (MISSION_COUNT 0).  MAVFTP: every
  request NAKed (UnknownCommand), so a ground station falls back to the
  parameter protocol at once.
* Landed state (EXTENDED_SYS_STATE): ON_GROUND while resting on z = 0; auto
  disarm COM_DISARM_LAND s after landing, or COM_DISARM_PRFLT s after arming
  without take-off.
* Non-offboard flight modes are flown by the autopilot's own position
  controller (the project's PIV controller on the true state): hold, land at
  MPC_LAND_SPEED, return to home then land, take off to MIS_TAKEOFF_ALT.

ArduPilot profile: ``MAV_AUTOPILOT_ARDUPILOTMEGA`` with ArduCopter mode numbers
(GUIDED = 4); parameters by C cast; SET_ATTITUDE_TARGET accepted in GUIDED; its
thrust is read as a climb rate (0.5 = hold altitude, 0 / 1 = PILOT_SPEED_UP
down / up) unless GUID_OPTIONS has bit 3 (value 8), then as thrust; with no
setpoint for GUID_TIMEOUT s the vehicle levels and holds its altitude (the mode
stays GUIDED); LAND disarms on touchdown.

Telemetry (to every link; default rates): HEARTBEAT 1 Hz, SYS_STATUS 1 Hz,
EXTENDED_SYS_STATE 2 Hz, ATTITUDE 10 Hz, ATTITUDE_QUATERNION 100 Hz,
LOCAL_POSITION_NED 50 Hz, ODOMETRY 100 Hz (the motion-capture pose rate of the
scenario; LOCAL_NED pose, BODY_FRD velocity and rates), HIGHRES_IMU 100 Hz,
GLOBAL_POSITION_INT 10 Hz, GPS_RAW_INT 2 Hz, VFR_HUD 4 Hz, HOME_POSITION and
GPS_GLOBAL_ORIGIN 0.5 Hz (and on request), AUTOPILOT_VERSION on request and at
start.  Pose, velocity and rates carry the scenario's measurement model
(:mod:`se23gen.sim.sensors`): pose sampled at 100 Hz with its noise, velocity
from the fd_lowpass estimator, gyro noise on every rate sample, all drawn on
demand from one generator seeded by ``SitlConfig.seed``.

Clock and lockstep.  :class:`Sitl` takes an injectable clock; :meth:`Sitl.step`
advances the plant by one dt.  :meth:`Sitl.run` steps in real time (monotonic
deadlines); :class:`Lockstep` drives a SITL and a companion on one
:class:`~firmware_bridge.mavlink_io.ManualClock`, alternately, so a whole flight
is deterministic and runs faster than real time.

Ground truth log (``log=FILE``): see :mod:`~firmware_bridge.sitl.log`.
"""

from firmware_bridge.sitl.autopilot import DEFAULT_HOME, DEFAULT_URLS, Sitl, SitlConfig
from firmware_bridge.sitl.lockstep import Lockstep, SitlActor
from firmware_bridge.sitl.profiles import apm_params, px4_params
from firmware_bridge.sitl.realtime import main_sitl
from firmware_bridge.sitl.telemetry import DEFAULT_RATES, POSE_MESSAGES

__all__ = [
    "DEFAULT_HOME",
    "DEFAULT_RATES",
    "DEFAULT_URLS",
    "POSE_MESSAGES",
    "Lockstep",
    "Sitl",
    "SitlActor",
    "SitlConfig",
    "apm_params",
    "main_sitl",
    "px4_params",
]
