"""Safety of the companion loop: input validation, staleness, the fallback ladder, limits, watchdog.

Everything here is pure bookkeeping on numbers the loop hands in, on the
loop's own (injectable) clock; nothing raises into the loop and every output
is finite.

* :class:`PoseValidator` -- each pose sample is checked the cycle it arrives:
  non-finite values, out-of-range position / velocity / rates, a quaternion
  that is not unit (|norm - 1| > 1e-3), a sender timestamp not after the last
  accepted one (out of order, or a repeat), a sample identical to the last one
  (a stuck source), a position or attitude jump against the prediction, a
  sample from a source other than the configured one.  Rejected samples are
  counted by reason and never touch the state.
* Staleness (:func:`staleness_level`) of the newest accepted pose, by the age
  of its validity time: older than 3 nominal pose periods (30 ms at 100 Hz) ->
  DEGRADED (prediction only; not a failsafe), older than 0.5 s -> HOVER (level
  hover), older than 2 s -> LAND.
* :class:`FallbackLadder` -- solver status not OK, non-finite output or a
  compute overrun: first the shifted previous solution (for the MPC horizon,
  at least 3 periods), then level hover thrust (up to 1 s), then land
  (latched).  One good cycle returns to normal from the first two rungs.
* :class:`SetpointLimiter` -- every setpoint is finite, its thrust within the
  vehicle's limits, its rates within rate_max, and a tilt limit holds: a rate
  command that would carry the vehicle past ``tilt_max`` within the look-ahead
  (:data:`TILT_LOOKAHEAD_S`, first order in the commanded rates) is replaced by a
  levelling command.  :meth:`SetpointLimiter.level` gives the
  level-hover command (level attitude from the predicted R, yaw rate zero,
  thrust m g / cos(tilt)).
* :class:`Geofence` -- an axis-aligned box in the world frame.
* :class:`FailsafeCounter` -- the integer ``failsafe_events``: level hover and
  land from staleness, geofence breaches and every rung entered on the
  fallback ladder.
* :class:`Watchdog` -- a thread that watches the loop's kicks; when the loop
  hangs past the timeout it blocks the link's sends (the stream stops and
  stays stopped, so the autopilot's own offboard-loss failsafe takes over).
  It never sends anything itself.  A stall of the whole machine or process
  (the watcher did not run either, or hypervisor steal explains the gap) is
  counted, not tripped on.
* :class:`LiveClock` -- the time the loop demonstrably ran, for the timeouts
  that wait on the peer (heartbeat, parameters, pose, mode and arming
  confirmation), so a machine stall is not read as a failed link.
* :func:`check_autopilot_params` -- the pre-arm check of the parameters that
  decide what the autopilot does when the companion goes quiet.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "DEGRADED",
    "FRESH",
    "HOVER",
    "LAND",
    "LiveClock",
    "RunQueueWait",
    "FailsafeCounter",
    "FallbackLadder",
    "Geofence",
    "PoseSample",
    "PoseValidator",
    "SetpointLimiter",
    "TILT_LOOKAHEAD_S",
    "Watchdog",
    "check_autopilot_params",
    "machine_steal_s",
    "realtime_priority",
    "staleness_level",
]

# Staleness levels.
FRESH, DEGRADED, HOVER, LAND = 0, 1, 2, 3
LEVEL_NAMES = {FRESH: "fresh", DEGRADED: "degraded", HOVER: "level-hover", LAND: "land"}

# Ladder rungs.
RUNG_NONE, RUNG_SHIFTED, RUNG_HOVER, RUNG_LAND = 0, 1, 2, 3
RUNG_NAMES = {0: "none", 1: "shifted-previous", 2: "level-hover", 3: "land"}


def staleness_level(age: float, pose_period: float, hover_s: float = 0.5, land_s: float = 2.0):
    """FRESH / DEGRADED / HOVER / LAND for a pose of ``age`` s (NaN or inf -> LAND)."""
    if not (age <= land_s):
        return LAND
    if age > hover_s:
        return HOVER
    if age > 3.0 * pose_period:
        return DEGRADED
    return FRESH


@dataclass
class PoseSample:
    """One pose measurement in the world frame (docs/CONVENTIONS.md), stamped on receipt.

    ``t_rx``: monotonic receipt time; ``t_src``: the sender's timestamp (s);
    ``t_valid``: when the pose was true on our clock (t_rx minus the latency
    in excess of the fastest seen); ``v`` / ``w`` may be None (not carried).
    """

    t_rx: float
    t_src: float
    p: np.ndarray
    R: np.ndarray
    q_norm: float
    v: np.ndarray | None = None
    w: np.ndarray | None = None
    source: tuple = (0, 0)
    kind: str = "odometry"
    t_valid: float = math.nan


@dataclass
class PoseValidator:
    """Checks pose samples (module docstring); ``rejected`` counts by reason."""

    source: tuple = (1, 1)
    pos_max_m: float = 100.0
    vel_max_mps: float = 20.0
    rate_max_rps: float = 35.0
    quat_tol: float = 1e-3
    jump_m: float = 0.30
    jump_deg: float = 30.0
    accepted: int = 0
    rejected: dict = field(default_factory=dict)
    last: PoseSample | None = None
    #: The latency reference is the fastest sample of the last ``offset_window_s``
    #: of receipts (a slow drift of the sender's clock is followed), and it starts
    #: afresh when the sender's clock stood still while ours ran: a gap between
    #: two samples longer on our clock than on the sender's by more than
    #: ``clock_pause_s`` (a simulator that stalled and resumed its own time, as
    #: ``se23gen sitl`` and PX4's lockstep SITL do).  Without that, every later
    #: sample would look that much older, for good.  A transport delay that
    #: grows by less than that is dated as a delay.
    offset_window_s: float = 10.0
    clock_pause_s: float = 0.3
    _lat: deque = field(default_factory=deque)  # (t_rx, t_rx - t_src), latencies increasing

    def reject(self, reason: str) -> tuple[bool, str]:
        """Count a rejection by ``reason`` (also for checks made before a sample exists:
        an unsupported frame, a handler error); returns ``(False, reason)``."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return False, reason

    def check(self, s: PoseSample, predicted=None) -> tuple[bool, str]:
        """(accepted, reason).  ``predicted`` = (p, v, R, t) of the loop's prediction or None.

        On acceptance ``s.t_valid`` is set and the sample becomes ``last``.
        """
        if tuple(s.source) != tuple(self.source):
            return self.reject("foreign_source")
        try:
            vals = [s.t_src, s.q_norm, *s.p.ravel(), *s.R.ravel()]
            if s.v is not None:
                vals += list(s.v)
            if s.w is not None:
                vals += list(s.w)
            if not all(math.isfinite(float(v)) for v in vals):
                return self.reject("non_finite")
        except (TypeError, ValueError):
            return self.reject("non_finite")
        if abs(s.q_norm - 1.0) > self.quat_tol:
            return self.reject("quat_not_unit")
        if float(np.max(np.abs(s.p))) > self.pos_max_m:
            return self.reject("out_of_range")
        if s.v is not None and float(np.max(np.abs(s.v))) > self.vel_max_mps:
            return self.reject("out_of_range")
        if s.w is not None and float(np.max(np.abs(s.w))) > self.rate_max_rps:
            return self.reject("out_of_range")
        last = self.last
        if last is not None:
            if s.t_src <= last.t_src:
                return self.reject("out_of_order")
            if np.array_equal(s.p, last.p) and np.array_equal(s.R, last.R):
                return self.reject("stuck")
        # latency relative to the fastest recent sample: the validity time on our clock
        lat = s.t_rx - s.t_src
        window = self._lat
        if last is not None and (s.t_rx - last.t_rx) - (s.t_src - last.t_src) > self.clock_pause_s:
            window.clear()  # the sender's clock paused: its samples are not late
        while window and window[0][0] < s.t_rx - self.offset_window_s:
            window.popleft()
        offset = min(window[0][1], lat) if window else lat
        t_valid = s.t_rx - (lat - offset)
        if predicted is not None:
            p_pred, v_pred, R_pred, t_pred = predicted
            back = t_pred - t_valid
            p_at = p_pred - v_pred * back if abs(back) < 1.0 else p_pred
            if float(np.linalg.norm(s.p - p_at)) > self.jump_m:
                return self.reject("position_jump")
            c = 0.5 * (float(np.trace(R_pred.T @ s.R)) - 1.0)
            if math.degrees(math.acos(max(-1.0, min(1.0, c)))) > self.jump_deg:
                return self.reject("attitude_jump")
        while window and window[-1][1] >= lat:  # a sliding-window minimum (monotonic deque)
            window.pop()
        window.append((s.t_rx, lat))
        s.t_valid = t_valid
        self.last = s
        self.accepted += 1
        return True, "ok"


