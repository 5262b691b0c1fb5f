"""The companion loop: a controller flown over MAVLink (``se23gen fly``, ``-m firmware_bridge``).

One fixed-rate loop (default 500 Hz) does everything, in this order, every
cycle, on an injectable monotonic clock:

1. **Receive** everything that has arrived (non-blocking), each message stamped
   on receipt, dispatched on ``msg.get_type()``; only the configured autopilot
   (default 1/1) is listened to.  Pose comes from ODOMETRY (pose in its
   ``frame_id``, velocity in its ``child_frame_id``), or LOCAL_POSITION_NED +
   ATTITUDE_QUATERNION, or ATT_POS_MOCAP; body rates from HIGHRES_IMU /
   ODOMETRY / ATTITUDE_QUATERNION.  NED / FRD are converted to the project's
   frames here (:mod:`firmware_bridge.mavlink_io`) and nowhere else.  Every
   sample goes through :class:`~firmware_bridge.safety.PoseValidator` first.
2. **Estimate**: between pose samples (100 Hz against 500 Hz) the state is
   predicted forward from the last accepted sample's validity time with the
   control model (``v' = -g e3 + f R e3 / m - R D R^T v / m``, the last
   commanded thrust f) and the gyro (``R' = R skew(w)``), in steps of at most
   one period.  Velocity: the source's when it carries one; for ATT_POS_MOCAP
   a finite difference of consecutive positions (on the sender's timestamps)
   through the first-order low-pass ``v <- v + alpha (dp/dt - v)``, alpha =
   0.19 by default (the ``realistic`` scenario's estimator: about 2 cm/s of
   noise for 1 mm of position noise at 100 Hz, and a lag of about
   T/2 + T (1 - alpha) / alpha = 48 ms).
3. **Decide** the phase (the staged engagement below) and **compute**: the
   controller's ``step(t, state18, window)`` (the generated C library through
   :func:`se23gen.runtime.make_c_controller` when it is importable and built,
   else the Python controller; only the Controller interface is used).
4. **Guard**: staleness (degraded -> level hover -> land), the fallback ladder
   (status not OK / non-finite / overrun), the geofence and the tilt limit
   (:mod:`firmware_bridge.safety`); the output is always finite and clamped.
5. **Send** SET_ATTITUDE_TARGET (type_mask 128: attitude ignored; body rates
   FRD in rad/s; thrust through the :class:`~firmware_bridge.mavlink_io.ThrustMap`),
   and HEARTBEAT at 1 Hz -- from the loop itself, never from a thread.
6. **Log** one row; kick the watchdog.

Staged engagement: wait for the autopilot's HEARTBEAT (timeout), read the
safety parameters and refuse unsafe ones (:func:`~firmware_bridge.safety.
check_autopilot_params`), wait for a valid pose, stream idle setpoints for at
least 1 s, request OFFBOARD (PX4: MAV_CMD_DO_SET_MODE, custom-mode flag, main
mode 6) or GUIDED (ArduPilot: mode 4) **once**, confirm it from HEARTBEAT
within 1 s or abort, arm, take off vertically to the trajectory's start (under
the PIV take-off controller, as the paper's flights took off under the
vehicle's default controller), hover 2 s, fly the trajectory with the
controller under test for the given duration, descend vertically, land,
disarm.  While on the ground the controllers' integral state is frozen
(``freeze_integral``, or ``reset()`` for controllers without it).  If anyone
else takes the vehicle out of OFFBOARD / GUIDED, the companion stops
commanding and never asks for the mode again.

Timing: the loop sleeps to each deadline (``MonotonicClock.sleep_until``; with
``spin`` / ``--spin`` it busy-waits instead, at nice -10), and a cycle whose
compute (wake to send) exceeds the period is a *missed deadline*; a
controller step that takes longer than the period is a *missed solve* (the
step is timed on its own; the ladder already discards a step past
``overrun_frac`` of the period).  Send intervals are measured between
consecutive sends.  Each cycle also records its thread's CPU time
(``compute_cpu_us``): on hardware, a missed deadline with little CPU time is a
preemption; under a hypervisor the time a vCPU was paused is charged as CPU
time too (seen on the 2-core VM this was measured on), so there it cannot
separate a stall from slow code.  The garbage
collector is frozen and disabled during the flight (a young-generation
collection runs once a second).  A :class:`~firmware_bridge.safety.Watchdog`
thread blocks the link's sends when the loop hangs past ``watchdog_s`` of
watched time, so a resumed loop cannot send a stale stream either; a stall of
the whole machine or process (the watcher was stopped too, or hypervisor
steal explains the gap) is counted in the summary (``stalls``) and the stream
goes on.  The timeouts that wait on the autopilot (heartbeat, parameters,
pose, mode and arming confirmation) count only the time in which the loop ran
(:class:`~firmware_bridge.safety.LiveClock`), so "no valid pose within 5 s"
means the pose source or the link failed, not that the machine stalled.

At exit: a summary (cycles, send-interval p50/p99/p99.9/max, missed deadlines,
solve time p50/p99/max of the controller under test (the track phase; the
take-off / landing PIV separately), failsafe events, position error) printed and written as
JSON, and a log (``.npz``, :data:`LOG_COLUMNS`) that ``se23gen plot-log``
turns into the paper's figures.
"""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge import safety as sf
from firmware_bridge.mavlink_io import mavlink
from se23gen.sim.sensors import rodrigues

__all__ = ["Companion", "FlyConfig", "FlyError", "LOG_COLUMNS", "run_fly"]


class FlyError(Exception):
    """A refusal before flight (bad configuration, unsafe autopilot, no link)."""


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
STREAMING = {PRESTREAM, CONFIRM_MODE, ARMING, FLYING, TOUCHDOWN, DISARMING, FAILSAFE_LAND}
TERMINAL = {DONE, ABORTED}
PHASES = ("takeoff", "hover", "track", "land")

LOG_COLUMNS = (
    [
        "t",
        "t_mission",
        "state",
        "phase",
        "staleness",
        "rung",
        "status",
        "solve_us",
        "compute_us",
        "interval_ms",
        "pose_age_ms",
        "thrust_norm",
    ]
    + ["px", "py", "pz", "vx", "vy", "vz"]
    + [f"R{i}{j}" for i in range(3) for j in range(3)]
    + ["wx", "wy", "wz"]
    + ["rpx", "rpy", "rpz", "rvx", "rvy", "rvz"]
    + [f"rR{i}{j}" for i in range(3) for j in range(3)]
    + ["rf", "rwx", "rwy", "rwz"]
    + ["f", "ux", "uy", "uz"]
    + ["compute_cpu_us", "iterations"]
    + ["receive_us", "control_us", "send_us"]  # where each cycle's compute went
    + ["rx_messages"]  # messages decoded this cycle
    # this cycle's involuntary / voluntary context switches (preempted / blocked: a lock,
    # the GIL, a blocking call) and page faults
    + ["preemptions", "blocked", "page_faults"]
)
_NCOL = len(LOG_COLUMNS)
_COL = {c: i for i, c in enumerate(LOG_COLUMNS)}
#: Pre-flight: the controller's step (p90 of 50 timed steps) must fit in this share of a period.
PREFLIGHT_STEP_FRAC = 0.5
#: A cycle-to-cycle gap counts towards the peer-wait timeouts up to this many periods
#: (at least 20 ms); a longer gap is the companion's own stall (sf.LiveClock).
LIVE_GAP_CAP_PERIODS = 4
#: The estimator's prediction takes at most this many steps per call.
PREDICT_MAX_STEPS = 64
_E3 = np.array([0.0, 0.0, 1.0])


