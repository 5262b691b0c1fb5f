"""``fly``, ``sitl``, ``plot-log``: the MAVLink bridge (``firmware_bridge/``) on the command line.

``fly`` runs the companion loop against an autopilot (or, with ``--lockstep``, against
the in-process SITL on one manual clock); ``sitl`` is the simulated MAVLink vehicle;
``plot-log`` turns a ``fly --log`` file into figures and the late-cycle table
(:mod:`se23gen.cli.late_cycles`).  The options' defaults are the fields of
``firmware_bridge.companion.FlyConfig`` and ``firmware_bridge.sitl.SitlConfig``, read
only when the help is shown (:mod:`se23gen.cli.options`): the handlers import
firmware_bridge lazily, and ``se23gen --help`` never loads it.
"""

from __future__ import annotations

import json
from operator import itemgetter
from pathlib import Path

from se23gen import validate
from se23gen.cli.inputs import PARAMS_HELP, fence, param_overrides, positive, thrust_poly
from se23gen.cli.options import ConfigDefaults, HelpFormatter
from se23gen.cli.output import check_output
from se23gen.exceptions import ConfigError, Se23genError

FLY = ConfigDefaults(
    "firmware_bridge.companion",
    "FlyConfig",
    {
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
        "estimator": "estimator",
        "params": "params_path",
        "tilt_max": "tilt_max_deg",
        "cpu": "cpu",
        "scenario": "scenario",
    },
)
SITL = ConfigDefaults(
    "firmware_bridge.sitl",
    "SitlConfig",
    {
        "scenario": "scenario",
        "autopilot": "autopilot",
        "trajectory": "trajectory",
        "seed": "seed",
        "log": "log",
        "signing_key": "signing_key",
        "gust_after_arm": "gust_after_arm_s",
    },
)
_AUTOPILOTS = ("px4", "ardupilot")
_SEEDS = (0, 2**32 - 1)
_SIGNING_KEY_HELP = "MAVLink 2 signing key (mode 600)"


def add_commands(sub) -> None:
    from se23gen.runs import CONTROLLERS, SCENARIOS, TRAJECTORY_NAMES

    sp = sub.add_parser(
        "fly", help="fly a controller over MAVLink (companion loop)", formatter_class=HelpFormatter
    )
    _add_fly_mission(sp, CONTROLLERS, TRAJECTORY_NAMES)
    _add_fly_pose_and_vehicle(sp, SCENARIOS)
    _add_fly_limits_and_scheduling(sp)
    _add_fly_lockstep(sp)
    sp.set_defaults(func=cmd_fly)
    _add_sitl(sub, SCENARIOS, TRAJECTORY_NAMES)

    sp = sub.add_parser("plot-log", help="figures of a se23gen fly log")
    sp.add_argument("log", metavar="LOG", help="the .npz written by se23gen fly --log")
    sp.add_argument("--out", metavar="DIR", help="figure directory (default: LOG without .npz)")
    sp.set_defaults(func=cmd_plot_log)


def _add_fly_mission(sp, controllers, trajectories) -> None:
    """The link, what flies and where its results go."""
    FLY.add(sp, "--connect", metavar="URL", help="pymavlink URL (PX4 SITL's offboard link)")
    FLY.add(sp, "--controller", choices=controllers, help="under test")
    FLY.add(sp, "--trajectory", choices=trajectories, help="to track")
    FLY.add(sp, "--duration", type=float, help="tracked s, (0, 3600]")
    FLY.add(sp, "--rate", type=float, help="loop rate in Hz, [20, 2000]")
    FLY.add(
        sp,
        "--backend",
        choices=("auto", "c", "python"),
        help="auto: the generated C library when built, else Python",
    )
    FLY.add(sp, "--signing-key", metavar="FILE", help=_SIGNING_KEY_HELP)
    FLY.add(sp, "--json", metavar="FILE", help="write the exit summary as JSON")
    FLY.add(
        sp,
        "--log",
        metavar="FILE",
        help="write the flight log (.npz, for plot-log) here (default: no log)",
    )


