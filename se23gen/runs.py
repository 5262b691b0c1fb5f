"""Named closed-loop runs and comparisons: what ``se23gen sim`` and ``compare`` do.

Joins the rooms by name: a trajectory from :mod:`se23gen.reference` built with
the parameters the *controller* believes (drag-free, as in the paper's model
mismatch, unless the controller's model carries the drag: then drag-aware,
:func:`se23gen.controllers.models_drag`), a controller from
:func:`se23gen.controllers.make_controller`, a scenario from
:mod:`se23gen.sim.scenarios`, and the simulator.  The hover phase of the
``realistic`` scenario is flown by the PIV controller, as the paper's flights
took off under the vehicle's default controller.

A scenario may name what ``compare`` flies on it by default (``COMPARE_DEFAULTS``:
``aggressive`` compares ``mpc``, ``lqr`` and ``pid`` on both fast trajectories);
the others fly :data:`COMPARED` on :data:`DEFAULT_TRAJECTORY`.  A scenario with
constraints (``Scenario.constraints``) is described per trajectory by
:func:`constraint_summary`: what the reference demands (peak thrust and tilt) and
the geofence and tilt limit derived from it, the numbers every run's metrics
measure violations against.
"""

from __future__ import annotations

from se23gen import reference, validate
from se23gen.controllers.registry import C_CONTROLLERS, CONTROLLERS
from se23gen.exceptions import ConfigError
from se23gen.sim import scenarios

# The names are the registries' (one home each): controllers and their C
# backends in se23gen.controllers.registry, trajectories in se23gen.reference,
# scenarios in se23gen.sim.scenarios.
#: The paper's comparison: what ``compare`` flies unless told otherwise.
COMPARED = ("lqr", "mpc", "mpc-paper", "pid")
TRAJECTORY_NAMES = tuple(reference.TRAJECTORIES)
SCENARIOS = tuple(scenarios.SCENARIOS)
BACKENDS = ("python", "c")
#: Defaults of a named run (``run_named``, ``compare``; the CLI's sim / compare defaults).
DEFAULT_CONTROLLER = "mpc"
DEFAULT_SCENARIO = "paper"
DEFAULT_TRAJECTORY = "circle"
DEFAULT_DURATION = 30.0
DEFAULT_SEED = 0
DEFAULT_BACKEND = "python"
#: Per scenario, what ``compare`` flies by default: (controllers, trajectories).
COMPARE_DEFAULTS = {"aggressive": (("mpc", "lqr", "pid"), scenarios.AGGRESSIVE_TRAJECTORIES)}


def default_controllers(scenario: str) -> tuple:
    """The controllers ``compare`` flies on ``scenario`` unless told otherwise."""
    return COMPARE_DEFAULTS.get(scenario, (COMPARED, None))[0]


def default_trajectories(scenario: str) -> tuple:
    """The trajectories ``compare`` flies on ``scenario`` (``sim`` and ``montecarlo``: the
    first) unless told otherwise."""
    return COMPARE_DEFAULTS.get(scenario, (None, (DEFAULT_TRAJECTORY,)))[1]


def constraint_summary(scenario, trajectory: str, duration: float = DEFAULT_DURATION):
    """For a scenario with constraints: the reference's demand and the run's constraints.

    Returns None when the scenario has no constraints, else a dict ``{"demand":
    ReferenceDemand.to_dict(), "constraints": Constraints.to_dict()}`` for the
    trajectory flown by the controller's vehicle for ``duration`` s, the same numbers
    :func:`se23gen.sim.simulate` derives for the run.
    """
    from se23gen.sim.constraints import reference_demand

    sc = scenarios.make(scenario) if isinstance(scenario, str) else scenario
    if sc.constraints is None:
        return None
    validate.positive("duration", duration, 1e5, hi_open=True, unit="s")
    ref = reference.named(trajectory, sc.controller_params, duration)
    n = max(1, int(round(duration / sc.dt)))
    demand = reference_demand(ref, n * sc.dt, sc.dt)
    return {
        "demand": demand.to_dict(),
        "constraints": sc.constraints.from_demand(demand).to_dict(),
    }


