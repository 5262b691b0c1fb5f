"""The companion loop: a controller flown over MAVLink (``se23gen fly``, ``-m firmware_bridge``).

One fixed-rate loop (default 500 Hz) does everything, in this order, every
cycle, on an injectable monotonic clock:

1. **Receive** everything that has arrived (non-blocking), each message stamped
   on receipt, dispatched on ``msg.get_type()`` to the autopilot's handlers
   (:mod:`firmware_bridge.autopilot`) and the pose's
   (:mod:`firmware_bridge.pose_input`: NED / FRD converted to the project's
   frames, every sample through :class:`~firmware_bridge.safety.PoseValidator`).
2. **Estimate**: the state predicted forward to now
   (:mod:`firmware_bridge.estimator`), and the pose's staleness level.
3. **Step** the engagement's state machine (:mod:`firmware_bridge.engagement`):
   in flight the controller's ``step(t, state18, window)`` with its guards
   (:mod:`firmware_bridge.flight`: staleness, the fallback ladder, the
   geofence) on the mission's references (:mod:`firmware_bridge.mission`).
4. **Send** SET_ATTITUDE_TARGET (type_mask 128: attitude ignored; body rates
   FRD in rad/s; thrust through the :class:`~firmware_bridge.mavlink_io.ThrustMap`),
   always finite, clamped and tilt-limited
   (:class:`~firmware_bridge.safety.SetpointLimiter`), and HEARTBEAT at 1 Hz
   -- from the loop itself, never from a thread.
5. **Log** one row (:mod:`firmware_bridge.flight_log`); kick the watchdog.

Timing: the loop waits for each deadline receiving (:meth:`Companion.wait_receiving`):
it blocks on the link (select) until 250 us before the deadline and decodes each
message as it arrives, then polls the link while it spins to the deadline, so
step 1 of a cycle finds only what came in its last ``RX_LAST_S``; decoding a pose
in Python (0.2-0.5 ms) no longer lies between the wake and the send, whose
interval it made uneven (with ``spin`` / ``--spin`` it polls the whole wait,
at nice -10).  On a manual clock (lockstep) the loop sleeps to the deadline
and the cycle receives everything.  A cycle's compute is timed from wake to
send, and its thread's CPU time recorded (``compute_cpu_us``; missed deadlines
and solves: :mod:`firmware_bridge.flight_log`).
The garbage collector is frozen and disabled during the flight (a
young-generation collection runs once a second).  A
:class:`~firmware_bridge.safety.Watchdog` thread blocks the link's sends when
the loop hangs past ``watchdog_s`` of watched time, so a resumed loop cannot
send a stale stream either; a stall of the whole machine or process (the
watcher was stopped too, or hypervisor steal explains the gap) is counted in
the summary (``stalls``) and the stream goes on.  The peer-wait timeouts count
only the time in which the loop ran (:class:`~firmware_bridge.safety.LiveClock`).

This module is the bridge's face for a flight: :class:`FlyConfig`,
:class:`FlyError`, :class:`Companion`, :func:`make_flight_controller`,
:func:`run_fly`, the states and :data:`LOG_COLUMNS` are importable from here.
"""

from __future__ import annotations

import gc
import json
import math
import signal
import sys
from pathlib import Path

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge import safety as sf
from firmware_bridge.autopilot import Autopilot
from firmware_bridge.engagement import (
    ABORTED,
    ARMING,
    CONFIRM_MODE,
    CONNECT,
    DISARMING,
    DONE,
    FAILSAFE_LAND,
    FLYING,
    OVERRIDE,
    PARAMS,
    PRESTREAM,
    STATE_NAMES,
    STOPPED,
    STREAMING,
    TERMINAL,
    TOUCHDOWN,
    WAIT_POSE,
    Engagement,
)
from firmware_bridge.estimator import PREDICT_MAX_STEPS, StateEstimator
from firmware_bridge.flight import Flight
from firmware_bridge.flight_log import (
    LOG_COLUMNS,
    FlightRecorder,
    print_summary,
    report_flight,
    summary_of,
)
from firmware_bridge.fly_config import (
    FlyConfig,
    FlyError,
    check_config,
    estimator_name,
    refuse,
)
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.mission import (
    PHASES,
    PREFLIGHT_STEP_FRAC,
    Mission,
    flight_limits,
    make_flight_controller,
    plan_flight,
    track_reference,
)
from firmware_bridge.pose_input import PoseInput
from firmware_bridge.wire.clock import yield_cpu

