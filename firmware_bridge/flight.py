"""One flying cycle: the mission's phase, the controller's step and the guards around it.

Each cycle of the FLYING state (:mod:`firmware_bridge.engagement`) takes the
phase at the mission time, the estimate (:mod:`firmware_bridge.estimator`) and
the phase's reference window, and:

1. on the ground the take-off / landing controller's integral state is frozen
   (``freeze_integral``, or ``reset()`` for controllers without it);
2. outside the geofence (any phase but the landing) the rest of the mission
   becomes a vertical descent from a point inside it;
3. staleness of the pose: level hover past 0.5 s, the autopilot's landing
   past 2 s (:func:`firmware_bridge.safety.staleness_level`);
4. the controller's ``step(t, state18, window)``, timed; its status, a
   non-finite output or an overrun climb the fallback ladder
   (:class:`firmware_bridge.safety.FallbackLadder`): the shifted previous
   solution, level hover, the autopilot's landing.  An overrun is a step that
   took more than ``overrun_frac`` of the period both on the wall clock and in
   the loop thread's CPU time: a step that only *waited* that long (the
   hypervisor or an interrupt took the CPU away mid-step, the thread's CPU
   clock did not advance) is a **stalled solve**, counted and logged but not a
   controller failure -- its output is as good as ever, and a cheaper rung
   would not have been any faster;
5. the landing ends in a touchdown once the vehicle rests near the ground for
   0.25 s (and the autopilot agrees, when it reports a landed state).

The cycle's result is a :class:`CycleOutput`: the setpoint, what the log
records, and a transition the state machine makes (touchdown, or landing
through the autopilot).  The paper's inputs: ``u = (f, w)``, thrust in N and
body rates in rad/s (``docs/CONVENTIONS.md``, "Tracking error and inputs").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_bridge import safety as sf
from firmware_bridge.mission import PHASES, freeze_integral

__all__ = ["CycleOutput", "Flight", "idle", "yaw_of"]

#: Near the ground: below its height plus this (m) ...
NEAR_GROUND_M = 0.03
#: ... with a vertical speed under this (m/s): resting, not passing through.
RESTING_VZ = 0.15
#: A landing is a touchdown after resting near the ground this long (s) ...
TOUCHDOWN_CONFIRM_S = 0.25
#: ... and not before this far (s) into the landing phase (it starts near the track's end).
LAND_DETECT_AFTER_S = 1.0
#: After a geofence breach the descent starts this far (m) inside the fence.
FENCE_INSET_M = 0.3
#: While the autopilot is asked to land: level, at this share of hover thrust (a slow descent).
FAILSAFE_DESCENT_THRUST = 0.92
#: Controller statuses whose output is no shifted previous solution: the state or
#: reference was refused (se23gen.controllers.base.Status.INVALID_INPUT), or the step raised.
INVALID_INPUT, STEP_RAISED = 2, 99


def idle() -> np.ndarray:
    """Ground idle: minimum thrust, no rates (normalised thrust 0)."""
    return np.array([0.0, 0.0, 0.0, 0.0])


def yaw_of(R9) -> float:
    """Heading (rad) of a row-major attitude."""
    R = np.asarray(R9, float).reshape(3, 3)
    return math.atan2(R[1, 0], R[0, 0])


@dataclass
class CycleOutput:
    """What a cycle commands and logs; ``touchdown`` / ``land`` ask the state machine for a
    transition (saying why), ``restart_at`` asks the loop to restart its schedule there."""

    u: np.ndarray | None = None  # (f N, w rad/s FLU) to send, or None: send nothing
    status: int = -1  # the controller's status (-1: no step this cycle)
    solve: float = math.nan  # the step's time (s)
    ref_stage: np.ndarray | None = None  # the reference stage (19) flown this cycle
    rung: int = sf.RUNG_NONE
    iterations: float = math.nan  # the step's solver iterations
    touchdown: str = ""
    land: str = ""
    restart_at: float | None = None


class Flight:
    """The flight between arming and touchdown: its mission and geofence, its clock, and
    each flying cycle (:meth:`step`, module docstring)."""

    def __init__(
        self, cfg, period, est, autopilot, limiter, ladder, failsafes, recorder, perf, cpu, say
    ) -> None:
        self.cfg = cfg
        self.period = period
        self.est = est
        self.autopilot = autopilot
        self.limiter = limiter
        self.ladder = ladder
        self.failsafes = failsafes
        self.recorder = recorder  # solve times
        self.perf = perf  # the clock the step is timed on
        self.cpu = cpu  # the loop thread's CPU clock (s): tells a slow step from a stalled one
        self.say = say
        self.mission = None
        self.fence: sf.Geofence | None = None
        self.t_mission0: float | None = None  # arming, on the loop's clock
        self.t_track = [math.nan, math.nan]  # the track phase's start and end
        self.phase_index = -1
        self.prev_staleness = sf.FRESH
        self.land_detect_t: float | None = None
        self.du_last_good: np.ndarray | None = None  # the last good step's input error
        self.track_err2 = 0.0
        self.track_n = 0

    def prepare(self, mission, fence) -> None:
        """Fly ``mission`` inside ``fence`` (the set-up's plan)."""
        self.mission = mission
        self.fence = fence
        self.est.floor = float(mission.z_ground)

    def pos_err_rms(self) -> float:
        return math.sqrt(self.track_err2 / self.track_n) if self.track_n else math.nan

    def descending_level(self) -> np.ndarray:
        """Level, slowly descending setpoint (while the autopilot is asked to land)."""
        return self.limiter.level(self.est.R, thrust=FAILSAFE_DESCENT_THRUST * self.limiter.hover)

    def land_now(self, now: float) -> bool:
        """Descend from where the vehicle is (a stop request); False when already landing."""
        mis = self.mission
        if mis is None or self.t_mission0 is None or mis.phases[mis.index].name == "land":
            return False
        mis.land_now(self.est.p.copy(), now - self.t_mission0, yaw=yaw_of(self.est.R.reshape(9)))
        return True

    # ---- the cycle ----------------------------------------------------------------------

    def step(self, now: float, staleness: int) -> CycleOutput:
        """One flying cycle at ``now`` with the pose's staleness level (module docstring)."""
        t_m = now - self.t_mission0
        ph = self._phase_at(now, t_m)
        t_ph = t_m - ph.t0
        x = self.est.state18()
        window = ph.sampler(t_ph + ph.ref.start)
        out = CycleOutput(ref_stage=window[0])
        near_ground, on_ground = self._ground(now, x, ph)
        if not self.fence.contains(x[0:3]) and ph.name != "land":
            self.failsafes.add("geofence", now, p=[float(v) for v in x[0:3]])
            inside = self.fence.clamp(x[0:3], inset=FENCE_INSET_M)
            self.mission.land_now(inside, t_m, yaw=yaw_of(x[6:15]))
            self.say("geofence breach: landing")
            return self.step(now, staleness)
        if staleness >= sf.HOVER and self.prev_staleness < sf.HOVER:
            self.failsafes.add("pose_stale_hover", now)
            self.say("pose older than 0.5 s: level hover")
        self.prev_staleness = staleness
        if staleness >= sf.LAND:
            self.failsafes.add("pose_stale_land", now)
            out.rung = sf.RUNG_LAND
            out.land = "pose older than 2 s"
            return out
        u = self._solve(now, ph, t_ph, x, window, out)
        if u is None:
            out.land = "fallback ladder: controller failing"
            return out
        if staleness == sf.HOVER:
            u = self.limiter.level(x[6:15].reshape(3, 3))
        if ph.name == "track" and staleness <= sf.DEGRADED:
            e = x[0:3] - out.ref_stage[0:3]
            self.track_err2 += float(e @ e)
            self.track_n += 1
        if ph.name == "land":
            out.touchdown = self._touchdown(now, t_ph, ph, near_ground)
            if out.touchdown:
                out.u = idle()
                return out
            if on_ground:  # resting on the ground, touchdown not yet confirmed: idle
                u = idle()
        out.u = u
        return out

    def _phase_at(self, now: float, t_m: float):
        """The phase at mission time ``t_m``; entering one: the track's controller starts
        afresh, and the track's start and end are recorded."""
        mis = self.mission
        i = mis.at(t_m)
        if i != mis.index:
            mis.index = i
            ph = mis.phases[i]
            if ph.name == "track":
                ph.ctrl.reset()
                self.t_track[0] = now
            elif mis.phases[i - 1].name == "track":
                self.t_track[1] = now
            self.say(f"phase {ph.name} at t = {t_m:.2f} s")
        ph = mis.phases[i]
        self.phase_index = PHASES.index(ph.name)
        return ph

    def _ground(self, now: float, x: np.ndarray, ph) -> tuple[bool, bool]:
        """(near the ground, on it); on it the take-off / landing integral is frozen."""
        ap = self.autopilot
        near_ground = x[2] < self.mission.z_ground + NEAR_GROUND_M and abs(x[5]) < RESTING_VZ
        on_ground = near_ground and (
            ap.landed(now) or not ap.reports_landed_state() or ph.name in ("takeoff", "land")
        )
        if ph.name in ("takeoff", "land"):
            freeze_integral(ph.ctrl, on_ground)
        return near_ground, on_ground

    def _solve(self, now, ph, t_ph, x, window, out: CycleOutput) -> np.ndarray | None:
        """The controller's setpoint, or the fallback ladder's; None: the ladder says land."""
        t0, c0 = self.perf(), self.cpu()
        u = None
        try:
            u, info = ph.ctrl.step(t_ph, x, window)
            out.status = int(info.status)
            # logged: a slow step with the usual iteration count was slowed down, not
            # given more work
            out.iterations = float(info.iterations)
        except Exception:  # noqa: BLE001 - a controller exception is a failed solve
            u, out.status = None, STEP_RAISED
        out.solve = self.perf() - t0
        solve_cpu = self.cpu() - c0
        self.recorder.record_solve(ph.name == "track", out.solve, self.period)
        status = out.status
        finite = u is not None and np.shape(u) == (4,) and bool(np.isfinite(u).all())
        budget = self.cfg.overrun_frac * self.period
        late = self.cfg.overrun_check and out.solve > budget
        overrun = late and solve_cpu > budget
        if late and not overrun:
            self.recorder.stalled_solves += 1
        ok = status == 0 and finite and not overrun
        reason = (
            ""
            if ok
            else ("overrun" if overrun else ("non_finite" if not finite else f"status_{status}"))
        )
        out.rung, entered = self.ladder.update(ok, now, reason)
        if entered:
            self.failsafes.add(f"ladder_{sf.RUNG_NAMES[out.rung]}", now, reason=reason)
        if ok:
            u = np.asarray(u, float)
            self.du_last_good = window[0, 15:19] - u
            return u
        if out.rung == sf.RUNG_SHIFTED:
            if finite and status not in (INVALID_INPUT, STEP_RAISED):
                return np.asarray(u, float)  # the controller's own shifted previous solution
            if self.du_last_good is not None:
                return window[0, 15:19] - self.du_last_good  # that correction, this reference
            return self.limiter.level(x[6:15].reshape(3, 3))
        if out.rung == sf.RUNG_HOVER:
            return self.limiter.level(x[6:15].reshape(3, 3))
        return None

    def _touchdown(self, now: float, t_ph: float, ph, near_ground: bool) -> str:
        """Why the landing is over ("" while it is not)."""
        ap = self.autopilot
        resting = (
            t_ph > LAND_DETECT_AFTER_S
            and near_ground
            and (ap.landed(now) or not ap.reports_landed_state() or t_ph > self.mission.T_land)
        )
        if resting:
            if self.land_detect_t is None:
                self.land_detect_t = now
            elif now - self.land_detect_t > TOUCHDOWN_CONFIRM_S:
                if math.isnan(self.t_track[1]):
                    self.t_track[1] = now
                return "touchdown"
        else:
            self.land_detect_t = None
        if t_ph > ph.t1 - ph.t0:
            return "landing timed out near the ground"
        return ""
