"""The ``se23gen`` command: the only place that knows every room.

Each subcommand imports what it needs lazily, so ``se23gen --help`` is fast and
a command never pays for rooms it does not use.  Errors in user input are
reported as one line naming the field and the allowed range, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from se23gen import __version__, validate
from se23gen.exceptions import ConfigError, Se23genError


def _load_params(path: str | None):
    from se23gen.model import QuadrotorParams

    if path is None:
        return QuadrotorParams()
    text = validate.read_text(f"--params {path}", path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise Se23genError(f"--params {path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise Se23genError(f"--params {path}: expected a JSON object of QuadrotorParams fields")
    from dataclasses import fields

    known = {f.name for f in fields(QuadrotorParams)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise Se23genError(
            f"--params {path}: unknown field(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(known))}"
        )
    return QuadrotorParams(**data)


def _cmd_params(args) -> int:
    params = _load_params(args.params)
    print(json.dumps(params.to_dict(), indent=2, sort_keys=True))
    return 0


def _cmd_verify(args) -> int:
    from se23gen import verify

    params = _load_params(args.params)
    validate.integer("--samples", args.samples, 1, 100000)
    _out(args, "json")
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
    _write_json(args.json, {"params": params.to_dict(), "results": verify.as_dicts(results)})
    return 0 if all(r.ok() for r in results) else 1


def _cmd_reference(args) -> int:
    import numpy as np

    from se23gen import reference

    params = _load_params(args.params)
    if args.out not in (None, "-"):
        _out(args, "out")
    factory = reference.TRAJECTORIES[args.trajectory]
    ref = factory(params=params, drag_aware=args.drag_aware)
    duration = ref.duration if args.duration is None else args.duration
    validate.number("--duration", duration, 0.0, 1e5, lo_open=True, unit="s")
    validate.number("--dt", args.dt, 0.0, duration, lo_open=True, unit="s")
    if duration / args.dt > 1e7:
        raise ConfigError("--dt", f"at least --duration / 1e7 = {duration / 1e7:g} s", args.dt)
    times = np.arange(0.0, duration + 0.5 * args.dt, args.dt)
    stages = ref.stages(times)
    cols = (
        ["t", "px", "py", "pz", "vx", "vy", "vz"]
        + [f"R{i}{j}" for i in range(3) for j in range(3)]
        + ["f", "wx", "wy", "wz"]
    )
    out = sys.stdout if args.out in (None, "-") else None
    lines = [",".join(cols)]
    lines += [",".join(f"{x:.12g}" for x in (t, *row)) for t, row in zip(times, stages)]
    text = "\n".join(lines) + "\n"
    if out is not None:
        out.write(text)
    else:
        validate.write_text("--out", args.out, text)
        print(f"wrote {len(times)} stages of {ref.name} to {args.out}")
    return 0


def _write_json(path: str | None, data, flag: str = "--json") -> None:
    """Write a run's results; if the path fails after all, they go to a named rescue file."""
    if path:
        validate.write_text(flag, path, json.dumps(data, indent=2, allow_nan=True) + "\n")


def _out(args, attr: str, *, directory: bool = False) -> None:
    """Check (and create the directory of) an output option before any work starts."""
    value = getattr(args, attr, None)
    if value:
        flag = "--" + attr.replace("_", "-")
        validate.output_path(flag, value, directory=directory)


def _plots(args, runs, traces, title: str, command: str, results) -> None:
    """Figures + report.md; the results are rescued to a named file if the writing fails."""
    if not args.plots:
        return
    from se23gen.report import write_report

    try:
        path = write_report(runs, traces, Path(args.plots), title, command)
    except OSError as exc:
        text = json.dumps(results, indent=2, allow_nan=True) + "\n"
        validate.rescue(f"--plots {args.plots}", exc.strerror or str(exc), text, "results.json")
    print(f"wrote {path}")


def _print_table(runs: list[dict]) -> None:
    from se23gen.report import TABLE_FIELDS, _fmt

    widths = [max(len(label), 9) for _, label, _ in TABLE_FIELDS]
    print("  ".join(label.rjust(w) for (_, label, _), w in zip(TABLE_FIELDS, widths)))
    for r in runs:
        print(
            "  ".join(
                _fmt(r.get(k, float("nan")), spec).rjust(w)
                for (k, _, spec), w in zip(TABLE_FIELDS, widths)
            )
        )


