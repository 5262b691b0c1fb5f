"""A MAVLink 2 SITL vehicle backed by the project's simulator plant (``se23gen sitl``).

What it is: the plant of a :mod:`se23gen.sim.scenarios` scenario (default
``realistic``: 1.05 kg, 30 ms rate loop, 10 ms actuation delay, motion-capture
noise) stepped at the scenario's dt (2 ms), with ground contact, behind an
autopilot that speaks MAVLink like PX4 (default) or ArduCopter
(``autopilot="ardupilot"``).  It starts landed and disarmed at the ground
point under the trajectory's start, and logs ground truth for evaluation.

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
  by COMMAND_ACK; others
  UNSUPPORTED.  SET_MODE is also understood.  A NaN in a float parameter the
  command lets a sender omit means "default / unused", as in PX4 and
  ArduPilot (MAVSDK sends NaN for them): arm's force flag (param2), DO_SET_MODE's
  custom sub mode (param3), and every parameter a command ignores (NAV_LAND's,
  the reserved ones); a NaN where the spec requires a value (arm's param1, the
  mode, take-off's altitude, a message id or interval), or an infinity, is
  DENIED.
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
start.  Pose, velocity and rates carry the scenario's measurement model: pose
sampled at 100 Hz with its noise, velocity from the fd_lowpass estimator,
gyro noise on every rate sample.

Clock and lockstep.  :class:`Sitl` takes an injectable clock; :meth:`Sitl.step`
advances the plant by one dt.  :meth:`Sitl.run` steps in real time (monotonic
deadlines); :class:`Lockstep` drives a SITL and a companion on one
:class:`~firmware_bridge.mavlink_io.ManualClock`, alternately, so a whole flight
is deterministic and runs faster than real time.

Ground truth log (``log=FILE``): CSV, one row per plant step
(``t_mono, t_sim, armed, custom_mode, landed, failsafe, p(3), v(3), R(9), w(3),
f, w_cmd(3), f_ext(3), setpoint_age``) and ``FILE.events.jsonl`` with one JSON
object per event (mode changes, arming, failsafes, first / last setpoints).
"""

from __future__ import annotations

import json
import math
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink

__all__ = ["Lockstep", "Sitl", "SitlConfig", "DEFAULT_URLS"]

#: Like PX4 SITL: the companion's (offboard) link and the ground station's.
DEFAULT_URLS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")
#: PX4 SITL's default home (Zurich), deg / m AMSL.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
FORCE_DISARM_MAGIC = 21196
#: Height (m) above which a landed vehicle counts as airborne (lift-off hysteresis).
LIFTOFF_HEIGHT = 0.02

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
_MSG_IDS = {
    name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
    for name in list(DEFAULT_RATES) + ["AUTOPILOT_VERSION"]
}
_IDS_TO_NAME = {v: k for k, v in _MSG_IDS.items()}

P_REAL = mavlink.MAV_PARAM_TYPE_REAL32
P_INT32 = mavlink.MAV_PARAM_TYPE_INT32
P_INT16 = mavlink.MAV_PARAM_TYPE_INT16
P_INT8 = mavlink.MAV_PARAM_TYPE_INT8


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


@dataclass
class SitlConfig:
    """Options of :class:`Sitl` (every one has a default)."""

    urls: tuple = DEFAULT_URLS
    scenario: str = "realistic"
    autopilot: str = "px4"
    trajectory: str = "circle"
    start_xy: tuple | None = None
    seed: int = 0
    log: str | None = None
    sysid: int = mio.AUTOPILOT_SYSID
    compid: int = mio.AUTOPILOT_COMPID
    signing_key: str | None = None
    params: dict = field(default_factory=dict)
    gust_after_arm_s: float | None = None
    home: tuple = DEFAULT_HOME
    rates: dict = field(default_factory=dict)
    record: bool = False  # keep ground truth in memory (``Sitl.truth``), for tests


class _Log:
    """Ground truth CSV + events JSONL, buffered (flushed about twice a second)."""

    COLS = (
        ["t_mono", "t_sim", "armed", "custom_mode", "landed", "failsafe"]
        + ["px", "py", "pz", "vx", "vy", "vz"]
        + [f"R{i}{j}" for i in range(3) for j in range(3)]
        + ["wx", "wy", "wz", "f", "wcx", "wcy", "wcz", "fex", "fey", "fez", "sp_age"]
    )

    def __init__(self, path: str | None) -> None:
        self.path = path
        self.rows: list[str] = []
        self.fh = None
        self.efh = None
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self.fh = open(path, "w", buffering=1 << 16)  # noqa: SIM115
            self.fh.write(",".join(self.COLS) + "\n")
            self.efh = open(str(path) + ".events.jsonl", "w", buffering=1)  # noqa: SIM115

    def row(self, values) -> None:
        if self.fh is not None:
            self.rows.append(",".join(f"{v:.9g}" for v in values))
            if len(self.rows) >= 256:
                self.flush()

    def event(self, ev: dict) -> None:
        if self.efh is not None:
            try:
                self.efh.write(json.dumps(ev) + "\n")
            except (OSError, TypeError, ValueError):
                pass

    def flush(self) -> None:
        if self.fh is not None and self.rows:
            try:
                self.fh.write("\n".join(self.rows) + "\n")
                self.fh.flush()
            except OSError:
                pass
            self.rows.clear()

    def close(self) -> None:
        self.flush()
        for f in (self.fh, self.efh):
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        self.fh = self.efh = None


