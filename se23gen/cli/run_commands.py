"""``sim``, ``compare``, ``montecarlo``: closed-loop runs in the simulator.

The options' defaults are the constants of the functions the handlers call:
``se23gen.runs.DEFAULT_*`` (duration, seed, backend) and
``se23gen.montecarlo.DEFAULT_DURATION``; the trajectory (and ``compare``'s
controllers) default to the scenario's (``se23gen.runs.default_trajectories`` /
``default_controllers``: ``circle`` and the paper's four, both fast trajectories and
``mpc, lqr, pid`` for ``aggressive``).  A scenario with constraints prints, per
trajectory, what the reference demands and the geofence and tilt limit derived
from it, and its table adds the violation columns.
"""

from __future__ import annotations

import sys

from se23gen import validate
from se23gen.cli.inputs import check_workers, name_list, positive
from se23gen.cli.output import check_output, print_table, write_json, write_plots

_WORKERS_HELP = "processes (default: every core)"
_PLOTS_HELP = "write figures and report.md here"


def add_commands(sub) -> None:
    from se23gen import montecarlo, runs
    from se23gen.runs import SCENARIOS

    sp = sub.add_parser("sim", help="fly one controller in the simulator")
    _add_run_options(sp)
    sp.add_argument("--scenario", choices=SCENARIOS, default=runs.DEFAULT_SCENARIO)
    sp.add_argument("--plots", metavar="DIR", help=_PLOTS_HELP)
    sp.set_defaults(func=cmd_sim)

    sp = sub.add_parser("compare", help="fly every controller on one scenario; table + plots")
    _add_run_options(sp, controller=False, repeat_trajectory=True)
    sp.add_argument("--scenario", choices=SCENARIOS, default=runs.DEFAULT_SCENARIO)
    sp.add_argument(
        "--controllers",
        metavar="LIST",
        default=None,
        help="comma-separated controllers (default: the scenario's, e.g. lqr,mpc,mpc-paper,pid)",
    )
    sp.add_argument("--plots", metavar="DIR", help=_PLOTS_HELP)
    sp.add_argument("--workers", type=int, default=None, help=_WORKERS_HELP)
    sp.set_defaults(func=cmd_compare)

    sp = sub.add_parser("montecarlo", help="seeded robustness campaign (Cohen et al. style)")
    _add_run_options(sp)
    sp.set_defaults(duration=montecarlo.DEFAULT_DURATION)
    sp.add_argument(
        "--scenario",
        choices=SCENARIOS,
        default=runs.DEFAULT_SCENARIO,
        help="the base of the draws (default %(default)s); aggressive: starts inside its geofence",
    )
    sp.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    sp.add_argument("--workers", type=int, default=None, help=_WORKERS_HELP)
    sp.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="send the runs to a Dask distributed scheduler ('local' starts one)",
    )
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_montecarlo)


def _add_run_options(sp, controller: bool = True, repeat_trajectory: bool = False) -> None:
    """The options every run command shares (defaults: ``se23gen.runs.DEFAULT_*``; the
    trajectory's is the scenario's, ``se23gen.runs.default_trajectories``)."""
    from se23gen import runs

    if controller:
        sp.add_argument("--controller", choices=runs.CONTROLLERS, default=runs.DEFAULT_CONTROLLER)
    others = "; ".join(
        f"{name}: {', '.join(ts if repeat_trajectory else ts[:1])}"
        for name, (_, ts) in runs.COMPARE_DEFAULTS.items()
    )
    sp.add_argument(
        "--trajectory",
        choices=runs.TRAJECTORY_NAMES,
        default=None,
        action="append" if repeat_trajectory else "store",
        help=("repeatable; " if repeat_trajectory else "")
        + f"default: the scenario's ({runs.DEFAULT_TRAJECTORY}; {others})",
    )
    sp.add_argument(
        "--duration",
        type=float,
        default=runs.DEFAULT_DURATION,
        help="s (default %(default)g)",
    )
    sp.add_argument(
        "--seed",
        type=int,
        default=runs.DEFAULT_SEED,
        help="noise seed (default %(default)s)",
    )
    sp.add_argument("--backend", choices=runs.BACKENDS, default=runs.DEFAULT_BACKEND)
    sp.add_argument("--json", metavar="FILE", help="write the results as JSON")