def _positive(name: str, value: float, hi: float = 1e5, unit: str = "s") -> float:
    return validate.number(name, value, 0.0, hi, lo_open=True, unit=unit)


def _cmd_sim(args) -> int:
    from se23gen import runs

    _positive("--duration", args.duration)
    _out(args, "json")
    _out(args, "plots", directory=True)
    result = runs.run_named(
        args.controller, args.trajectory, args.scenario, args.duration, args.seed, args.backend
    )
    metrics = result.metrics()
    _print_table([metrics])
    _write_json(args.json, metrics)
    _plots(
        args,
        [metrics],
        [runs.trace_of(result)],
        f"se23gen sim: {args.controller} on {args.trajectory} ({args.scenario})",
        " ".join(["se23gen", *sys.argv[1:]]) if sys.argv else "se23gen sim",
        metrics,
    )
    return 0


def _cmd_compare(args) -> int:
    from se23gen import runs

    _positive("--duration", args.duration)
    _workers(args.workers)
    _out(args, "json")
    _out(args, "plots", directory=True)
    runs, traces = runs.compare(
        args.scenario,
        args.trajectory,
        args.duration,
        args.seed,
        args.backend,
        workers=args.workers,
    )
    _print_table(runs)
    results = {"scenario": args.scenario, "runs": runs}
    _write_json(args.json, results)
    _plots(
        args,
        runs,
        traces,
        f"se23gen compare: {args.trajectory}, scenario {args.scenario}",
        f"se23gen compare --scenario {args.scenario} --trajectory {args.trajectory} "
        f"--duration {args.duration:g} --seed {args.seed} --backend {args.backend}",
        results,
    )
    return 0


def _workers(workers) -> None:
    if workers is not None:
        validate.integer("--workers", workers, 1, 1024)


def _cmd_montecarlo(args) -> int:
    from se23gen import montecarlo

    _positive("--duration", args.duration)
    validate.integer("--runs", args.runs, 1, 10**6)
    _workers(args.workers)
    _out(args, "json")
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
    keys = ("runs", "converged", "success_rate", "pos_err_ss_m_p50", "pos_err_ss_m_p95")
    print(
        "  ".join(
            f"{k}={out[k]:.4g}" if isinstance(out[k], float) else f"{k}={out[k]}" for k in keys
        )
    )
    _write_json(args.json, out)
    return 0


def _cmd_codegen(args) -> int:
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


def _cmd_build(args) -> int:
    from se23gen import build

    if args.all == (args.directory is not None):
        raise Se23genError("give exactly one of DIR or --all")
    libs = build.build_all() if args.all else [build.build(args.directory)]
    for lib in libs:
        print(f"built {lib}")
    return 0


def _int_list(flag: str, text: str) -> tuple:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError as exc:
        raise Se23genError(f"{flag} {text!r}: expected comma-separated integers") from exc


def _cmd_bench(args) -> int:
    from se23gen import bench

    opts = bench.BenchOptions(
        steps=args.steps,
        horizons=_int_list("--horizons", args.horizons),
        configs=tuple(c.strip() for c in args.configs.split(",") if c.strip()),
        skip_peers=args.skip_peers,
        row_budget_s=args.row_budget,
        reference_budget_s=args.reference_budget,
        active_qps=args.active_qps,
        peer_install_timeout_s=args.peer_install_timeout,
        realtime_duration_s=args.realtime_duration,
        sim_duration_s=args.sim_duration,
        work=Path(args.work) if args.work else bench.DEFAULT_WORK,
    )
    return bench.main(opts, args.json)


# Defaults of fly / sitl come from their config dataclasses (FlyConfig, SitlConfig): the
# parser keeps None ("not given") and the help text reads the dataclass when it is shown.
_FLY = ("firmware_bridge.companion", "FlyConfig")
_SITL = ("firmware_bridge.sitl", "SitlConfig")


def _config_default(module: str, cls: str, field: str):
    import dataclasses
    import importlib

    f = {f.name: f for f in dataclasses.fields(getattr(importlib.import_module(module), cls))}
    f = f[field]
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[misc]