class Sitl:
    """The simulated vehicle (module docstring).  ``step()`` = one plant period."""

    def __init__(self, config: SitlConfig | None = None, *, links=None, clock=None) -> None:
        from se23gen import reference
        from se23gen.controllers import make_controller
        from se23gen.sim import scenarios
        from se23gen.sim.plant import PlantStepper

        self.cfg = cfg = config or SitlConfig()
        if cfg.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot = {cfg.autopilot!r}: allowed 'px4' | 'ardupilot'")
        self.px4 = cfg.autopilot == "px4"
        self.clock = clock or mio.MonotonicClock(spin_s=0.0)
        sc = scenarios.make(cfg.scenario) if isinstance(cfg.scenario, str) else cfg.scenario
        self.scenario = sc
        self.dt = sc.dt
        self.plant = sc.plant
        self.nominal = sc.controller_params
        self.stepper = PlantStepper(self.plant, self.dt)
        self.x = self.stepper.x
        self.F_max = float(self.plant.thrust_max)
        hover_norm = self.nominal.mass * self.nominal.g / self.F_max
        table = px4_params(hover_norm) if self.px4 else apm_params(hover_norm)
        self.param_names = list(table)
        self.params = {k: float(v) for k, (v, _) in table.items()}
        self.param_types = {k: t for k, (_, t) in table.items()}
        for k, v in cfg.params.items():
            if k not in self.params:
                raise ValueError(f"parameter {k!r} unknown to the {cfg.autopilot} profile")
            self.params[k] = float(v)

        # Start landed under the trajectory's start.
        ref = reference.named(cfg.trajectory, self.nominal, 30.0)
        s0 = ref.sample(0.0)
        xy = s0.p[0:2] if cfg.start_xy is None else np.asarray(cfg.start_xy, float)
        self.home_xyz = np.array([xy[0], xy[1], 0.0])
        self.yaw0 = float(s0.psi)
        self.x[:] = 0.0
        self.x[0:3] = self.home_xyz
        self.x[6:15] = _rz(self.yaw0).reshape(9)

        # Autopilot state.
        self.armed = False
        self.landed = True
        self.ever_airborne = False
        self.t_landed = None
        self.t_armed = None
        self.failsafe = False
        self.custom_mode = (
            mio.px4_custom_mode(mio.PX4_MAIN_POSCTL) if self.px4 else mio.APM_STABILIZE
        )
        self.sp = None  # (t_rx, type_mask, q, rates_frd, thrust)
        self.sp_times: list[float] = []
        self.sp_count = 0
        self.guided_timed_out = False
        self.guided_takeoff_t: float | None = None  # ArduPilot: NAV_TAKEOFF in GUIDED, when
        self._vz_int = 0.0
        self.events: list[dict] = []
        self.internal = make_controller("pid", None, self.nominal, dt=self.dt)
        self.internal.reset()
        self.p_sp = self.x[0:3].copy()
        self.target = self.x[0:3].copy()
        self.internal_kind = "idle"
        self.hold_yaw = self.yaw0

        # Actuation delay FIFO.
        self.n_delay = sc.delay_steps
        self.fifo = np.zeros((max(1, self.n_delay), 4))
        self.fifo_head = 0
        self.u_applied = np.zeros(4)
        self.f_ext = np.zeros(3)
        self.gust_t0 = None

        # Measurement model.
        self.rng = np.random.default_rng(cfg.seed)
        self.pos_sigma = sc.pos_noise_m
        self.att_sigma = math.radians(sc.att_noise_deg)
        self.gyro_sigma = sc.gyro_noise_rps
        self.vel_sigma = sc.vel_noise_mps
        self.est_p = self.x[0:3].copy()
        self.est_v = np.zeros(3)
        self.est_R = self.x[6:15].reshape(3, 3).copy()
        self._fd_prev = None
        self._fd_period = 1.0 / (sc.pose_rate_hz or 100.0)
        self._fd_alpha = sc.velocity_filter_alpha or 1.0
        self.pose_period = 1.0 / (sc.pose_rate_hz or 100.0)
        self.t_pose_next = 0.0

        # Links.
        self.signing = None
        if links is None:
            links = []
            try:
                for i, url in enumerate(cfg.urls):
                    signing = None
                    if cfg.signing_key:
                        # one timestamps file per link: each link's streams and our own
                        # timestamp on it are saved apart (no last-save-wins)
                        signing = mio.SigningConfig.from_file(
                            cfg.signing_key,
                            link_id=i,
                            state_path=f"{cfg.signing_key}.link{i}.timestamps",
                        )
                    links.append(
                        mio.open_link(url, cfg.sysid, cfg.compid, clock=self.clock, signing=signing)
                    )
            except (mio.LinkError, mio.SigningError) as exc:
                for link in links:
                    link.transport.close()
                raise ValueError(str(exc)) from None
        self.links = list(links)
        rates = dict(DEFAULT_RATES)
        rates.update(cfg.rates)
        self.periods = {k: (1.0 / v if v > 0 else None) for k, v in rates.items()}
        self._default_rates = rates
        self.next_due = {k: 0.0 for k in rates}
        for i, k in enumerate(sorted(rates)):
            self.next_due[k] = 0.0005 * i  # stagger
        self.k = 0
        self.t_sim = 0.0
        self.t_start = None
        self.log = _Log(cfg.log)
        self.truth: list = []  # (t_mono, p(3), v(3), armed, custom_mode, landed) with record
        self.stopped = False
        self._handlers = {
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "FILE_TRANSFER_PROTOCOL": self._on_file_transfer,
            "HEARTBEAT": self._on_heartbeat,
            "TIMESYNC": self._on_timesync,
        }
        self.peers: dict = {}
        self._event("boot", autopilot=cfg.autopilot, scenario=sc.name, home=list(self.home_xyz))
        self._send_all(self._autopilot_version())

    # ---- events -----------------------------------------------------------------------

    def _event(self, kind: str, **data) -> None:
        ev = {"event": kind, "t_mono": self.clock.now(), "t_sim": self.t_sim, **data}
        self.events.append(ev)
        self.log.event(ev)

    # ---- modes ------------------------------------------------------------------------

    @property
    def mode_name(self) -> str:
        ap = mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        return mio.mode_name(ap, self.custom_mode)

    def in_offboard(self) -> bool:
        if self.px4:
            return mio.px4_mode_of(self.custom_mode)[0] == mio.PX4_MAIN_OFFBOARD
        return self.custom_mode == mio.APM_GUIDED

    def stream_active(self, now: float) -> bool:
        """PX4's condition for OFFBOARD: >= 2 setpoints in the last second, last one fresh."""
        if self.sp is None:
            return False
        recent = [t for t in self.sp_times if now - t <= 1.0]
        return len(recent) >= 2 and (now - self.sp[0]) <= self.loss_timeout()

    def loss_timeout(self) -> float:
        return self.params["COM_OF_LOSS_T"] if self.px4 else self.params["GUID_TIMEOUT"]

    def _set_mode(self, custom_mode: int, reason: str) -> None:
        if custom_mode == self.custom_mode:
            return
        old = self.mode_name
        self.custom_mode = int(custom_mode)
        self.guided_timed_out = False
        self.guided_takeoff_t = None
        self._enter_internal_mode()
        self._event("mode", old=old, new=self.mode_name, reason=reason)

    def _enter_internal_mode(self, takeoff_alt: float | None = None) -> None:
        """Set up the autopilot's own controller for the new mode (or, with
        ``takeoff_alt``, a take-off to that height in the current one)."""
        p = self.x[0:3].copy()
        self.p_sp = p.copy()
        self.target = p.copy()
        self.hold_yaw = _yaw_of(self.x[6:15].reshape(3, 3))
        self.internal.reset()
        kind = "hold"
        if self.px4:
            main, sub = mio.px4_mode_of(self.custom_mode)
            if main == mio.PX4_MAIN_AUTO and sub == mio.PX4_AUTO_LAND:
                kind = "land"
            elif main == mio.PX4_MAIN_AUTO and sub == mio.PX4_AUTO_RTL:
                kind = "rtl"
            elif main == mio.PX4_MAIN_AUTO and sub == mio.PX4_AUTO_TAKEOFF:
                kind = "takeoff"
        else:
            if self.custom_mode == mio.APM_LAND:
                kind = "land"
            elif self.custom_mode == mio.APM_RTL:
                kind = "rtl"
        if takeoff_alt is not None:
            kind = "takeoff"
        if kind == "takeoff":
            alt = self.params.get("MIS_TAKEOFF_ALT", 1.0) if takeoff_alt is None else takeoff_alt
            self.target = np.array([p[0], p[1], alt])
        self.internal_kind = kind

    # ---- message handlers -------------------------------------------------------------

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", self.cfg.sysid)
        tc = getattr(msg, "target_component", 0)
        return ts in (self.cfg.sysid, 0) and tc in (self.cfg.compid, 0)

    def _on_heartbeat(self, msg, link, now) -> None:
        self.peers[(msg.get_srcSystem(), msg.get_srcComponent())] = now

    def _on_timesync(self, msg, link, now) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns), as PX4 does
            link.send(mavlink.MAVLink_timesync_message(int(self.t_sim * 1e9), msg.ts1))

    def _on_set_attitude_target(self, msg, link, now) -> None:
        if not self._for_us(msg):
            return
        vals = [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust, *msg.q]
        if not all(math.isfinite(v) for v in vals):
            self._event("setpoint_rejected", reason="non-finite")
            return
        if self.sp is None:
            self._event("first_setpoint")
        self.sp = (
            now,
            int(msg.type_mask),
            tuple(msg.q),
            (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
            float(msg.thrust),
        )
        self.sp_count += 1
        self.sp_times.append(now)
        if len(self.sp_times) > 64:
            del self.sp_times[:32]
        if self.guided_timed_out:
            self.guided_timed_out = False
            self._event("guided_resumed")

    def _ack(self, link, msg, command: int, result: int) -> None:
        link.send(
            mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_command(self, msg, link, now) -> None:
        if not self._for_us(msg):
            return
        try:
            self._dispatch_command(msg, link, now)
        except (ValueError, OverflowError):  # NaN / inf / absurd parameters
            self._ack(link, msg, int(msg.command), mavlink.MAV_RESULT_DENIED)

    def _dispatch_command(self, msg, link, now) -> None:
        """One COMMAND_LONG / COMMAND_INT.  A NaN in a float parameter that MAVLink lets
        a sender leave out means "default / unused" (what MAVSDK sends, what PX4 and
        ArduPilot accept); a NaN where a value is required, or an infinity, is DENIED."""
        cmd = int(msg.command)
        A = mavlink
        res = A.MAV_RESULT_UNSUPPORTED
        if cmd == A.MAV_CMD_COMPONENT_ARM_DISARM:
            force = round(_param(msg.param2, 0.0)) == FORCE_DISARM_MAGIC  # param2: optional
            res = self._arm_disarm(_required(msg.param1) > 0.5, force)
        elif cmd == A.MAV_CMD_DO_SET_MODE:
            res = self._request_mode(
                int(_required(msg.param1)),
                _required(msg.param2),
                _param(msg.param3, 0.0),  # custom sub mode, optional
                now,
                "command",
            )
        elif cmd == A.MAV_CMD_NAV_LAND:
            res = self._request_land()
        elif cmd == A.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if self.armed and not self.landed:
                self._set_mode(
                    mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_RTL)
                    if self.px4
                    else mio.APM_RTL,
                    "command",
                )
                res = A.MAV_RESULT_ACCEPTED
            else:
                res = A.MAV_RESULT_DENIED
        elif cmd == A.MAV_CMD_NAV_TAKEOFF:
            if self.armed and self.px4:
                self._set_mode(
                    mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_TAKEOFF), "command"
                )
                res = A.MAV_RESULT_ACCEPTED
            elif self.armed and self.custom_mode == mio.APM_GUIDED and self.landed:
                # ArduCopter: take off in GUIDED to param7 m (and stay in GUIDED); the
                # autopilot's controller flies it until the next guided setpoint
                # param7: altitude, required (the spec gives NaN no meaning here)
                alt = float(msg.param7)
                if not math.isfinite(alt) or alt <= 0.0 or alt > 100.0:
                    raise ValueError(f"takeoff altitude {alt}: allowed (0, 100] m")
                self._enter_internal_mode(takeoff_alt=alt)
                self.guided_takeoff_t = now
                self._event("guided_takeoff", alt=alt)
                res = A.MAV_RESULT_ACCEPTED
            else:
                res = A.MAV_RESULT_DENIED
        elif cmd == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _IDS_TO_NAME.get(int(_required(msg.param1)))
            if name is None or name == "AUTOPILOT_VERSION":
                res = A.MAV_RESULT_DENIED
            else:
                us = _required(msg.param2)  # -1 off, 0 default; NaN has no meaning here
                if us < 0:
                    self.periods[name] = None
                elif us == 0:
                    r = self._default_rates.get(name, 0.0)
                    self.periods[name] = 1.0 / r if r > 0 else None
                else:
                    self.periods[name] = max(us * 1e-6, self.dt)
                self.next_due[name] = self.t_sim
                res = A.MAV_RESULT_ACCEPTED
        elif cmd == A.MAV_CMD_REQUEST_MESSAGE:
            m = self._message_by_id(int(_required(msg.param1)))
            if m is None:
                res = A.MAV_RESULT_DENIED
            else:
                self._ack(link, msg, cmd, A.MAV_RESULT_ACCEPTED)
                link.send(m)
                return
        elif cmd == A.MAV_CMD_GET_HOME_POSITION:
            # superseded by REQUEST_MESSAGE, still sent by ground stations (MAVProxy)
            # and answered by PX4 and ArduPilot alike
            self._ack(link, msg, cmd, A.MAV_RESULT_ACCEPTED)
            link.send(self._build("HOME_POSITION"))
            return
        elif cmd == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, msg, cmd, A.MAV_RESULT_ACCEPTED)
            link.send(self._autopilot_version())
            return
        self._ack(link, msg, cmd, res)

    def _on_set_mode(self, msg, link, now) -> None:
        if msg.target_system not in (self.cfg.sysid, 0):
            return
        if self.px4:
            main, sub = mio.px4_mode_of(msg.custom_mode)
            self._request_mode(int(msg.base_mode), main, sub, now, "set_mode")
        else:
            self._request_mode(int(msg.base_mode), msg.custom_mode, 0, now, "set_mode")

    def _request_mode(self, base_mode: int, p2: float, p3: float, now: float, how: str) -> int:
        A = mavlink
        if not (base_mode & A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return A.MAV_RESULT_DENIED
        if self.px4:
            main, sub = int(round(p2)), int(round(p3))
            if (main, sub if main == mio.PX4_MAIN_AUTO else 0) not in mio.PX4_MODE_NAMES:
                return A.MAV_RESULT_DENIED
            if main == mio.PX4_MAIN_OFFBOARD and not self.stream_active(now):
                self._event("offboard_denied", reason="no setpoint stream")
                return A.MAV_RESULT_TEMPORARILY_REJECTED
            if main != mio.PX4_MAIN_AUTO:
                sub = 0
            self.failsafe = False
            self._set_mode(mio.px4_custom_mode(main, sub), how)
            return A.MAV_RESULT_ACCEPTED
        mode = int(round(p2))
        if mode not in mio.APM_MODE_NAMES:
            return A.MAV_RESULT_DENIED
        self.failsafe = False
        self._set_mode(mode, how)
        return A.MAV_RESULT_ACCEPTED

    def _request_land(self) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(
            mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_LAND) if self.px4 else mio.APM_LAND,
            "command",
        )
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm_disarm(self, arm: bool, force: bool) -> int:
        A = mavlink
        now = self.clock.now()
        if arm:
            if self.armed:
                return A.MAV_RESULT_ACCEPTED
            if not self.landed:
                return A.MAV_RESULT_DENIED
            if self.px4 and self.in_offboard() and not self.stream_active(now):
                return A.MAV_RESULT_TEMPORARILY_REJECTED
            self.armed = True
            self.t_armed = now
            self.ever_airborne = False
            self.internal.reset()
            self.failsafe = False
            if self.cfg.gust_after_arm_s is not None:
                self.gust_t0 = self.t_sim + float(self.cfg.gust_after_arm_s)
            self._event("armed")
            return A.MAV_RESULT_ACCEPTED
        if not self.armed:
            return A.MAV_RESULT_ACCEPTED
        if not self.landed and not force:
            return A.MAV_RESULT_DENIED
        self._disarm("command" if not force else "forced")
        return A.MAV_RESULT_ACCEPTED

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe = False
        self._event("disarmed", reason=reason)

    def _param_value(self, name: str):
        i = self.param_names.index(name)
        t = self.param_types[name]
        carried = mio.encode_param(self.params[name], t, self.px4)
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"), carried, t, len(self.param_names), i
        )

    def _on_param_request_list(self, msg, link, now) -> None:
        if not self._for_us(msg):
            return
        for name in self.param_names:
            link.send(self._param_value(name))

    def _on_param_request_read(self, msg, link, now) -> None:
        if not self._for_us(msg):
            return
        name = None
        if msg.param_index >= 0:
            if msg.param_index < len(self.param_names):
                name = self.param_names[msg.param_index]
        else:
            name = mio.param_id_str(msg.param_id)
        if name in self.params:
            link.send(self._param_value(name))

    def _on_param_set(self, msg, link, now) -> None:
        if not self._for_us(msg):
            return
        name = mio.param_id_str(msg.param_id)
        if name not in self.params:
            return
        value = mio.decode_param(msg.param_value, self.param_types[name], self.px4)
        if not math.isfinite(value):
            return
        old = self.params[name]
        self.params[name] = value
        self._event("param_set", name=name, old=old, new=value)
        self._send_all(self._param_value(name))

    def _on_mission_request_list(self, msg, link, now) -> None:
        if not self._for_us(msg):
            return
        link.send(
            mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        )

    def _on_file_transfer(self, msg, link, now) -> None:
        """MAVFTP: no file system here, so every request gets a NAK (UnknownCommand).

        Ground stations try MAVFTP first for the parameter file
        (``@PARAM/param.pck``); an explicit NAK makes them fall back to the
        parameter protocol at once instead of after their FTP timeout.
        """
        if not self._for_us(msg):
            return
        req = bytes(msg.payload)
        if len(req) < 12:
            return
        payload = bytearray(251)
        seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF  # a reply is request + 1
        payload[0:2] = seq.to_bytes(2, "little")
        payload[2] = req[2]  # session
        payload[3] = _FTP_NAK
        payload[4] = 1  # data size: one error byte
        payload[5] = req[3]  # the opcode refused
        payload[12] = _FTP_ERR_UNKNOWN_COMMAND
        link.send(
            mavlink.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)
            )
        )

    # ---- telemetry --------------------------------------------------------------------

    def _send_all(self, msg) -> None:
        """One message to every link (every link sees the same vehicle).

        Packed once per link: each link carries its own MAVLink sequence
        numbers (and signing timestamps), which its replies (acks, parameters)
        advance too; one frame packed for all would leave gaps in every other
        link's sequence, and a ground station counts gaps as lost packets.
        """
        if msg is None:
            return
        for link in self.links:
            link.send(msg)  # a field out of range counts as tx_errors, never raises

    def _autopilot_version(self):
        A = mavlink
        caps = (
            A.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | A.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | A.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | A.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | (
                A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                if self.px4
                else A.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            )
        )
        if self.cfg.signing_key:
            caps |= A.MAV_PROTOCOL_CAPABILITY_MAVLINK2  # signing rides on MAVLink 2
        version = (1 << 24) | (14 << 16) | (0 << 8) | 255 if self.px4 else (4 << 24) | (5 << 16)
        return A.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5E23
        )

    def _message_by_id(self, msg_id: int):
        name = _IDS_TO_NAME.get(msg_id)
        if name == "AUTOPILOT_VERSION":
            return self._autopilot_version()
        if name is None:
            return None
        return self._build(name)

    def _heartbeat(self):
        A = mavlink
        base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= A.MAV_MODE_FLAG_SAFETY_ARMED
        if self.in_offboard():
            base |= A.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.failsafe:
            status = A.MAV_STATE_CRITICAL
        elif self.armed:
            status = A.MAV_STATE_ACTIVE
        else:
            status = A.MAV_STATE_STANDBY
        ap = A.MAV_AUTOPILOT_PX4 if self.px4 else A.MAV_AUTOPILOT_ARDUPILOTMEGA
        return A.MAVLink_heartbeat_message(
            A.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode, status, 3
        )

    def _gyro_frd(self) -> np.ndarray:
        w = self.x[15:18] + self.gyro_sigma * self.rng.standard_normal(3)
        return mio.frd_from_body(w)

    def _global(self, p):
        lat0, lon0, alt0 = self.cfg.home
        Re = 6378137.0
        lat = lat0 + math.degrees(p[1] / Re)
        lon = lon0 + math.degrees(p[0] / (Re * math.cos(math.radians(lat0))))
        return int(lat * 1e7), int(lon * 1e7), int((alt0 + p[2]) * 1000)

    def _build(self, name: str):
        A = mavlink
        tb_ms = int(self.t_sim * 1000) & 0xFFFFFFFF
        t_us = int(self.t_sim * 1e6)
        if name == "HEARTBEAT":
            return self._heartbeat()
        if name == "SYS_STATUS":
            sensors = (
                A.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | A.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | A.MAV_SYS_STATUS_SENSOR_GPS
                | A.MAV_SYS_STATUS_SENSOR_VISION_POSITION
                | A.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | A.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                | A.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                | A.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            )
            health = sensors
            if not self.px4:
                # ArduPilot reports the fence healthy whenever it is not breached, present
                # or not; its ground station (MAVProxy) reads a missing bit as a breach.
                health |= A.MAV_SYS_STATUS_GEOFENCE
            return A.MAVLink_sys_status_message(
                sensors,
                sensors,
                health,
                250,
                16200,
                800 if self.armed else 50,
                90,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if name == "EXTENDED_SYS_STATE":
            ls = A.MAV_LANDED_STATE_ON_GROUND if self.landed else A.MAV_LANDED_STATE_IN_AIR
            return A.MAVLink_extended_sys_state_message(A.MAV_VTOL_STATE_MC, ls)
        if name in ("ATTITUDE", "ATTITUDE_QUATERNION", "VFR_HUD"):
            R_ned = mio.rot_ned_frd_from_world(self.est_R)
            wf = self._gyro_frd()
            if name == "ATTITUDE_QUATERNION":
                q = mio.quat_from_rot(R_ned)
                return A.MAVLink_attitude_quaternion_message(tb_ms, *q, *wf, [0.0, 0.0, 0.0, 0.0])
            roll = math.atan2(R_ned[2, 1], R_ned[2, 2])
            pitch = -math.asin(max(-1.0, min(1.0, R_ned[2, 0])))
            yaw = math.atan2(R_ned[1, 0], R_ned[0, 0])
            if name == "ATTITUDE":
                return A.MAVLink_attitude_message(tb_ms, roll, pitch, yaw, *wf)
            v = self.est_v
            hdg = int(math.degrees(yaw)) % 360
            thr = int(100 * self.u_applied[0] / self.F_max)
            return A.MAVLink_vfr_hud_message(
                float(np.hypot(v[0], v[1])),
                float(np.hypot(v[0], v[1])),
                hdg,
                thr,
                float(self.cfg.home[2] + self.est_p[2]),
                float(v[2]),
            )
        if name == "LOCAL_POSITION_NED":
            pn = mio.ned_from_world(self.est_p)
            vn = mio.ned_from_world(self.est_v)
            return A.MAVLink_local_position_ned_message(tb_ms, *pn, *vn)
        if name == "ODOMETRY":
            pn = mio.ned_from_world(self.est_p)
            R_ned = mio.rot_ned_frd_from_world(self.est_R)
            q = mio.quat_from_rot(R_ned)
            v_frd = R_ned.T @ mio.ned_from_world(self.est_v)
            wf = self._gyro_frd()
            pc = [math.nan] + [0.0] * 20
            pc[0] = self.pos_sigma**2 if self.pos_sigma > 0 else 1e-8
            vc = [math.nan] + [0.0] * 20
            vc[0] = self.vel_sigma**2 if self.vel_sigma > 0 else 1e-8
            return A.MAVLink_odometry_message(
                t_us,
                A.MAV_FRAME_LOCAL_NED,
                A.MAV_FRAME_BODY_FRD,
                *pn,
                list(q),
                *v_frd,
                *wf,
                pc,
                vc,
                0,
                A.MAV_ESTIMATOR_TYPE_MOCAP,
                100,
            )
        if name == "ATT_POS_MOCAP":
            pn = mio.ned_from_world(self.est_p)
            q = mio.quat_from_rot(mio.rot_ned_frd_from_world(self.est_R))
            return A.MAVLink_att_pos_mocap_message(t_us, list(q), *pn, [math.nan] + [0.0] * 20)
        if name == "HIGHRES_IMU":
            R = self.x[6:15].reshape(3, 3)
            u = self.u_applied
            m = self.plant.mass
            v_b = R.T @ self.x[3:6]
            acc_b = np.array([0.0, 0.0, u[0] / m]) - (self.plant.D @ v_b) / m
            if self.landed:
                acc_b = R.T @ np.array([0.0, 0.0, self.plant.g])
            acc_frd = mio.frd_from_body(acc_b)
            wf = self._gyro_frd()
            return A.MAVLink_highres_imu_message(
                t_us,
                *acc_frd,
                *wf,
                0.2,
                0.0,
                0.4,
                1013.25 - 0.12 * self.x[2],
                0.0,
                float(self.x[2]),
                25.0,
                0x1FFF,
                0,
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._global(self.est_p)
            vn = mio.ned_from_world(self.est_v)
            yaw = _yaw_of(self.est_R)
            hdg = int(((90.0 - math.degrees(yaw)) % 360.0) * 100)
            return A.MAVLink_global_position_int_message(
                tb_ms,
                lat,
                lon,
                alt,
                int(self.est_p[2] * 1000),
                int(vn[0] * 100),
                int(vn[1] * 100),
                int(vn[2] * 100),
                hdg,
            )
        if name == "GPS_RAW_INT":
            lat, lon, alt = self._global(self.est_p)
            return A.MAVLink_gps_raw_int_message(
                t_us, A.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, 0, 65535, 14
            )
        if name == "HOME_POSITION":
            lat, lon, alt = self._global(self.home_xyz)
            pn = mio.ned_from_world(self.home_xyz)
            return A.MAVLink_home_position_message(
                lat, lon, alt, *pn, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us
            )
        if name == "GPS_GLOBAL_ORIGIN":
            lat0, lon0, alt0 = self.cfg.home
            return A.MAVLink_gps_global_origin_message(
                int(lat0 * 1e7), int(lon0 * 1e7), int(alt0 * 1000), t_us
            )
        return None

    def _telemetry(self, pose_fresh: bool) -> None:
        t = self.t_sim
        for name, period in self.periods.items():
            if period is None:
                continue
            if name in POSE_MESSAGES and not pose_fresh:
                continue  # pose-derived messages go out with a new pose sample only
            due = self.next_due[name]
            if t + 1e-9 >= due:
                self._send_all(self._build(name))
                due += period
                if due <= t:
                    due = t + period
                self.next_due[name] = due

    # ---- measurement ------------------------------------------------------------------

    def _sample_pose(self) -> None:
        """The estimator's output at the pose rate (scenario measurement model)."""
        from se23gen.sim.sensors import rodrigues

        x = self.x
        p_meas = x[0:3] + self.pos_sigma * self.rng.standard_normal(3)
        R = x[6:15].reshape(3, 3)
        if self.att_sigma > 0:
            R = R @ rodrigues(self.att_sigma * self.rng.standard_normal(3))
        if self.scenario.vel_estimator == "fd_lowpass":
            if self._fd_prev is None:
                self.est_v = x[3:6].copy()
            else:
                fd = (p_meas - self._fd_prev) / self._fd_period
                self.est_v = self.est_v + self._fd_alpha * (fd - self.est_v)
            self._fd_prev = p_meas
        else:
            self.est_v = x[3:6] + self.vel_sigma * self.rng.standard_normal(3)
        self.est_p = p_meas
        self.est_R = R

    # ---- control ----------------------------------------------------------------------

    def _offboard_command(self) -> np.ndarray | None:
        """(f N, w FLU) from the latest setpoint, or None when there is none to follow."""
        if self.sp is None:
            return None
        _, mask, q, rates_frd, thrust = self.sp
        R = self.x[6:15].reshape(3, 3)
        w = np.zeros(3)
        rates_ignored = (mask & 0b111) == 0b111
        if not rates_ignored:
            w = mio.body_from_frd(np.array(rates_frd, dtype=float))
            for i in range(3):
                if mask & (1 << i):
                    w[i] = 0.0
        if not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE):
            R_des = mio.world_rot_from_quat_ned_frd(q)
            if np.isfinite(R_des).all():
                e_R = _vee(0.5 * (R_des.T @ R - R.T @ R_des))
                w = w - 8.0 * e_R
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            f = self.nominal.mass * self.nominal.g
        elif self.px4 or (int(self.params["GUID_OPTIONS"]) & 8):
            f = min(max(thrust, 0.0), 1.0) * self.F_max
        else:
            climb = (min(max(thrust, 0.0), 1.0) - 0.5) * 2.0 * self.params["PILOT_SPEED_UP"] / 100
            f = self._vertical_rate_thrust(climb)
        return np.array([f, *w])

    def _vertical_rate_thrust(self, vz_cmd: float) -> float:
        """ArduCopter-like climb-rate loop (PI on the vertical speed) -> thrust (N)."""
        m, g = self.nominal.mass, self.nominal.g
        R33 = max(0.3, self.x[14])
        e = vz_cmd - self.x[5]
        if not self.landed:
            self._vz_int = min(max(self._vz_int + 2.0 * e * self.dt, -5.0), 5.0)
        return m * (g + 3.0 * e + self._vz_int) / R33

    def _internal_command(self) -> np.ndarray:
        """The autopilot's own position controller for the current mode."""
        dt = self.dt
        kind = self.internal_kind
        x = self.x
        if kind == "land":
            speed = self.params.get("MPC_LAND_SPEED", self.params.get("LAND_SPEED", 50) / 100)
            self.target = np.array([self.p_sp[0], self.p_sp[1], -0.5])
            vmax = speed
        elif kind == "rtl":
            alt = max(x[2], self.params.get("RTL_RETURN_ALT", 1.5))
            tgt = np.array([self.home_xyz[0], self.home_xyz[1], alt])
            if np.linalg.norm(self.p_sp[0:2] - tgt[0:2]) < 0.05:
                self.internal_kind = "land"
            self.target = tgt
            vmax = 1.0
        elif kind == "takeoff":
            vmax = self.params.get("MPC_TKO_SPEED", 1.0)
            if abs(self.p_sp[2] - self.target[2]) < 0.02:
                self.internal_kind = "hold"
        else:
            vmax = 1.0
        d = self.target - self.p_sp
        nd = float(np.linalg.norm(d))
        step = vmax * dt
        v_sp = np.zeros(3)
        if nd > step:
            v_sp = d / nd * vmax
            self.p_sp = self.p_sp + v_sp * dt
        else:
            self.p_sp = self.target.copy()
        stage = np.zeros(19)
        stage[0:3] = self.p_sp
        stage[3:6] = v_sp
        stage[6:15] = _rz(self.hold_yaw).reshape(9)
        stage[15] = self.nominal.mass * self.nominal.g
        self.internal.freeze_integral = self.landed
        u, _ = self.internal.step(self.t_sim, x, stage.reshape(1, 19))
        return u

    def _command(self, now: float) -> np.ndarray:
        if not self.armed:
            return np.zeros(4)
        if self.in_offboard():
            age = now - self.sp[0] if self.sp is not None else math.inf
            if self.px4:
                if age > self.params["COM_OF_LOSS_T"]:
                    self._offboard_loss(now, age)
                    return self._command(now) if self.armed else np.zeros(4)
                u = self._offboard_command()
                return u if u is not None else np.zeros(4)
            if self.guided_takeoff_t is not None:
                if self.sp is None or self.sp[0] < self.guided_takeoff_t:
                    return self._internal_command()  # the take-off, until a new setpoint
                self.guided_takeoff_t = None
            if age > self.params["GUID_TIMEOUT"]:
                if not self.guided_timed_out:
                    self.guided_timed_out = True
                    self._event("guided_timeout", t_last_setpoint=self.sp and self.sp[0])
                R = self.x[6:15].reshape(3, 3)
                R_lvl = _rz(_yaw_of(R))
                e_R = _vee(0.5 * (R_lvl.T @ R - R.T @ R_lvl))
                return np.array([self._vertical_rate_thrust(0.0), *(-8.0 * e_R)])
            u = self._offboard_command()
            return u if u is not None else np.zeros(4)
        return self._internal_command()

    def _offboard_loss(self, now: float, age: float) -> None:
        t_last = self.sp[0] if self.sp is not None else None
        if not self.armed:
            self._set_mode(mio.px4_custom_mode(mio.PX4_MAIN_POSCTL), "offboard_lost_disarmed")
            return
        action = int(self.params["COM_OBL_RC_ACT"])
        target = mio.PX4_OFFBOARD_LOSS_ACTIONS.get(action, (mio.PX4_MAIN_POSCTL, 0))
        self.failsafe = True
        self._event(
            "offboard_loss_failsafe",
            t_last_setpoint=t_last,
            age=age,
            action=action,
            timeout=self.params["COM_OF_LOSS_T"],
        )
        if target is None:
            self._set_mode(mio.px4_custom_mode(mio.PX4_MAIN_POSCTL), "failsafe")
            self._disarm("failsafe_terminate" if action == 6 else "failsafe_disarm")
            return
        self._set_mode(mio.px4_custom_mode(*target), "failsafe")

    # ---- the step ---------------------------------------------------------------------

    def step(self) -> None:
        """One plant period: receive, decide, actuate, integrate, contact, telemetry, log."""
        now = self.clock.now()
        if self.t_start is None:
            self.t_start = now
        for link in self.links:
            for rx in link.poll():
                h = self._handlers.get(rx.msg.get_type())
                if h is None:
                    continue
                try:
                    h(rx.msg, link, rx.t_rx)
                except Exception as exc:  # noqa: BLE001 - a bad message must not stop the vehicle
                    self._event("handler_error", msg=rx.msg.get_type(), error=repr(exc)[:200])

        pose_fresh = False
        if self.t_sim + 1e-9 >= self.t_pose_next:
            self._sample_pose()
            self.t_pose_next += self.pose_period
            pose_fresh = True

        u_cmd = self._command(now)
        if not np.isfinite(u_cmd).all():
            u_cmd = np.array([self.nominal.mass * self.nominal.g, 0.0, 0.0, 0.0])
        # actuation delay
        if self.n_delay:
            u = self.fifo[self.fifo_head].copy()
            self.fifo[self.fifo_head] = u_cmd
            self.fifo_head = (self.fifo_head + 1) % self.n_delay
        else:
            u = u_cmd
        pl = self.plant
        if self.armed:
            u[0] = min(max(u[0], pl.thrust_min), pl.thrust_max)
        else:
            u[:] = 0.0
        rm = pl.rate_max
        for i in range(3):
            u[1 + i] = min(max(u[1 + i], -rm[i]), rm[i])
        self.u_applied = u
        fe = self.f_ext
        fe[:] = 0.0
        if self.gust_t0 is not None and self.gust_t0 <= self.t_sim < (
            self.gust_t0 + self.scenario.gust_duration_s
        ):
            fe[:] = self.scenario.gust_force_n
        x = self.x
        if x[2] <= 1e-9 and u[0] * x[14] <= pl.mass * pl.g:
            # resting on the ground: the contact force balances the rest
            x[2] = 0.0
            x[3:6] = 0.0
            x[15:18] = 0.0
        else:
            self.stepper.u[:] = u
            self.stepper.advance()
        self._contact()
        if not math.isfinite(float(np.sum(x))):
            self._event("plant_nonfinite")
            x[:] = 0.0
            x[0:3] = self.home_xyz
            x[6:15] = np.eye(3).reshape(9)
        self._landed_logic(now)
        self._telemetry(pose_fresh)
        sp_age = (now - self.sp[0]) if self.sp is not None else -1.0
        if self.cfg.record:
            self.truth.append((now, *x[0:6], self.armed, self.custom_mode, self.landed))
        self.log.row(
            [
                now,
                self.t_sim,
                int(self.armed),
                self.custom_mode,
                int(self.landed),
                int(self.failsafe),
                *x,
                *u,
                *fe,
                sp_age,
            ]
        )
        self.k += 1
        self.t_sim = self.k * self.dt

    def _contact(self) -> None:
        """Ground contact at z = 0 and the landed state (2 cm hysteresis on lift-off)."""
        x = self.x
        if x[2] > 0.0:
            if self.landed and x[2] > LIFTOFF_HEIGHT:
                self.landed = False
                self.ever_airborne = True
                self._event("takeoff")
            return
        impact = float(x[5])
        x[2] = 0.0
        if not self.landed:
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, x[14]))))
            self.landed = True
            self.t_landed = self.clock.now()
            hard = bool(impact < -2.0 or tilt > 45)
            self._event("touchdown", vz=impact, tilt_deg=tilt, hard=hard)
        yaw = _yaw_of(x[6:15].reshape(3, 3))
        x[3:6] = 0.0
        x[6:15] = _rz(yaw).reshape(9)
        x[15:18] = 0.0

    def _landed_logic(self, now: float) -> None:
        if not self.armed:
            return
        if self.landed:
            land_mode = self.internal_kind == "land" and not self.in_offboard()
            if not self.px4 and land_mode and self.ever_airborne:
                self._disarm("landed")
                return
            delay = self.params.get("COM_DISARM_LAND", self.params.get("DISARM_DELAY", 10))
            if self.ever_airborne and self.t_landed is not None and now - self.t_landed > delay:
                self._disarm("auto_disarm_landed")
                return
            pre = self.params.get("COM_DISARM_PRFLT", self.params.get("DISARM_DELAY", 10))
            if not self.ever_airborne and self.t_armed is not None and now - self.t_armed > pre:
                self._disarm("auto_disarm_preflight")

    # ---- running ----------------------------------------------------------------------

    def run(self, duration: float | None = None) -> None:
        """Step in real time until stopped (``stop()``, SIGTERM / SIGINT) or ``duration`` s."""
        clock = self.clock
        t0 = clock.now()
        k = 0
        behind_events = 0
        while not self.stopped:
            deadline = t0 + k * self.dt
            now = clock.now()
            if now < deadline:
                clock.sleep_until(deadline)
            elif now - deadline > 0.1:
                # stalled for > 100 ms: re-anchor instead of fast-forwarding physics
                behind_events += 1
                self._event("realtime_slip", behind_s=now - deadline)
                t0 = now - k * self.dt
            self.step()
            k += 1
            if duration is not None and k * self.dt >= duration:
                break
            if k % 250 == 0:
                self.log.flush()
                for link in self.links:
                    link.refresh_signing_time()
            if k % 500 == 0:
                import gc

                gc.collect(0)

    def stop(self) -> None:
        self.stopped = True

    def close(self) -> None:
        self._event("shutdown")
        self.log.close()
        for link in self.links:
            link.close()


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