@dataclass
class FlyConfig:
    """Options of one flight (``se23gen fly``); every field has a default."""

    connect: str = "udpin:0.0.0.0:14540"
    controller: str = "mpc"
    trajectory: str = "circle"
    duration: float = 30.0
    rate_hz: float = 500.0
    backend: str = "auto"  # auto | c | python
    signing_key: str | None = None
    json_path: str | None = None
    log_path: str | None = None  # no log unless asked (``--log FILE``)
    scenario: str = "realistic"  # whose controller params the companion believes
    params_path: str | None = None
    own_ids: tuple = (mio.COMPANION_SYSID, mio.COMPANION_COMPID)
    target_ids: tuple = (mio.AUTOPILOT_SYSID, mio.AUTOPILOT_COMPID)
    pose_source: str = "odometry"  # odometry | local | mocap
    pose_sender: tuple | None = None  # ids of the pose's sender (default: target_ids)
    pose_rate_hz: float = 100.0
    vel_alpha: float = 0.19
    thrust_poly: tuple | None = None
    tilt_max_deg: float = 35.0
    fence: tuple | None = None  # (xmin, xmax, ymin, ymax, zmin, zmax)
    takeoff_speed: float = 0.6
    land_speed: float = 0.5
    hover_s: float = 2.0
    prestream_s: float = 1.0
    heartbeat_timeout_s: float = 10.0
    param_timeout_s: float = 5.0
    pose_timeout_s: float = 5.0
    mode_confirm_s: float = 1.0
    arm_confirm_s: float = 2.0
    disarm_confirm_s: float = 3.0
    override_wait_s: float = 60.0
    failsafe_land_s: float = 30.0  # then stop commanding: the autopilot's own failsafe lands
    max_loss_timeout_s: float = 3.0
    overrun_frac: float = 0.8
    overrun_check: bool = True  # off in lockstep, where wall time means nothing
    watchdog_s: float = 0.2
    watchdog_thread: bool = True
    max_start_offset_m: float = 0.5
    realtime: bool = True  # ask for SCHED_FIFO (or a negative nice) for the loop
    spin: bool = False  # busy-wait between cycles (at nice -10, not SCHED_FIFO): see run()
    quiet: bool = False


def _check_limits(cfg: FlyConfig) -> None:
    """The safety limits and rates of a flight, before anything opens (FlyError naming them)."""
    from se23gen import validate
    from se23gen.exceptions import ConfigError

    try:
        validate.number(
            "--tilt-max", cfg.tilt_max_deg, 0.0, 90.0, lo_open=True, hi_open=True, unit="deg"
        )
        validate.number("--pose-rate", cfg.pose_rate_hz, 0.0, 1000.0, lo_open=True, unit="Hz")
        ids = tuple(cfg.target_ids)
        if len(ids) != 2:
            raise ConfigError("target_ids", "(system, component)", cfg.target_ids)
        validate.integer("--target-system", ids[0], 1, 255)
        validate.integer("--target-component", ids[1], 0, 255)
        if cfg.fence is not None:
            f = validate.vector("--fence", list(cfg.fence), 6, unit="m")
            if not (f[0] < f[1] and f[2] < f[3] and f[4] < f[5]):
                raise ConfigError("--fence", "XMIN < XMAX, YMIN < YMAX, ZMIN < ZMAX", cfg.fence)
        if cfg.thrust_poly is not None:
            validate.vector("--thrust-poly", list(cfg.thrust_poly))
    except ConfigError as exc:
        raise FlyError(str(exc)) from None


# --------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------


def make_flight_controller(name, ref, params, dt, duration, backend="auto"):
    """(controller, backend used, note) -- the generated C library when possible."""
    note = ""
    if backend in ("auto", "c"):
        try:
            from se23gen.runtime import make_c_controller

            ctrl = make_c_controller(name, ref, params, dt=dt, duration=duration)
            return ctrl, "c", note
        except Exception as exc:  # noqa: BLE001 - any failure means: not available
            if backend == "c":
                raise FlyError(
                    f"--backend c: the generated C controller {name!r} is not available "
                    f"({type(exc).__name__}: {exc})"
                ) from exc
            note = (
                f"generated C controller unavailable ({type(exc).__name__}: "
                f"{str(exc)[:120]}); flying the Python {name!r}"
            )
    from se23gen.controllers import make_controller

    return make_controller(name, ref, params, dt=dt, duration=duration), "python", note


def _freeze(ctrl, on: bool) -> None:
    """Freeze a controller's integral state (attribute) or keep it at zero (reset)."""
    if hasattr(ctrl, "freeze_integral"):
        ctrl.freeze_integral = bool(on)
    elif on:
        ctrl.reset()


# --------------------------------------------------------------------------------------
# Mission: the references of one flight
# --------------------------------------------------------------------------------------


@dataclass
class _Phase:
    name: str
    t0: float
    t1: float
    ref: object
    ctrl: object
    sampler: object


class Mission:
    """Take-off, hover, track and land references with their controllers, on one clock."""

    def __init__(self, cfg: FlyConfig, params, track_ref, track_ctrl, ground_p, psi0) -> None:
        from se23gen import reference
        from se23gen.controllers import make_controller
        from se23gen.sim.runner import WindowSampler

        dt = 1.0 / cfg.rate_hz
        s0 = track_ref.sample(0.0)
        p_start = np.array(s0.p, float)
        z_g = float(ground_p[2])
        rise = max(0.05, p_start[2] - z_g)
        T_to = max(2.0, 1.875 * rise / max(cfg.takeoff_speed, 0.05))  # peak speed ~ takeoff_speed
        g0 = np.array([p_start[0], p_start[1], z_g])
        to_ref = reference.waypoints(np.array([g0, p_start]), [0.0, T_to], yaw=psi0, params=params)
        hv_ref = reference.hover(
            position=tuple(p_start), yaw=psi0, duration=max(cfg.hover_s, 1.0), params=params
        )
        se = track_ref.sample(cfg.duration)
        p_end = np.array(se.p, float)
        drop = max(0.05, p_end[2] - z_g) + 0.15
        T_land = max(2.5, 1.875 * drop / max(cfg.land_speed, 0.05))
        l_end = np.array([p_end[0], p_end[1], z_g - 0.15])
        ld_ref = reference.waypoints(
            np.array([p_end, l_end]), [0.0, T_land], yaw=float(se.psi), params=params
        )
        self.pid = make_controller("pid", hv_ref, params, dt=dt)
        self.pid.reset()
        smp = WindowSampler
        t1 = T_to
        t2 = t1 + cfg.hover_s
        t3 = t2 + cfg.duration
        self.phases = [
            _Phase("takeoff", 0.0, t1, to_ref, self.pid, smp(to_ref, 1, self.pid.window_step)),
            _Phase("hover", t1, t2, hv_ref, self.pid, smp(hv_ref, 1, self.pid.window_step)),
            _Phase(
                "track",
                t2,
                t3,
                track_ref,
                track_ctrl,
                smp(track_ref, track_ctrl.n_stages, track_ctrl.window_step),
            ),
            _Phase(
                "land",
                t3,
                t3 + T_land + 5.0,
                ld_ref,
                self.pid,
                smp(ld_ref, 1, self.pid.window_step),
            ),
        ]
        self.T_land = T_land
        self.z_ground = z_g
        self.params = params
        self.psi0 = psi0
        self.index = 0
        self.dt = dt
        pts = np.vstack(
            [
                to_ref.stages(np.linspace(0, T_to, 50))[:, 0:3],
                track_ref.stages(np.linspace(0, cfg.duration, 400))[:, 0:3],
                ld_ref.stages(np.linspace(0, T_land, 50))[:, 0:3],
            ]
        )
        self.points = pts

    def at(self, t_m: float) -> int:
        """Phase index for mission time ``t_m`` (never goes back)."""
        i = self.index
        while i < len(self.phases) - 1 and t_m >= self.phases[i].t1:
            i += 1
        return i

    def land_now(self, p_from, t_m: float, yaw: float) -> None:
        """Replace the rest of the mission by a vertical descent from ``p_from``."""
        from se23gen import reference
        from se23gen.sim.runner import WindowSampler

        p = np.asarray(p_from, float)
        drop = max(0.05, p[2] - self.z_ground) + 0.15
        T = max(2.5, 1.875 * drop / 0.4)
        end = np.array([p[0], p[1], self.z_ground - 0.15])
        ref = reference.waypoints(np.array([p, end]), [0.0, T], yaw=yaw, params=self.params)
        ph = _Phase(
            "land", t_m, t_m + T + 5.0, ref, self.pid, WindowSampler(ref, 1, self.pid.window_step)
        )
        self.phases = self.phases[: self.index + 1] + [ph]
        self.phases[self.index].t1 = t_m
        self.T_land = T