class _Formatter(argparse.HelpFormatter):
    """Appends "(default: X)" read from the config dataclass of options that have one."""

    def _get_help_string(self, action):
        h = action.help or ""
        src = getattr(action, "config_default", None)
        if src is not None:
            value = _config_default(*src)
            if isinstance(value, tuple) and src[2] == "target_ids":
                value = value[getattr(action, "config_index", 0)]
            if value is not None and value is not False:
                h += f" (default: {value})"
        return h


def _opt(sp, *flags, cfg: tuple, field: str, index: int | None = None, **kw):
    """An option whose default is ``cfg``'s dataclass field (None in the parser)."""
    action = sp.add_argument(*flags, default=None, **kw)
    action.config_default = (*cfg, field)
    if index is not None:
        action.config_index = index
    return action


def _given(args, mapping: dict) -> dict:
    """{config field: value} of the options the user gave (the dataclass has the rest)."""
    return {
        field: getattr(args, dest)
        for dest, field in mapping.items()
        if getattr(args, dest) is not None
    }


def _fence(text: str) -> tuple:
    try:
        vals = tuple(float(c) for c in text.split(","))
    except ValueError:
        vals = ()
    allowed = "XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX: 6 finite numbers (m), each MIN < MAX"
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
        raise ConfigError("--fence", allowed, text)
    for axis, (lo, hi) in zip("xyz", (vals[0:2], vals[2:4], vals[4:6])):
        if not lo < hi:
            raise ConfigError("--fence", allowed, text, f"{axis}: {lo:g} >= {hi:g} (inverted box)")
    return vals


def _thrust_poly(text: str) -> tuple:
    try:
        vals = tuple(float(c) for c in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) < 2 or not all(math.isfinite(v) for v in vals):
        raise ConfigError("--thrust-poly", "C0,C1[,C2...]: at least 2 finite numbers", text)
    return vals


_FLY_OPTIONS = {
    "connect": "connect",
    "controller": "controller",
    "trajectory": "trajectory",
    "duration": "duration",
    "rate": "rate_hz",
    "backend": "backend",
    "signing_key": "signing_key",
    "json": "json_path",
    "log": "log_path",
    "pose": "pose_source",
    "pose_rate": "pose_rate_hz",
    "params": "params_path",
    "tilt_max": "tilt_max_deg",
    "scenario": "scenario",
}


def _cmd_fly(args) -> int:
    from firmware_bridge import mavlink_io as mio
    from firmware_bridge.companion import FlyConfig, run_fly

    if args.duration is not None:
        _positive("--duration", args.duration, 3600.0)
    if args.rate is not None:
        validate.number("--rate", args.rate, 20.0, 2000.0, unit="Hz")
    if args.pose_rate is not None:
        validate.number("--pose-rate", args.pose_rate, 0.0, 1000.0, lo_open=True, unit="Hz")
    if args.tilt_max is not None:
        validate.number(
            "--tilt-max", args.tilt_max, 0.0, 90.0, lo_open=True, hi_open=True, unit="deg"
        )
    if args.connect is not None and not args.lockstep:
        try:
            mio.check_url(args.connect)
        except mio.LinkError as exc:
            raise ConfigError("--connect", "a link URL", args.connect, str(exc)) from None
    ids = _config_default(*_FLY, "target_ids")
    target = (
        ids[0]
        if args.target_system is None
        else validate.integer("--target-system", args.target_system, 1, 255),
        ids[1]
        if args.target_component is None
        else validate.integer("--target-component", args.target_component, 0, 255),
    )
    _out(args, "json")
    _out(args, "log")
    _out(args, "sitl_log")
    kw = _given(args, _FLY_OPTIONS)
    cfg = FlyConfig(
        **kw,
        thrust_poly=_thrust_poly(args.thrust_poly) if args.thrust_poly else None,
        fence=_fence(args.fence) if args.fence else None,
        target_ids=target,
        realtime=not args.no_realtime,
        spin=args.spin,
    )
    lockstep_only = {
        "--sitl-log": args.sitl_log,
        "--sitl-param": args.sitl_param,
        "--seed": args.seed,
        "--autopilot": args.autopilot,
    }
    if not args.lockstep:
        given = [k for k, v in lockstep_only.items() if v is not None]
        if given:
            raise Se23genError(f"{', '.join(given)}: only with --lockstep")
        return run_fly(cfg)
    from firmware_bridge.harness import run_lockstep_fly

    autopilot = args.autopilot or _config_default(*_SITL, "autopilot")
    sitl = {
        "scenario": cfg.scenario,
        "autopilot": autopilot,
        "trajectory": cfg.trajectory,
        "seed": 0 if args.seed is None else validate.integer("--seed", args.seed, 0, 2**32 - 1),
        "log": args.sitl_log,
        "params": _param_overrides(args.sitl_param, "--sitl-param"),
    }
    if autopilot == "ardupilot" and "GUID_OPTIONS" not in sitl["params"]:
        sitl["params"]["GUID_OPTIONS"] = 8.0  # thrust as thrust: what the companion requires
    return run_lockstep_fly(cfg, sitl)


