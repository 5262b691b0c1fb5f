"""The staged engagement: the flight's state machine, one handler per state.

Wait for the autopilot's HEARTBEAT (timeout), read the safety parameters and
refuse unsafe ones (:func:`~firmware_bridge.safety.check_autopilot_params`),
wait for a valid pose and plan the flight on it
(:func:`~firmware_bridge.mission.plan_flight`), stream idle setpoints for at
least 1 s, request OFFBOARD (PX4) or GUIDED (ArduPilot) **once**, confirm it
from HEARTBEAT within 1 s or abort, arm, fly the mission (take-off, hover,
track, land: :class:`~firmware_bridge.flight.Flight`), touch down, disarm.  If
anyone else takes the vehicle out of OFFBOARD / GUIDED, the companion stops
commanding and never asks for the mode again (OVERRIDE); it waits for the
vehicle to disarm.  When the pose goes stale or the fallback ladder gives up
in flight, the autopilot is asked to land (FAILSAFE_LAND) while the companion
streams level, slowly descending setpoints.

The timeouts that wait on the autopilot (heartbeat, parameters, pose, mode and
arming confirmation, disarming) count only the time in which the loop ran
(:class:`~firmware_bridge.safety.LiveClock`), so "no valid pose within 5 s"
means the pose source or the link failed, not that the machine stalled.

:meth:`Engagement.step` dispatches on the state through a table of handlers,
as the loop dispatches messages on ``msg.get_type()``; each returns the
cycle's :class:`~firmware_bridge.flight.CycleOutput`.
"""

from __future__ import annotations

import math

from firmware_bridge import mavlink_io as mio
from firmware_bridge import safety as sf
from firmware_bridge.flight import CycleOutput, idle
from firmware_bridge.fly_config import FlyError
from firmware_bridge.mavlink_io import mavlink

__all__ = [
    "ABORTED",
    "ARMING",
    "CONFIRM_MODE",
    "CONNECT",
    "DISARMING",
    "DONE",
    "FAILSAFE_LAND",
    "FLYING",
    "OVERRIDE",
    "PARAMS",
    "PRESTREAM",
    "STATE_NAMES",
    "STOPPED",
    "STREAMING",
    "TERMINAL",
    "TOUCHDOWN",
    "WAIT_POSE",
    "Engagement",
]

# States of the engagement machine.
CONNECT, PARAMS, WAIT_POSE, PRESTREAM, CONFIRM_MODE, ARMING, FLYING = range(7)
TOUCHDOWN, DISARMING, DONE, ABORTED, OVERRIDE, STOPPED, FAILSAFE_LAND = range(7, 14)
STATE_NAMES = {
    CONNECT: "connect",
    PARAMS: "params",
    WAIT_POSE: "wait_pose",
    PRESTREAM: "prestream",
    CONFIRM_MODE: "confirm_mode",
    ARMING: "arming",
    FLYING: "flying",
    TOUCHDOWN: "touchdown",
    DISARMING: "disarming",
    DONE: "done",
    ABORTED: "aborted",
    OVERRIDE: "override",
    STOPPED: "stopped",
    FAILSAFE_LAND: "failsafe_land",
}
#: The states in which the companion streams setpoints.
STREAMING = {PRESTREAM, CONFIRM_MODE, ARMING, FLYING, TOUCHDOWN, DISARMING, FAILSAFE_LAND}
TERMINAL = {DONE, ABORTED}

#: Valid pose samples needed before the flight is planned.
POSE_SAMPLES_TO_PLAN = 5
#: Parameter reads are repeated this often (s) until all have come.
PARAM_RETRY_S = 0.3
#: Arming (disarming) is asked again every this many seconds, up to this many times.
ARM_RETRY_S, ARM_MAX_REQUESTS, DISARM_MAX_REQUESTS = 0.5, 3, 5
#: Idle on the ground this long (s) after touchdown before disarming.
TOUCHDOWN_IDLE_S = 0.5
#: A vehicle handed over (or stopped) must have been left this long (s), and be
#: disarmed, before the companion is done with it.
HANDS_OFF_MIN_S = 0.5


