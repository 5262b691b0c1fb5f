"""Closed-loop simulation of one controller on one reference under one scenario.

:func:`simulate` runs the loop at the scenario's control period dt::

    measure -> controller.step(t, measured_state, window) -> delay FIFO -> saturate -> plant

* the window is ``ref.window(t, controller.n_stages, controller.window_step)``,
  evaluated each step from the reference's vectorised stage Function (the same
  mapped Function ``Reference.window`` uses, through a pre-bound
  ``Function.buffer``: identical numbers, ~5 us for 11 stages instead of ~45 us);
  a fresh copy goes to the controller every step;
* the measurement is :class:`se23gen.sim.sensors.Sensor`'s (pose at the pose
  rate, held; velocity estimator; gyro);
* the delay FIFO holds ``delay_steps`` commands and starts full of the initial
  reference input (f_r, w_r);
* the vehicle saturates what it receives to its own limits (thrust in
  [thrust_min, thrust_max], |w_i| <= rate_max; the commanded u is recorded
  unsaturated, and ``bound_violations`` counts commands outside the limits);
* the plant is one fused RK4 Function call per period
  (:class:`se23gen.sim.plant.PlantStepper`), with the gust as f_ext.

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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from se23gen import reference as reference_mod
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.model import NX_PLANT, QuadrotorParams
from se23gen.reference import STAGE_SIZE, Reference
from se23gen.sim.plant import PlantStepper
from se23gen.sim.scenarios import Scenario
from se23gen.sim.sensors import Sensor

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
    ``ref.window(t, n_stages, h)`` (same Function, same times t + h k).
    """

    def __init__(self, ref: Reference, n_stages: int, h: float) -> None:
        if isinstance(n_stages, bool) or int(n_stages) != n_stages or n_stages < 1:
            raise ConfigError("controller.n_stages", "an integer >= 1", n_stages)
        if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise ConfigError("controller.window_step", "a finite step > 0 s", h)
        n = int(n_stages)
        self.n_stages = n
        self.h = float(h)
        self._offsets = self.h * np.arange(n)
        self._ts = np.zeros(n)
        self._out = np.zeros((n, STAGE_SIZE))
        fn = ref.stage_function().map(n)
        buf, ev = fn.buffer()
        buf.set_arg(0, memoryview(self._ts))
        buf.set_res(0, memoryview(self._out))
        self._fn = fn
        self._buf = buf
        self._eval = ev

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
    of the plant, for bound violations.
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
        controller-under-test's steps.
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
) -> SimResult:
    """Fly ``controller`` on ``ref`` for ``duration`` s (tracking) under ``scenario``.

    ``seed`` seeds every noise source (numpy ``SeedSequence``).
    ``hover_controller`` flies the hover phase (required when
    ``scenario.hover_start_s > 0``).  ``backend`` and ``trajectory`` (default
    ``ref.name``) label the metrics; ``substeps`` is passed to the plant stepper
    (default: :func:`se23gen.sim.plant.default_substeps`).
    """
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
    n_track = max(1, int(round(dur / dt)))
    n_hover = scenario.hover_steps
    if n_hover > 0:
        if hover_controller is None:
            raise ConfigError(
                "simulate.hover_controller",
                "a controller (e.g. the PIV take-off controller) when scenario.hover_start_s > 0",
                None,
            )
        _check_controller("simulate.hover_controller", hover_controller)
    n_total = n_hover + n_track

    plant: QuadrotorParams = scenario.plant
    stepper = PlantStepper(plant, dt, substeps)
    sensor = Sensor(scenario, n_total, seed)
    sample_track = WindowSampler(ref, controller.n_stages, controller.window_step)
    if n_hover > 0:
        s0 = ref.sample(0.0)
        hover_ref = reference_mod.hover(
            position=s0.p,
            yaw=s0.psi,
            duration=max(scenario.hover_start_s, 1.0),
            params=ref.params,
            drag_aware=ref.drag_aware,
        )
        sample_hover = WindowSampler(
            hover_ref, hover_controller.n_stages, hover_controller.window_step
        )
        first_stage = sample_hover(0.0)[0]
        hover_controller.reset()
    else:
        first_stage = sample_track(0.0)[0]
        controller.reset()

    # Records.
    t_rec = np.empty(n_total)
    x_rec = np.empty((n_total, NX_PLANT))
    r_rec = np.empty((n_total, STAGE_SIZE))
    u_rec = np.empty((n_total, 4))
    ua_rec = np.empty((n_total, 4))
    fe_rec = np.zeros((n_total, 3))
    m_rec = np.empty((n_total, NX_PLANT))
    st_rec = np.empty(n_total, dtype=np.int64)
    sol_rec = np.empty(n_total)
    it_rec = np.empty(n_total, dtype=np.int64)
    wall_rec = np.empty(n_total)
    trk_rec = np.zeros(n_total, dtype=bool)
    trk_rec[n_hover:] = True

    # Delay FIFO (ring buffer), full of the initial reference input.
    n_delay = scenario.delay_steps
    fifo = np.empty((max(1, n_delay), 4))
    fifo[:] = first_stage[15:19]
    head = 0

    # Gust on the tracking steps [k0, k1).
    k0, k1 = scenario.gust_steps(dur)
    gust = np.asarray(scenario.gust_force_n, dtype=float)
    g0, g1 = n_hover + k0, n_hover + min(k1, n_track)
    fe_rec[g0:g1] = gust

    lo = np.array([plant.thrust_min, *(-r for r in plant.rate_max)])
    hi = np.array([plant.thrust_max, *plant.rate_max])
    x = stepper.x
    x[:] = _initial_state(first_stage, scenario)
    u_in = stepper.u
    f_in = stepper.f_ext
    lim = DIVERGENCE_POS_ERR_M**2
    isfinite = math.isfinite
    perf = time.perf_counter

    ctrl, sample = (hover_controller, sample_hover) if n_hover > 0 else (controller, sample_track)
    diverged = False
    n_rec = n_total
    for i in range(n_total):
        if i == n_hover and n_hover > 0:
            ctrl, sample = controller, sample_track
            controller.reset()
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
        err2 = e0 * e0 + e1 * e1 + e2 * e2
        if not (isfinite(x.sum()) and err2 <= lim):
            diverged = True
            m_rec[i] = np.nan
            u_rec[i] = np.nan
            ua_rec[i] = np.nan
            st_rec[i] = STATUS_NOT_RUN
            sol_rec[i] = 0.0
            it_rec[i] = 0
            wall_rec[i] = 0.0
            n_rec = i + 1
            break
        meas = sensor.measure(i, x, m_rec[i])
        w0 = perf()
        u, info = ctrl.step(t_ctrl, meas, window)
        wall_rec[i] = perf() - w0
        u_rec[i] = u
        st_rec[i] = int(info.status)
        sol_rec[i] = info.solve_time_s
        it_rec[i] = info.iterations
        if n_delay:
            u_in[:] = fifo[head]
            fifo[head] = u_rec[i]
            head += 1
            if head == n_delay:
                head = 0
        else:
            u_in[:] = u_rec[i]
        np.clip(u_in, lo, hi, out=u_in)
        ua_rec[i] = u_in
        f_in[:] = fe_rec[i]
        stepper.advance()

    final = np.full(NX_PLANT, np.nan) if diverged else x.copy()
    if not diverged and not isfinite(final.sum()):
        diverged = True
    if not diverged:
        # The last state must also be within the divergence bound.
        end = ref.stages([n_track * dt])[0]
        if float(np.sum((final[0:3] - end[0:3]) ** 2)) > lim:
            diverged = True

    sl = slice(0, n_rec)
    return SimResult(
        t=t_rec[sl],
        state=x_rec[sl],
        ref=r_rec[sl],
        u=u_rec[sl],
        status=st_rec[sl],
        solve_time_s=sol_rec[sl],
        iterations=it_rec[sl],
        tracking=trk_rec[sl],
        controller=str(controller.name),
        trajectory=ref.name if trajectory is None else str(trajectory),
        scenario=scenario.name,
        dt=dt,
        duration=dur,
        limits=(plant.thrust_min, plant.thrust_max, tuple(plant.rate_max)),
        diverged=diverged,
        backend=str(backend),
        measured=m_rec[sl],
        u_applied=ua_rec[sl],
        f_ext=fe_rec[sl],
        step_time_s=wall_rec[sl],
        final_state=final,
        extra={
            "hover_steps": n_hover,
            "delay_steps": n_delay,
            "substeps": stepper.substeps,
            "seed": seed,
        },
    )