def _param_overrides(items, flag: str) -> dict:
    """``NAME=NUMBER`` items as a dict of autopilot parameter overrides."""
    overrides = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            x = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip() or not math.isfinite(x):
            raise ConfigError(flag, "NAME=NUMBER (a finite number)", item)
        overrides[name.strip()] = x
    return overrides


_SITL_OPTIONS = {
    "scenario": "scenario",
    "autopilot": "autopilot",
    "trajectory": "trajectory",
    "seed": "seed",
    "log": "log",
    "signing_key": "signing_key",
    "gust_after_arm": "gust_after_arm_s",
}


def _cmd_sitl(args) -> int:
    from firmware_bridge import mavlink_io as mio
    from firmware_bridge.sitl import SitlConfig, main_sitl

    overrides = _param_overrides(args.param, "--param")
    for url in args.mavlink or ():
        try:
            mio.check_url(url)
        except mio.LinkError as exc:
            raise ConfigError("--mavlink", "a link URL", url, str(exc)) from None
    if args.duration is not None:
        _positive("--duration", args.duration, 1e7)
    if args.gust_after_arm is not None:
        validate.number("--gust-after-arm", args.gust_after_arm, 0.0, 1e6, unit="s")
    if args.seed is not None:
        validate.integer("--seed", args.seed, 0, 2**32 - 1)
    _out(args, "log")
    kw = _given(args, _SITL_OPTIONS)
    if args.mavlink:
        kw["urls"] = tuple(args.mavlink)
    cfg = SitlConfig(**kw, params=overrides)
    try:
        return main_sitl(cfg, duration=args.duration, realtime=not args.no_realtime)
    except ValueError as exc:
        raise Se23genError(str(exc)) from exc


def _cmd_plot_log(args) -> int:
    """Figures of a ``se23gen fly`` log (self-describing .npz) with se23gen.report."""
    import numpy as np

    from se23gen.report import Trace, plot_run
    from se23gen.sim.runner import attitude_error_deg

    try:
        data = np.load(args.log, allow_pickle=False)
        meta = json.loads(str(data["meta"]))
        log = data["log"]
    except (OSError, KeyError, ValueError) as exc:
        raise Se23genError(f"{args.log}: not a se23gen fly log ({exc})") from exc
    col = {c: i for i, c in enumerate(meta["columns"])}
    track = log[:, col["phase"]] == meta["phases"].index("track")
    if not track.any():
        raise Se23genError(f"{args.log}: no rows of the track phase (did the flight track?)")
    L = log[track]

    def cols(*names):
        return L[:, [col[n] for n in names]]

    t = L[:, col["t_mission"]] - L[0, col["t_mission"]]
    p, p_ref = cols("px", "py", "pz"), cols("rpx", "rpy", "rpz")
    R = cols(*[f"R{i}{j}" for i in range(3) for j in range(3)])
    R_ref = cols(*[f"rR{i}{j}" for i in range(3) for j in range(3)])
    name = f"{meta['summary'].get('controller', 'fly')}-flight"
    trace = Trace(
        controller=name,
        t=t,
        p=p,
        p_ref=p_ref,
        pos_err=np.linalg.norm(p - p_ref, axis=1),
        vel_err=np.linalg.norm(cols("vx", "vy", "vz") - cols("rvx", "rvy", "rvz"), axis=1),
        att_err_deg=attitude_error_deg(R, R_ref),
    )
    out = Path(args.out) if args.out else Path(args.log).with_suffix("")
    validate.output_path("--out", out, directory=True)
    paths = plot_run(trace, out)
    iv = data["intervals_ms"] if "intervals_ms" in data else np.zeros(0)
    if iv.size:
        from se23gen.report import _plt

        plt = _plt()
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.hist(iv, bins=200, log=True)
        ax.set_xlabel("send interval [ms]")
        ax.set_ylabel("count")
        ax.set_title(f"SET_ATTITUDE_TARGET intervals ({iv.size} sends)")
        paths.append(out / f"intervals_{name}.png")
        fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
        plt.close(fig)
    late = _late_cycles(log, col, meta)
    if late is not None:
        paths.append(out / "late_cycles.txt")
        paths[-1].write_text(late)
        print(late, end="")
    for path in paths:
        print(f"wrote {path}")
    return 0