__all__ = [
    "ABORTED",
    "ARMING",
    "CONFIRM_MODE",
    "CONNECT",
    "DISARMING",
    "DONE",
    "FAILSAFE_LAND",
    "FLYING",
    "LOG_COLUMNS",
    "OVERRIDE",
    "PARAMS",
    "PHASES",
    "PREDICT_MAX_STEPS",
    "PREFLIGHT_STEP_FRAC",
    "PRESTREAM",
    "STATE_NAMES",
    "STOPPED",
    "STREAMING",
    "TERMINAL",
    "TOUCHDOWN",
    "WAIT_POSE",
    "Companion",
    "FlyConfig",
    "FlyError",
    "Mission",
    "StateEstimator",
    "make_flight_controller",
    "print_summary",
    "report_flight",
    "run_fly",
]

#: A cycle-to-cycle gap counts towards the peer-wait timeouts up to this many periods
#: (at least 20 ms); a longer gap is the companion's own stall (sf.LiveClock).
LIVE_GAP_CAP_PERIODS = 4
#: The companion's HEARTBEAT period (s), as MAVLink asks of every component.
HEARTBEAT_PERIOD_S = 1.0
#: What arrives in the last RX_LAST_S before a deadline is left to the cycle's receive
#: (the wait stops polling then, so the cycle starts on time).
RX_LAST_S = 5e-5