class FallbackLadder:
    """The fallback ladder (module docstring), on the loop's clock.

    :meth:`update` is called once per cycle with whether the controller's
    output is usable; it returns the rung to fly this cycle.
    """

    def __init__(self, shift_s: float, hover_s: float = 1.0) -> None:
        self.shift_s = float(shift_s)
        self.hover_s = float(hover_s)
        self.rung = RUNG_NONE
        self.t_fail = None
        self.entries = {RUNG_SHIFTED: 0, RUNG_HOVER: 0, RUNG_LAND: 0}
        self.reasons: dict = {}

    def update(self, ok: bool, now: float, reason: str = "") -> tuple[int, bool]:
        """(rung, entered) where ``entered`` tells that a new rung began this cycle."""
        if self.rung == RUNG_LAND:
            return RUNG_LAND, False
        if ok:
            self.rung = RUNG_NONE
            self.t_fail = None
            return RUNG_NONE, False
        if reason:
            self.reasons[reason] = self.reasons.get(reason, 0) + 1
        if self.t_fail is None:
            self.t_fail = now
        dt = now - self.t_fail
        if dt < self.shift_s:
            rung = RUNG_SHIFTED
        elif dt < self.shift_s + self.hover_s:
            rung = RUNG_HOVER
        else:
            rung = RUNG_LAND
        entered = rung != self.rung
        if entered:
            self.entries[rung] += 1
        self.rung = rung
        return rung, entered