def _late_cycles(log, col, meta) -> str | None:
    """The cycles whose compute ran past the period, and where their time went.

    For each late cycle: its receive / control / send sections (us), the
    messages it decoded, its solve time and iterations, and whether the kernel
    preempted the loop's thread or it page-faulted, against the medians of all
    streaming cycles; then in which section the excess over the median
    cycle fell.  A contiguous pause of the process lands in one section; a
    code path that is sometimes slow shows up in the same section with the
    same cause (many messages, many iterations) each time.
    """
    import numpy as np

    need = ("compute_us", "receive_us", "control_us", "send_us", "solve_us", "iterations")
    need += ("rx_messages", "preemptions", "blocked", "page_faults")
    if any(c not in col for c in need) or "streaming_states" not in meta:
        return None  # a log from before these columns
    period_us = 1e6 / float(meta["summary"]["rate_hz"])
    L = log[np.isin(log[:, col["state"]], meta["streaming_states"])]
    if not L.size:
        return None
    secs = ("receive_us", "control_us", "send_us")
    med = {c: float(np.nanmedian(L[:, col[c]])) for c in secs + ("solve_us", "rx_messages")}
    late = L[L[:, col["compute_us"]] > period_us]
    lines = [
        f"late cycles (compute past the {period_us:.0f} us period): {late.shape[0]} of "
        f"{L.shape[0]} streaming cycles",
        "medians over all streaming cycles: "
        + ", ".join(f"{c[:-3]} {med[c]:.0f} us" for c in secs + ("solve_us",))
        + f", {med['rx_messages']:.0f} messages decoded",
    ]
    if late.shape[0]:
        lines.append(
            "    t [s]  compute  receive (msgs)  control (solve, iter)     send   [us]"
            "  preempted blocked faults"
        )
        where = dict.fromkeys(("receive", "control", "solver", "send"), 0)
        for r in late:
            excess = {c: r[col[c]] - med[c] for c in secs}
            top = max(excess, key=excess.get)[:-3]
            solve = r[col["solve_us"]]
            if (
                top == "control"
                and np.isfinite(solve)
                and solve - med["solve_us"] > 0.5 * (excess["control_us"])
            ):
                top = "solver"
            where[top] += 1
            lines.append(
                f"{r[col['t']]:9.3f} {r[col['compute_us']]:8.0f} {r[col['receive_us']]:8.0f} "
                f"({r[col['rx_messages']]:3.0f})  {r[col['control_us']]:7.0f} ({solve:6.0f}, "
                f"{r[col['iterations']]:2.0f})  {r[col['send_us']]:7.0f}"
                f"  {r[col['preemptions']]:9.0f} {r[col['blocked']]:7.0f} "
                f"{r[col['page_faults']]:6.0f}   -> {top}"
            )
        pre = int((late[:, col["preemptions"]] > 0).sum())
        blk = int((late[:, col["blocked"]] > 0).sum())
        flt = int((late[:, col["page_faults"]] > 0).sum())
        lines.append(
            f"late cycles preempted (involuntary context switch): {pre}; blocked (voluntary "
            f"switch: a lock, the GIL, a blocking call): {blk}; with a page fault: {flt}"
        )
        lines.append(
            "the excess fell in: "
            + ", ".join(
                f"{k} {v}" + (" (inside the controller's step)" if k == "solver" else "")
                for k, v in where.items()
            )
        )
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    from se23gen.reference import TRAJECTORIES

    p = argparse.ArgumentParser(
        prog="se23gen",
        description="SE_2(3) error-dynamics controllers for quadrotors, generated as C.",
    )
    p.add_argument("--version", action="version", version=f"se23gen {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    sp = sub.add_parser("params", help="print the vehicle parameters (defaults or --params FILE)")
    sp.add_argument("--params", metavar="FILE", help="JSON object of QuadrotorParams fields")
    sp.set_defaults(func=_cmd_params)

    sp = sub.add_parser(
        "verify",
        help="verify the closed-form A, B against the Jacobian of the exact error dynamics",
    )
    sp.add_argument("--params", metavar="FILE", help="JSON object of QuadrotorParams fields")
    sp.add_argument("--samples", type=int, default=200, help="random stages (default 200)")
    sp.add_argument("--seed", type=int, default=0, help="seed of the random stages (default 0)")
    sp.add_argument("--json", metavar="FILE", help="also write the residuals as JSON")
    sp.set_defaults(func=_cmd_verify)

    sp = sub.add_parser("reference", help="sample a reference trajectory to CSV")
    sp.add_argument("--trajectory", choices=sorted(TRAJECTORIES), default="circle")
    sp.add_argument("--duration", type=float, default=None, help="s (default: one period)")
    sp.add_argument("--dt", type=float, default=0.01, help="sample step in s (default 0.01)")
    sp.add_argument("--drag-aware", action="store_true", help="attitude and thrust with drag D")
    sp.add_argument("--params", metavar="FILE", help="JSON object of QuadrotorParams fields")
    sp.add_argument("--out", metavar="FILE", help="CSV file (default: standard output)")
    sp.set_defaults(func=_cmd_reference)

    from se23gen import montecarlo, runs
    from se23gen.runs import BACKENDS, CONTROLLERS, SCENARIOS, TRAJECTORY_NAMES

    # the run commands' defaults are the constants the functions they call use
    def run_options(sp, controller: bool = True):
        if controller:
            sp.add_argument("--controller", choices=CONTROLLERS, default="mpc")
        sp.add_argument("--trajectory", choices=TRAJECTORY_NAMES, default=runs.DEFAULT_TRAJECTORY)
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
        sp.add_argument("--backend", choices=BACKENDS, default=runs.DEFAULT_BACKEND)
        sp.add_argument("--json", metavar="FILE", help="write the results as JSON")

    sp = sub.add_parser("sim", help="fly one controller in the simulator")
    run_options(sp)
    sp.add_argument("--scenario", choices=SCENARIOS, default="paper")
    sp.add_argument("--plots", metavar="DIR", help="write figures and report.md here")
    sp.set_defaults(func=_cmd_sim)

    sp = sub.add_parser("compare", help="fly every controller on one scenario; table + plots")
    run_options(sp, controller=False)
    sp.add_argument("--scenario", choices=SCENARIOS, default="paper")
    sp.add_argument("--plots", metavar="DIR", help="write figures and report.md here")
    sp.add_argument("--workers", type=int, default=None, help="processes (default: every core)")
    sp.set_defaults(func=_cmd_compare)

    sp = sub.add_parser("montecarlo", help="seeded robustness campaign (Cohen et al. style)")
    run_options(sp)
    sp.set_defaults(duration=montecarlo.DEFAULT_DURATION)
    sp.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    sp.add_argument("--workers", type=int, default=None, help="processes (default: every core)")
    sp.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="send the runs to a Dask distributed scheduler ('local' starts one)",
    )
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.set_defaults(func=_cmd_montecarlo)

    sp = sub.add_parser(
        "codegen", help="generate the C of an MPC config (CasADi + templates) and build it"
    )
    sp.add_argument("--config", metavar="FILE", help="a codegen TOML (see se23gen/configs/)")
    sp.add_argument("--out", metavar="DIR", help="output directory (default generated/NAME/)")
    sp.add_argument("--all", action="store_true", help="every packaged config into generated/NAME/")
    sp.add_argument("--root", metavar="DIR", help="with --all: instead of generated/")
    sp.add_argument("--no-compile", action="store_true", help="write the sources only")
    sp.set_defaults(func=_cmd_codegen)

    sp = sub.add_parser(
        "build", help="compile generated sources into DIR/build/libse23_mpc.so (no CasADi)"
    )
    sp.add_argument("directory", nargs="?", metavar="DIR", help="a generated/NAME/ directory")
    sp.add_argument("--all", action="store_true", help="every generated/*/ with a manifest")
    sp.set_defaults(func=_cmd_build)

    sp = sub.add_parser(
        "bench", help="time the generated MPC step against Python, QP solvers, acados, TinyMPC"
    )
    sp.add_argument("--json", metavar="FILE", help="write the results as JSON")
    sp.add_argument("--steps", type=int, default=10000, help="closed-loop steps (default 10000)")
    sp.add_argument("--horizons", default="10,20,40", help="N values (default 10,20,40)")
    sp.add_argument("--configs", default="mpc", help="packaged configs (mpc; or mpc,mpc-paper)")
    sp.add_argument("--skip-peers", action="store_true", help="no acados / TinyMPC environments")
    sp.add_argument(
        "--row-budget",
        type=float,
        default=20.0,
        help="s of solving per row before it stops (default 20; 0 = all steps)",
    )
    sp.add_argument(
        "--reference-budget",
        type=float,
        default=30.0,
        help="wall s of tight Clarabel reference solves per N (default 30; 0 = all)",
    )
    sp.add_argument(
        "--active-qps",
        type=int,
        default=200,
        help="recorded QPs re-solved with active bounds, for accuracy (default 200)",
    )
    sp.add_argument(
        "--peer-install-timeout",
        type=float,
        default=600.0,
        help="time limit of each peer environment's install, s (default 600)",
    )
    sp.add_argument(
        "--realtime-duration",
        type=float,
        default=30.0,
        help="s of the real-time-factor run (default 30; 0 = skip)",
    )
    sp.add_argument(
        "--sim-duration",
        type=float,
        default=10.0,
        help="s of the timed `se23gen sim --backend c` run (default 10; 0 = skip)",
    )
    sp.add_argument("--work", metavar="DIR", help="cache and scratch directory (default .bench/)")
    sp.set_defaults(func=_cmd_bench)
    _add_bridge_commands(sub)
    return p