def _add_fly_pose_and_vehicle(sp, scenarios) -> None:
    """Where the pose comes from and what the controller believes of the vehicle."""
    from se23gen.estimation import BRIDGE_ESTIMATORS as ESTIMATORS

    FLY.add(
        sp,
        "--pose",
        choices=("odometry", "local", "mocap"),
        help="pose input: ODOMETRY, LOCAL_POSITION_NED+ATTITUDE_QUATERNION, ATT_POS_MOCAP",
    )
    FLY.add(sp, "--pose-rate", type=float, help="nominal pose rate, (0, 1000] Hz")
    FLY.add(
        sp,
        "--estimator",
        choices=ESTIMATORS,
        show=lambda v: (
            "the scenario's: model_kf for aggressive, else fd_lowpass" if v is None else v
        ),
        help="velocity: fd_lowpass (the source's, else a low-passed difference of poses) "
        "or model_kf (a Kalman filter on the poses and the commanded thrust, for 1 mm poses; "
        "the source's velocity unused)",
    )
    FLY.add(
        sp,
        "--scenario",
        choices=scenarios,
        help="the controller's model parameters (with --lockstep also the SITL's plant)",
    )
    FLY.add(sp, "--params", metavar="FILE", help=PARAMS_HELP)
    sp.add_argument(
        "--thrust-poly",
        metavar="C0,C1,..",
        help="thrust calibration u = C0 + C1 f + ... instead of the hover map",
    )


def _add_fly_limits_and_scheduling(sp) -> None:
    """Tilt and geofence limits, the autopilot's ids, and how the loop is scheduled."""
    FLY.add(
        sp,
        "--tilt-max",
        type=float,
        show=lambda v: "35 deg; a scenario with constraints: its tilt limit" if v is None else v,
        help="tilt limit, (0, 90) deg",
    )
    sp.add_argument(
        "--fence",
        metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
        help="geofence box in m, each MIN < MAX (default: the flight's box + 1 m; a scenario "
        "with constraints: + its fence margin)",
    )
    ids = {"field": "target_ids", "type": int}
    FLY.add(sp, "--target-system", **ids, show=itemgetter(0), help="[1, 255]")
    FLY.add(sp, "--target-component", **ids, show=itemgetter(1), help="[0, 255]")
    sp.add_argument(
        "--no-realtime",
        action="store_true",
        help="do not ask for SCHED_FIFO / a negative nice for the loop",
    )
    FLY.add(
        sp,
        "--cpu",
        type=int,
        help="pin the loop to this CPU (one of the process's; a real companion isolates "
        "it with isolcpus= and nohz_full= on the kernel command line, see the README)",
    )
    sp.add_argument(
        "--spin",
        action="store_true",
        help="busy-wait between cycles instead of sleeping (keeps one core at 100 %%; "
        "runs at nice -10, not SCHED_FIFO, whose throttle would stall a spinning loop)",
    )


def _add_fly_lockstep(sp) -> None:
    lk = sp.add_argument_group(
        "lockstep",
        "--lockstep flies an in-process SITL on one manual clock instead of --connect: "
        "deterministic, faster than real time, the same summary and log (timing "
        "figures are the manual clock's)",
    )
    lk.add_argument("--lockstep", action="store_true", help="fly the in-process SITL")
    SITL.add(lk, "--autopilot", choices=_AUTOPILOTS, help="profile")
    SITL.add(lk, "--seed", type=int, help="the SITL's sensor noise seed")
    lk.add_argument("--sitl-log", metavar="FILE", help="the SITL's ground truth CSV")
    lk.add_argument(
        "--sitl-param",
        metavar="NAME=VALUE",
        action="append",
        help="override an autopilot parameter of the SITL (repeatable)",
    )