@dataclass
class Geofence:
    """Axis-aligned box (world frame, m)."""

    lo: np.ndarray
    hi: np.ndarray

    def contains(self, p, margin: float = 0.0) -> bool:
        p = np.asarray(p, float)
        return bool((p >= self.lo - margin).all() and (p <= self.hi + margin).all())

    def clamp(self, p, inset: float = 0.0) -> np.ndarray:
        return np.minimum(np.maximum(np.asarray(p, float), self.lo + inset), self.hi - inset)

    @classmethod
    def around(cls, points, margin_xy: float = 1.0, margin_up: float = 1.0, floor: float = -0.5):
        P = np.asarray(points, float).reshape(-1, 3)
        lo = P.min(axis=0) - np.array([margin_xy, margin_xy, 0.0])
        hi = P.max(axis=0) + np.array([margin_xy, margin_xy, margin_up])
        lo[2] = min(lo[2], 0.0) + floor
        return cls(lo=lo, hi=hi)


#: The tilt limiter's look-ahead (s): one period of the realistic vehicle's 30 ms rate
#: loop.  0.1 s of the commanded rate, held first order, read a correction the MPC makes
#: for a few periods as 0.1 s of tilting: on ``aggressive`` circle-fast (tilt limit 61.5
#: deg, the preview MPC at 57-58 deg) it levelled from 11 s on and fought the MPC into a
#: geofence breach, in the lockstep flight and in 3 of 4 real-time ones; at 0.03 s it
#: never fires there (``tests/test_aggressive.py``, 20 s), and it still levels any
#: command that would pass the limit within 30 ms.
TILT_LOOKAHEAD_S = 0.03