# --------------------------------------------------------------------------------------
# State estimation
# --------------------------------------------------------------------------------------


class StateEstimator:
    """Last accepted pose, predicted forward with the model and the gyro (module docstring)."""

    def __init__(self, params, max_step: float, vel_alpha: float) -> None:
        self.m = float(params.mass)
        self.g = float(params.g)
        self.D = np.asarray(params.D, float)
        self.max_step = float(max_step)
        self.alpha = float(vel_alpha)
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.w = np.zeros(3)
        self.t = math.nan
        self.t_sample = -math.inf
        self.valid = False
        self.f_cmd = self.m * self.g
        self.w_cmd = np.zeros(3)
        self.gyro = np.zeros(3)
        self.t_gyro = -math.inf
        self._fd_prev = None
        self.v_fd = np.zeros(3)
        self.on_ground_clamp = True

    def gyro_sample(self, w: np.ndarray, t_rx: float) -> None:
        self.gyro = w
        self.t_gyro = t_rx

    def accept(self, s: sf.PoseSample, now: float) -> None:
        if s.v is None:
            # finite difference + low-pass on the sender's clock
            if self._fd_prev is None:
                self.v_fd = np.zeros(3) if not self.valid else self.v.copy()
            else:
                p0, t0 = self._fd_prev
                h = s.t_src - t0
                if 1e-4 < h < 0.5:
                    self.v_fd = self.v_fd + self.alpha * ((s.p - p0) / h - self.v_fd)
            self._fd_prev = (s.p.copy(), s.t_src)
            v = self.v_fd
        else:
            v = s.v
        self.p = s.p.copy()
        self.v = np.array(v, float)
        self.R = s.R.copy()
        if s.w is not None:
            self.gyro = s.w
            self.t_gyro = s.t_rx
        self.t = s.t_valid
        self.t_sample = s.t_valid
        self.valid = True
        self.predict(now)

    def _rates(self, now: float) -> np.ndarray:
        return self.gyro if now - self.t_gyro < 0.1 else self.w_cmd

    def predict(self, now: float) -> None:
        if not self.valid:
            return
        if now - self.t > 1.0:  # far too old to integrate: keep attitude moving only
            self.t = now - 1.0
        w = self._rates(now)
        full = (now - self.t_sample) <= 0.5
        m, g, D = self.m, self.g, self.D
        # steps of at most one period, and at most PREDICT_MAX_STEPS of them per call (a
        # late sample costs a bounded time; steps lengthen only past that span)
        max_step = max(self.max_step, (now - self.t) / PREDICT_MAX_STEPS)
        while now - self.t > 1e-9:
            h = min(max_step, now - self.t)
            R = self.R
            if full:
                a = (self.f_cmd / m) * R[:, 2] - (R @ (D @ (R.T @ self.v))) / m
                a[2] -= g
                self.p = self.p + self.v * h + 0.5 * h * h * a
                self.v = self.v + a * h
                if self.on_ground_clamp and self.p[2] < self._floor:
                    self.p[2] = self._floor
                    if self.v[2] < 0:
                        self.v[2] = 0.0
            self.R = R @ rodrigues(w * h)
            self.t += h
        self.w = w

    _floor = -math.inf

    def state18(self) -> np.ndarray:
        x = np.empty(18)
        x[0:3] = self.p
        x[3:6] = self.v
        x[6:15] = self.R.reshape(9)
        x[15:18] = self.w
        return x


# --------------------------------------------------------------------------------------
# The companion
# --------------------------------------------------------------------------------------


