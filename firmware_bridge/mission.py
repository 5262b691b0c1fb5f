"""What one flight flies: its references and controllers, phase by phase, and its set-up.

A flight is four phases on one mission clock (zero at arming): **take-off**
vertically from the ground point under the trajectory's start, **hover** there
(``hover_s``), **track** the trajectory with the controller under test for the
flight's duration, **land** vertically from the trajectory's end.  Take-off,
hover and landing fly the PIV controller, as the paper's flights took off under
the vehicle's default controller; their references are minimum-snap moves at
rest at both ends (:func:`se23gen.reference.waypoints`) and a hover.  A stop
request or a geofence breach replaces the rest of the mission by a vertical
descent from where the vehicle is (:meth:`Mission.land_now`).

:func:`plan_flight` is the set-up on the first valid pose: it refuses a
vehicle off the start or not on the ground, a plan that leaves the geofence and
a controller whose step does not fit in half a period (``PREFLIGHT_STEP_FRAC``).
:func:`make_flight_controller` gives the generated C controller when it is
importable and built (:func:`se23gen.runtime.make_c_controller`), else the
Python one; only the Controller interface is used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from firmware_bridge import safety as sf
from firmware_bridge.fly_config import FlyConfig, FlyError

__all__ = [
    "PHASES",
    "RAMP_ACCEL",
    "RAMP_START_SPEED",
    "PREFLIGHT_STEP_FRAC",
    "Mission",
    "Phase",
    "freeze_integral",
    "make_flight_controller",
    "flight_limits",
    "hand_limits",
    "plan_flight",
    "track_reference",
]

PHASES = ("takeoff", "hover", "track", "land")
#: Pre-flight: the controller's step (p90 of 50 timed steps) must fit in this share of a period.
PREFLIGHT_STEP_FRAC = 0.5
#: A move of d metres at speed v takes T = MOVE_TIME_PER_SPEED d / v.  15/8 is the peak-to-mean
#: speed ratio of a minimum-jerk (quintic) rest-to-rest move, so v was meant as the peak
#: speed; the references are minimum-snap (septic, ratio 35/16): their peak is 7/6 of v.
MOVE_TIME_PER_SPEED = 1.875
#: Landings aim this far (m) below the ground: the reference keeps descending through
#: touchdown, so the vehicle settles on the ground (and the land detector sees it resting)
#: instead of hovering just above a ground height the estimate knows to a few cm.
LAND_BELOW_GROUND_M = 0.15
#: Unplanned descents (a stop request, a geofence breach) start from wherever the vehicle
#: is, at this fixed speed (m/s), slower than the planned landing's default 0.5 m/s and
#: independent of ``--land-speed``.
UNPLANNED_LAND_SPEED = 0.4
#: A trajectory starting faster than this (m/s) is entered from rest (track_reference; a
#: slower start, e.g. the 0.21 m/s of the default circle, is a step the controllers absorb) ...
RAMP_START_SPEED = 0.5
#: ... over a ramp whose clock acceleration adds at most this (m/s^2) along the path.
RAMP_ACCEL = 1.5
#: Shortest moves: distance (m), speed (m/s), take-off and landing times (s).
MIN_MOVE_M, MIN_SPEED, TAKEOFF_MIN_S, LAND_MIN_S = 0.05, 0.05, 2.0, 2.5
#: The land phase lasts this long past its reference (s), to settle and be detected;
#: after it the landing has timed out near the ground.
LAND_SETTLE_S = 5.0
#: The vehicle must start within this height (m) of the ground; the ground is taken
#: at the start pose's height, at most this (m).
ON_GROUND_MAX_Z, GROUND_MAX_Z = 0.3, 0.1


def track_reference(trajectory: str, params, duration: float, drag_aware: bool = False):
    """The track phase's reference: the named trajectory (drag-aware for a controller whose
    model carries drag), entered from rest when it starts at speed (the aggressive ones:
    :func:`se23gen.reference.ramped`, over ``RAMP_PEAK_RATE |v_r(0)| / RAMP_ACCEL`` s, at
    least 1 s), since the vehicle arrives hovering; returns ``(ref, note)`` (note empty
    when not ramped)."""
    from se23gen import reference

    ref = reference.named(trajectory, params, duration, drag_aware=drag_aware)
    speed = float(np.linalg.norm(ref.sample(ref.start).v))
    if speed <= RAMP_START_SPEED:
        return ref, ""
    from se23gen.reference._ramp import RAMP_PEAK_RATE

    T = max(1.0, RAMP_PEAK_RATE * speed / RAMP_ACCEL)
    note = f"track: {trajectory} starts at {speed:.2f} m/s: entered from rest over {T:.2f} s"
    return reference.ramped(ref, T), note


#: The limits of a flight whose scenario has no constraints: tilt (deg), fence margin (m).
DEFAULT_TILT_MAX_DEG, DEFAULT_FENCE_MARGIN_M = 35.0, 1.0


def flight_limits(cfg: FlyConfig, ref, period: float) -> tuple[float, float, str]:
    """The bridge's tilt limit (deg) and geofence margin (m) around the planned flight:
    ``--tilt-max`` when given, else 35 deg; for a scenario with constraints (aggressive)
    its own, derived from the track reference as the simulator derives them
    (:meth:`se23gen.sim.constraints.ConstraintSpec.derive`: peak tilt + margin, the
    fence margin) -- the last line of defence may not refuse what the scenario asks
    for.  Returns ``(tilt_max_deg, fence_margin_m, note)``."""
    from se23gen.sim import scenarios

    spec = scenarios.make(cfg.scenario).constraints
    if spec is None:
        tilt = DEFAULT_TILT_MAX_DEG if cfg.tilt_max_deg is None else cfg.tilt_max_deg
        return tilt, DEFAULT_FENCE_MARGIN_M, ""
    c = spec.derive(ref, cfg.duration, period)
    tilt = c.tilt_max_deg if cfg.tilt_max_deg is None else cfg.tilt_max_deg
    note = (
        f"limits: scenario {cfg.scenario}: tilt limit {tilt:.1f} deg, geofence "
        f"{spec.fence_margin_m:g} m around the flight"
    )
    return tilt, spec.fence_margin_m, note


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


def freeze_integral(ctrl, on: bool) -> None:
    """Freeze a controller's integral state (attribute) or keep it at zero (reset)."""
    if hasattr(ctrl, "freeze_integral"):
        ctrl.freeze_integral = bool(on)
    elif on:
        ctrl.reset()


