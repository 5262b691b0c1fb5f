"""``params``, ``verify``, ``reference``: the vehicle model, its error dynamics, its trajectories.

``verify`` checks the closed-form A, B of the linearised error dynamics
(``docs/CONVENTIONS.md``, "Models") against ``casadi.jacobian`` and finite differences;
``reference`` samples a flat-output trajectory (state, attitude, thrust and body rates)
to CSV.
"""

from __future__ import annotations

import json
import sys

from se23gen import validate
from se23gen.cli.inputs import PARAMS_HELP, load_params
from se23gen.cli.output import check_output, write_json
from se23gen.exceptions import ConfigError


def add_commands(sub) -> None:
    from se23gen.reference import TRAJECTORIES
    from se23gen.runs import DEFAULT_TRAJECTORY

    sp = sub.add_parser("params", help="print the vehicle parameters (defaults or --params FILE)")
    sp.add_argument("--params", metavar="FILE", help=PARAMS_HELP)
    sp.set_defaults(func=cmd_params)

    sp = sub.add_parser(
        "verify",
        help="verify the closed-form A, B against the Jacobian of the exact error dynamics",
    )
    sp.add_argument("--params", metavar="FILE", help=PARAMS_HELP)
    sp.add_argument("--samples", type=int, default=200, help="random stages (default 200)")
    sp.add_argument("--seed", type=int, default=0, help="seed of the random stages (default 0)")
    sp.add_argument("--json", metavar="FILE", help="also write the residuals as JSON")
    sp.set_defaults(func=cmd_verify)

    sp = sub.add_parser("reference", help="sample a reference trajectory to CSV")
    sp.add_argument("--trajectory", choices=sorted(TRAJECTORIES), default=DEFAULT_TRAJECTORY)
    sp.add_argument("--duration", type=float, default=None, help="s (default: one period)")
    sp.add_argument("--dt", type=float, default=0.01, help="sample step in s (default 0.01)")
    sp.add_argument("--drag-aware", action="store_true", help="attitude and thrust with drag D")
    sp.add_argument("--params", metavar="FILE", help=PARAMS_HELP)
    sp.add_argument("--out", metavar="FILE", help="CSV file (default: standard output)")
    sp.set_defaults(func=cmd_reference)


def cmd_params(args) -> int:
    params = load_params(args.params)
    print(json.dumps(params.to_dict(), indent=2, sort_keys=True))
    return 0


def cmd_verify(args) -> int:
    from se23gen import verify

    params = load_params(args.params)
    validate.integer("--samples", args.samples, 1, 100000)
    check_output(args, "json")
    results = verify.run(params, n_random=args.samples, seed=args.seed)
    header = (
        f"{'source':<18} {'stages':>6} {'|A-jac|':>10} {'|B-jac|':>10} "
        f"{'|A-fd|':>10} {'|B-fd|':>10} {'|F(0,0)|':>10}  ok"
    )
    print("closed-form A, B vs casadi.jacobian and finite differences of the exact")
    print("error dynamics at xi = 0, du = 0 (tolerances 1e-9 exact, 1e-6 fd)")
    print(header)
    for r in results:
        print(
            f"{r.source:<18} {r.stages:>6} {r.max_abs_A_vs_jacobian:>10.2e} "
            f"{r.max_abs_B_vs_jacobian:>10.2e} {r.max_abs_A_vs_fd:>10.2e} "
            f"{r.max_abs_B_vs_fd:>10.2e} {r.max_abs_F_at_zero:>10.2e}  "
            f"{'yes' if r.ok() else 'NO'}"
        )
    write_json(args.json, {"params": params.to_dict(), "results": verify.as_dicts(results)})
    return 0 if all(r.ok() for r in results) else 1


_REFERENCE_COLUMNS = (
    ["t", "px", "py", "pz", "vx", "vy", "vz"]
    + [f"R{i}{j}" for i in range(3) for j in range(3)]
    + ["f", "wx", "wy", "wz"]
)


def cmd_reference(args) -> int:
    import numpy as np

    from se23gen import reference

    params = load_params(args.params)
    to_stdout = args.out in (None, "-")
    if not to_stdout:
        check_output(args, "out")
    factory = reference.TRAJECTORIES[args.trajectory]
    ref = factory(params=params, drag_aware=args.drag_aware)
    duration = ref.duration if args.duration is None else args.duration
    validate.number("--duration", duration, 0.0, 1e5, lo_open=True, unit="s")
    validate.number("--dt", args.dt, 0.0, duration, lo_open=True, unit="s")
    if duration / args.dt > 1e7:
        raise ConfigError("--dt", f"at least --duration / 1e7 = {duration / 1e7:g} s", args.dt)
    times = np.arange(0.0, duration + 0.5 * args.dt, args.dt)
    stages = ref.stages(times)
    lines = [",".join(_REFERENCE_COLUMNS)]
    lines += [",".join(f"{x:.12g}" for x in (t, *row)) for t, row in zip(times, stages)]
    text = "\n".join(lines) + "\n"
    if to_stdout:
        sys.stdout.write(text)
    else:
        validate.write_text("--out", args.out, text)
        print(f"wrote {len(times)} stages of {ref.name} to {args.out}")
    return 0