def _add_sitl(sub, scenarios, trajectories) -> None:
    sp = sub.add_parser(
        "sitl", help="a MAVLink SITL vehicle backed by the simulator", formatter_class=HelpFormatter
    )
    SITL.add(
        sp,
        "--mavlink",
        field="urls",
        show=" and ".join,
        metavar="URL",
        action="append",
        help="a link (repeatable; replaces the defaults %(default)s)",
    )
    SITL.add(sp, "--scenario", choices=scenarios, help="the plant")
    SITL.add(sp, "--autopilot", choices=_AUTOPILOTS, help="profile")
    SITL.add(
        sp,
        "--trajectory",
        choices=trajectories,
        help="start landed under this trajectory's start",
    )
    SITL.add(
        sp, "--log", metavar="FILE", help="ground truth CSV (+ FILE.events.jsonl) (default: none)"
    )
    SITL.add(sp, "--seed", type=int, help="sensor noise seed")
    SITL.add(sp, "--signing-key", metavar="FILE", help=_SIGNING_KEY_HELP)
    sp.add_argument(
        "--param",
        metavar="NAME=VALUE",
        action="append",
        help="override an autopilot parameter (repeatable)",
    )
    SITL.add(
        sp,
        "--gust-after-arm",
        type=float,
        metavar="S",
        help="the scenario's gust S seconds after arming (default: none)",
    )
    sp.add_argument("--duration", type=float, default=None, help="stop after S (default: never)")
    sp.add_argument(
        "--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / a negative nice"
    )
    sp.set_defaults(func=cmd_sitl)


# --------------------------------------------------------------------------------------
# handlers
# --------------------------------------------------------------------------------------


def _check_url(flag: str, url: str) -> None:
    from firmware_bridge import mavlink_io as mio

    try:
        mio.check_url(url)
    except mio.LinkError as exc:
        raise ConfigError(flag, "a link URL", url, str(exc)) from None


def _check_fly_numbers(args) -> None:
    if args.duration is not None:
        positive("--duration", args.duration, 3600.0)
    if args.rate is not None:
        validate.number("--rate", args.rate, 20.0, 2000.0, unit="Hz")
    if args.pose_rate is not None:
        validate.number("--pose-rate", args.pose_rate, 0.0, 1000.0, lo_open=True, unit="Hz")
    if args.tilt_max is not None:
        validate.number(
            "--tilt-max", args.tilt_max, 0.0, 90.0, lo_open=True, hi_open=True, unit="deg"
        )


def _target_ids(args) -> tuple:
    """(system, component) of the autopilot: the options given, else FlyConfig's."""
    system, component = FLY.default("target_ids")
    if args.target_system is not None:
        system = validate.integer("--target-system", args.target_system, 1, 255)
    if args.target_component is not None:
        component = validate.integer("--target-component", args.target_component, 0, 255)
    return system, component


def cmd_fly(args) -> int:
    from firmware_bridge.companion import FlyConfig, run_fly
    from firmware_bridge.fly_config import FlyError, check_config, refuse

    _check_fly_numbers(args)
    if args.connect is not None and not args.lockstep:
        _check_url("--connect", args.connect)
    target = _target_ids(args)
    check_output(args, "json")
    check_output(args, "log")
    check_output(args, "sitl_log")
    cfg = FlyConfig(
        **FLY.given(args),
        thrust_poly=thrust_poly(args.thrust_poly) if args.thrust_poly else None,
        fence=fence(args.fence) if args.fence else None,
        target_ids=target,
        realtime=not args.no_realtime,
        spin=args.spin,
    )
    try:
        check_config(cfg)  # every option before anything starts
    except FlyError as exc:
        return refuse(exc)
    if args.lockstep:
        return _fly_lockstep(args, cfg)
    lockstep_only = {
        "--sitl-log": args.sitl_log,
        "--sitl-param": args.sitl_param,
        "--seed": args.seed,
        "--autopilot": args.autopilot,
    }
    given = [k for k, v in lockstep_only.items() if v is not None]
    if given:
        raise Se23genError(f"{', '.join(given)}: only with --lockstep")
    return run_fly(cfg)


def _fly_lockstep(args, cfg) -> int:
    """``fly --lockstep``: the flight against the in-process SITL, which flies ``cfg``'s
    scenario and trajectory."""
    from firmware_bridge.harness import run_lockstep_fly

    autopilot = args.autopilot or SITL.default("autopilot")
    seed = (
        SITL.default("seed")
        if args.seed is None
        else validate.integer("--seed", args.seed, *_SEEDS)
    )
    sitl = {
        "scenario": cfg.scenario,
        "autopilot": autopilot,
        "trajectory": cfg.trajectory,
        "seed": seed,
        "log": args.sitl_log,
        "params": param_overrides(args.sitl_param, "--sitl-param"),
    }
    if autopilot == "ardupilot" and "GUID_OPTIONS" not in sitl["params"]:
        sitl["params"]["GUID_OPTIONS"] = 8.0  # thrust as thrust: what the companion requires
    return run_lockstep_fly(cfg, sitl)