def run_named(
    controller: str,
    trajectory: str = DEFAULT_TRAJECTORY,
    scenario=DEFAULT_SCENARIO,
    duration: float = DEFAULT_DURATION,
    seed: int = DEFAULT_SEED,
    backend: str = DEFAULT_BACKEND,
):
    """One closed-loop run; returns the simulator's ``SimResult``."""
    from se23gen.controllers import make_controller, models_drag
    from se23gen.sim import simulate

    validate.one_of("controller", controller, CONTROLLERS)
    validate.one_of("backend", backend, BACKENDS)
    validate.positive("duration", duration, 1e5, hi_open=True, unit="s")
    sc = scenarios.make(scenario) if isinstance(scenario, str) else scenario
    params = sc.controller_params
    dt = sc.dt
    # a controller whose model carries drag flies the drag-aware reference (the same path,
    # the attitude and thrust of its model); the run's constraints come from the drag-free
    # one for every controller, the numbers constraint_summary prints
    ref = reference.named(trajectory, params, duration, drag_aware=models_drag(controller))
    constraints = None
    if sc.constraints is not None:
        n_track = max(1, int(round(duration / dt)))
        constraints = sc.constraints.derive(
            reference.named(trajectory, params, duration), n_track * dt, dt
        )
    if backend == "c":
        from se23gen.runtime import make_c_controller

        ctrl = make_c_controller(controller, ref, params, dt=dt, duration=duration)
    else:
        ctrl = make_controller(controller, ref, params, dt=dt, duration=duration)
    hover_ctrl = None
    if sc.hover_start_s > 0:
        start = ref.sample(0.0)
        hover_ref = reference.hover(position=tuple(start.p), yaw=float(start.psi), params=params)
        hover_ctrl = make_controller("pid", hover_ref, params, dt=dt)
    return simulate(
        ctrl, ref, sc, duration, seed, hover_ctrl, backend=backend, trajectory=trajectory,
        constraints=constraints,
    )  # fmt: skip


def trace_of(result):
    """The figures' view of a SimResult: tracking rows only, ground truth (with the
    run's constraints and the vehicle's tilt when it has constraints)."""
    import numpy as np

    from se23gen.report import Trace
    from se23gen.sim.constraints import tilt_deg

    tr = np.asarray(result.tracking, dtype=bool)
    ok = tr & np.all(np.isfinite(result.state), axis=1)
    with_c = result.constraints is not None
    return Trace(
        controller=result.controller,
        t=result.t[ok],
        p=result.state[ok, 0:3],
        p_ref=result.ref[ok, 0:3],
        pos_err=result.pos_err[ok],
        vel_err=result.vel_err[ok],
        att_err_deg=result.att_err_deg[ok],
        tilt_deg=tilt_deg(result.state[ok, 6:15]) if with_c else None,
        constraints=result.constraints,
    )


def _compare_one(job: tuple) -> tuple[dict, object]:
    controller, scenario, trajectory, duration, seed, backend = job
    if backend == "c" and controller not in C_CONTROLLERS:
        backend = "python"
    result = run_named(controller, trajectory, scenario, duration, seed, backend)
    return result.metrics(), trace_of(result)


def compare(
    scenario: str = DEFAULT_SCENARIO,
    trajectory=DEFAULT_TRAJECTORY,
    duration: float = DEFAULT_DURATION,
    seed: int = DEFAULT_SEED,
    backend: str = DEFAULT_BACKEND,
    controllers=COMPARED,
    workers: int | None = None,
):
    """Every controller on one scenario (same seed); returns (metrics list, traces).

    ``trajectory`` is a name or a sequence of names; the runs are in trajectory-major
    order (every controller on the first trajectory, then on the next).
    """
    import concurrent.futures as cf
    import os

    scenarios.make(scenario)  # validate before forking
    names = (trajectory,) if isinstance(trajectory, str) else tuple(trajectory)
    if not names:
        raise ConfigError("trajectory", "one or more trajectory names", trajectory)
    for t in names:
        validate.one_of("trajectory", t, TRAJECTORY_NAMES)
    for c in controllers:
        validate.one_of("controller", c, CONTROLLERS)
    jobs = [(c, scenario, t, duration, seed, backend) for t in names for c in controllers]
    n = min(len(jobs), workers or os.cpu_count() or 1)
    if n <= 1:
        out = [_compare_one(j) for j in jobs]
    else:
        with cf.ProcessPoolExecutor(max_workers=n) as pool:
            out = list(pool.map(_compare_one, jobs))
    return [m for m, _ in out], [t for _, t in out]