@dataclass
class Phase:
    """One phase: mission times ``[t0, t1)``, its reference, controller and window sampler."""

    name: str
    t0: float
    t1: float
    ref: object
    ctrl: object
    sampler: object


def _move_time(distance: float, speed: float, shortest: float) -> float:
    return max(shortest, MOVE_TIME_PER_SPEED * distance / max(speed, MIN_SPEED))


def _descent(p_top, z_ground: float, speed: float, yaw: float, params):
    """(reference, duration): a vertical descent from ``p_top`` to below the ground."""
    from se23gen import reference

    p = np.asarray(p_top, float)
    drop = max(MIN_MOVE_M, p[2] - z_ground) + LAND_BELOW_GROUND_M
    T = _move_time(drop, speed, LAND_MIN_S)
    end = np.array([p[0], p[1], z_ground - LAND_BELOW_GROUND_M])
    return reference.waypoints(np.array([p, end]), [0.0, T], yaw=yaw, params=params), T


class Mission:
    """Take-off, hover, track and land references with their controllers, on one clock."""

    def __init__(self, cfg: FlyConfig, params, track_ref, track_ctrl, ground_p, psi0) -> None:
        from se23gen import reference
        from se23gen.controllers import make_controller
        from se23gen.sim.runner import WindowSampler

        dt = 1.0 / cfg.rate_hz
        p_start = np.array(track_ref.sample(0.0).p, float)
        z_g = float(ground_p[2])
        rise = max(MIN_MOVE_M, p_start[2] - z_g)
        T_to = _move_time(rise, cfg.takeoff_speed, TAKEOFF_MIN_S)
        g0 = np.array([p_start[0], p_start[1], z_g])
        to_ref = reference.waypoints(np.array([g0, p_start]), [0.0, T_to], yaw=psi0, params=params)
        hv_ref = reference.hover(
            position=tuple(p_start), yaw=psi0, duration=max(cfg.hover_s, 1.0), params=params
        )
        se = track_ref.sample(cfg.duration)
        ld_ref, T_land = _descent(se.p, z_g, cfg.land_speed, float(se.psi), params)
        self.pid = make_controller("pid", hv_ref, params, dt=dt)
        self.pid.reset()
        t1 = T_to
        t2 = t1 + cfg.hover_s
        t3 = t2 + cfg.duration
        self.phases = [
            self._pid_phase("takeoff", 0.0, t1, to_ref),
            self._pid_phase("hover", t1, t2, hv_ref),
            Phase(
                "track",
                t2,
                t3,
                track_ref,
                track_ctrl,
                WindowSampler.of(track_ref, track_ctrl),
            ),
            self._pid_phase("land", t3, t3 + T_land + LAND_SETTLE_S, ld_ref),
        ]
        self.T_land = T_land
        self.z_ground = z_g
        self.params = params
        self.psi0 = psi0
        self.index = 0
        self.dt = dt
        self.points = np.vstack(
            [
                to_ref.stages(np.linspace(0, T_to, 50))[:, 0:3],
                track_ref.stages(np.linspace(0, cfg.duration, 400))[:, 0:3],
                ld_ref.stages(np.linspace(0, T_land, 50))[:, 0:3],
            ]
        )

    def _pid_phase(self, name: str, t0: float, t1: float, ref) -> Phase:
        from se23gen.sim.runner import WindowSampler

        return Phase(name, t0, t1, ref, self.pid, WindowSampler(ref, 1, self.pid.window_step))

    def at(self, t_m: float) -> int:
        """Phase index for mission time ``t_m`` (never goes back)."""
        i = self.index
        while i < len(self.phases) - 1 and t_m >= self.phases[i].t1:
            i += 1
        return i

    def land_now(self, p_from, t_m: float, yaw: float) -> None:
        """Replace the rest of the mission by a vertical descent from ``p_from``."""
        ref, T = _descent(p_from, self.z_ground, UNPLANNED_LAND_SPEED, yaw, self.params)
        ph = self._pid_phase("land", t_m, t_m + T + LAND_SETTLE_S, ref)
        self.phases = self.phases[: self.index + 1] + [ph]
        self.phases[self.index].t1 = t_m
        self.T_land = T