class SetpointLimiter:
    """Finite, clamped, tilt-limited (f, w) setpoints (module docstring)."""

    def __init__(
        self,
        params,
        tilt_max_deg: float = 35.0,
        lookahead_s: float = TILT_LOOKAHEAD_S,
        k_level: float = 6.0,
    ) -> None:
        from se23gen import validate

        self.params = params
        tilt = validate.number(
            "tilt_max_deg", tilt_max_deg, 0.0, 90.0, lo_open=True, hi_open=True, unit="deg"
        )
        self.tilt_max = math.radians(tilt)
        self.cos_tilt_max = math.cos(self.tilt_max)
        self.lookahead = float(lookahead_s)
        self.k_level = float(k_level)
        self.rate_max = np.asarray(params.rate_max, float)
        self.f_lo = float(params.thrust_min)
        self.f_hi = float(params.thrust_max)
        self.hover = float(params.mass * params.g)
        self.tilt_limited = 0
        self.non_finite = 0

    def level(self, R: np.ndarray, thrust: float | None = None) -> np.ndarray:
        """Level-hover command: rates towards level (yaw rate 0), thrust m g / cos(tilt)."""
        R = np.asarray(R, float).reshape(3, 3)
        if not np.isfinite(R).all():
            return np.array([self.hover, 0.0, 0.0, 0.0])
        z_w = R[2, :]  # world up in body coordinates (R^T e3)
        # rotation axis (body) taking body z towards world up: e = b3 x (R^T e3)
        w = self.k_level * np.array([-z_w[1], z_w[0], 0.0])
        c = max(float(R[2, 2]), 0.5)
        f = (self.hover if thrust is None else thrust) / c
        return self._clamp(np.array([f, w[0], w[1], 0.0]))

    def _clamp(self, u: np.ndarray) -> np.ndarray:
        out = np.empty(4)
        out[0] = min(max(float(u[0]), self.f_lo), self.f_hi)
        out[1:4] = np.minimum(np.maximum(u[1:4], -self.rate_max), self.rate_max)
        return out

    def limit(self, u, R) -> np.ndarray:
        """The setpoint to send for the controller's ``u`` at attitude ``R``."""
        u = np.asarray(u, float)
        R = np.asarray(R, float).reshape(3, 3)
        if u.shape != (4,) or not np.isfinite(u).all():
            self.non_finite += 1
            return self.level(R)
        u = self._clamp(u)
        if np.isfinite(R).all():
            # tilt after the look-ahead under the commanded rates (first order)
            h = self.lookahead
            # d/dt (R e3)_z = (R skew(w) e3)_z = R[2,:] . (w x e3) = R20 w1 - R21 w0
            cz_next = R[2, 2] + h * (R[2, 0] * u[2] - R[2, 1] * u[1])
            if cz_next < self.cos_tilt_max and cz_next < R[2, 2]:
                self.tilt_limited += 1
                lv = self.level(R)
                u = np.array([u[0], lv[1], lv[2], u[3]])
        return self._clamp(u)


class FailsafeCounter:
    """The integer ``failsafe_events`` and what they were."""

    def __init__(self) -> None:
        self.count = 0
        self.kinds: dict = {}
        self.log: list = []

    def add(self, kind: str, t: float, **data) -> None:
        self.count += 1
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if len(self.log) < 1000:
            self.log.append({"kind": kind, "t": t, **data})