def _print_constraints(scenario: str, trajectories, duration: float) -> dict:
    """For a scenario with constraints, one line per trajectory (the reference's demand,
    the geofence and the tilt limit); returns {trajectory: constraint_summary}."""
    from se23gen import runs

    out = {}
    for t in trajectories:
        info = runs.constraint_summary(scenario, t, duration)
        if info is None:
            return {}
        d, c = info["demand"], info["constraints"]
        box = ", ".join(
            f"{a} [{lo:.3f}, {hi:.3f}]" for a, lo, hi in zip("xyz", c["fence_min"], c["fence_max"])
        )
        print(
            f"{t}: reference peak thrust {d['thrust_peak_n']:.2f} N = "
            f"{100 * d['thrust_peak_frac']:.1f} % of thrust_max, peak tilt "
            f"{d['tilt_peak_deg']:.2f} deg; geofence {box} m (floor {c['fence_min'][2]:.3f} m), "
            f"tilt limit {c['tilt_max_deg']:.2f} deg"
        )
        out[t] = info
    return out


def cmd_sim(args) -> int:
    from se23gen import runs

    positive("--duration", args.duration)
    check_output(args, "json")
    check_output(args, "plots", directory=True)
    if args.trajectory is None:
        args.trajectory = runs.default_trajectories(args.scenario)[0]
    _print_constraints(args.scenario, [args.trajectory], args.duration)
    result = runs.run_named(
        args.controller, args.trajectory, args.scenario, args.duration, args.seed, args.backend
    )
    metrics = result.metrics()
    print_table([metrics])
    write_json(args.json, metrics)
    write_plots(
        args,
        [metrics],
        [runs.trace_of(result)],
        f"se23gen sim: {args.controller} on {args.trajectory} ({args.scenario})",
        " ".join(["se23gen", *sys.argv[1:]]) if sys.argv else "se23gen sim",
        metrics,
    )
    return 0


def cmd_compare(args) -> int:
    from se23gen import runs

    positive("--duration", args.duration)
    check_workers(args.workers)
    check_output(args, "json")
    check_output(args, "plots", directory=True)
    trajectories = tuple(args.trajectory or runs.default_trajectories(args.scenario))
    controllers = (
        name_list(args.controllers)
        if args.controllers is not None
        else runs.default_controllers(args.scenario)
    )
    for c in controllers:
        validate.one_of("--controllers", c, runs.CONTROLLERS)
    if not controllers:
        validate.one_of("--controllers", args.controllers, runs.CONTROLLERS)
    refs = _print_constraints(args.scenario, trajectories, args.duration)
    metrics, traces = runs.compare(
        args.scenario,
        trajectories,
        args.duration,
        args.seed,
        args.backend,
        controllers=controllers,
        workers=args.workers,
    )
    print_table(metrics)
    results = {"scenario": args.scenario, "runs": metrics}
    if refs:
        results["references"] = refs
    write_json(args.json, results)
    extra = f" --controllers {','.join(controllers)}" if args.controllers is not None else ""
    for t in trajectories:
        pick = [i for i, m in enumerate(metrics) if m["trajectory"] == t]
        write_plots(
            args,
            [metrics[i] for i in pick],
            [traces[i] for i in pick],
            f"se23gen compare: {t}, scenario {args.scenario}",
            f"se23gen compare --scenario {args.scenario} --trajectory {t} "
            f"--duration {args.duration:g} --seed {args.seed} --backend {args.backend}{extra}",
            results,
            sub="" if len(trajectories) == 1 else t,
        )
    return 0


_CAMPAIGN_SUMMARY = ("runs", "converged", "success_rate", "pos_err_ss_m_p50", "pos_err_ss_m_p95")


def cmd_montecarlo(args) -> int:
    from se23gen import montecarlo, runs

    positive("--duration", args.duration)
    validate.integer("--runs", args.runs, 1, 10**6)
    check_workers(args.workers)
    check_output(args, "json")
    if args.trajectory is None:
        args.trajectory = runs.default_trajectories(args.scenario)[0]
    _print_constraints(args.scenario, [args.trajectory], args.duration)
    out = montecarlo.campaign(
        args.controller,
        args.runs,
        seed=args.seed,
        duration=args.duration,
        scenario=args.scenario,
        trajectory=args.trajectory,
        backend=args.backend,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=None if not args.no_progress else False,
    )
    print(
        "  ".join(
            f"{k}={out[k]:.4g}" if isinstance(out[k], float) else f"{k}={out[k]}"
            for k in (*_CAMPAIGN_SUMMARY, *montecarlo.CONSTRAINT_SUMMARY)
            if k in out
        )
    )
    write_json(args.json, out)
    return 0