def plan_flight(
    cfg: FlyConfig, params, ref, ctrl, p, period: float, backend: str,
    fence_margin_m: float = DEFAULT_FENCE_MARGIN_M, tilt_max_deg: float | None = None,
    perf=None,
):  # fmt: skip
    """(mission, geofence) for a vehicle at ``p``, or FlyError saying why not (module docstring).

    A controller that takes stage constraints (``accepts_constraints``: ``mpc-preview``)
    is given the geofence and ``tilt_max_deg`` (the limiter's) as its own limits
    (:func:`hand_limits`), so it plans inside what the bridge enforces last.
    Also times the controller under test (which warms it up) on ``perf`` (the
    companion's compute timer: ``time.perf_counter`` in a real flight, the manual
    clock's in lockstep, where the check cannot depend on the machine's load) and
    warms up the PIV.
    """
    s0 = ref.sample(0.0)
    off = float(np.hypot(p[0] - s0.p[0], p[1] - s0.p[1]))
    if off > cfg.max_start_offset_m:
        raise FlyError(
            f"the vehicle is {off:.2f} m from the ground point under the "
            f"trajectory's start (allowed {cfg.max_start_offset_m:g} m)"
        )
    if p[2] > ON_GROUND_MAX_Z:
        raise FlyError(f"the vehicle is not on the ground (z = {p[2]:.2f} m)")
    ground = np.array([p[0], p[1], min(p[2], GROUND_MAX_Z)])
    try:
        mission = Mission(cfg, params, ref, ctrl, ground, float(s0.psi))
    except Exception as exc:  # noqa: BLE001
        raise FlyError(f"cannot plan the flight: {exc}") from exc
    if cfg.fence is not None:
        f = np.asarray(cfg.fence, float)
        fence = sf.Geofence(lo=f[[0, 2, 4]], hi=f[[1, 3, 5]])
    else:
        margin = fence_margin_m
        fence = sf.Geofence.around(mission.points, margin_xy=margin, margin_up=margin)
    if not all(fence.contains(q) for q in mission.points):
        raise FlyError("the planned flight leaves the geofence")
    hand_limits(ctrl, fence, tilt_max_deg)
    x = np.zeros(18)  # at rest on the reference's start
    st = ref.sample(0.0).stage()
    x[0:6] = st[0:6]
    x[6:15] = st[6:15]
    p90 = _step_time_p90(ctrl, ref, x, period, perf or time.perf_counter)
    budget = PREFLIGHT_STEP_FRAC * period  # the rest of the cycle needs the other half
    if cfg.overrun_check and p90 > budget:
        raise FlyError(
            f"controller {cfg.controller!r} ({backend}) takes {p90 * 1e3:.2f} ms per "
            f"step (p90), more than {PREFLIGHT_STEP_FRAC:.0%} of the "
            f"{period * 1e3:.2f} ms period; use the generated C backend or --rate <= "
            f"{int(PREFLIGHT_STEP_FRAC / p90)} Hz"
        )
    mission.pid.step(0.0, x, mission.phases[1].sampler(0.0))
    mission.pid.reset()
    return mission, fence


def hand_limits(ctrl, fence, tilt_max_deg: float | None) -> bool:
    """Give a controller that takes stage constraints (``accepts_constraints``) the
    bridge's geofence box (its bottom face the floor) and tilt limit, the protocol the
    simulator follows (:meth:`se23gen.sim.Constraints.stage_limits`); the bridge's own
    checks stay the last line of defence.  Returns whether the controller took them;
    FlyError when it refuses them (a limit outside its config's range)."""
    if not getattr(ctrl, "accepts_constraints", False):
        return False
    limits = {
        "fence_lower": tuple(float(v) for v in fence.lo),
        "fence_upper": tuple(float(v) for v in fence.hi),
        "floor": float(fence.lo[2]),
    }
    if tilt_max_deg is not None:
        limits["tilt_max_deg"] = float(tilt_max_deg)
    try:
        ctrl.set_constraints(limits)
    except Exception as exc:  # noqa: BLE001
        name = type(ctrl).__name__
        raise FlyError(f"controller {name} refused the flight's limits: {exc}") from exc
    return True


def _step_time_p90(ctrl, ref, x, period: float, perf) -> float:
    """p90 of the controller's step time over 50 steps on ``perf`` (after 10 to warm
    up); the controller is reset afterwards."""
    from se23gen.sim.runner import WindowSampler

    smp = WindowSampler.of(ref, ctrl)
    times = []
    for k in range(60):
        w = smp(k * period)
        t0 = perf()
        ctrl.step(k * period, x, w)
        times.append(perf() - t0)
    ctrl.reset()
    return float(np.percentile(times[10:], 90))