class Engagement:
    """The state machine (module docstring).  ``plan()`` builds the flight's
    (mission, geofence) from the current estimate; ``now()`` reads the loop's clock."""

    def __init__(self, cfg, params, autopilot, validator, flight, recorder, live, plan, now, say):
        self.cfg = cfg
        self.params = params
        self.autopilot = autopilot
        self.validator = validator
        self.flight = flight
        self.recorder = recorder  # when the setpoint stream started
        self.live = live
        self.plan = plan
        self.now = now
        self.say = say
        self.state = CONNECT
        self.t_state: float | None = None
        self.live_at_state = 0.0
        self.staleness = sf.LAND
        self.engaged = False  # the mode was confirmed: from then on the vehicle is ours
        self.exit_reason = ""
        self.exit_code = 0
        self.stop_requests = 0
        self.t_next_param = -math.inf
        self.thrust_map: mio.ThrustMap | None = None
        self.handlers = {  # state -> handler(now) -> CycleOutput
            CONNECT: self._connect,
            PARAMS: self._params,
            WAIT_POSE: self._wait_pose,
            PRESTREAM: self._prestream,
            CONFIRM_MODE: self._confirm_mode,
            ARMING: self._arming,
            FLYING: self._flying,
            FAILSAFE_LAND: self._failsafe_land,
            TOUCHDOWN: self._touchdown,
            DISARMING: self._disarming,
            OVERRIDE: self._hands_off,
            STOPPED: self._hands_off,
        }

    def begin(self, now: float) -> None:
        self.t_state = now

    def step(self, now: float, staleness: int) -> CycleOutput:
        """This cycle's handler, with the pose's staleness level."""
        self.staleness = staleness
        handler = self.handlers.get(self.state)
        return handler(now) if handler is not None else CycleOutput()

    # ---- transitions --------------------------------------------------------------------

    def set_state(self, s: int, now: float, why: str = "") -> None:
        if s != self.state:
            self.state = s
            self.t_state = now
            self.live_at_state = self.live.t
            if why:
                self.say(f"{STATE_NAMES[s]}: {why}")

    def abort(self, now: float, why: str) -> None:
        self.exit_reason = why
        self.exit_code = 1
        self.set_state(ABORTED, now, why)

    def halt(self, now: float, why: str, code: int, note: str = "") -> None:
        """Stop commanding for good (a watchdog trip, an internal error)."""
        self.exit_reason = why
        self.exit_code = code
        self.set_state(STOPPED, now, why + note)

    def request_stop(self, now: float) -> None:
        """First call: land now (or abort on the ground); second call: stop commanding."""
        self.stop_requests += 1
        if self.stop_requests >= 2 or self.state != FLYING:
            if self.state in STREAMING or self.state in (CONNECT, PARAMS, WAIT_POSE):
                self.exit_reason = "stopped by signal"
                self.exit_code = 130
                self.set_state(STOPPED if self.engaged else ABORTED, now, "stopped by signal")
            return
        if self.flight.land_now(now):
            self.say("stop requested: landing")

    def _taken_over(self, now: float) -> bool:
        """Someone else (the pilot, the autopilot's own failsafe) took the vehicle out of
        OFFBOARD / GUIDED: stop commanding, and never ask for the mode again."""
        if self.autopilot.in_offboard():
            return False
        if self.state == FAILSAFE_LAND:
            self.exit_reason += "; handed over to the autopilot"
            self.set_state(OVERRIDE, now, "autopilot took over; no longer commanding")
        else:
            self.exit_reason = "vehicle taken out of OFFBOARD/GUIDED by someone else"
            self.set_state(OVERRIDE, now, self.exit_reason + "; no longer commanding")
        return True

    def _enter_failsafe_land(self, now: float, why: str) -> None:
        if self.state != FAILSAFE_LAND:
            self.set_state(FAILSAFE_LAND, now, f"{why}: asking the autopilot to land")
            self.autopilot.land()
            self.exit_reason = f"failsafe land ({why})"

    def _waited(self) -> float:
        """Time in the current state during which the loop ran (s): see sf.LiveClock."""
        return self.live.t - self.live_at_state

    def _stall_note(self) -> str:
        x = self.live.excluded_s
        return f"; {x:.1f} s of machine stall not counted" if x >= 0.05 else ""

    # ---- before the stream: link, parameters, pose, plan ----------------------------------

    def _connect(self, now: float) -> CycleOutput:
        ap = self.autopilot
        if ap.kind is not None:
            self.say(f"autopilot {ap.kind} at {ap.target[0]}/{ap.target[1]}")
            self.set_state(PARAMS, now)
        elif self._waited() > self.cfg.heartbeat_timeout_s:
            self.abort(
                now,
                f"no HEARTBEAT from {ap.target[0]}/{ap.target[1]} within "
                f"{self.cfg.heartbeat_timeout_s:g} s{self._stall_note()}",
            )
        return CycleOutput()

    def _params(self, now: float) -> CycleOutput:
        ap, cfg = self.autopilot, self.cfg
        missing = [n for n in ap.safety_params() if n not in ap.params]
        if not missing:
            problems = sf.check_autopilot_params(ap.kind, ap.params, cfg.max_loss_timeout_s)
            if problems:
                self.abort(now, "unsafe autopilot parameters: " + "; ".join(problems))
                return CycleOutput()
            self.thrust_map = self._thrust_map(ap.hover_thrust())
            self.say(f"thrust: {self.thrust_map.describe()}")
            if cfg.pose_source == "local":
                for mid in (
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                ):
                    ap.set_message_interval(mid, cfg.pose_rate_hz)
            self.set_state(WAIT_POSE, now)
        elif self._waited() > cfg.param_timeout_s:
            self.abort(
                now,
                f"parameters not read within {cfg.param_timeout_s:g} s: "
                + ", ".join(missing)
                + self._stall_note(),
            )
        elif now >= self.t_next_param:
            self.t_next_param = now + PARAM_RETRY_S
            ap.request_params(missing)
        return CycleOutput()

    def _thrust_map(self, hover: float) -> mio.ThrustMap:
        """Newtons to normalised thrust: ``--thrust-poly`` when given, else the hover thrust."""
        w = self.params.mass * self.params.g
        if self.cfg.thrust_poly:
            return mio.ThrustMap(
                "poly", coeffs=self.cfg.thrust_poly, weight_n=w, f_max=self.params.thrust_max
            )
        return mio.ThrustMap("hover", hover_thrust_norm=hover, weight_n=w)

    def _wait_pose(self, now: float) -> CycleOutput:
        if self.staleness == sf.FRESH and self.validator.accepted >= POSE_SAMPLES_TO_PLAN:
            if self._set_up(self.now()):
                self.set_state(PRESTREAM, self.now(), "streaming idle setpoints")
                return CycleOutput(restart_at=self.now())  # the set-up took long
        elif self._waited() > self.cfg.pose_timeout_s:
            self.abort(
                now,
                f"no valid pose within {self.cfg.pose_timeout_s:g} s "
                f"(rejected: {self.validator.rejected}{self._stall_note()})",
            )
        return CycleOutput()

    def _set_up(self, now: float) -> bool:
        """Plan the flight on the current estimate; False (aborted) when refused."""
        try:
            mission, fence = self.plan()
        except FlyError as exc:
            self.abort(now, str(exc))
            return False
        self.flight.prepare(mission, fence)
        return True

    # ---- on the ground, streaming: mode, arming -----------------------------------------

    def _pose_lost(self, now: float) -> bool:
        if self.staleness >= sf.HOVER:
            self.abort(now, "pose lost before take-off")
            return True
        return False

    def _prestream(self, now: float) -> CycleOutput:
        if self._pose_lost(now):
            return CycleOutput()
        t0 = self.recorder.t_stream0
        if t0 is not None and now - t0 >= self.cfg.prestream_s + 1e-6:
            self.autopilot.request_mode()
            self.set_state(CONFIRM_MODE, now, "OFFBOARD/GUIDED requested")
        return CycleOutput(u=idle())

    def _confirm_mode(self, now: float) -> CycleOutput:
        if self._pose_lost(now):
            return CycleOutput()
        ap = self.autopilot
        if ap.in_offboard() and ap.t_hb > self.t_state:
            self.engaged = True
            ap.arm()
            self.set_state(ARMING, now, "mode confirmed; arming")
        elif self._waited() > self.cfg.mode_confirm_s:
            self.abort(
                now,
                f"mode not confirmed by HEARTBEAT within {self.cfg.mode_confirm_s:g} s"
                + self._stall_note(),
            )
            return CycleOutput()
        return CycleOutput(u=idle())

    def _arming(self, now: float) -> CycleOutput:
        if self._pose_lost(now) or self._taken_over(now):
            return CycleOutput()
        ap = self.autopilot
        if ap.armed:
            self.flight.t_mission0 = now
            self.set_state(FLYING, now, "armed; taking off")
        elif self._waited() > self.cfg.arm_confirm_s:
            self.abort(now, f"not armed within {self.cfg.arm_confirm_s:g} s{self._stall_note()}")
            return CycleOutput()
        elif self._waited() > ARM_RETRY_S * ap.arm_requests and ap.arm_requests < ARM_MAX_REQUESTS:
            ap.arm()
        return CycleOutput(u=idle())

    # ---- in the air, and after ----------------------------------------------------------

    def _flying(self, now: float) -> CycleOutput:
        if self._taken_over(now):
            return CycleOutput()
        out = self.flight.step(now, self.staleness)
        if out.land:
            self._enter_failsafe_land(now, out.land)
            out.u = self._failsafe_setpoint(now)
        elif out.touchdown:
            self.set_state(TOUCHDOWN, now, out.touchdown)
        return out

    def _failsafe_land(self, now: float) -> CycleOutput:
        if self._taken_over(now):
            return CycleOutput()
        return CycleOutput(u=self._failsafe_setpoint(now))

    def _failsafe_setpoint(self, now: float):
        """Level, slowly descending setpoints until the autopilot takes over or it lands."""
        if self.autopilot.landed(now):
            self.set_state(TOUCHDOWN, now, "landed (autopilot's landed state)")
            return idle()
        if self.state == FAILSAFE_LAND and now - self.t_state > self.cfg.failsafe_land_s:
            self.exit_code = 5
            self.exit_reason += "; not landed in time, stream stopped"
            self.set_state(STOPPED, now, "failsafe land timed out: stopping the stream")
            return None
        return self.flight.descending_level()

    def _touchdown(self, now: float) -> CycleOutput:
        if self._taken_over(now):
            return CycleOutput()
        if now - self.t_state > TOUCHDOWN_IDLE_S:
            self.autopilot.disarm()
            self.set_state(DISARMING, now, "landed; disarming")
        return CycleOutput(u=idle())

    def _disarming(self, now: float) -> CycleOutput:
        ap = self.autopilot
        if not ap.armed:
            self.exit_reason = self.exit_reason or "flight complete"
            self.set_state(DONE, now, "disarmed")
            return CycleOutput()
        if self._waited() > self.cfg.disarm_confirm_s:
            self.abort(now, "not disarmed after landing" + self._stall_note())
            return CycleOutput()
        if self._waited() > ARM_RETRY_S * ap.disarm_requests and (
            ap.disarm_requests < DISARM_MAX_REQUESTS
        ):
            ap.disarm()
        return CycleOutput(u=idle())

    def _hands_off(self, now: float) -> CycleOutput:
        """OVERRIDE / STOPPED: no longer commanding; done once the vehicle is disarmed."""
        if not self.autopilot.armed and now - self.t_state > HANDS_OFF_MIN_S:
            self.exit_reason = self.exit_reason or "vehicle disarmed"
            self.set_state(DONE, now)
        elif now - self.t_state > self.cfg.override_wait_s:
            self.set_state(DONE, now, "gave up waiting for the vehicle to disarm")
        return CycleOutput()
