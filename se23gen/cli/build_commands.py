"""``codegen``, ``build``, ``bench``: the generated C controllers, compiled and timed.

``codegen`` renders an MPC config (``se23gen/configs/*.toml``) through CasADi and
``templates/`` into ``generated/NAME/``; ``build`` compiles those sources without
CasADi; ``bench`` times them (its options are the fields of
``se23gen.bench.BenchOptions``, whose defaults the help text shows).
"""

from __future__ import annotations

from pathlib import Path

from se23gen import validate
from se23gen.cli.inputs import int_list, name_list
from se23gen.cli.options import ConfigDefaults, HelpFormatter
from se23gen.exceptions import Se23genError

BENCH = ConfigDefaults(
    "se23gen.bench",
    "BenchOptions",
    {
        "steps": "steps",
        "row_budget": "row_budget_s",
        "reference_budget": "reference_budget_s",
        "active_qps": "active_qps",
        "state_steps": "state_steps",
        "lag_steps": "lag_steps",
        "paired_rounds": "paired_rounds",
        "step_replays": "step_replays",
        "peer_install_timeout": "peer_install_timeout_s",
        "realtime_duration": "realtime_duration_s",
        "sim_duration": "sim_duration_s",
    },
)


def _comma_list(values) -> str:
    return ",".join(str(v) for v in values)


def add_commands(sub) -> None:
    sp = sub.add_parser(
        "codegen", help="generate the C of an MPC config (CasADi + templates) and build it"
    )
    sp.add_argument("--config", metavar="FILE", help="a codegen TOML (see se23gen/configs/)")
    sp.add_argument("--out", metavar="DIR", help="output directory (default generated/NAME/)")
    sp.add_argument("--all", action="store_true", help="every packaged config into generated/NAME/")
    sp.add_argument("--root", metavar="DIR", help="with --all: instead of generated/")
    sp.add_argument("--no-compile", action="store_true", help="write the sources only")
    sp.set_defaults(func=cmd_codegen)

    sp = sub.add_parser(
        "build", help="compile generated sources into DIR/build/libse23_mpc.so (no CasADi)"
    )
    sp.add_argument("directory", nargs="?", metavar="DIR", help="a generated/NAME/ directory")
    sp.add_argument("--all", action="store_true", help="every generated/*/ with a manifest")
    sp.set_defaults(func=cmd_build)

    _add_bench(sub)


def _add_bench(sub) -> None:
    sp = sub.add_parser(
        "bench",
        help="time the generated MPC step against Python, QP solvers, acados, TinyMPC",
        formatter_class=HelpFormatter,
    )
    sp.add_argument("--json", metavar="FILE", help="write the results as JSON")
    BENCH.add(sp, "--steps", type=int, help="closed-loop steps (default %(default)s)")
    BENCH.add(
        sp, "--horizons", field="horizons", show=_comma_list, help="N values (default %(default)s)"
    )
    BENCH.add(
        sp,
        "--configs",
        field="configs",
        show=_comma_list,
        help="packaged configs (%(default)s; or mpc,mpc-paper)",
    )
    sp.add_argument("--skip-peers", action="store_true", help="no acados / TinyMPC environments")
    BENCH.add(
        sp,
        "--row-budget",
        type=float,
        help="s of solving per row before it stops (default %(default)g; 0 = all steps)",
    )
    BENCH.add(
        sp,
        "--reference-budget",
        type=float,
        help="wall s of tight Clarabel reference solves per N (default %(default)g; 0 = all)",
    )
    BENCH.add(
        sp,
        "--active-qps",
        type=int,
        help="recorded QPs re-solved and timed with active bounds (default %(default)s)",
    )
    BENCH.add(
        sp,
        "--state-steps",
        type=int,
        help="closed-loop steps of the problem with active state rows (default %(default)s; "
        "0 = skip it)",
    )
    BENCH.add(
        sp,
        "--lag-steps",
        type=int,
        help="closed-loop steps of the problem with the rate loop in the model (default "
        "%(default)s; 0 = skip it)",
    )
    BENCH.add(
        sp,
        "--paired-rounds",
        type=int,
        help="interleaved pairs of blocks timing ocp_riccati's growth between the two "
        "largest horizons and ocp_riccati against acados_best at every N (default "
        "%(default)s; 0 = skip both, and the whole step's paired runs against acados_best)",
    )
    BENCH.add(
        sp,
        "--step-replays",
        type=int,
        help="replays of the whole step's recording per N, spread over its section; a "
        "step's time is its median over them (default %(default)s)",
    )
    BENCH.add(
        sp,
        "--peer-install-timeout",
        type=float,
        help="time limit of each peer environment's install, s (default %(default)g)",
    )
    BENCH.add(
        sp,
        "--realtime-duration",
        type=float,
        help="s of the real-time-factor run (default %(default)g; 0 = skip)",
    )
    BENCH.add(
        sp,
        "--sim-duration",
        type=float,
        help="s of the timed `se23gen sim --backend c` run (default %(default)g; 0 = skip)",
    )
    BENCH.add(
        sp,
        "--work",
        field="work",
        show=lambda path: f"{path.name}/",
        metavar="DIR",
        help="cache and scratch directory (default %(default)s)",
    )
    sp.set_defaults(func=cmd_bench)


def cmd_codegen(args) -> int:
    from se23gen import build, codegen

    if args.all == (args.config is not None):
        raise Se23genError("give exactly one of --config FILE or --all")
    if args.all:
        if args.out is not None:
            raise Se23genError("--out goes with --config; --all writes generated/NAME/")
        cfgs = [codegen.load_config(path) for path in codegen.packaged_configs()]
        root = build.generated_root() if args.root is None else Path(args.root)
        targets = [(cfg, root / cfg.name) for cfg in cfgs]
    else:
        cfg = codegen.load_config(args.config)
        out = Path(args.out) if args.out is not None else build.generated_root() / cfg.name
        targets = [(cfg, out)]
    for _, out in targets:  # every output directory checked before generating any
        validate.output_path("--out" if args.out else "--root", out, directory=True)
    for cfg, out in targets:
        manifest = codegen.generate(cfg, out, compile=not args.no_compile)
        built = "" if args.no_compile else f"; built {build.library_path(out)}"
        print(
            f"wrote {out}: {len(manifest['files'])} files + {build.MANIFEST} "
            f"(config {cfg.name!r} sha256 {manifest['config_sha256'][:12]}..){built}"
        )
    return 0


def cmd_build(args) -> int:
    from se23gen import build

    if args.all == (args.directory is not None):
        raise Se23genError("give exactly one of DIR or --all")
    libs = build.build_all() if args.all else [build.build(args.directory)]
    for lib in libs:
        print(f"built {lib}")
    return 0


def cmd_bench(args) -> int:
    from se23gen import bench

    opts = BENCH.given(args)
    if args.horizons is not None:
        opts["horizons"] = int_list("--horizons", args.horizons)
    if args.configs is not None:
        opts["configs"] = name_list(args.configs)
    if args.work:  # an empty --work is the default directory, as it always was
        opts["work"] = Path(args.work)
    return bench.main(bench.BenchOptions(**opts, skip_peers=args.skip_peers), args.json)
