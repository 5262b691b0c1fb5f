"""The autopilot of the SITL: modes, arming, setpoints and its own controllers, the step.

:class:`Sitl` wraps one :class:`se23gen.sim.vehicle.Vehicle` (the physics and
sensors of a :mod:`se23gen.sim.scenarios` scenario, with a ground) in the
autopilot a companion talks to over MAVLink: the profile of PX4 or ArduCopter
(:mod:`~firmware_bridge.sitl.profiles`), what it does with each message
(:mod:`~firmware_bridge.sitl.protocol`), its telemetry
(:mod:`~firmware_bridge.sitl.telemetry`) and its ground-truth log
(:mod:`~firmware_bridge.sitl.log`).  The vehicle starts landed and disarmed
at the ground point under the trajectory's start.

One :meth:`Sitl.step` (one plant period dt) runs, in order: receive (every
link, each message to its handler); a pose sample when due (every
1 / pose_rate_hz s, 100 Hz when the scenario has none, on the SITL's clock);
the command of the current mode; the vehicle (delay, saturation, motors off
while disarmed, plant, ground); the landed state (ON_GROUND while resting on
z = 0, 2 cm lift-off hysteresis; auto disarm after landing or after arming
without take-off); the telemetry due; the log.

Commands: in the offboard mode, armed, the latest setpoint drives the vehicle
(type_mask 128: body rates in FRD and normalised thrust, ``u * thrust_max``
newtons, a linearised thrust curve; attitude targets are also understood), as
the profile reads it.  The hover thrust the autopilot reports
(MPC_THR_HOVER / MOT_THST_HOVER) is the *nominal* vehicle's (the scenario's
controller params), so the scenario's unknown extra mass stays unknown to the
companion, as in the simulation.  The other modes are flown by the
autopilot's own position controller (the project's PIV controller on the true
state): hold, land at the profile's landing speed, return to home then land,
take off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.sitl import profiles, telemetry
from firmware_bridge.sitl.control import ClimbRate, OwnFlight, setpoint_command
from firmware_bridge.sitl.log import TruthLog
from firmware_bridge.sitl.protocol import HANDLERS
from firmware_bridge.sitl.realtime import run_realtime
from se23gen.lie import so3_from_yaw
from se23gen.sim.vehicle import Gust, Vehicle

__all__ = ["DEFAULT_HOME", "DEFAULT_URLS", "Sitl", "SitlConfig"]

#: Like PX4 SITL: the companion's (offboard) link and the ground station's.
DEFAULT_URLS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")
#: PX4 SITL's default home (Zurich), deg / m AMSL.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
#: Height (m) above which a landed vehicle counts as airborne (lift-off hysteresis).
LIFTOFF_HEIGHT = 0.02
#: Pose rate (Hz) of a scenario without one (its perfect state, sampled like motion capture).
DEFAULT_POSE_RATE_HZ = 100.0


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


def _open_links(cfg: SitlConfig, clock) -> list:
    """The links of ``cfg.urls`` (signed with ``cfg.signing_key`` when given); ValueError."""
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
            links.append(mio.open_link(url, cfg.sysid, cfg.compid, clock=clock, signing=signing))
    except (mio.LinkError, mio.SigningError) as exc:
        for link in links:
            link.transport.close()
        raise ValueError(str(exc)) from None
    return links


class Sitl:
    """The simulated vehicle behind its autopilot (module docstring).  ``step()`` = one period."""

    def __init__(self, config: SitlConfig | None = None, *, links=None, clock=None) -> None:
        from se23gen import reference
        from se23gen.sim import scenarios

        self.cfg = cfg = config or SitlConfig()
        self.profile = profiles.profile(cfg.autopilot)
        self.clock = clock or mio.MonotonicClock(spin_s=0.0)
        sc = scenarios.make(cfg.scenario) if isinstance(cfg.scenario, str) else cfg.scenario
        self.scenario = sc
        self.dt = sc.dt
        self.plant = sc.plant
        self.nominal = sc.controller_params
        self.pose_period = 1.0 / (sc.pose_rate_hz or DEFAULT_POSE_RATE_HZ)
        self.vehicle = Vehicle(sc, cfg.seed, pose_period_s=self.pose_period, ground=True)
        self.x = self.vehicle.x
        self.F_max = float(self.plant.thrust_max)
        self._init_params()

        # Start landed under the trajectory's start.
        ref = reference.named(cfg.trajectory, self.nominal, 30.0)
        s0 = ref.sample(0.0)
        xy = s0.p[0:2] if cfg.start_xy is None else np.asarray(cfg.start_xy, float)
        self.home_xyz = np.array([xy[0], xy[1], 0.0])
        self.yaw0 = float(s0.psi)
        self.vehicle.place(self.home_xyz, so3_from_yaw(self.yaw0))
        self.vehicle.pose.reset(self.x)
        self.t_pose_next = 0.0

        # Autopilot state.
        self.armed = False
        self.landed = True
        self.ever_airborne = False
        self.t_landed = None
        self.t_armed = None
        self.failsafe = False
        self.custom_mode = self.profile.initial_mode
        self.sp = None  # (t_rx, type_mask, q, rates_frd, thrust)
        self.sp_times: list[float] = []
        self.sp_count = 0
        self.guided_timed_out = False
        self.guided_takeoff_t: float | None = None  # ArduPilot: NAV_TAKEOFF in GUIDED, when
        self.events: list[dict] = []
        self.own = OwnFlight(self)  # the autopilot's own modes
        self.climb = ClimbRate(self.nominal, self.dt)  # ArduCopter's guided thrust

        self.links = list(links) if links is not None else _open_links(cfg, self.clock)
        self.telemetry = telemetry.Schedule(cfg.rates)
        self.k = 0
        self.t_sim = 0.0
        self.t_start = None
        self.log = TruthLog(cfg.log)
        self.truth: list = []  # (t_mono, p(3), v(3), armed, custom_mode, landed) with record
        self.stopped = False
        self.peers: dict = {}
        self._event("boot", autopilot=cfg.autopilot, scenario=sc.name, home=list(self.home_xyz))
        self._send_all(telemetry.autopilot_version(self))

    def _init_params(self) -> None:
        """The profile's parameter table, the hover thrust the nominal vehicle's, and
        ``cfg.params`` over it (ValueError for a name the profile does not know)."""
        hover_norm = self.nominal.mass * self.nominal.g / self.F_max
        table = self.profile.params(hover_norm)
        self.param_names = list(table)
        self.params = {k: float(v) for k, (v, _) in table.items()}
        self.param_types = {k: t for k, (_, t) in table.items()}
        for k, v in self.cfg.params.items():
            if k not in self.params:
                raise ValueError(f"parameter {k!r} unknown to the {self.cfg.autopilot} profile")
            self.params[k] = float(v)

    # ---- events and links -------------------------------------------------------------

    def _event(self, kind: str, **data) -> None:
        ev = {"event": kind, "t_mono": self.clock.now(), "t_sim": self.t_sim, **data}
        self.events.append(ev)
        self.log.event(ev)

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

    def _receive(self) -> None:
        for link in self.links:
            for rx in link.poll():
                h = HANDLERS.get(rx.msg.get_type())
                if h is None:
                    continue
                try:
                    h(self, rx.msg, link, rx.t_rx)
                except Exception as exc:  # noqa: BLE001 - a bad message must not stop the vehicle
                    self._event("handler_error", msg=rx.msg.get_type(), error=repr(exc)[:200])

    # ---- modes ------------------------------------------------------------------------

    @property
    def mode_name(self) -> str:
        return self.profile.mode_name(self.custom_mode)

    def in_offboard(self) -> bool:
        return self.profile.is_offboard(self.custom_mode)

    def stream_active(self, now: float) -> bool:
        """PX4's condition for OFFBOARD: >= 2 setpoints in the last second, last one fresh."""
        if self.sp is None:
            return False
        recent = [t for t in self.sp_times if now - t <= 1.0]
        return len(recent) >= 2 and (now - self.sp[0]) <= self.loss_timeout()

    def loss_timeout(self) -> float:
        return self.params[self.profile.loss_timeout_param]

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
        kind = "takeoff" if takeoff_alt is not None else self.profile.flight_kind(self.custom_mode)
        if kind == "takeoff" and takeoff_alt is None:
            takeoff_alt = self.profile.takeoff_alt(self.params)
        self.own.enter(kind, takeoff_alt)

    def _request_mode(self, base_mode: int, p2: float, p3: float, now: float, how: str) -> int:
        """DO_SET_MODE / SET_MODE: the profile reads the mode; returns the MAV_RESULT."""
        if not (base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return mavlink.MAV_RESULT_DENIED
        mode = self.profile.requested_mode(p2, p3)
        if mode is None:
            return mavlink.MAV_RESULT_DENIED
        if self._needs_stream(mode, now):
            self._event("offboard_denied", reason="no setpoint stream")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.failsafe = False
        self._set_mode(mode, how)
        return mavlink.MAV_RESULT_ACCEPTED

    def _needs_stream(self, custom_mode: int, now: float) -> bool:
        """The profile's offboard mode refused for want of a setpoint stream."""
        return (
            self.profile.offboard_needs_stream
            and self.profile.is_offboard(custom_mode)
            and not self.stream_active(now)
        )

    def _request_land(self) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(self.profile.land_mode, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    # ---- arming -----------------------------------------------------------------------

    def _arm_disarm(self, arm: bool, force: bool) -> int:
        A = mavlink
        now = self.clock.now()
        if arm:
            if self.armed:
                return A.MAV_RESULT_ACCEPTED
            if not self.landed:
                return A.MAV_RESULT_DENIED
            if self._needs_stream(self.custom_mode, now):
                return A.MAV_RESULT_TEMPORARILY_REJECTED
            self.armed = True
            self.t_armed = now
            self.ever_airborne = False
            self.own.piv.reset()
            self.failsafe = False
            if self.cfg.gust_after_arm_s is not None:
                t0 = self.t_sim + float(self.cfg.gust_after_arm_s)
                force_n = self.scenario.gust_force_n
                t1 = t0 + self.scenario.gust_duration_s
                self.vehicle.gust = Gust.between(force_n, t0, t1, self.dt)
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

    # ---- setpoints and control --------------------------------------------------------

    def receive_setpoint(self, now: float, mask: int, q, rates_frd, thrust: float) -> None:
        """A finite SET_ATTITUDE_TARGET for us, received at ``now``."""
        if self.sp is None:
            self._event("first_setpoint")
        self.sp = (now, mask, q, rates_frd, thrust)
        self.sp_count += 1
        self.sp_times.append(now)
        if len(self.sp_times) > 64:
            del self.sp_times[:32]
        if self.guided_timed_out:
            self.guided_timed_out = False
            self._event("guided_resumed")

    def _command(self, now: float) -> np.ndarray:
        """(f N, w FLU) of the current mode: zero disarmed, the profile's offboard loop, or
        the autopilot's own controller."""
        if not self.armed:
            return np.zeros(4)
        if self.in_offboard():
            return self.profile.offboard_command(self, now)
        return self.own.command()

    def _setpoint_command(self) -> np.ndarray | None:
        """(f N, w FLU) from the latest setpoint, or None when there is none to follow."""
        return None if self.sp is None else setpoint_command(self, self.sp)

    # ---- the step ---------------------------------------------------------------------

    def step(self) -> None:
        """One plant period: receive, sample, decide, actuate, integrate, land, telemetry, log."""
        now = self.clock.now()
        if self.t_start is None:
            self.t_start = now
        self._receive()
        pose_fresh = self._sample_pose_if_due()

        u_cmd = self._command(now)
        if not np.isfinite(u_cmd).all():
            u_cmd = np.array([self.nominal.mass * self.nominal.g, 0.0, 0.0, 0.0])
        vehicle = self.vehicle
        u = vehicle.actuate(u_cmd, motors_on=self.armed)
        self._landed_state(vehicle.step())
        x = self.x
        if not math.isfinite(float(np.sum(x))):
            self._event("plant_nonfinite")
            vehicle.place(self.home_xyz, np.eye(3))
        self._auto_disarm(now)
        self.telemetry.send_due(self, pose_fresh)
        self._record(now, u, vehicle.f_ext)
        self.k += 1
        self.t_sim = self.k * self.dt

    def _sample_pose_if_due(self) -> bool:
        """A new pose sample at the pose rate (on t_sim); True when one was taken."""
        if self.t_sim + 1e-9 < self.t_pose_next:
            return False
        self.vehicle.sample_pose()
        self.t_pose_next += self.pose_period
        return True

    def _landed_state(self, touch) -> None:
        """The landed state from the vehicle's ground contact (2 cm hysteresis on lift-off)."""
        if touch is None:
            if self.landed and self.x[2] > LIFTOFF_HEIGHT:
                self.landed = False
                self.ever_airborne = True
                self._event("takeoff")
            return
        if not self.landed:
            self.landed = True
            self.t_landed = self.clock.now()
            hard = bool(touch.vz < -2.0 or touch.tilt_deg > 45)
            self._event("touchdown", vz=touch.vz, tilt_deg=touch.tilt_deg, hard=hard)

    def _auto_disarm(self, now: float) -> None:
        if not self.armed or not self.landed:
            return
        land_mode = self.own.kind == "land" and not self.in_offboard()
        if self.profile.disarms_on_touchdown and land_mode and self.ever_airborne:
            self._disarm("landed")
            return
        delay = self.profile.disarm_landed_s(self.params)
        if self.ever_airborne and self.t_landed is not None and now - self.t_landed > delay:
            self._disarm("auto_disarm_landed")
            return
        pre = self.profile.disarm_preflight_s(self.params)
        if not self.ever_airborne and self.t_armed is not None and now - self.t_armed > pre:
            self._disarm("auto_disarm_preflight")

    def _record(self, now: float, u: np.ndarray, fe: np.ndarray) -> None:
        x = self.x
        sp_age = (now - self.sp[0]) if self.sp is not None else -1.0
        if self.cfg.record:
            self.truth.append((now, *x[0:6], self.armed, self.custom_mode, self.landed))
        flags = (int(self.armed), self.custom_mode, int(self.landed), int(self.failsafe))
        self.log.row([now, self.t_sim, *flags, *x, *u, *fe, sp_age])

    # ---- running ----------------------------------------------------------------------

    def run(self, duration: float | None = None) -> None:
        """Step in real time until stopped (``stop()``, SIGTERM / SIGINT) or ``duration`` s."""
        run_realtime(self, duration)

    def stop(self) -> None:
        self.stopped = True

    def close(self) -> None:
        self._event("shutdown")
        self.log.close()
        for link in self.links:
            link.close()