class Companion:
    """The loop (module docstring).  ``cycle()`` is one period; ``run()`` the real-time loop."""

    def __init__(self, cfg: FlyConfig, *, link=None, clock=None, params=None) -> None:
        from se23gen import reference
        from se23gen.controllers.registry import CONTROLLERS
        from se23gen.sim import scenarios

        self.cfg = cfg
        if not (math.isfinite(cfg.rate_hz) and 20.0 <= cfg.rate_hz <= 2000.0):
            raise FlyError(f"--rate = {cfg.rate_hz!r}: allowed [20, 2000] Hz")
        if not (math.isfinite(cfg.duration) and 0 < cfg.duration <= 3600):
            raise FlyError(f"--duration = {cfg.duration!r}: allowed (0, 3600] s")
        _check_limits(cfg)
        if cfg.pose_source not in ("odometry", "local", "mocap"):
            raise FlyError(f"pose source {cfg.pose_source!r}: allowed odometry | local | mocap")
        if cfg.controller not in CONTROLLERS:
            raise FlyError(f"--controller {cfg.controller!r}: allowed {', '.join(CONTROLLERS)}")
        if cfg.trajectory not in reference.TRAJECTORIES:
            raise FlyError(
                f"--trajectory {cfg.trajectory!r}: allowed {', '.join(reference.TRAJECTORIES)}"
            )
        # --spin: never sleep (spin_s = inf): the vCPU of a VM that halts between cycles
        # resumes with cold caches, and each cycle then costs about twice as much
        self.clock = clock or mio.MonotonicClock(spin_s=math.inf if cfg.spin else 2.5e-4)
        self.period = 1.0 / cfg.rate_hz
        self.pose_period = 1.0 / cfg.pose_rate_hz
        if params is None and cfg.params_path:
            from se23gen.model import QuadrotorParams

            try:
                params = QuadrotorParams(**json.loads(Path(cfg.params_path).read_text()))
            except (OSError, ValueError, TypeError) as exc:
                raise FlyError(f"--params {cfg.params_path}: {exc}") from exc
        if params is None:
            params = scenarios.make(cfg.scenario).controller_params
        self.params = params
        self.ref = reference.named(cfg.trajectory, params, cfg.duration)
        self.ctrl, self.backend, self.backend_note = make_flight_controller(
            cfg.controller, self.ref, params, self.period, cfg.duration, cfg.backend
        )
        if self.backend_note:
            self._say(self.backend_note)
        if link is None:
            signing = None
            if cfg.signing_key:
                try:
                    signing = mio.SigningConfig.from_file(cfg.signing_key, link_id=0)
                except mio.SigningError as exc:
                    raise FlyError(str(exc)) from None
                if signing.store is not None and signing.store.error:
                    self._say(signing.store.error)
            try:
                link = mio.open_link(cfg.connect, *cfg.own_ids, clock=self.clock, signing=signing)
            except Exception as exc:  # noqa: BLE001
                raise FlyError(f"--connect {cfg.connect}: cannot open ({exc})") from exc
        self.link = link
        self.target = tuple(cfg.target_ids)
        self.validator = sf.PoseValidator(source=tuple(cfg.pose_sender or cfg.target_ids))
        self.est = StateEstimator(params, self.period, cfg.vel_alpha)
        self.limiter = sf.SetpointLimiter(params, cfg.tilt_max_deg)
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
        self.live_at_state = 0.0
        self.thrust_map = None
        self.mission: Mission | None = None
        self.fence: sf.Geofence | None = None

        # autopilot view
        self.autopilot = None  # "px4" | "ardupilot"
        self.ap_type = None
        self.ap_mode = None
        self.ap_armed = False
        self.t_hb = -math.inf
        self.ap_landed_state = None
        self.t_landed_state = -math.inf
        self.ap_params: dict = {}
        self.acks: dict = {}
        self.statustexts: list = []
        self.foreign = 0

        # engagement
        self.state = CONNECT
        self.t_state = None
        self.t_boot = None
        self.mode_requests = 0
        self.arm_requests = 0
        self.disarm_requests = 0
        self.land_requests = 0
        self.engaged = False
        self.exit_reason = ""
        self.exit_code = 0
        self.t_mission0 = None
        self.t_next_hb = -math.inf
        self.t_next_param = -math.inf
        self.lpn = None
        self.aq = None
        self.staleness = sf.LAND
        self.prev_staleness = sf.FRESH
        self.phase_index = -1
        self.t_track = [math.nan, math.nan]
        self.land_detect_t = None
        self.hover_entered = False
        self.u_last_good = None
        self.du_last_good = None
        self.stop_requests = 0

        # stats and log
        n_max = int((cfg.duration + cfg.hover_s + 60.0 + 120.0) * cfg.rate_hz)
        self.log = np.full((min(n_max, 2_000_000), _NCOL), np.nan)
        self.n_log = 0
        self.cycles = 0
        self.t_last_send = None
        self.t_stream0 = None
        self._reanchor = False
        self.intervals = np.zeros(self.log.shape[0])
        self.n_int = 0
        self.solve_us = np.zeros(self.log.shape[0])
        self.n_solve = 0
        self.solve_aux_us = np.zeros(self.log.shape[0])
        self.n_solve_aux = 0
        self.missed_deadlines = 0
        self.missed_solves = 0
        self.skipped_slots = 0
        self.compute_max = 0.0
        self.compute_cpu_max = 0.0
        self._cpu_now = getattr(self.clock, "cpu_now", None) or (lambda: 0.0)
        self._perf = getattr(self.clock, "perf", None) or self.clock.now
        self._cpu0 = 0.0
        self._usage = getattr(self.clock, "usage", None) or (lambda: (0, 0, 0, 0))
        self._usage0 = (0, 0, 0, 0)
        self._usage_delta = (0, 0, 0)
        self.machine_steal_s = math.nan  # hypervisor steal over run() (both vCPUs)
        self._iterations = math.nan
        self._sections = (math.nan, math.nan, math.nan)
        self._rx_count = 0
        self.track_err2 = 0.0
        self.track_n = 0
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "ODOMETRY": self._on_odometry,
            "LOCAL_POSITION_NED": self._on_local_position,
            "ATTITUDE_QUATERNION": self._on_attitude_quaternion,
            "ATT_POS_MOCAP": self._on_mocap,
            "HIGHRES_IMU": self._on_highres_imu,
            "PARAM_VALUE": self._on_param_value,
            "COMMAND_ACK": self._on_command_ack,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "STATUSTEXT": self._on_statustext,
        }

    # ---- small helpers ----------------------------------------------------------------

    def _say(self, text: str) -> None:
        if not self.cfg.quiet:
            print(f"se23gen fly: {text}", file=sys.stderr, flush=True)

    def _set_state(self, s: int, now: float, why: str = "") -> None:
        if s != self.state:
            self.state = s
            self.t_state = now
            self.live_at_state = self.live.t
            if why:
                self._say(f"{STATE_NAMES[s]}: {why}")

    def _abort(self, now: float, why: str) -> None:
        self.exit_reason = why
        self.exit_code = 1
        self._set_state(ABORTED, now, why)

    def _from_autopilot(self, msg) -> bool:
        return (msg.get_srcSystem(), msg.get_srcComponent()) == self.target

    def _on_watchdog(self, gap: float) -> None:
        # called from the watchdog thread or the loop: only flags and blocks sends
        self.link.block_sends()

    def _on_stall(self, gap: float) -> None:
        # called from the loop (Watchdog.kick): the machine or this process stopped
        self._say(
            f"stall: the loop did not run for {gap * 1e3:.0f} ms (the machine or this "
            "process was stopped, not the loop hung); counted, stream kept"
        )

    def _waited(self) -> float:
        """Time in the current state during which the loop ran (s): see sf.LiveClock."""
        return self.live.t - self.live_at_state

    def _stall_note(self) -> str:
        x = self.live.excluded_s
        return f"; {x:.1f} s of machine stall not counted" if x >= 0.05 else ""

    # ---- handlers (receive path: never raise, validate everything) --------------------

    def _on_heartbeat(self, msg, rx) -> None:
        if not self._from_autopilot(msg):
            return
        ap = msg.autopilot
        if self.autopilot is None:
            if ap == mavlink.MAV_AUTOPILOT_PX4:
                self.autopilot = "px4"
            elif ap == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
                self.autopilot = "ardupilot"
            else:
                return
            self.ap_type = ap
            self.link.lock_peer(rx.addr)
        self.ap_mode = int(msg.custom_mode)
        self.ap_armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.t_hb = rx.t_rx

    def in_offboard(self) -> bool:
        if self.ap_mode is None:
            return False
        if self.autopilot == "px4":
            return mio.px4_mode_of(self.ap_mode)[0] == mio.PX4_MAIN_OFFBOARD
        return self.ap_mode == mio.APM_GUIDED

    def _gyro(self, w_frd, rx) -> None:
        w = mio.body_from_frd(np.asarray(w_frd, float))
        if np.isfinite(w).all() and float(np.max(np.abs(w))) < 35.0:
            self.est.gyro_sample(w, rx.t_rx)

    def _offer(self, s: sf.PoseSample) -> None:
        pred = None
        if self.est.valid and (s.t_rx - self.est.t_sample) < 0.5:
            self.est.predict(s.t_rx)
            pred = (self.est.p, self.est.v, self.est.R, self.est.t)
        ok, _ = self.validator.check(s, pred)
        if ok:
            self.est.accept(s, self.clock.now())

    def _on_odometry(self, msg, rx) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.cfg.pose_source != "odometry":
            if self._from_autopilot(msg) and msg.rollspeed == msg.rollspeed:
                self._gyro((msg.rollspeed, msg.pitchspeed, msg.yawspeed), rx)
            return
        q = np.array(msg.q, float)
        R_w, qn = _attitude_ned_frd(q)
        pos = np.array([msg.x, msg.y, msg.z], float)
        if msg.frame_id == mavlink.MAV_FRAME_LOCAL_NED:
            p = mio.world_from_ned(pos)
        elif msg.frame_id == mavlink.MAV_FRAME_LOCAL_ENU:
            p = pos
            R_w = mio.rot_from_quat(q) if qn > 0 else R_w  # ENU / FLU pose
        else:
            self.validator._reject("unsupported_frame")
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
            self.validator._reject("unsupported_frame")
            return
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], float)
        w = mio.body_from_frd(rates) if np.isfinite(rates).all() else None
        s = sf.PoseSample(
            t_rx=rx.t_rx,
            t_src=msg.time_usec * 1e-6,
            p=p,
            R=R_w,
            q_norm=qn,
            v=v,
            w=w,
            source=src,
            kind="odometry",
        )
        self._offer(s)

    def _on_local_position(self, msg, rx) -> None:
        if self.cfg.pose_source != "local":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        p = mio.world_from_ned([msg.x, msg.y, msg.z])
        v = mio.world_from_ned([msg.vx, msg.vy, msg.vz])
        aq = self.aq
        t_src = msg.time_boot_ms * 1e-3
        if aq is None or abs(aq[0] - t_src) > 0.02 or aq[3] != src:
            return
        s = sf.PoseSample(
            t_rx=rx.t_rx,
            t_src=t_src,
            p=p,
            R=aq[1],
            q_norm=aq[2],
            v=v,
            w=None,
            source=src,
            kind="local",
        )
        self._offer(s)

    def _on_attitude_quaternion(self, msg, rx) -> None:
        if not self._from_autopilot(msg):
            return
        self._gyro((msg.rollspeed, msg.pitchspeed, msg.yawspeed), rx)
        if self.cfg.pose_source == "local":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], float)
            R, qn = _attitude_ned_frd(q)
            self.aq = (
                msg.time_boot_ms * 1e-3,
                R,
                qn,
                (msg.get_srcSystem(), msg.get_srcComponent()),
            )

    def _on_mocap(self, msg, rx) -> None:
        if self.cfg.pose_source != "mocap":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        q = np.array(msg.q, float)
        R, qn = _attitude_ned_frd(q)
        p = mio.world_from_ned([msg.x, msg.y, msg.z])
        s = sf.PoseSample(
            t_rx=rx.t_rx,
            t_src=msg.time_usec * 1e-6,
            p=p,
            R=R,
            q_norm=qn,
            v=None,
            w=None,
            source=src,
            kind="mocap",
        )
        self._offer(s)

    def _on_highres_imu(self, msg, rx) -> None:
        if self._from_autopilot(msg):
            self._gyro((msg.xgyro, msg.ygyro, msg.zgyro), rx)

    def _on_param_value(self, msg, rx) -> None:
        if not self._from_autopilot(msg) or self.autopilot is None:
            return
        name = mio.param_id_str(msg.param_id)
        self.ap_params[name] = mio.decode_param(
            msg.param_value, msg.param_type, self.autopilot == "px4"
        )

    def _on_command_ack(self, msg, rx) -> None:
        if self._from_autopilot(msg):
            self.acks[int(msg.command)] = (int(msg.result), rx.t_rx)

    def _on_extended_sys_state(self, msg, rx) -> None:
        if self._from_autopilot(msg):
            self.ap_landed_state = int(msg.landed_state)
            self.t_landed_state = rx.t_rx

    def _on_statustext(self, msg, rx) -> None:
        if self._from_autopilot(msg) and len(self.statustexts) < 100:
            self.statustexts.append(str(msg.text)[:50])

    def _receive(self) -> None:
        # on datagram links nothing but HEARTBEAT counts until the autopilot's address is
        # known (then the link accepts that address only)
        tr = self.link.transport
        unlocked = getattr(tr, "datagram", False) and tr.locked_peer is None
        got = self.link.poll()
        self._rx_count = len(got)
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
                self.validator.rejected["handler_error"] = (
                    self.validator.rejected.get("handler_error", 0) + 1
                )

    # ---- commands ---------------------------------------------------------------------

    def _command(self, cmd: int, *p) -> None:
        ps = list(p) + [0.0] * (7 - len(p))
        self.link.send(
            mavlink.MAVLink_command_long_message(self.target[0], self.target[1], cmd, 0, *ps)
        )

    def _request_mode(self) -> None:
        self.mode_requests += 1
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.autopilot == "px4":
            self._command(mavlink.MAV_CMD_DO_SET_MODE, flag, mio.PX4_MAIN_OFFBOARD, 0)
        else:
            self._command(mavlink.MAV_CMD_DO_SET_MODE, flag, mio.APM_GUIDED, 0)

    def _heartbeat(self, now: float) -> None:
        if now < self.t_next_hb:
            return
        self.t_next_hb = now + 1.0 if self.t_next_hb == -math.inf else self.t_next_hb + 1.0
        if self.t_next_hb < now:
            self.t_next_hb = now + 1.0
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

    def _send_setpoint(self, now: float, u: np.ndarray) -> float:
        """Send (f N, w FLU) as SET_ATTITUDE_TARGET; returns the normalised thrust sent."""
        thr = self.thrust_map.to_normalised(float(u[0])) if self.thrust_map else 0.0
        wf = mio.frd_from_body(u[1:4])
        tb = int((now - self.t_boot) * 1000) & 0xFFFFFFFF
        msg = mavlink.MAVLink_set_attitude_target_message(
            tb,
            self.target[0],
            self.target[1],
            mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            [1.0, 0.0, 0.0, 0.0],
            float(wf[0]),
            float(wf[1]),
            float(wf[2]),
            thr,
        )
        if self.link.send(msg):
            t = self.clock.now()
            if self.t_stream0 is None:
                self.t_stream0 = t
            if self.t_last_send is not None and self.n_int < self.intervals.shape[0]:
                self.intervals[self.n_int] = t - self.t_last_send
                self.n_int += 1
            self.t_last_send = t
        return thr

    def _idle(self) -> np.ndarray:
        """Ground idle: minimum thrust, no rates (normalised thrust 0)."""
        return np.array([0.0, 0.0, 0.0, 0.0])

    # ---- set-up steps (non-blocking, on the loop's clock) ------------------------------

    def _params_step(self, now: float) -> None:
        names = (
            ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER"]
            if self.autopilot == "px4"
            else ["GUID_TIMEOUT", "GUID_OPTIONS", "MOT_THST_HOVER"]
        )
        missing = [n for n in names if n not in self.ap_params]
        if not missing:
            problems = sf.check_autopilot_params(
                self.autopilot, self.ap_params, self.cfg.max_loss_timeout_s
            )
            if problems:
                self._abort(now, "unsafe autopilot parameters: " + "; ".join(problems))
                return
            hover = self.ap_params["MPC_THR_HOVER" if self.autopilot == "px4" else "MOT_THST_HOVER"]
            w = self.params.mass * self.params.g
            if self.cfg.thrust_poly:
                self.thrust_map = mio.ThrustMap(
                    "poly", coeffs=self.cfg.thrust_poly, weight_n=w, f_max=self.params.thrust_max
                )
            else:
                self.thrust_map = mio.ThrustMap("hover", hover_thrust_norm=hover, weight_n=w)
            self._say(f"thrust: {self.thrust_map.describe()}")
            if self.cfg.pose_source == "local":
                for mid in (
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                ):
                    self._command(
                        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / self.cfg.pose_rate_hz
                    )
            self._set_state(WAIT_POSE, now)
            return
        if self._waited() > self.cfg.param_timeout_s:
            self._abort(
                now,
                f"parameters not read within {self.cfg.param_timeout_s:g} s: "
                + ", ".join(missing)
                + self._stall_note(),
            )
            return
        if now >= self.t_next_param:
            self.t_next_param = now + 0.3
            for n in missing:
                self.link.send(
                    mavlink.MAVLink_param_request_read_message(
                        self.target[0], self.target[1], n.encode("ascii"), -1
                    )
                )

    def _setup_mission(self, now: float) -> bool:
        """Build the mission from the first valid pose; False (aborted) when refused."""
        cfg = self.cfg
        p = self.est.p.copy()
        s0 = self.ref.sample(0.0)
        off = float(np.hypot(p[0] - s0.p[0], p[1] - s0.p[1]))
        if off > cfg.max_start_offset_m:
            self._abort(
                now,
                f"the vehicle is {off:.2f} m from the ground point under the "
                f"trajectory's start (allowed {cfg.max_start_offset_m:g} m)",
            )
            return False
        if p[2] > 0.3:
            self._abort(now, f"the vehicle is not on the ground (z = {p[2]:.2f} m)")
            return False
        ground = np.array([p[0], p[1], min(p[2], 0.1)])
        try:
            self.mission = Mission(cfg, self.params, self.ref, self.ctrl, ground, float(s0.psi))
        except Exception as exc:  # noqa: BLE001
            self._abort(now, f"cannot plan the flight: {exc}")
            return False
        self.est._floor = float(ground[2])
        if cfg.fence is not None:
            f = np.asarray(cfg.fence, float)
            self.fence = sf.Geofence(lo=f[[0, 2, 4]], hi=f[[1, 3, 5]])
        else:
            self.fence = sf.Geofence.around(self.mission.points)
        if not all(self.fence.contains(q) for q in self.mission.points):
            self._abort(now, "the planned flight leaves the geofence")
            return False
        # pre-flight timing of the controller under test (also warms it up)
        from se23gen.sim.runner import WindowSampler

        smp = WindowSampler(self.ref, self.ctrl.n_stages, self.ctrl.window_step)
        x = np.zeros(18)
        st = self.ref.sample(0.0).stage()
        x[0:6] = st[0:6]
        x[6:15] = st[6:15]
        times = []
        for k in range(60):
            w = smp(k * self.period)
            t0 = time.perf_counter()
            self.ctrl.step(k * self.period, x, w)
            times.append(time.perf_counter() - t0)
        self.ctrl.reset()
        p90 = float(np.percentile(times[10:], 90))
        budget = PREFLIGHT_STEP_FRAC * self.period  # the rest of the cycle needs the other half
        if cfg.overrun_check and p90 > budget:
            self._abort(
                now,
                f"controller {cfg.controller!r} ({self.backend}) takes {p90 * 1e3:.2f} ms per "
                f"step (p90), more than {PREFLIGHT_STEP_FRAC:.0%} of the "
                f"{self.period * 1e3:.2f} ms period; use the generated C backend or --rate <= "
                f"{int(PREFLIGHT_STEP_FRAC / p90)} Hz",
            )
            return False
        self.mission.pid.step(0.0, x, self.mission.phases[1].sampler(0.0))
        self.mission.pid.reset()
        return True

    # ---- the cycle --------------------------------------------------------------------

    def cycle(self) -> int:
        """One period of the loop; returns the state (never raises)."""
        now = self.clock.now()
        self._cpu0 = self._cpu_now()
        self._usage0 = self._usage()
        try:
            return self._cycle(now)
        except Exception as exc:  # noqa: BLE001 - last resort: stop commanding, safely
            self.exit_reason = f"internal error: {type(exc).__name__}: {exc}"
            self.exit_code = 3
            self.link.block_sends()
            self._set_state(STOPPED, now, self.exit_reason)
            return self.state

    def tick(self) -> None:  # lockstep actor interface
        self.cycle()

    def _cycle(self, now: float) -> int:
        cfg = self.cfg
        if self.t_boot is None:
            self.t_boot = now
            self.t_state = now
        self.live.advance(now)
        # hung loop: the watchdog's verdict (armed only while streaming)
        if self.state in STREAMING and not self.watchdog.armed:
            self.watchdog.arm()
        if self.watchdog.check(now) and self.state not in (STOPPED, DONE, ABORTED):
            self.exit_reason = (
                f"watchdog: loop hung {self.watchdog.trip_gap * 1e3:.0f} ms "
                "(watched time, less steal)"
            )
            if self.watchdog.trip_where:
                self._say(f"watchdog: the loop was at {self.watchdog.trip_where}")
            self.exit_code = 4
            self._set_state(STOPPED, now, self.exit_reason + "; stream stopped")
        self.watchdog.kick()
        self._iterations = math.nan
        perf = self._perf
        p0 = perf()
        self._receive()
        self.est.predict(now)
        p1 = perf()
        age = now - self.est.t_sample if self.est.valid else math.inf
        self.staleness = sf.staleness_level(age, self.pose_period)
        self._heartbeat(now)
        st = self.state
        u = None
        status = -1
        solve = math.nan
        ref_stage = None
        rung = sf.RUNG_NONE

        if st == CONNECT:
            if self.autopilot is not None:
                self._say(f"autopilot {self.autopilot} at {self.target[0]}/{self.target[1]}")
                self._set_state(PARAMS, now)
            elif self._waited() > cfg.heartbeat_timeout_s:
                self._abort(
                    now,
                    f"no HEARTBEAT from {self.target[0]}/{self.target[1]} within "
                    f"{cfg.heartbeat_timeout_s:g} s{self._stall_note()}",
                )
        elif st == PARAMS:
            self._params_step(now)
        elif st == WAIT_POSE:
            if self.staleness == sf.FRESH and self.validator.accepted >= 5:
                if self._setup_mission(self.clock.now()):
                    self._set_state(PRESTREAM, self.clock.now(), "streaming idle setpoints")
                    now = self.clock.now()
                    self._reanchor = True  # the set-up took long: restart the schedule
            elif self._waited() > cfg.pose_timeout_s:
                self._abort(
                    now,
                    f"no valid pose within {cfg.pose_timeout_s:g} s "
                    f"(rejected: {self.validator.rejected}{self._stall_note()})",
                )
        elif st in (PRESTREAM, CONFIRM_MODE, ARMING):
            u = self._idle()
            if self.staleness >= sf.HOVER:
                self._abort(now, "pose lost before take-off")
                u = None
            elif st == PRESTREAM:
                if self.t_stream0 is not None and now - self.t_stream0 >= cfg.prestream_s + 1e-6:
                    self._request_mode()
                    self._set_state(CONFIRM_MODE, now, "OFFBOARD/GUIDED requested")
            elif st == CONFIRM_MODE:
                if self.in_offboard() and self.t_hb > self.t_state:
                    self.engaged = True
                    self.arm_requests += 1
                    self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                    self._set_state(ARMING, now, "mode confirmed; arming")
                elif self._waited() > cfg.mode_confirm_s:
                    self._abort(
                        now,
                        f"mode not confirmed by HEARTBEAT within {cfg.mode_confirm_s:g} s"
                        + self._stall_note(),
                    )
                    u = None
            elif st == ARMING:
                if not self.in_offboard():
                    self._override(now)
                    u = None
                elif self.ap_armed:
                    self.t_mission0 = now
                    self._set_state(FLYING, now, "armed; taking off")
                elif self._waited() > cfg.arm_confirm_s:
                    self._abort(
                        now, f"not armed within {cfg.arm_confirm_s:g} s{self._stall_note()}"
                    )
                    u = None
                elif self._waited() > 0.5 * self.arm_requests and self.arm_requests < 3:
                    self.arm_requests += 1
                    self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if self.state in (FLYING, FAILSAFE_LAND, TOUCHDOWN, DISARMING) and self.state == st:
            if not self.in_offboard() and self.state != DISARMING:
                self._override(now)
            elif self.state == FLYING:
                u, status, solve, ref_stage, rung = self._fly(now)
            elif self.state == FAILSAFE_LAND:
                u = self._failsafe_land(now)
            elif self.state == TOUCHDOWN:
                u = self._idle()
                if now - self.t_state > 0.5:
                    self.disarm_requests += 1
                    self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
                    self._set_state(DISARMING, now, "landed; disarming")
            elif self.state == DISARMING:
                u = self._idle()
                if not self.ap_armed:
                    self.exit_reason = self.exit_reason or "flight complete"
                    self._set_state(DONE, now, "disarmed")
                    u = None
                elif self._waited() > cfg.disarm_confirm_s:
                    self._abort(now, "not disarmed after landing" + self._stall_note())
                    u = None
                elif self._waited() > 0.5 * self.disarm_requests and self.disarm_requests < 5:
                    self.disarm_requests += 1
                    self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        elif self.state in (OVERRIDE, STOPPED):
            if not self.ap_armed and now - self.t_state > 0.5:
                self.exit_reason = self.exit_reason or "vehicle disarmed"
                self._set_state(DONE, now)
            elif now - self.t_state > cfg.override_wait_s:
                self._set_state(DONE, now, "gave up waiting for the vehicle to disarm")

        thr = math.nan
        p2 = perf()
        if u is not None and self.state in STREAMING:
            R = self.est.R
            u = self.limiter.limit(u, R) if self.state != PRESTREAM and u[0] > 0 else u
            if not np.isfinite(u).all():
                u = self.limiter.level(R)
            self.est.f_cmd = float(u[0]) if self.ap_armed else 0.0
            self.est.w_cmd = u[1:4].copy()
            thr = self._send_setpoint(now, u)
        p3 = perf()
        self._sections = (p1 - p0, p2 - p1, p3 - p2)
        t_done = self.clock.now()
        compute = t_done - now
        compute_cpu = self._cpu_now() - self._cpu0
        nivcsw, nvcsw, minflt, majflt = self._usage()
        u0 = self._usage0
        self._usage_delta = (nivcsw - u0[0], nvcsw - u0[1], minflt - u0[2] + majflt - u0[3])
        if st in STREAMING:  # (not the set-up cycle that starts the stream)
            if compute > self.period:
                self.missed_deadlines += 1
            self.compute_max = max(self.compute_max, compute)
            self.compute_cpu_max = max(self.compute_cpu_max, compute_cpu)
        self._log_row(now, st, status, solve, compute, age, thr, ref_stage, u, rung, compute_cpu)
        self.cycles += 1
        return self.state

    def _override(self, now: float) -> None:
        if self.state == FAILSAFE_LAND:
            self.exit_reason += "; handed over to the autopilot"
            self._set_state(OVERRIDE, now, "autopilot took over; no longer commanding")
            return
        self.exit_reason = "vehicle taken out of OFFBOARD/GUIDED by someone else"
        self._set_state(OVERRIDE, now, self.exit_reason + "; no longer commanding")

    # ---- flight -----------------------------------------------------------------------

    def _fly(self, now: float):
        cfg = self.cfg
        mis = self.mission
        t_m = now - self.t_mission0
        i = mis.at(t_m)
        if i != mis.index:
            mis.index = i
            ph = mis.phases[i]
            if ph.name == "track":
                self.ctrl.reset()
                self.t_track[0] = now
            elif mis.phases[i - 1].name == "track":
                self.t_track[1] = now
            self._say(f"phase {ph.name} at t = {t_m:.2f} s")
        ph = mis.phases[i]
        self.phase_index = PHASES.index(ph.name)
        t_ph = t_m - ph.t0
        x = self.est.state18()
        window = ph.sampler(t_ph + ph.ref.start)
        ref_stage = window[0]

        # on the ground: integral frozen
        landed_ap = (
            self.ap_landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            and now - self.t_landed_state < 1.0
        )
        near_ground = x[2] < mis.z_ground + 0.03 and abs(x[5]) < 0.15
        on_ground = near_ground and (
            landed_ap or self.ap_landed_state is None or ph.name in ("takeoff", "land")
        )
        if ph.name in ("takeoff", "land"):
            _freeze(ph.ctrl, on_ground)

        # geofence
        if not self.fence.contains(x[0:3]) and ph.name != "land":
            self.failsafes.add("geofence", now, p=[float(v) for v in x[0:3]])
            inside = self.fence.clamp(x[0:3], inset=0.3)
            mis.land_now(inside, t_m, yaw=_yaw(x[6:15]))
            self._say("geofence breach: landing")
            return self._fly(now)

        # staleness
        lvl = self.staleness
        if lvl >= sf.HOVER and self.prev_staleness < sf.HOVER:
            self.failsafes.add("pose_stale_hover", now)
            self._say("pose older than 0.5 s: level hover")
        self.prev_staleness = lvl
        if lvl >= sf.LAND:
            self.failsafes.add("pose_stale_land", now)
            self._enter_failsafe_land(now, "pose older than 2 s")
            return self._failsafe_land(now), -1, math.nan, ref_stage, sf.RUNG_LAND

        t0 = self._perf()
        try:
            u, info = ph.ctrl.step(t_ph, x, window)
            status = int(info.status)
            # logged: a slow step with the usual iteration count was slowed down, not
            # given more work
            self._iterations = float(info.iterations)
        except Exception:  # noqa: BLE001 - a controller exception is a failed solve
            u, status = None, 99
        solve = self._perf() - t0
        if solve > self.period:
            self.missed_solves += 1
        if ph.name == "track":  # the controller under test
            if self.n_solve < self.solve_us.shape[0]:
                self.solve_us[self.n_solve] = solve * 1e6
                self.n_solve += 1
        elif self.n_solve_aux < self.solve_aux_us.shape[0]:  # take-off / hover / landing PIV
            self.solve_aux_us[self.n_solve_aux] = solve * 1e6
            self.n_solve_aux += 1
        finite = u is not None and np.shape(u) == (4,) and bool(np.isfinite(u).all())
        overrun = cfg.overrun_check and solve > cfg.overrun_frac * self.period
        ok = status == 0 and finite and not overrun
        reason = (
            ""
            if ok
            else ("overrun" if overrun else ("non_finite" if not finite else f"status_{status}"))
        )
        rung, entered = self.ladder.update(ok, now, reason)
        if entered:
            self.failsafes.add(f"ladder_{sf.RUNG_NAMES[rung]}", now, reason=reason)
        if ok:
            u = np.asarray(u, float)
            self.u_last_good = u.copy()
            self.du_last_good = (window[0, 15:19] - u, window[0, 6:15].copy())
        elif rung == sf.RUNG_SHIFTED:
            if finite and status not in (2, 99):
                u = np.asarray(u, float)  # the controller's own shifted previous solution
            elif self.du_last_good is not None:
                du, _ = self.du_last_good
                u = window[0, 15:19] - du  # previous correction on the current reference
            else:
                u = self.limiter.level(x[6:15].reshape(3, 3))
        elif rung == sf.RUNG_HOVER:
            u = self.limiter.level(x[6:15].reshape(3, 3))
        else:
            self._enter_failsafe_land(now, "fallback ladder: controller failing")
            return self._failsafe_land(now), status, solve, ref_stage, rung

        if lvl == sf.HOVER:
            u = self.limiter.level(x[6:15].reshape(3, 3))
        if ph.name == "track" and lvl <= sf.DEGRADED:
            e = x[0:3] - ref_stage[0:3]
            self.track_err2 += float(e @ e)
            self.track_n += 1
        if ph.name == "land":
            if (
                t_ph > 1.0
                and near_ground
                and (landed_ap or self.ap_landed_state is None or t_ph > mis.T_land)
            ):
                if self.land_detect_t is None:
                    self.land_detect_t = now
                elif now - self.land_detect_t > 0.25:
                    if math.isnan(self.t_track[1]):
                        self.t_track[1] = now
                    self._set_state(TOUCHDOWN, now, "touchdown")
                    return self._idle(), status, solve, ref_stage, rung
            else:
                self.land_detect_t = None
            if t_ph > ph.t1 - ph.t0:
                self._set_state(TOUCHDOWN, now, "landing timed out near the ground")
                return self._idle(), status, solve, ref_stage, rung
        if on_ground and ph.name == "land":
            u = np.array([0.0, 0.0, 0.0, 0.0])
        return u, status, solve, ref_stage, rung

    def _enter_failsafe_land(self, now: float, why: str) -> None:
        if self.state != FAILSAFE_LAND:
            self._set_state(FAILSAFE_LAND, now, f"{why}: asking the autopilot to land")
            self.land_requests += 1
            self._command(mavlink.MAV_CMD_NAV_LAND)
            self.exit_reason = f"failsafe land ({why})"

    def _failsafe_land(self, now: float) -> np.ndarray:
        """Level, slowly descending setpoints until the autopilot takes over or it lands."""
        landed = (
            self.ap_landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            and now - self.t_landed_state < 1.0
        )
        if landed:
            self._set_state(TOUCHDOWN, now, "landed (autopilot's landed state)")
            return self._idle()
        if self.state == FAILSAFE_LAND and now - self.t_state > self.cfg.failsafe_land_s:
            self.exit_code = 5
            self.exit_reason += "; not landed in time, stream stopped"
            self._set_state(STOPPED, now, "failsafe land timed out: stopping the stream")
            return None
        hover = self.params.mass * self.params.g
        return self.limiter.level(self.est.R, thrust=0.92 * hover)

    # ---- log and summary --------------------------------------------------------------

    def _log_row(
        self, now, st, status, solve, compute, age, thr, ref_stage, u, rung, compute_cpu
    ) -> None:
        i = self.n_log
        if i >= self.log.shape[0]:
            return
        row = self.log[i]
        t_m = now - self.t_mission0 if self.t_mission0 is not None else math.nan
        iv = self.intervals[self.n_int - 1] * 1e3 if self.n_int else math.nan
        row[0:12] = (
            now - (self.t_boot or now),
            t_m,
            st,
            self.phase_index,
            self.staleness,
            rung,
            status,
            solve * 1e6,
            compute * 1e6,
            iv,
            age * 1e3,
            thr,
        )
        if self.est.valid:
            row[12:30] = self.est.state18()
        if ref_stage is not None:
            row[30:49] = ref_stage
        if u is not None:
            row[49:53] = u
        row[_COL["compute_cpu_us"]] = compute_cpu * 1e6
        row[_COL["iterations"]] = self._iterations
        rx, ctl, tx = self._sections
        row[_COL["receive_us"]] = rx * 1e6
        row[_COL["control_us"]] = ctl * 1e6
        row[_COL["send_us"]] = tx * 1e6
        row[_COL["rx_messages"]] = self._rx_count
        row[_COL["preemptions"]], row[_COL["blocked"]], row[_COL["page_faults"]] = self._usage_delta
        self.n_log = i + 1

    def summary(self) -> dict:
        iv = self.intervals[: self.n_int] * 1e3
        sv = self.solve_us[: self.n_solve]  # the controller under test (track phase)
        sa = self.solve_aux_us[: self.n_solve_aux]  # the take-off / hover / landing PIV

        def pct(a, q):
            return float(np.percentile(a, q)) if a.size else math.nan

        return {
            "cycles": int(self.cycles),
            "rate_hz": self.cfg.rate_hz,
            "interval_p50_ms": pct(iv, 50),
            "interval_p99_ms": pct(iv, 99),
            "interval_p999_ms": pct(iv, 99.9),
            "interval_max_ms": float(iv.max()) if iv.size else math.nan,
            "missed_deadlines": int(self.missed_deadlines),
            "missed_solves": int(self.missed_solves),
            "skipped_slots": int(self.skipped_slots),
            "compute_max_ms": self.compute_max * 1e3,
            "compute_cpu_max_ms": self.compute_cpu_max * 1e3,
            "machine_steal_ms": self.machine_steal_s * 1e3,
            "stalls": int(self.watchdog.stalls),
            "stall_max_ms": self.watchdog.stall_max_s * 1e3,
            "stall_total_ms": self.watchdog.stall_total_s * 1e3,
            "live_excluded_ms": self.live.excluded_s * 1e3,
            "solve_us_p50": pct(sv, 50),
            "solve_us_p99": pct(sv, 99),
            "solve_us_max": float(sv.max()) if sv.size else math.nan,
            "solve_aux_us_p50": pct(sa, 50),
            "solve_aux_us_p99": pct(sa, 99),
            "solve_aux_us_max": float(sa.max()) if sa.size else math.nan,
            "failsafe_events": int(self.failsafes.count),
            "failsafe_kinds": dict(self.failsafes.kinds),
            "pos_err_rms_m": (
                math.sqrt(self.track_err2 / self.track_n) if self.track_n else math.nan
            ),
            "pos_err_source": "companion estimate against the reference, track phase",
            "controller": self.cfg.controller,
            "backend": self.backend,
            "trajectory": self.cfg.trajectory,
            "duration": self.cfg.duration,
            "autopilot": self.autopilot,
            "state": STATE_NAMES[self.state],
            "exit_reason": self.exit_reason,
            "exit_code": int(self.exit_code),
            "mode_requests": int(self.mode_requests),
            "pose_accepted": int(self.validator.accepted),
            "pose_rejected": dict(self.validator.rejected),
            "ladder_entries": {sf.RUNG_NAMES[k]: v for k, v in self.ladder.entries.items()},
            "tilt_limited": int(self.limiter.tilt_limited),
            "link": dict(self.link.counters),
            "t_track_start_mono": self.t_track[0],
            "t_track_end_mono": self.t_track[1],
            "sends": int(self.n_int + (1 if self.t_last_send is not None else 0)),
            "clock": getattr(self.clock, "kind", type(self.clock).__name__),
        }

    def write_log(self, path) -> None:
        n = self.n_log
        meta = {
            "columns": LOG_COLUMNS,
            "summary": self.summary(),
            "phases": PHASES,
            "streaming_states": sorted(STREAMING),
            "states": STATE_NAMES,
            "config": {
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in self.cfg.__dict__.items()
                if k != "signing_key"
            },
        }
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            log=self.log[:n],
            meta=json.dumps(meta, default=str),
            intervals_ms=self.intervals[: self.n_int] * 1e3,
            solve_us=self.solve_us[: self.n_solve],
            solve_aux_us=self.solve_aux_us[: self.n_solve_aux],
        )

    # ---- real-time loop ---------------------------------------------------------------

    def request_stop(self) -> None:
        """First call: land now (or abort on the ground); second call: stop commanding."""
        self.stop_requests += 1
        now = self.clock.now()
        if self.stop_requests >= 2 or self.state not in (FLYING,):
            if self.state in STREAMING or self.state in (CONNECT, PARAMS, WAIT_POSE):
                self.exit_reason = "stopped by signal"
                self.exit_code = 130
                self._set_state(STOPPED if self.engaged else ABORTED, now, "stopped by signal")
            return
        if self.mission is not None and self.t_mission0 is not None:
            t_m = now - self.t_mission0
            if self.mission.phases[self.mission.index].name != "land":
                self.mission.land_now(self.est.p.copy(), t_m, yaw=_yaw(self.est.R.reshape(9)))
                self._say("stop requested: landing")

    def run(self) -> dict:
        """The fixed-rate loop until the flight ends; returns the summary."""
        clock = self.clock
        period = self.period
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
                clock.sleep_until(t_next)
                self.cycle()
                t_next += period
                now = clock.now()
                if self._reanchor:
                    self._reanchor = False
                    t_next = now
                elif now > t_next + period:  # fell behind by more than a period: skip slots
                    n = int((now - t_next) / period)
                    self.skipped_slots += n
                    t_next += n * period
        finally:
            gc.enable()
            self.watchdog.stop()
            if runq is not None:
                runq.close()
            self.machine_steal_s = sf.machine_steal_s() - steal0
        return self.summary()


