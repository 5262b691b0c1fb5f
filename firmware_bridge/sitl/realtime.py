"""``se23gen sitl``: the SITL in real time on the monotonic clock, until stopped.

:func:`run_realtime` steps a :class:`~firmware_bridge.sitl.autopilot.Sitl` at
its dt against monotonic deadlines; after a stall of more than 100 ms it
re-anchors its deadlines (a ``realtime_slip`` event) instead of fast-forwarding
the physics.  :func:`main_sitl` is the command: the SITL, its links and log,
SIGTERM / SIGINT to stop, the garbage collector frozen for the run.
"""

from __future__ import annotations

import gc
import math
import signal
import sys

__all__ = ["main_sitl", "run_realtime"]

#: A stall longer than this (s) re-anchors the real-time deadlines.
SLIP_S = 0.1


def run_realtime(sitl, duration: float | None = None) -> None:
    """Step ``sitl`` in real time until ``sitl.stop()`` or ``duration`` s."""
    clock = sitl.clock
    t0 = clock.now()
    k = 0
    while not sitl.stopped:
        deadline = t0 + k * sitl.dt
        now = clock.now()
        if now < deadline:
            clock.sleep_until(deadline)
        elif now - deadline > SLIP_S:
            sitl._event("realtime_slip", behind_s=now - deadline)
            t0 = now - k * sitl.dt
        sitl.step()
        k += 1
        if duration is not None and k * sitl.dt >= duration:
            break
        if k % 250 == 0:
            sitl.log.flush()
            for link in sitl.links:
                link.refresh_signing_time()
        if k % 500 == 0:
            gc.collect(0)


def main_sitl(cfg, duration: float | None = None, realtime: bool = True) -> int:
    """``se23gen sitl``: run until SIGTERM / SIGINT (or ``duration`` s, > 0)."""
    from firmware_bridge.sitl.autopilot import Sitl

    if duration is not None and not (
        isinstance(duration, int | float) and math.isfinite(duration) and 0 < duration <= 1e7
    ):
        raise ValueError(f"--duration = {duration!r} is invalid: allowed (0, 1e7] s or none")
    sitl = Sitl(cfg)
    if realtime:
        from firmware_bridge.safety import realtime_priority

        print(f"se23gen sitl: scheduling: {realtime_priority()}", file=sys.stderr, flush=True)
    print(
        f"se23gen sitl: {cfg.autopilot} vehicle, scenario {sitl.scenario.name}, home "
        f"{tuple(round(float(v), 3) for v in sitl.home_xyz)}, links: {', '.join(cfg.urls)}",
        flush=True,
    )

    def _stop(signum, frame):
        sitl.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        sitl.run(duration)
    finally:
        gc.enable()
        sitl.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"se23gen sitl: stopped after {sitl.t_sim:.1f} s of simulated flight", file=sys.stderr)
    return 0
