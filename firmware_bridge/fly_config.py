"""The options of one flight (``se23gen fly``) and their checks, before anything opens.

:class:`FlyConfig` is what the command line fills in (``se23gen/cli.py``
reads its field defaults for ``--help``; it stays importable from
:mod:`firmware_bridge.companion`).  :func:`check_config` refuses a bad one
with a :class:`FlyError` naming the option, before a link, a controller or a
reference is built.  Units are SI except where an option says otherwise
(``--tilt-max`` in degrees), as ``docs/CONVENTIONS.md`` requires.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

from firmware_bridge import mavlink_io as mio
from firmware_bridge.estimator import ESTIMATORS

__all__ = ["FlyConfig", "FlyError", "check_config", "refuse"]


class FlyError(Exception):
    """A refusal before flight (bad configuration, unsafe autopilot, no link)."""


def refuse(exc: BaseException) -> int:
    """How ``se23gen fly`` refuses: one line on stderr naming the reason; exit code 2."""
    print(f"se23gen fly: error: {exc}", file=sys.stderr)
    return 2


@dataclass
class FlyConfig:
    """Options of one flight (``se23gen fly``); every field has a default."""

    connect: str = "udpin:0.0.0.0:14540"
    controller: str = "mpc"
    trajectory: str = "circle"
    duration: float = 30.0
    rate_hz: float = 500.0
    backend: str = "auto"  # auto | c | python
    signing_key: str | None = None
    json_path: str | None = None
    log_path: str | None = None  # no log unless asked (``--log FILE``)
    scenario: str = "realistic"  # whose controller params the companion believes
    params_path: str | None = None
    own_ids: tuple = (mio.COMPANION_SYSID, mio.COMPANION_COMPID)
    target_ids: tuple = (mio.AUTOPILOT_SYSID, mio.AUTOPILOT_COMPID)
    pose_source: str = "odometry"  # odometry | local | mocap
    pose_sender: tuple | None = None  # ids of the pose's sender (default: target_ids)
    pose_rate_hz: float = 100.0
    vel_alpha: float = 0.19
    estimator: str | None = None  # fd_lowpass | model_kf; None: the scenario's (estimator_name)
    thrust_poly: tuple | None = None
    tilt_max_deg: float | None = None  # None: 35, or the scenario's (mission.flight_limits)
    fence: tuple | None = None  # (xmin, xmax, ymin, ymax, zmin, zmax)
    takeoff_speed: float = 0.6
    land_speed: float = 0.5
    hover_s: float = 2.0
    prestream_s: float = 1.0
    heartbeat_timeout_s: float = 10.0
    param_timeout_s: float = 5.0
    pose_timeout_s: float = 5.0
    mode_confirm_s: float = 1.0
    arm_confirm_s: float = 2.0
    disarm_confirm_s: float = 3.0
    override_wait_s: float = 60.0
    failsafe_land_s: float = 30.0  # then stop commanding: the autopilot's own failsafe lands
    max_loss_timeout_s: float = 3.0
    overrun_frac: float = 0.8
    overrun_check: bool = True  # off in lockstep, where wall time means nothing
    watchdog_s: float = 0.2
    watchdog_thread: bool = True
    max_start_offset_m: float = 0.5
    realtime: bool = True  # ask for SCHED_FIFO (or a negative nice) for the loop
    spin: bool = False  # busy-wait between cycles (at nice -10, not SCHED_FIFO): see run()
    cpu: int | None = None  # pin the loop (and the threads it starts) to this CPU
    quiet: bool = False


def estimator_name(cfg: FlyConfig) -> str:
    """The bridge's estimator: ``--estimator``, else the scenario's (``model_kf`` where the
    simulator's scenario flies the model-aided filter, as ``aggressive`` does)."""
    if cfg.estimator is not None:
        return cfg.estimator
    from se23gen.sim import scenarios

    return "model_kf" if scenarios.make(cfg.scenario).estimator == "model_kf" else "fd_lowpass"


def check_config(cfg: FlyConfig) -> None:
    """Refuse a flight's options (FlyError naming the first bad one), in this order:
    rate, duration, the safety limits, pose source, controller, trajectory."""
    from se23gen import reference
    from se23gen.controllers.registry import CONTROLLERS

    if not (math.isfinite(cfg.rate_hz) and 20.0 <= cfg.rate_hz <= 2000.0):
        raise FlyError(f"--rate = {cfg.rate_hz!r}: allowed [20, 2000] Hz")
    if not (math.isfinite(cfg.duration) and 0 < cfg.duration <= 3600):
        raise FlyError(f"--duration = {cfg.duration!r}: allowed (0, 3600] s")
    _check_limits(cfg)
    if cfg.pose_source not in ("odometry", "local", "mocap"):
        raise FlyError(f"pose source {cfg.pose_source!r}: allowed odometry | local | mocap")
    if cfg.estimator is not None and cfg.estimator not in ESTIMATORS:
        raise FlyError(f"--estimator {cfg.estimator!r}: allowed {' | '.join(ESTIMATORS)}")
    if cfg.controller not in CONTROLLERS:
        raise FlyError(f"--controller {cfg.controller!r}: allowed {', '.join(CONTROLLERS)}")
    if cfg.trajectory not in reference.TRAJECTORIES:
        raise FlyError(
            f"--trajectory {cfg.trajectory!r}: allowed {', '.join(reference.TRAJECTORIES)}"
        )


def _check_limits(cfg: FlyConfig) -> None:
    """The safety limits and rates of a flight (FlyError naming them)."""
    from se23gen import validate
    from se23gen.exceptions import ConfigError

    try:
        if cfg.tilt_max_deg is not None:
            validate.number(
                "--tilt-max", cfg.tilt_max_deg, 0.0, 90.0, lo_open=True, hi_open=True, unit="deg"
            )
        validate.number("--pose-rate", cfg.pose_rate_hz, 0.0, 1000.0, lo_open=True, unit="Hz")
        ids = tuple(cfg.target_ids)
        if len(ids) != 2:
            raise ConfigError("target_ids", "(system, component)", cfg.target_ids)
        validate.integer("--target-system", ids[0], 1, 255)
        validate.integer("--target-component", ids[1], 0, 255)
        if cfg.fence is not None:
            f = validate.vector("--fence", list(cfg.fence), 6, unit="m")
            if not (f[0] < f[1] and f[2] < f[3] and f[4] < f[5]):
                raise ConfigError("--fence", "XMIN < XMAX, YMIN < YMAX, ZMIN < ZMAX", cfg.fence)
        if cfg.thrust_poly is not None:
            validate.vector("--thrust-poly", list(cfg.thrust_poly))
        if cfg.cpu is not None:
            allowed = available_cpus()
            if isinstance(cfg.cpu, bool) or not isinstance(cfg.cpu, int) or cfg.cpu not in allowed:
                raise ConfigError("--cpu", f"one of this process's CPUs {sorted(allowed)}", cfg.cpu)
    except ConfigError as exc:
        raise FlyError(str(exc)) from None


def available_cpus() -> set:
    """The CPUs this process may run on (``os.sched_getaffinity``; all of them where the
    platform has no affinity call)."""
    import os

    try:
        return set(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return set(range(os.cpu_count() or 1))