# MAVFTP (mavlink.io/en/services/ftp.html): payload = seq u16, session u8, opcode u8,
# size u8, req_opcode u8, burst_complete u8, padding u8, offset u32, data[239]
_FTP_NAK = 129
_FTP_ERR_UNKNOWN_COMMAND = 7


def _param(value, default: float) -> float:
    """A command's optional float parameter: NaN means "default / unused" (MAVLink);
    an infinity is refused (ValueError, so the command is DENIED)."""
    x = float(value)
    if math.isnan(x):
        return float(default)
    if math.isinf(x):
        raise ValueError(f"parameter {x}: not finite")
    return x


def _required(value) -> float:
    """A command's required float parameter: finite (else ValueError: DENIED)."""
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"parameter {x}: required")
    return x


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw_of(R) -> float:
    R = np.asarray(R).reshape(3, 3)
    return math.atan2(R[1, 0], R[0, 0])


def _vee(W) -> np.ndarray:
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


class Lockstep:
    """Drive actors on one :class:`~firmware_bridge.mavlink_io.ManualClock`, deterministically.

    Each actor has a ``period`` (s) and a ``tick()``; :meth:`run` advances the
    clock to the earliest due actor and ticks it (ties in the order given, so a
    SITL listed first steps before the companion in the same instant).
    ``until(fn)`` stops early when ``fn()`` is true after a tick.
    """

    def __init__(self, clock: mio.ManualClock, actors: list) -> None:
        self.clock = clock
        self.actors = list(actors)
        t = clock.now()
        self.due = [t for _ in self.actors]

    def run(self, seconds: float, until=None) -> float:
        t_end = self.clock.now() + seconds
        while True:
            i = min(range(len(self.actors)), key=lambda j: (self.due[j], j))
            t = self.due[i]
            if t > t_end:
                break
            if t > self.clock.now():
                self.clock.t = t
            self.actors[i].tick()
            self.due[i] = t + self.actors[i].period
            if until is not None and until():
                break
        return self.clock.now()