def cmd_sitl(args) -> int:
    from firmware_bridge.sitl import SitlConfig, main_sitl

    overrides = param_overrides(args.param, "--param")
    for url in args.mavlink or ():
        _check_url("--mavlink", url)
    if args.duration is not None:
        positive("--duration", args.duration, 1e7)
    if args.gust_after_arm is not None:
        validate.number("--gust-after-arm", args.gust_after_arm, 0.0, 1e6, unit="s")
    if args.seed is not None:
        validate.integer("--seed", args.seed, *_SEEDS)
    check_output(args, "log")
    kw = SITL.given(args)
    if args.mavlink:
        kw["urls"] = tuple(args.mavlink)
    cfg = SitlConfig(**kw, params=overrides)
    try:
        return main_sitl(cfg, duration=args.duration, realtime=not args.no_realtime)
    except ValueError as exc:
        raise Se23genError(str(exc)) from exc


def cmd_plot_log(args) -> int:
    """Figures of a ``se23gen fly`` log (self-describing .npz) with se23gen.report."""
    import numpy as np

    from se23gen.cli.late_cycles import late_cycles
    from se23gen.report import plot_run

    try:
        data = np.load(args.log, allow_pickle=False)
        meta = json.loads(str(data["meta"]))
        log = data["log"]
    except (OSError, KeyError, ValueError) as exc:
        raise Se23genError(f"{args.log}: not a se23gen fly log ({exc})") from exc
    col = {c: i for i, c in enumerate(meta["columns"])}
    trace = _tracking_trace(args.log, log, col, meta)
    out = Path(args.out) if args.out else Path(args.log).with_suffix("")
    validate.output_path("--out", out, directory=True)
    paths = plot_run(trace, out)
    intervals = data["intervals_ms"] if "intervals_ms" in data else np.zeros(0)
    if intervals.size:
        paths.append(_plot_send_intervals(intervals, out / f"intervals_{trace.controller}.png"))
    late = late_cycles(log, col, meta)
    if late is not None:
        paths.append(out / "late_cycles.txt")
        paths[-1].write_text(late)
        print(late, end="")
    for path in paths:
        print(f"wrote {path}")
    return 0


def _tracking_trace(name: str, log, col: dict, meta: dict):
    """The track phase of a flight log as a ``se23gen.report.Trace`` (errors against the
    reference the companion tracked)."""
    import numpy as np

    from se23gen.report import Trace
    from se23gen.sim.runner import attitude_error_deg

    track = log[:, col["phase"]] == meta["phases"].index("track")
    if not track.any():
        raise Se23genError(f"{name}: no rows of the track phase (did the flight track?)")
    L = log[track]

    def cols(*names):
        return L[:, [col[n] for n in names]]

    t = L[:, col["t_mission"]] - L[0, col["t_mission"]]
    p, p_ref = cols("px", "py", "pz"), cols("rpx", "rpy", "rpz")
    R = cols(*[f"R{i}{j}" for i in range(3) for j in range(3)])
    R_ref = cols(*[f"rR{i}{j}" for i in range(3) for j in range(3)])
    return Trace(
        controller=f"{meta['summary'].get('controller', 'fly')}-flight",
        t=t,
        p=p,
        p_ref=p_ref,
        pos_err=np.linalg.norm(p - p_ref, axis=1),
        vel_err=np.linalg.norm(cols("vx", "vy", "vz") - cols("rvx", "rvy", "rvz"), axis=1),
        att_err_deg=attitude_error_deg(R, R_ref),
    )


def _plot_send_intervals(intervals, path: Path) -> Path:
    """Histogram of the intervals between SET_ATTITUDE_TARGET sends."""
    from se23gen.report import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.hist(intervals, bins=200, log=True)
    ax.set_xlabel("send interval [ms]")
    ax.set_ylabel("count")
    ax.set_title(f"SET_ATTITUDE_TARGET intervals ({intervals.size} sends)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