class Watchdog:
    """Detects a hung loop; on a hang calls ``on_trip`` once (which stops the stream).

    ``kick()`` from every loop cycle; a daemon thread checks every
    ``timeout_s / 4`` on a monotonic clock.  It sends nothing.

    A hung loop is told from a stalled machine.  The loop has hung when it
    has not kicked for ``timeout_s`` of *watched* time: time during which this
    watcher demonstrably ran on schedule (consecutive checks at most
    ``2 * check period`` apart), less the time the CPU was taken away from the
    loop over it (``steal``: cumulative seconds, the hypervisor's steal
    (:func:`machine_steal_s`) plus the loop thread's run-queue wait
    (:class:`RunQueueWait`): the machine was overloaded, the code did not hang).  A gap that the
    watcher did not see either (the whole process, or the whole guest, was
    not running: a long gap on every clock), or that taken time explains, is a
    *stall*: the loop resumes, and the stall is counted (``stalls``,
    ``stall_max_s``, ``stall_total_s``; ``on_stall(gap)`` is called from the
    loop's ``kick``).  That is what a vehicle needs: the companion froze, the
    autopilot flew on its last setpoint and, past its own offboard-loss
    timeout, took over; the resumed loop reads fresh pose data before it
    computes (a stale pose still drives the staleness levels and the
    fallback ladder).  A loop that is stuck while the rest of the process
    runs (a blocking call, a deadlock, an endless solve) trips.

    Without the thread (``start()`` not called: the lockstep harness) nothing
    watches, so every gap counts as watched, as before.
    """

    def __init__(
        self, timeout_s: float, on_trip, clock=time.monotonic, steal=None, on_stall=None
    ) -> None:
        self.timeout_s = float(timeout_s)
        self.on_trip = on_trip
        self.on_stall = on_stall
        self.clock = clock
        self.steal = steal  # () -> cumulative steal in s, or None (no steal accounting)
        self.check_period_s = max(0.005, self.timeout_s / 4.0)
        self.last_kick = clock()
        self.armed = False
        self.tripped = False
        self.trip_gap = 0.0
        self.trip_where = ""  # the loop thread's stack when the watcher tripped
        self._loop_ident: int | None = None
        self.stalls = 0
        self.stall_max_s = 0.0
        self.stall_total_s = 0.0
        self._watching = False  # the thread runs
        self._last_watch: float | None = None  # the thread's last check (monotonic)
        self._watched = 0.0  # watched time since the last kick, up to the thread's last check
        self._steal_at_kick: float | None = None  # sampled by the thread after each kick
        self._steal_now = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def kick(self) -> None:
        now = self.clock()
        gap = now - self.last_kick
        if self.armed and not self.tripped and gap > self.timeout_s:
            # a gap past the timeout that did not trip: the machine (or process) stalled
            self.stalls += 1
            self.stall_total_s += gap
            self.stall_max_s = max(self.stall_max_s, gap)
            if self.on_stall is not None:
                try:
                    self.on_stall(gap)
                except Exception:  # noqa: BLE001 - reporting must not break the loop
                    pass
        self.last_kick = now
        self._watched = 0.0
        self._steal_at_kick = None

    def _loop_stack(self) -> str:
        """Where the loop thread is (innermost frames), seen from the watcher thread."""
        if self._loop_ident is None or self._loop_ident == threading.get_ident():
            return ""
        frame = sys._current_frames().get(self._loop_ident)
        if frame is None:
            return ""
        return " <- ".join(
            f"{Path(fs.filename).name}:{fs.lineno} {fs.name}"
            for fs in reversed(traceback.extract_stack(frame, limit=8))
        )

    def arm(self) -> None:
        """Start watching (from now); before this, stalls are not stalls (set-up work).
        Called from the loop's thread (whose stack a trip records)."""
        self._loop_ident = threading.get_ident()
        self.last_kick = self.clock()
        self._watched = 0.0
        self._steal_at_kick = None
        self.armed = True

    def watched_gap(self, now: float) -> float:
        """Watched time since the last kick, less the steal measured over it (s)."""
        if not self._watching:
            return now - self.last_kick
        tail = 0.0
        if self._last_watch is not None and now - self._last_watch <= 2.0 * self.check_period_s:
            tail = max(0.0, now - max(self._last_watch, self.last_kick))
        stolen = 0.0
        if self._steal_at_kick is not None:
            stolen = max(0.0, self._steal_now - self._steal_at_kick)
        return self._watched + tail - stolen

    def check(self, now: float | None = None) -> bool:
        """Trip if the loop has hung past the timeout; True when tripped."""
        if self.tripped:
            return True
        if not self.armed:
            return False
        now = self.clock() if now is None else now
        gap = self.watched_gap(now)
        if gap > self.timeout_s:
            self.tripped = True
            self.trip_gap = gap
            self.trip_where = self._loop_stack()
            try:
                self.on_trip(gap)
            except Exception:  # noqa: BLE001 - the watchdog must not die
                pass
        return self.tripped

    def watch(self, now: float | None = None) -> bool:
        """One check of the watcher (the thread's body; tests call it on a manual clock)."""
        now = self.clock() if now is None else now
        last = self._last_watch
        if last is not None and now - last <= 2.0 * self.check_period_s:
            self._watched += max(0.0, now - max(last, self.last_kick))
        self._last_watch = now
        if self.steal is not None:
            s = self.steal()
            if math.isfinite(s):
                self._steal_now = s
                if self._steal_at_kick is None:
                    self._steal_at_kick = s
        return self.check(now)

    def start(self, thread: bool = True) -> None:
        """Start the watcher thread; ``thread=False``: the caller calls :meth:`watch`
        on schedule itself (a lockstep actor on a manual clock)."""
        self._watching = True
        self._last_watch = self.clock()
        if not thread:
            return

        def watch():
            while not self._stop.wait(self.check_period_s):
                if self.watch():
                    return

        self._thread = threading.Thread(target=watch, name="se23-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


class LiveClock:
    """Time this process demonstrably ran, for the timeouts that wait on the peer.

    ``advance(now)`` every loop cycle: each cycle-to-cycle gap counts up to
    ``cap_s`` (a longer gap is the loop's own stall: the machine, or this
    process, was not running), and every ``steal_every_s`` the hypervisor
    steal measured since (``steal``, cumulative s) is taken off what the
    capped gaps did not already exclude -- the peer on the same machine (the
    SITL) may have been the one stopped.  A timeout such as "no valid pose
    within 5 s" then means five seconds in which the companion ran and the
    pose did not come: the link or the pose source failed, not the machine.
    ``excluded_s`` is the time not counted.
    """

    def __init__(self, cap_s: float, steal=None, steal_every_s: float = 0.25) -> None:
        self.cap_s = float(cap_s)
        self.steal = steal
        self.steal_every_s = float(steal_every_s)
        self.t = 0.0  # live time
        self.excluded_s = 0.0
        self._prev: float | None = None
        self._since_steal = 0.0  # wall time since the last steal sample
        self._capped_since_steal = 0.0  # of it, excluded by the cap
        self._steal0 = steal() if steal is not None else math.nan

    def advance(self, now: float) -> float:
        if self._prev is None:
            self._prev = now
            return self.t
        gap = max(0.0, now - self._prev)
        self._prev = now
        counted = min(gap, self.cap_s)
        self.t += counted
        self.excluded_s += gap - counted
        self._since_steal += gap
        self._capped_since_steal += gap - counted
        if self.steal is not None and self._since_steal >= self.steal_every_s:
            s = self.steal()
            if math.isfinite(s) and math.isfinite(self._steal0):
                extra = max(0.0, (s - self._steal0) - self._capped_since_steal)
                extra = min(extra, self._since_steal - self._capped_since_steal)
                self.t -= extra
                self.excluded_s += extra
            self._steal0 = s
            self._since_steal = 0.0
            self._capped_since_steal = 0.0
        return self.t


#: PX4 COM_OBL_RC_ACT values accepted before arming (hold, altitude, return, land, hold).
PX4_SAFE_LOSS_ACTIONS = {0: "position hold", 1: "altitude hold", 3: "return", 4: "land", 5: "hold"}


def check_autopilot_params(autopilot: str, params: dict, max_loss_timeout_s: float = 3.0):
    """Problems (list of one-line messages; empty when safe) with the safety parameters.

    PX4: ``COM_OF_LOSS_T`` in (0, max] s and ``COM_OBL_RC_ACT`` one of
    position / altitude hold, return, land, hold (not manual, terminate or
    disarm); ``MPC_THR_HOVER`` present.  ArduPilot: ``GUID_TIMEOUT`` in
    (0, max] s, ``GUID_OPTIONS`` bit 3 (8) set so that thrust is thrust and not a
    climb rate; ``MOT_THST_HOVER`` present.  A missing parameter is a problem.
    """
    out = []

    def get(name):
        v = params.get(name)
        if v is None or not math.isfinite(v):
            out.append(f"{name}: not read from the autopilot")
            return None
        return v

    if autopilot == "px4":
        t = get("COM_OF_LOSS_T")
        if t is not None and not (0.0 < t <= max_loss_timeout_s):
            out.append(
                f"COM_OF_LOSS_T = {t:g} s: the offboard-loss timeout must be in "
                f"(0, {max_loss_timeout_s:g}] s"
            )
        a = get("COM_OBL_RC_ACT")
        if a is not None and int(a) not in PX4_SAFE_LOSS_ACTIONS:
            out.append(
                f"COM_OBL_RC_ACT = {int(a)}: the offboard-loss action must be one of "
                + ", ".join(f"{k} ({v})" for k, v in PX4_SAFE_LOSS_ACTIONS.items())
                + " (not manual, terminate or disarm)"
            )
        h = get("MPC_THR_HOVER")
        if h is not None and not (0.05 <= h <= 0.95):
            out.append(f"MPC_THR_HOVER = {h:g}: allowed [0.05, 0.95]")
    elif autopilot == "ardupilot":
        t = get("GUID_TIMEOUT")
        if t is not None and not (0.0 < t <= max_loss_timeout_s):
            out.append(
                f"GUID_TIMEOUT = {t:g} s: the guided timeout must be in "
                f"(0, {max_loss_timeout_s:g}] s"
            )
        o = get("GUID_OPTIONS")
        if o is not None and not (int(o) & 8):
            out.append(
                f"GUID_OPTIONS = {int(o)}: bit 3 (value 8) must be set so that "
                "SET_ATTITUDE_TARGET thrust is read as thrust, not as a climb rate"
            )
        h = get("MOT_THST_HOVER")
        if h is not None and not (0.05 <= h <= 0.95):
            out.append(f"MOT_THST_HOVER = {h:g}: allowed [0.05, 0.95]")
    else:
        out.append(f"autopilot {autopilot!r}: unknown, cannot check its failsafe parameters")
    return out


def pin_to_cpu(cpu: int) -> str:
    """Pin the calling thread (and the threads it starts afterwards: the watchdog, which
    inherits it) to ``cpu``; returns what was obtained.  On a companion computer the CPU
    is best isolated from the scheduler's other work (``isolcpus=`` / ``nohz_full=``)."""
    try:
        os.sched_setaffinity(0, {int(cpu)})
    except (AttributeError, OSError, ValueError) as exc:
        return f"not pinned (CPU {cpu}: {exc})"
    return f"pinned to CPU {cpu}"


def realtime_priority(priority: int = 20, lock_memory: bool = True, fifo: bool = True) -> str:
    """Ask the OS to schedule this thread first; returns what was obtained.

    ``SCHED_FIFO`` at ``priority`` (Linux; needs CAP_SYS_NICE or root), else a
    nice value of -10, else nothing.  Threads started afterwards (the watchdog)
    inherit it.  A loop at this priority still sleeps most of each period, so it
    cannot starve the machine.  With ``lock_memory`` the process's pages are
    also locked in RAM (``mlockall(MCL_CURRENT | MCL_FUTURE)``, as real-time
    Linux loops do), so no cycle waits for a page to come back from swap; where
    that is not permitted (RLIMIT_MEMLOCK) the loop runs unlocked and says so.
    ``fifo=False`` skips SCHED_FIFO for the nice value: a loop that busy-waits
    would otherwise run into the kernel's real-time throttle
    (``sched_rt_runtime_us``, by default 950 ms of every second).
    """
    parts = []
    try:
        if not fifo:
            raise PermissionError("SCHED_FIFO not asked for")
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        parts.append(f"SCHED_FIFO priority {int(priority)}")
    except (AttributeError, OSError, ValueError):
        try:
            os.nice(-10)
            parts.append("nice -10")
        except OSError:
            parts.append("normal priority (no permission for SCHED_FIFO or a negative nice)")
    if lock_memory:
        parts.append(_lock_memory())
    return ", ".join(parts)


def machine_steal_s() -> float:
    """Time the hypervisor ran something else on this guest's vCPUs (s, all CPUs), or NaN.

    The ``steal`` column of ``/proc/stat`` (Linux guests; USER_HZ ticks).  A
    flight's difference says how much of the machine was taken away underneath
    it: time no scheduling priority can win back.
    """
    global _PROC_STAT_FD
    try:
        if _PROC_STAT_FD is None:
            _PROC_STAT_FD = os.open("/proc/stat", os.O_RDONLY)  # kept open: pread is cheap
        fields = os.pread(_PROC_STAT_FD, 256, 0).split(b"\n", 1)[0].split()
        if fields[0] != b"cpu" or len(fields) < 9:
            return math.nan
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


_PROC_STAT_FD: int | None = None


class RunQueueWait:
    """Time a thread has spent runnable but not running, cumulative (s), or NaN.

    The second field of Linux's ``/proc/self/task/TID/schedstat`` (ns): the
    time the guest kernel kept the thread waiting for a CPU that other work
    held.  Together with :func:`machine_steal_s` (the host taking the CPU) it
    is the time a loop lost to the machine rather than to its own code; a
    thread blocked in a call, or waiting for the GIL, is not on the run queue
    and is not counted.  ``tid``: a native thread id (default: the caller's).
    Reads by ``pread`` on a descriptor kept open (about a microsecond).
    """

    def __init__(self, tid: int | None = None) -> None:
        tid = threading.get_native_id() if tid is None else int(tid)
        try:
            self._fd: int | None = os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = None

    def __call__(self) -> float:
        if self._fd is None:
            return math.nan
        try:
            return int(os.pread(self._fd, 128, 0).split()[1]) * 1e-9
        except (OSError, ValueError, IndexError):
            return math.nan

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _lock_memory() -> str:
    import ctypes
    import ctypes.util

    MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.mlockall
    except (OSError, AttributeError):
        return "memory not locked (no mlockall)"
    fn.argtypes = [ctypes.c_int]
    fn.restype = ctypes.c_int
    if fn(MCL_CURRENT | MCL_FUTURE) == 0:
        return "memory locked"
    return f"memory not locked ({os.strerror(ctypes.get_errno())})"