class Companion:
    """The loop (module docstring).  ``cycle()`` is one period; ``run()`` the real-time loop.

    ``link``, ``clock`` and ``params`` replace the configured link, the monotonic
    clock and the scenario's controller parameters (the lockstep harness, tests).
    """

    def __init__(self, cfg: FlyConfig, *, link=None, clock=None, params=None) -> None:
        self.cfg = cfg
        check_config(cfg)
        # --spin: never sleep (spin_s = inf): the vCPU of a VM that halts between cycles
        # resumes with cold caches, and each cycle then costs about twice as much
        self.clock = clock or mio.MonotonicClock(spin_s=math.inf if cfg.spin else 2.5e-4)
        self.period = 1.0 / cfg.rate_hz
        self.pose_period = 1.0 / cfg.pose_rate_hz
        self.params = params if params is not None else self._load_params()
        from se23gen.controllers import models_drag

        self.ref, ramp_note = track_reference(
            cfg.trajectory, self.params, cfg.duration, models_drag(cfg.controller)
        )
        if ramp_note:
            self._say(ramp_note)
        self.ctrl, self.backend, self.backend_note = make_flight_controller(
            cfg.controller, self.ref, self.params, self.period, cfg.duration, cfg.backend
        )
        if self.backend_note:
            self._say(self.backend_note)
        self.link = link if link is not None else self._open_link()
        self.autopilot = Autopilot(self.link, cfg.target_ids)
        self.validator = sf.PoseValidator(source=tuple(cfg.pose_sender or cfg.target_ids))
        self.est = StateEstimator(self.params, self.period, cfg.vel_alpha, estimator_name(cfg))
        self.pose = PoseInput(
            cfg.pose_source, cfg.target_ids, self.validator, self.est, self.clock.now
        )
        self.tilt_max_deg, self.fence_margin_m, limits_note = flight_limits(
            cfg, self.ref, self.period
        )
        if limits_note:
            self._say(limits_note)
        self.limiter = sf.SetpointLimiter(self.params, self.tilt_max_deg)
        self.failsafes = sf.FailsafeCounter()
        shift = max(3 * self.period, (self.ctrl.n_stages - 1) * self.ctrl.window_step)
        self.ladder = sf.FallbackLadder(shift_s=shift, hover_s=1.0)
        # hypervisor steal only on the real clock (a manual clock's flight stays deterministic)
        steal = sf.machine_steal_s if getattr(self.clock, "kind", "") == "monotonic" else None
        self.watchdog = sf.Watchdog(
            cfg.watchdog_s,
            self._on_watchdog,
            clock=self.clock.now,
            steal=steal,
            on_stall=self._on_stall,
        )
        # the peer-wait timeouts count only time in which this loop ran (sf.LiveClock)
        self.live = sf.LiveClock(cap_s=max(LIVE_GAP_CAP_PERIODS * self.period, 0.02), steal=steal)
        self.recorder = FlightRecorder(cfg)
        self._perf = getattr(self.clock, "perf", None) or self.clock.now
        self.flight = Flight(
            cfg,
            self.period,
            self.est,
            self.autopilot,
            self.limiter,
            self.ladder,
            self.failsafes,
            self.recorder,
            self._perf,
            lambda: self._cpu_now(),  # read late: the cycle's instruments are set below
            self._say,
        )
        self.engagement = Engagement(
            cfg,
            self.params,
            self.autopilot,
            self.validator,
            self.flight,
            self.recorder,
            self.live,
            self._plan,
            self.clock.now,
            self._say,
        )
        self.staleness = sf.LAND
        self.t_boot = None
        self.t_next_hb = -math.inf
        self.cycles = 0
        self._reanchor = False
        self._handlers = {**self.autopilot.handlers(), **self.pose.handlers()}
        # the cycle's instruments (a manual clock charges no CPU time and no switches)
        self._cpu_now = getattr(self.clock, "cpu_now", None) or (lambda: 0.0)
        self._cpu0 = 0.0
        self._usage = getattr(self.clock, "usage", None) or (lambda: (0, 0, 0, 0))
        self._usage0 = (0, 0, 0, 0)
        self._rx_count = 0
        self._rx_ahead = 0  # messages decoded while waiting for the cycle (wait_receiving)

    def _load_params(self):
        """``--params FILE`` (QuadrotorParams as JSON), else the scenario's controller params."""
        from se23gen.sim import scenarios

        if self.cfg.params_path:
            from se23gen.model import QuadrotorParams

            try:
                return QuadrotorParams(**json.loads(Path(self.cfg.params_path).read_text()))
            except (OSError, ValueError, TypeError) as exc:
                raise FlyError(f"--params {self.cfg.params_path}: {exc}") from exc
        return scenarios.make(self.cfg.scenario).controller_params

    def _open_link(self):
        cfg = self.cfg
        signing = None
        if cfg.signing_key:
            try:
                signing = mio.SigningConfig.from_file(cfg.signing_key, link_id=0)
            except mio.SigningError as exc:
                raise FlyError(str(exc)) from None
            if signing.store is not None and signing.store.error:
                self._say(signing.store.error)
        try:
            return mio.open_link(cfg.connect, *cfg.own_ids, clock=self.clock, signing=signing)
        except Exception as exc:  # noqa: BLE001
            raise FlyError(f"--connect {cfg.connect}: cannot open ({exc})") from exc

    def _plan(self):
        """The flight's (mission, geofence) from the estimate, for the controller under test
        (``ctrl`` as it is then: tests wrap it before the flight)."""
        return plan_flight(
            self.cfg, self.params, self.ref, self.ctrl, self.est.p.copy(), self.period,
            self.backend, self.fence_margin_m, self.tilt_max_deg, self._perf,
        )  # fmt: skip

    # ---- the flight as seen from outside -------------------------------------------------

    @property
    def state(self) -> int:
        return self.engagement.state

    @property
    def exit_reason(self) -> str:
        return self.engagement.exit_reason

    @property
    def exit_code(self) -> int:
        return self.engagement.exit_code

    @property
    def mission(self) -> Mission | None:
        return self.flight.mission

    @property
    def t_mission0(self) -> float | None:
        return self.flight.t_mission0

    @property
    def t_track(self) -> list:
        return self.flight.t_track

    @property
    def mode_requests(self) -> int:
        return self.autopilot.mode_requests

    @property
    def land_requests(self) -> int:
        return self.autopilot.land_requests

    @property
    def log(self) -> np.ndarray:
        return self.recorder.log

    @property
    def n_log(self) -> int:
        return self.recorder.n_log

    def summary(self) -> dict:
        return summary_of(self)

    def write_log(self, path) -> None:
        config = {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in self.cfg.__dict__.items()
            if k != "signing_key"
        }
        self.recorder.write(path, self.summary(), config)

    # ---- small helpers ------------------------------------------------------------------

    def _say(self, text: str) -> None:
        if not self.cfg.quiet:
            print(f"se23gen fly: {text}", file=sys.stderr, flush=True)

    def _on_watchdog(self, gap: float) -> None:
        # called from the watchdog thread or the loop: only flags and blocks sends
        self.link.block_sends()

    def _on_stall(self, gap: float) -> None:
        # called from the loop (Watchdog.kick): the machine or this process stopped
        self._say(
            f"stall: the loop did not run for {gap * 1e3:.0f} ms (the machine or this "
            "process was stopped, not the loop hung); counted, stream kept"
        )

    # ---- receive and send ---------------------------------------------------------------

    def _receive(self) -> int:
        """Decode and dispatch what has arrived; returns how many messages."""
        # on datagram links nothing but HEARTBEAT counts until the autopilot's address is
        # known (then the link accepts that address only)
        tr = self.link.transport
        unlocked = getattr(tr, "datagram", False) and tr.locked_peer is None
        got = self.link.poll()
        for rx in got:
            name = rx.msg.get_type()
            if unlocked and name != "HEARTBEAT":
                unlocked = tr.locked_peer is None
                if unlocked:
                    continue
            h = self._handlers.get(name)
            if h is None:
                continue
            try:
                h(rx.msg, rx)
            except Exception:  # noqa: BLE001 - a malformed message is dropped, never raised
                self.validator.reject("handler_error")
        return len(got)

    def wait_receiving(self, deadline: float) -> None:
        """Wait for ``deadline`` and decode what arrives meanwhile (module docstring,
        "Timing"): block on the link until the clock's spin window, then poll it while
        spinning until ``RX_LAST_S`` before the deadline, then spin to it.  Messages are
        stamped on receipt either way; the cycle counts them (``rx_messages``).  A manual
        clock just sleeps to the deadline."""
        clock = self.clock
        if getattr(clock, "kind", "") != "monotonic":
            clock.sleep_until(deadline)
            return
        try:
            spin_s = float(getattr(clock, "spin_s", 0.0))
            block_until = deadline - spin_s
            while (rest := block_until - clock.now()) > 0:
                if self.link.wait(rest):
                    self._rx_ahead += self._receive()
            poll_until = deadline - RX_LAST_S
            while clock.now() < poll_until:
                self._rx_ahead += self._receive()
                yield_cpu()
        except Exception as exc:  # noqa: BLE001 - as in cycle(): stop commanding, safely
            self._halt_on_internal_error(clock.now(), exc)
        clock.sleep_until(deadline)

    def _heartbeat(self, now: float) -> None:
        if now < self.t_next_hb:
            return
        P = HEARTBEAT_PERIOD_S
        self.t_next_hb = now + P if self.t_next_hb == -math.inf else self.t_next_hb + P
        if self.t_next_hb < now:
            self.t_next_hb = now + P
        status = mavlink.MAV_STATE_ACTIVE
        if self.failsafes.count or self.state in (FAILSAFE_LAND, STOPPED):
            status = mavlink.MAV_STATE_CRITICAL
        self.link.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, status, 3
            )
        )
        self.link.refresh_signing_time()
        if self.cycles > 0:
            self.link.save_signing_state()
            gc.collect(0)

    def _send(self, now: float, u):
        """Guard and send the cycle's setpoint while streaming: (u sent, normalised thrust)."""
        if u is None or self.state not in STREAMING:
            return u, math.nan
        R = self.est.R
        u = self.limiter.limit(u, R) if self.state != PRESTREAM and u[0] > 0 else u
        if not np.isfinite(u).all():
            u = self.limiter.level(R)
        self.est.f_cmd = float(u[0]) if self.autopilot.armed else 0.0
        self.est.w_cmd = u[1:4].copy()
        return u, self._send_setpoint(now, u)

    def _send_setpoint(self, now: float, u: np.ndarray) -> float:
        """Send (f N, w FLU) as SET_ATTITUDE_TARGET; returns the normalised thrust sent."""
        thrust_map = self.engagement.thrust_map
        thr = thrust_map.to_normalised(float(u[0])) if thrust_map else 0.0
        wf = mio.frd_from_body(u[1:4])
        tb = int((now - self.t_boot) * 1000) & 0xFFFFFFFF
        msg = mavlink.MAVLink_set_attitude_target_message(
            tb,
            self.autopilot.target[0],
            self.autopilot.target[1],
            mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            [1.0, 0.0, 0.0, 0.0],
            float(wf[0]),
            float(wf[1]),
            float(wf[2]),
            thr,
        )
        if self.link.send(msg):
            self.recorder.record_send(self.clock.now())
        return thr

    # ---- the cycle ----------------------------------------------------------------------

    def cycle(self) -> int:
        """One period of the loop; returns the state (never raises)."""
        now = self.clock.now()
        self._cpu0 = self._cpu_now()
        self._usage0 = self._usage()
        try:
            return self._cycle(now)
        except Exception as exc:  # noqa: BLE001 - last resort: stop commanding, safely
            self._halt_on_internal_error(now, exc)
            return self.state

    def _halt_on_internal_error(self, now: float, exc: Exception) -> None:
        """The last resort of the loop's own code: block the stream, halt (exit code 3)."""
        self.link.block_sends()
        self.engagement.halt(now, f"internal error: {type(exc).__name__}: {exc}", 3)

    def tick(self) -> None:  # lockstep actor interface
        self.cycle()

    def _cycle(self, now: float) -> int:
        if self.t_boot is None:
            self.t_boot = now
            self.engagement.begin(now)
        self.live.advance(now)
        self._watch(now)
        perf = self._perf
        p0 = perf()
        self._rx_count = self._rx_ahead + self._receive()
        self._rx_ahead = 0
        self.est.predict(now)
        p1 = perf()
        age = now - self.est.t_sample if self.est.valid else math.inf
        self.staleness = sf.staleness_level(age, self.pose_period)
        self._heartbeat(now)
        st = self.state
        out = self.engagement.step(now, self.staleness)
        if out.restart_at is not None:  # the set-up took long: restart the schedule
            now = out.restart_at
            self._reanchor = True
        p2 = perf()
        u, thr = self._send(now, out.u)
        p3 = perf()
        self._account(now, st, out, u, thr, age, (p1 - p0, p2 - p1, p3 - p2))
        self.cycles += 1
        return self.state

    def _watch(self, now: float) -> None:
        """The watchdog: armed while streaming; a hung loop's verdict stops the stream."""
        wd = self.watchdog
        if self.state in STREAMING and not wd.armed:
            wd.arm()
        if wd.check(now) and self.state not in (STOPPED, DONE, ABORTED):
            why = f"watchdog: loop hung {wd.trip_gap * 1e3:.0f} ms (watched time, less steal)"
            if wd.trip_where:
                self._say(f"watchdog: the loop was at {wd.trip_where}")
            self.engagement.halt(now, why, 4, "; stream stopped")
        wd.kick()

    def _account(self, now, st, out, u, thr, age, sections) -> None:
        """The cycle's compute, CPU time and usage; its log row."""
        compute = self.clock.now() - now
        compute_cpu = self._cpu_now() - self._cpu0
        nivcsw, nvcsw, minflt, majflt = self._usage()
        u0 = self._usage0
        usage = (nivcsw - u0[0], nvcsw - u0[1], minflt - u0[2] + majflt - u0[3])
        if st in STREAMING:  # (not the set-up cycle that starts the stream)
            self.recorder.record_compute(compute, compute_cpu, self.period)
        t0 = self.t_mission0
        self.recorder.row(
            t=now - (self.t_boot or now),
            t_mission=now - t0 if t0 is not None else math.nan,
            state=st,
            phase=self.flight.phase_index,
            staleness=self.staleness,
            out=out,
            compute=compute,
            age=age,
            thr=thr,
            x18=self.est.state18() if self.est.valid else None,
            u=u,
            compute_cpu=compute_cpu,
            sections=sections,
            rx_messages=self._rx_count,
            usage=usage,
        )

    # ---- real-time loop -----------------------------------------------------------------

    def request_stop(self) -> None:
        """First call: land now (or abort on the ground); second call: stop commanding."""
        self.engagement.request_stop(self.clock.now())

    def run(self) -> dict:
        """The fixed-rate loop until the flight ends; returns the summary."""
        clock = self.clock
        period = self.period
        if self.cfg.cpu is not None:
            self._say(f"placement: {sf.pin_to_cpu(self.cfg.cpu)}")
        if self.cfg.realtime:
            self._say(f"scheduling: {sf.realtime_priority(fifo=not self.cfg.spin)}")
        runq = None
        if self.cfg.watchdog_thread:
            if self.watchdog.steal is not None:
                # the loop thread's run-queue wait counts as taken away, like steal
                runq = sf.RunQueueWait()
                steal = self.watchdog.steal
                self.watchdog.steal = lambda: steal() + runq()
            self.watchdog.start()
        gc.collect()
        gc.freeze()
        gc.disable()
        steal0 = sf.machine_steal_s()
        try:
            t_next = clock.now()
            while self.state not in TERMINAL:
                self.wait_receiving(t_next)
                self.cycle()
                t_next += period
                now = clock.now()
                if self._reanchor:
                    self._reanchor = False
                    t_next = now
                elif now > t_next + period:  # fell behind by more than a period: skip slots
                    n = int((now - t_next) / period)
                    self.recorder.skipped_slots += n
                    t_next += n * period
        finally:
            gc.enable()
            self.watchdog.stop()
            if runq is not None:
                runq.close()
            self.recorder.machine_steal_s = sf.machine_steal_s() - steal0
        return self.summary()


def run_fly(cfg: FlyConfig) -> int:
    """``se23gen fly``: the whole flight; prints the summary, writes JSON and the log."""
    try:
        comp = Companion(cfg)
    except FlyError as exc:
        return refuse(exc)

    def _sig(signum, frame):
        comp.request_stop()

    old = {s: signal.signal(s, _sig) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        summary = comp.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        try:
            comp.link.close()
        except Exception:  # noqa: BLE001
            pass
    report_flight(comp, summary, cfg)
    return int(summary["exit_code"])