def _add_bridge_commands(sub) -> None:
    """``fly``, ``sitl`` and ``plot-log`` (handlers import firmware_bridge lazily)."""
    from se23gen.runs import CONTROLLERS, SCENARIOS, TRAJECTORY_NAMES

    sp = sub.add_parser(
        "fly", help="fly a controller over MAVLink (companion loop)", formatter_class=_Formatter
    )
    F = {"cfg": _FLY}
    _opt(
        sp,
        "--connect",
        **F,
        field="connect",
        metavar="URL",
        help="pymavlink URL (PX4 SITL's offboard link)",
    )
    _opt(sp, "--controller", **F, field="controller", choices=CONTROLLERS, help="under test")
    _opt(sp, "--trajectory", **F, field="trajectory", choices=TRAJECTORY_NAMES, help="to track")
    _opt(sp, "--duration", **F, field="duration", type=float, help="tracked s, (0, 3600]")
    _opt(sp, "--rate", **F, field="rate_hz", type=float, help="loop rate in Hz, [20, 2000]")
    _opt(
        sp,
        "--backend",
        **F,
        field="backend",
        choices=("auto", "c", "python"),
        help="auto: the generated C library when built, else Python",
    )
    _opt(
        sp,
        "--signing-key",
        **F,
        field="signing_key",
        metavar="FILE",
        help="MAVLink 2 signing key (mode 600)",
    )
    _opt(
        sp, "--json", **F, field="json_path", metavar="FILE", help="write the exit summary as JSON"
    )
    _opt(
        sp,
        "--log",
        **F,
        field="log_path",
        metavar="FILE",
        help="write the flight log (.npz, for plot-log) here (default: no log)",
    )
    _opt(
        sp,
        "--pose",
        **F,
        field="pose_source",
        choices=("odometry", "local", "mocap"),
        help="pose input: ODOMETRY, LOCAL_POSITION_NED+ATTITUDE_QUATERNION, ATT_POS_MOCAP",
    )
    _opt(
        sp,
        "--pose-rate",
        **F,
        field="pose_rate_hz",
        type=float,
        help="nominal pose rate, (0, 1000] Hz",
    )
    _opt(
        sp,
        "--scenario",
        **F,
        field="scenario",
        choices=SCENARIOS,
        help="the controller's model parameters (with --lockstep also the SITL's plant)",
    )
    _opt(
        sp,
        "--params",
        **F,
        field="params_path",
        metavar="FILE",
        help="JSON object of QuadrotorParams fields",
    )
    sp.add_argument(
        "--thrust-poly",
        metavar="C0,C1,..",
        help="thrust calibration u = C0 + C1 f + ... instead of the hover map",
    )
    _opt(sp, "--tilt-max", **F, field="tilt_max_deg", type=float, help="tilt limit, (0, 90) deg")
    sp.add_argument(
        "--fence",
        metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
        help="geofence box in m, each MIN < MAX (default: the flight's box + 1 m)",
    )
    _opt(sp, "--target-system", **F, field="target_ids", index=0, type=int, help="[1, 255]")
    _opt(sp, "--target-component", **F, field="target_ids", index=1, type=int, help="[0, 255]")
    sp.add_argument(
        "--no-realtime",
        action="store_true",
        help="do not ask for SCHED_FIFO / a negative nice for the loop",
    )
    sp.add_argument(
        "--spin",
        action="store_true",
        help="busy-wait between cycles instead of sleeping (keeps one core at 100 %%; "
        "runs at nice -10, not SCHED_FIFO, whose throttle would stall a spinning loop)",
    )
    lk = sp.add_argument_group(
        "lockstep",
        "--lockstep flies an in-process SITL on one manual clock instead of --connect: "
        "deterministic, faster than real time, the same summary and log (timing "
        "figures are the manual clock's)",
    )
    S = {"cfg": _SITL}
    lk.add_argument("--lockstep", action="store_true", help="fly the in-process SITL")
    _opt(lk, "--autopilot", **S, field="autopilot", choices=("px4", "ardupilot"), help="profile")
    _opt(lk, "--seed", **S, field="seed", type=int, help="the SITL's sensor noise seed")
    lk.add_argument("--sitl-log", metavar="FILE", help="the SITL's ground truth CSV")
    lk.add_argument(
        "--sitl-param",
        metavar="NAME=VALUE",
        action="append",
        help="override an autopilot parameter of the SITL (repeatable)",
    )
    sp.set_defaults(func=_cmd_fly)

    sp = sub.add_parser(
        "sitl", help="a MAVLink SITL vehicle backed by the simulator", formatter_class=_Formatter
    )
    sp.add_argument(
        "--mavlink",
        metavar="URL",
        action="append",
        help="a link (repeatable; replaces the defaults udpout:127.0.0.1:14540 "
        "and udpout:127.0.0.1:14550)",
    )
    _opt(sp, "--scenario", **S, field="scenario", choices=SCENARIOS, help="the plant")
    _opt(sp, "--autopilot", **S, field="autopilot", choices=("px4", "ardupilot"), help="profile")
    _opt(
        sp,
        "--trajectory",
        **S,
        field="trajectory",
        choices=TRAJECTORY_NAMES,
        help="start landed under this trajectory's start",
    )
    _opt(
        sp,
        "--log",
        **S,
        field="log",
        metavar="FILE",
        help="ground truth CSV (+ FILE.events.jsonl) (default: none)",
    )
    _opt(sp, "--seed", **S, field="seed", type=int, help="sensor noise seed")
    _opt(
        sp,
        "--signing-key",
        **S,
        field="signing_key",
        metavar="FILE",
        help="MAVLink 2 signing key (mode 600)",
    )
    sp.add_argument(
        "--param",
        metavar="NAME=VALUE",
        action="append",
        help="override an autopilot parameter (repeatable)",
    )
    _opt(
        sp,
        "--gust-after-arm",
        **S,
        field="gust_after_arm_s",
        type=float,
        metavar="S",
        help="the scenario's gust S seconds after arming (default: none)",
    )
    sp.add_argument("--duration", type=float, default=None, help="stop after S (default: never)")
    sp.add_argument(
        "--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / a negative nice"
    )
    sp.set_defaults(func=_cmd_sitl)

    sp = sub.add_parser("plot-log", help="figures of a se23gen fly log")
    sp.add_argument("log", metavar="LOG", help="the .npz written by se23gen fly --log")
    sp.add_argument("--out", metavar="DIR", help="figure directory (default: LOG without .npz)")
    sp.set_defaults(func=_cmd_plot_log)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Se23genError as exc:
        print(f"se23gen {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
