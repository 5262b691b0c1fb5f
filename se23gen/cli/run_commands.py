"""``sim``, ``compare``, ``montecarlo``: closed-loop runs in the simulator.

The options' defaults are the constants of the functions the handlers call:
``se23gen.runs.DEFAULT_*`` (trajectory, duration, seed, backend) and
``se23gen.montecarlo.DEFAULT_DURATION``.
"""

from __future__ import annotations

import sys

from se23gen import validate
from se23gen.cli.inputs import check_workers, positive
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
    _add_run_options(sp, controller=False)
    sp.add_argument("--scenario", choices=SCENARIOS, default=runs.DEFAULT_SCENARIO)
    sp.add_argument("--plots", metavar="DIR", help=_PLOTS_HELP)
    sp.add_argument("--workers", type=int, default=None, help=_WORKERS_HELP)
    sp.set_defaults(func=cmd_compare)

    sp = sub.add_parser("montecarlo", help="seeded robustness campaign (Cohen et al. style)")
    _add_run_options(sp)
    sp.set_defaults(duration=montecarlo.DEFAULT_DURATION)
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


def _add_run_options(sp, controller: bool = True) -> None:
    """The options every run command shares (defaults: ``se23gen.runs.DEFAULT_*``)."""
    from se23gen import runs

    if controller:
        sp.add_argument("--controller", choices=runs.CONTROLLERS, default=runs.DEFAULT_CONTROLLER)
    sp.add_argument("--trajectory", choices=runs.TRAJECTORY_NAMES, default=runs.DEFAULT_TRAJECTORY)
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


def cmd_sim(args) -> int:
    from se23gen import runs

    positive("--duration", args.duration)
    check_output(args, "json")
    check_output(args, "plots", directory=True)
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
    metrics, traces = runs.compare(
        args.scenario,
        args.trajectory,
        args.duration,
        args.seed,
        args.backend,
        workers=args.workers,
    )
    print_table(metrics)
    results = {"scenario": args.scenario, "runs": metrics}
    write_json(args.json, results)
    write_plots(
        args,
        metrics,
        traces,
        f"se23gen compare: {args.trajectory}, scenario {args.scenario}",
        f"se23gen compare --scenario {args.scenario} --trajectory {args.trajectory} "
        f"--duration {args.duration:g} --seed {args.seed} --backend {args.backend}",
        results,
    )
    return 0


_CAMPAIGN_SUMMARY = ("runs", "converged", "success_rate", "pos_err_ss_m_p50", "pos_err_ss_m_p95")


def cmd_montecarlo(args) -> int:
    from se23gen import montecarlo

    positive("--duration", args.duration)
    validate.integer("--runs", args.runs, 1, 10**6)
    check_workers(args.workers)
    check_output(args, "json")
    out = montecarlo.campaign(
        args.controller,
        args.runs,
        seed=args.seed,
        duration=args.duration,
        trajectory=args.trajectory,
        backend=args.backend,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=None if not args.no_progress else False,
    )
    print(
        "  ".join(
            f"{k}={out[k]:.4g}" if isinstance(out[k], float) else f"{k}={out[k]}"
            for k in _CAMPAIGN_SUMMARY
        )
    )
    write_json(args.json, out)
    return 0