class SitlActor:
    """A SITL as a lockstep actor (period = its dt)."""

    def __init__(self, sitl: Sitl) -> None:
        self.sitl = sitl
        self.period = sitl.dt

    def tick(self) -> None:
        self.sitl.step()


def main_sitl(cfg: SitlConfig, duration: float | None = None, realtime: bool = True) -> int:
    """``se23gen sitl``: run until SIGTERM / SIGINT (or ``duration`` s, > 0)."""
    if duration is not None and not (
        isinstance(duration, int | float) and math.isfinite(duration) and 0 < duration <= 1e7
    ):
        raise ValueError(f"--duration = {duration!r} is invalid: allowed (0, 1e7] s or none")
    sitl = Sitl(cfg)
    if realtime:
        from firmware_bridge.safety import realtime_priority

        print(f"se23gen sitl: scheduling: {realtime_priority()}", file=sys.stderr, flush=True)
    print(
        f"se23gen sitl: {cfg.autopilot} vehicle, scenario {sitl.scenario.name}, home "
        f"{tuple(round(float(v), 3) for v in sitl.home_xyz)}, links: {', '.join(cfg.urls)}",
        flush=True,
    )

    def _stop(signum, frame):
        sitl.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    import gc

    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        sitl.run(duration)
    finally:
        gc.enable()
        sitl.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"se23gen sitl: stopped after {sitl.t_sim:.1f} s of simulated flight", file=sys.stderr)
    return 0