def _attitude_ned_frd(q) -> tuple[np.ndarray, float]:
    """World attitude of a NED/FRD quaternion, and its norm for the validator
    (which rejects a quaternion that is not unit); NaN for a non-finite one."""
    qn = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
    R = mio.world_rot_from_quat_ned_frd(q) if qn > 0 else np.full((3, 3), math.nan)
    return R, qn


def _yaw(R9) -> float:
    R = np.asarray(R9, float).reshape(3, 3)
    return math.atan2(R[1, 0], R[0, 0])


def print_summary(s: dict, file=None) -> None:
    file = sys.stdout if file is None else file  # (bound late: stdout may be replaced)
    print(
        f"se23gen fly: {s['state']} ({s['exit_reason'] or 'ok'}): {s['cycles']} cycles at "
        f"{s['rate_hz']:g} Hz; send interval p50 {s['interval_p50_ms']:.3f} ms, p99 "
        f"{s['interval_p99_ms']:.3f} ms, p99.9 {s['interval_p999_ms']:.3f} ms, max "
        f"{s['interval_max_ms']:.3f} ms; missed deadlines {s['missed_deadlines']}, missed "
        f"solves {s['missed_solves']}; solve "
        f"p50 {s['solve_us_p50']:.1f} us, p99 {s['solve_us_p99']:.1f} us, max "
        f"{s['solve_us_max']:.1f} us ({s['controller']}, "
        f"{s['backend']}); failsafe events {s['failsafe_events']}; position error RMS "
        f"{s['pos_err_rms_m']:.4f} m"
        + (
            f"; stalls {s['stalls']} (max {s['stall_max_ms']:.0f} ms, counted, stream kept)"
            if s.get("stalls")
            else ""
        )
        + (
            f"; hypervisor steal during the flight {s['machine_steal_ms']:.0f} ms"
            if math.isfinite(s.get("machine_steal_ms", math.nan))
            else ""
        ),
        file=file,
        flush=True,
    )


