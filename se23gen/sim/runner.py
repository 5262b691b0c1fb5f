"""Closed-loop simulation of one controller on one reference under one scenario.

:func:`simulate` runs the loop at the scenario's control period dt::

    measure -> controller.step(t, measured_state, window) -> vehicle (delay, saturate, plant)

* the window is ``ref.window(t, controller.n_stages, controller.window_step)``,
  evaluated each step from the reference's vectorised stage Function (the same
  mapped Function ``Reference.window`` uses, through a pre-bound
  ``Function.buffer``: identical numbers, ~5 us for 11 stages instead of ~45 us);
  a fresh copy goes to the controller every step;
* the vehicle is :class:`se23gen.sim.vehicle.Vehicle` without a ground: its
  measurement (:class:`se23gen.sim.sensors.Sensor`: pose at the pose rate,
  held; velocity estimator; gyro; noise drawn up front from the seed), its
  delay line of ``delay_steps`` commands, started full of the initial
  reference input (f_r, w_r), its saturation to its own limits (thrust in
  [thrust_min, thrust_max], |w_i| <= rate_max; the commanded u is recorded
  unsaturated, and ``bound_violations`` counts commands outside the limits),
  and the plant, one fused RK4 Function call per period with the scenario's
  gust as f_ext.

The parts: :func:`_check_run` (the arguments), :class:`_Phases` (hover, then
tracking), :class:`_Records` (the per-step arrays), :func:`_fly` (the loop)
and :func:`_end_diverged` (the last state's check).

Hover phase.  With ``scenario.hover_start_s > 0`` the run begins with
``hover_steps`` steps of ``hover_controller`` on a hover reference at the
trajectory's start point ``ref.sample(0).p`` and yaw ``ref.sample(0).psi``
(hover clock from 0); then the controller under test is reset and flies the
trajectory with its clock starting at 0.  Recorded times are on the trajectory
clock, so hover rows have t < 0.

Initial state: the first stage of the reference flown first (the hover point
or the trajectory at t = 0) plus the scenario's initial errors
(p_r + dp, v_r + dv, R_r exp(skew(dth))), body rates w_r.

Divergence: before each controller call the true state is checked; a
non-finite state or a position error |p - p_r| > 2 m records that step (with no
command: u = NaN, status -1) and stops the run with ``diverged = True``.

Errors in :meth:`SimResult.metrics` are ground truth (the true plant state
against the reference), over the tracking phase only.

Constraints: when the scenario has ``constraints`` (a
:class:`~se23gen.sim.constraints.ConstraintSpec`), the run's geofence and tilt
limit are derived from the reference flown and the tracked duration
(:meth:`ConstraintSpec.derive`) and kept in :attr:`SimResult.constraints`; the
metrics then add the violations of the tracking rows
(:func:`se23gen.sim.constraints.violations`, keys ``VIOLATION_FIELDS``) and the
constraints themselves.  Without constraints the metrics are exactly
``METRIC_FIELDS``.  The run's constraints go to the controller under test when it
takes them (the protocol: ``controller.accepts_constraints`` true and
``controller.set_constraints(limits)``, given :meth:`Constraints.stage_limits`:
the fence box, the floor = its bottom and the tilt limit), before the run starts, so
an MPC with linearised stage constraints flies inside them; the bridge's geofence
and tilt limit stay the last line of defence.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from se23gen import reference as reference_mod
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.model import NX_PLANT
from se23gen.reference import STAGE_SIZE, Reference
from se23gen.sim.constraints import Constraints, violations
from se23gen.sim.scenarios import Scenario
from se23gen.sim.vehicle import Gust, Vehicle

__all__ = [
    "DIVERGENCE_POS_ERR_M",
    "METRIC_FIELDS",
    "STATUS_NOT_RUN",
    "SimResult",
    "WindowSampler",
    "attitude_error_deg",
    "simulate",
]

#: Position error (m) above which a run is declared diverged.
DIVERGENCE_POS_ERR_M = 2.0
#: Status recorded for a step on which no controller ran (the diverged last row).
STATUS_NOT_RUN = -1
#: Slack of the bound-violation count.
BOUND_SLACK = 1e-9
#: Keys of :meth:`SimResult.metrics`, in order.
METRIC_FIELDS = (
    "controller",
    "trajectory",
    "scenario",
    "backend",
    "dt",
    "duration",
    "pos_err_rms_m",
    "pos_err_ss_m",
    "pos_err_max_m",
    "vel_err_ss_mps",
    "att_err_ss_deg",
    "solve_time_us_median",
    "solve_time_us_p99",
    "bound_violations",
    "diverged",
)


class WindowSampler:
    """``ref.window(t, n_stages, h)`` through a pre-bound buffer of the same mapped Function.

    ``sampler(t)`` returns a new (n_stages, 19) array equal to
    ``ref.window(t, n_stages, h)`` (same Function, same times t + h k), or, with
    ``offsets`` (n_stages increasing times from 0: a non-uniform prediction grid),
    the stages at t + offsets.  :meth:`of` samples for a controller (its
    ``window_offsets`` when it has them, else ``n_stages`` at ``window_step``).
    """

    def __init__(self, ref: Reference, n_stages: int, h: float, offsets=None) -> None:
        if isinstance(n_stages, bool) or int(n_stages) != n_stages or n_stages < 1:
            raise ConfigError("controller.n_stages", "an integer >= 1", n_stages)
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise ConfigError("controller.window_step", "a finite step > 0 s", h)
        n = int(n_stages)
        self.n_stages = n
        self.h = float(h)
        if offsets is None:
            self._offsets = self.h * np.arange(n)
        else:
            o = np.asarray(offsets, dtype=float)
            if o.shape != (n,) or o[0] != 0.0 or not np.all(np.diff(o) > 0):
                raise ConfigError(
                    "controller.window_offsets", f"{n} increasing times from 0 s", offsets
                )
            self._offsets = o.copy()
        self._ts = np.zeros(n)
        self._out = np.zeros((n, STAGE_SIZE))
        fn = ref.stage_function().map(n)
        buf, ev = fn.buffer()
        buf.set_arg(0, memoryview(self._ts))
        buf.set_res(0, memoryview(self._out))
        self._fn = fn
        self._buf = buf
        self._eval = ev

    @classmethod
    def of(cls, ref: Reference, controller) -> WindowSampler:
        """The window of ``controller`` (the rule of controllers.base: ``window_offsets``
        when the controller has them, else ``n_stages`` at ``window_step``)."""
        offsets = getattr(controller, "window_offsets", None)
        return cls(ref, controller.n_stages, controller.window_step, offsets)

    def __call__(self, t: float) -> np.ndarray:
        np.add(self._offsets, t, out=self._ts)
        self._eval()
        return self._out.copy()


def attitude_error_deg(R: np.ndarray, R_r: np.ndarray) -> np.ndarray:
    """Angle (deg) of R^T R_r for stacks of row-major 9-vectors or (n, 3, 3) matrices."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    R_r = np.asarray(R_r, dtype=float).reshape(-1, 3, 3)
    M = np.einsum("nji,njk->nik", R, R_r)
    cos = 0.5 * (M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2] - 1.0)
    anti = 0.5 * np.stack(
        [M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1
    )
    return np.degrees(np.arctan2(np.linalg.norm(anti, axis=1), cos))


@dataclass(frozen=True, eq=False)
class SimResult:
    """Per-step record of a run (n rows; hover rows first, then tracking rows).

    Arrays: ``t`` (n,) trajectory clock (hover rows negative); ``state`` (n, 18)
    true plant state at t; ``ref`` (n, 19) reference stage at t (the window's
    first stage); ``u`` (n, 4) commanded input; ``u_applied`` (n, 4) what the
    plant received over [t, t + dt) (delayed, saturated); ``f_ext`` (n, 3)
    external force over that period; ``measured`` (n, 18) what the controller
    saw; ``status`` (n,) int (StepInfo status, -1 = no step); ``solve_time_s``,
    ``iterations`` (n,) from StepInfo; ``step_time_s`` (n,) wall time of the
    controller call; ``tracking`` (n,) bool, False in the hover phase.
    ``final_state`` (18,) is the state after the last recorded step (NaN if the
    run stopped on divergence).  ``limits`` = (thrust_min, thrust_max, rate_max)
    of the plant, for bound violations.  ``constraints``: the run's geofence and
    tilt limit (module docstring), or None.
    """

    t: np.ndarray
    state: np.ndarray
    ref: np.ndarray
    u: np.ndarray
    status: np.ndarray
    solve_time_s: np.ndarray
    iterations: np.ndarray
    tracking: np.ndarray
    controller: str
    trajectory: str
    scenario: str
    dt: float
    duration: float
    limits: tuple
    diverged: bool = False
    backend: str = "python"
    measured: np.ndarray | None = None
    u_applied: np.ndarray | None = None
    f_ext: np.ndarray | None = None
    step_time_s: np.ndarray | None = None
    final_state: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    constraints: Constraints | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def pos_err(self) -> np.ndarray:
        """|p - p_r| (m) per row."""
        return np.linalg.norm(self.state[:, 0:3] - self.ref[:, 0:3], axis=1)

    @property
    def vel_err(self) -> np.ndarray:
        """|v - v_r| (m/s) per row."""
        return np.linalg.norm(self.state[:, 3:6] - self.ref[:, 3:6], axis=1)

    @property
    def att_err_deg(self) -> np.ndarray:
        """Angle of R^T R_r (deg) per row."""
        return attitude_error_deg(self.state[:, 6:15], self.ref[:, 6:15])

    def bound_violation_mask(self) -> np.ndarray:
        """Rows whose commanded u is outside the limits (+-1e-9), among rows with a step."""
        fmin, fmax, rmax = self.limits
        u = self.u
        with np.errstate(invalid="ignore"):
            inside = (
                (u[:, 0] >= fmin - BOUND_SLACK)
                & (u[:, 0] <= fmax + BOUND_SLACK)
                & np.all(np.abs(u[:, 1:4]) <= np.asarray(rmax) + BOUND_SLACK, axis=1)
            )
        return (self.status != STATUS_NOT_RUN) & ~inside

    def metrics(self) -> dict:
        """The per-run summary (SI units; errors are ground truth, tracking rows only).

        ``ss`` = mean over the last third (the final max(1, n // 3) of the n
        tracking rows); rms and max over all tracking rows; rows with a
        non-finite state are left out of the error statistics (and make the
        run diverged).  Solve times (us) and bound violations count the
        controller-under-test's steps.  With :attr:`constraints`, the keys of
        ``VIOLATION_FIELDS`` follow (ground truth over the tracking rows with a
        finite state; percentages of all tracking rows), then ``constraints``
        (their dict).
        """
        tr = np.asarray(self.tracking, dtype=bool)
        st = self.state[tr]
        rf = self.ref[tr]
        finite = np.all(np.isfinite(st), axis=1)
        pe = np.linalg.norm(st[:, 0:3] - rf[:, 0:3], axis=1)
        ve = np.linalg.norm(st[:, 3:6] - rf[:, 3:6], axis=1)
        ae = attitude_error_deg(st[:, 6:15], rf[:, 6:15]) if len(st) else np.zeros(0)
        n = len(st)
        last = np.zeros(n, dtype=bool)
        if n:
            last[n - max(1, n // 3) :] = True

        def mean(x, mask):
            sel = x[mask & finite]
            return float(np.mean(sel)) if sel.size else math.nan

        pe_f = pe[finite]
        with np.errstate(invalid="ignore"):
            blown = bool(np.any(~finite) or np.any(pe_f > DIVERGENCE_POS_ERR_M))
        ran = tr & (self.status != STATUS_NOT_RUN)
        solve_us = 1e6 * np.asarray(self.solve_time_s, dtype=float)[ran]
        out = {
            "controller": str(self.controller),
            "trajectory": str(self.trajectory),
            "scenario": str(self.scenario),
            "backend": str(self.backend),
            "dt": float(self.dt),
            "duration": float(self.duration),
            "pos_err_rms_m": float(np.sqrt(np.mean(pe_f**2))) if pe_f.size else math.nan,
            "pos_err_ss_m": mean(pe, last),
            "pos_err_max_m": float(np.max(pe_f)) if pe_f.size else math.nan,
            "vel_err_ss_mps": mean(ve, last),
            "att_err_ss_deg": mean(ae, last),
            "solve_time_us_median": float(np.median(solve_us)) if solve_us.size else math.nan,
            "solve_time_us_p99": float(np.percentile(solve_us, 99)) if solve_us.size else math.nan,
            "bound_violations": int(np.count_nonzero(self.bound_violation_mask() & tr)),
            "diverged": bool(self.diverged or blown),
        }
        if self.constraints is not None:
            out |= violations(self.constraints, st[:, 0:3], st[:, 6:15], self.dt, n_samples=n)
            out["constraints"] = self.constraints.to_dict()
        return out


def _check_controller(field_name: str, c) -> None:
    for attr in ("step", "reset", "n_stages", "window_step", "name"):
        if not hasattr(c, attr):
            raise ConfigError(
                field_name,
                "a controller (se23gen.controllers.base.Controller)",
                type(c).__name__,
                f"missing attribute {attr!r}",
            )


def _initial_state(stage: np.ndarray, sc: Scenario) -> np.ndarray:
    x = np.zeros(NX_PLANT)
    x[0:3] = stage[0:3] + np.asarray(sc.init_pos_offset_m)
    x[3:6] = stage[3:6] + np.asarray(sc.init_vel_offset_mps)
    R_r = stage[6:15].reshape(3, 3)
    x[6:15] = (R_r @ so3_exp(np.asarray(sc.init_att_offset_rad))).reshape(9)
    x[15:18] = stage[16:19]
    return x


def _check_run(controller, ref, scenario, duration, seed, hover_controller) -> tuple:
    """(duration, tracking steps, hover steps) of a valid run, else ConfigError."""
    _check_controller("simulate.controller", controller)
    if not isinstance(ref, Reference):
        raise ConfigError("simulate.ref", "a se23gen.reference.Reference", type(ref).__name__)
    if not isinstance(scenario, Scenario):
        raise ConfigError("simulate.scenario", "a se23gen.sim.Scenario", type(scenario).__name__)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError("simulate.seed", "an integer >= 0 (every run is seeded)", seed)
    dt = scenario.dt
    try:
        dur = float(duration)
    except (TypeError, ValueError) as exc:
        raise ConfigError("simulate.duration", "a finite duration >= dt (s)", duration) from exc
    if not (math.isfinite(dur) and dur >= dt * (1 - 1e-9)):
        raise ConfigError("simulate.duration", f"a finite duration >= dt = {dt:g} s", duration)
    n_hover = scenario.hover_steps
    if n_hover > 0:
        if hover_controller is None:
            raise ConfigError(
                "simulate.hover_controller",
                "a controller (e.g. the PIV take-off controller) when scenario.hover_start_s > 0",
                None,
            )
        _check_controller("simulate.hover_controller", hover_controller)
    return dur, max(1, int(round(dur / dt))), n_hover


def _sampler(ref: Reference, controller) -> WindowSampler:
    return WindowSampler.of(ref, controller)


class _Phases:
    """Who flies when: ``n_hover`` steps of the hover controller, then the controller under test.

    Each phase is a (controller, :class:`WindowSampler`) pair; ``first_stage``
    is the first reference stage flown (the run's initial state and the delay
    line's fill).  The phase flown first is reset here, the tracking one when
    it takes over (:meth:`switch`).
    """

    def __init__(self, controller, ref: Reference, scenario: Scenario, hover_controller, n_hover):
        self.n_hover = n_hover
        self.tracking = (controller, _sampler(ref, controller))
        if n_hover > 0:
            s0 = ref.sample(0.0)
            hover_ref = reference_mod.hover(
                position=s0.p,
                yaw=s0.psi,
                duration=max(scenario.hover_start_s, 1.0),
                params=ref.params,
                drag_aware=ref.drag_aware,
            )
            self.hover = (hover_controller, _sampler(hover_ref, hover_controller))
        else:
            self.hover = None
        ctrl, sample = self.first()
        self.first_stage = sample(0.0)[0]
        ctrl.reset()

    def first(self):
        return self.tracking if self.hover is None else self.hover

    def switch(self):
        """The end of the hover phase: the controller under test, reset."""
        self.tracking[0].reset()
        return self.tracking


class _Records:
    """The per-step arrays of :class:`SimResult`, n rows."""

    def __init__(self, n: int, n_hover: int, f_ext: np.ndarray) -> None:
        self.t = np.empty(n)
        self.state = np.empty((n, NX_PLANT))
        self.ref = np.empty((n, STAGE_SIZE))
        self.u = np.empty((n, 4))
        self.u_applied = np.empty((n, 4))
        self.f_ext = f_ext
        self.measured = np.empty((n, NX_PLANT))
        self.status = np.empty(n, dtype=np.int64)
        self.solve_time_s = np.empty(n)
        self.iterations = np.empty(n, dtype=np.int64)
        self.step_time_s = np.empty(n)
        self.tracking = np.zeros(n, dtype=bool)
        self.tracking[n_hover:] = True

    def no_step(self, i: int) -> None:
        """Row i ran no controller (the diverged last row)."""
        self.measured[i] = np.nan
        self.u[i] = np.nan
        self.u_applied[i] = np.nan
        self.status[i] = STATUS_NOT_RUN
        self.solve_time_s[i] = 0.0
        self.iterations[i] = 0
        self.step_time_s[i] = 0.0

    def rows(self, n: int) -> dict:
        """The first n rows of every array, as :class:`SimResult` keywords."""
        return {k: v[:n] for k, v in vars(self).items()}


def _fly(phases: _Phases, vehicle: Vehicle, rec: _Records, n_total: int) -> int | None:
    """The loop (module docstring); returns the diverged row, or None when all ran."""
    n_hover = phases.n_hover
    dt = vehicle.dt
    x = vehicle.x
    # bound once: the loop's own cost is a few microseconds a step (test_sim pins it)
    measure, actuate, advance = vehicle.sensor.measure, vehicle.actuate, vehicle.step
    t_rec, x_rec, r_rec, m_rec = rec.t, rec.state, rec.ref, rec.measured
    u_rec, ua_rec, wall_rec = rec.u, rec.u_applied, rec.step_time_s
    st_rec, sol_rec, it_rec = rec.status, rec.solve_time_s, rec.iterations
    lim = DIVERGENCE_POS_ERR_M**2
    isfinite = math.isfinite
    perf = time.perf_counter
    ctrl, sample = phases.first()
    for i in range(n_total):
        if i == n_hover and n_hover > 0:
            ctrl, sample = phases.switch()
        k = i - n_hover
        t = k * dt
        t_ctrl = t if k >= 0 else i * dt
        window = sample(t_ctrl)
        stage = window[0]
        t_rec[i] = t
        x_rec[i] = x
        r_rec[i] = stage
        e0 = x[0] - stage[0]
        e1 = x[1] - stage[1]
        e2 = x[2] - stage[2]
        if not (isfinite(x.sum()) and e0 * e0 + e1 * e1 + e2 * e2 <= lim):
            rec.no_step(i)
            return i
        meas = measure(i, x, m_rec[i])
        w0 = perf()
        u, info = ctrl.step(t_ctrl, meas, window)
        wall_rec[i] = perf() - w0
        u_rec[i] = u
        st_rec[i] = int(info.status)
        sol_rec[i] = info.solve_time_s
        it_rec[i] = info.iterations
        ua_rec[i] = actuate(u_rec[i])
        advance()
    return None


def _end_diverged(final: np.ndarray, end_stage: np.ndarray) -> bool:
    """The state after the last step is non-finite or beyond the divergence bound."""
    if not math.isfinite(final.sum()):
        return True
    return float(np.sum((final[0:3] - end_stage[0:3]) ** 2)) > DIVERGENCE_POS_ERR_M**2


def simulate(
    controller,
    ref: Reference,
    scenario: Scenario,
    duration: float,
    seed: int,
    hover_controller=None,
    *,
    backend: str = "python",
    trajectory: str | None = None,
    substeps: int | None = None,
    constraints: Constraints | None = None,
) -> SimResult:
    """Fly ``controller`` on ``ref`` for ``duration`` s (tracking) under ``scenario``.

    ``seed`` seeds every noise source (numpy ``SeedSequence``).
    ``hover_controller`` flies the hover phase (required when
    ``scenario.hover_start_s > 0``).  ``backend`` and ``trajectory`` (default
    ``ref.name``) label the metrics; ``substeps`` is passed to the plant stepper
    (default: :func:`se23gen.sim.plant.default_substeps`).  ``constraints``
    replaces those the scenario's spec derives (module docstring).
    """
    dur, n_track, n_hover = _check_run(controller, ref, scenario, duration, seed, hover_controller)
    if constraints is None and scenario.constraints is not None:
        constraints = scenario.constraints.derive(ref, n_track * scenario.dt, scenario.dt)
    elif constraints is not None and not isinstance(constraints, Constraints):
        raise ConfigError(
            "simulate.constraints", "None or a se23gen.sim.Constraints", type(constraints).__name__
        )
    if constraints is not None and getattr(controller, "accepts_constraints", False):
        controller.set_constraints(constraints.stage_limits())
    n_total = n_hover + n_track
    phases = _Phases(controller, ref, scenario, hover_controller, n_hover)
    vehicle = Vehicle(
        scenario, seed, n_steps=n_total, substeps=substeps, delay_fill=phases.first_stage[15:19]
    )
    vehicle.x[:] = _initial_state(phases.first_stage, scenario)
    vehicle.gust = Gust.of_run(scenario, dur, n_hover, n_track)
    rec = _Records(n_total, n_hover, vehicle.gust.over(n_total))

    stopped = _fly(phases, vehicle, rec, n_total)
    diverged = stopped is not None
    final = np.full(NX_PLANT, np.nan) if diverged else vehicle.x.copy()
    if not diverged:
        diverged = _end_diverged(final, ref.stages([n_track * scenario.dt])[0])

    plant = scenario.plant
    return SimResult(
        **rec.rows(n_total if stopped is None else stopped + 1),
        controller=str(controller.name),
        trajectory=ref.name if trajectory is None else str(trajectory),
        scenario=scenario.name,
        dt=scenario.dt,
        duration=dur,
        limits=(plant.thrust_min, plant.thrust_max, tuple(plant.rate_max)),
        diverged=diverged,
        backend=str(backend),
        final_state=final,
        constraints=constraints,
        extra={
            "hover_steps": n_hover,
            "delay_steps": scenario.delay_steps,
            "substeps": vehicle.stepper.substeps,
            "seed": seed,
        },
    )