def _finite_or_null(x):
    """The summary with NaN / inf as JSON null (strict JSON: what jq and browsers read)."""
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_or_null(v) for v in x]
    if isinstance(x, float | np.floating) and not math.isfinite(x):
        return None
    return x


def report_flight(comp: Companion, summary: dict, cfg: FlyConfig) -> None:
    """Print the exit summary, write it as JSON and write the log (as configured).

    A path that cannot be written after the flight (it was checked before) never
    loses the results: the JSON and the log then go to rescue files in the
    temporary directory, named on standard error.
    """
    import tempfile

    print_summary(summary)
    text = json.dumps(_finite_or_null(summary), indent=2, default=float, allow_nan=False) + "\n"
    if cfg.json_path:
        try:
            Path(cfg.json_path).parent.mkdir(parents=True, exist_ok=True)
            Path(cfg.json_path).write_text(text)
        except OSError as exc:
            fd, rescued = tempfile.mkstemp(prefix="se23gen-rescued-", suffix="-fly.json")
            with open(fd, "w") as fh:
                fh.write(text)
            print(
                f"se23gen fly: --json {cfg.json_path}: cannot write ({exc.strerror or exc}); "
                f"the summary was saved to {rescued}",
                file=sys.stderr,
            )
    if cfg.log_path:
        try:
            comp.write_log(cfg.log_path)
            print(f"se23gen fly: log written to {cfg.log_path}", file=sys.stderr)
        except OSError as exc:
            fd, rescued = tempfile.mkstemp(prefix="se23gen-rescued-", suffix="-fly.npz")
            os.close(fd)
            comp.write_log(rescued)
            print(
                f"se23gen fly: --log {cfg.log_path}: cannot write ({exc.strerror or exc}); "
                f"the log was saved to {rescued}",
                file=sys.stderr,
            )


def run_fly(cfg: FlyConfig) -> int:
    """``se23gen fly``: the whole flight; prints the summary, writes JSON and the log."""
    try:
        comp = Companion(cfg)
    except FlyError as exc:
        print(f"se23gen fly: error: {exc}", file=sys.stderr)
        return 2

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
