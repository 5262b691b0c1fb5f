"""Injectable clocks in monotonic seconds: the real one and a manual one for lockstep.

Every :class:`~firmware_bridge.wire.link.Link` stamps what it receives with its
clock's ``now``; the companion loop and the SITL sleep with ``sleep_until``
and time their compute with ``perf`` and ``cpu_now``.  Both clocks have the
same face (``kind``, ``now``, ``perf``, ``cpu_now``, ``usage``,
``sleep_until``), so a whole flight runs on a :class:`ManualClock` unchanged.
"""

from __future__ import annotations

import os
import resource
import time

#: sched_yield: gives the CPU to a runnable thread of the same priority and releases the GIL.
yield_cpu = getattr(os, "sched_yield", lambda: None)

# per-thread resource usage is Linux's; elsewhere the process's (the loop is its main load)
_RUSAGE_THREAD = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)


class MonotonicClock:
    """``time.monotonic()`` with a sleep that lands on deadlines.

    :meth:`sleep_until` sleeps with ``time.sleep`` until ``spin_s`` before the
    deadline and spins the rest (Linux wakes a sleeping thread tens of us late;
    the spin keeps the send instant on the deadline).  ``spin_s = inf`` never
    sleeps (``se23gen fly --spin``): on a VM an idle vCPU is descheduled by the
    host and resumes with cold caches, which doubles the next cycle's cost.
    """

    kind = "monotonic"

    def __init__(self, spin_s: float = 2.5e-4) -> None:
        self.spin_s = float(spin_s)
        self.now = time.monotonic
        #: Interval timer for compute (the solve): the finest clock there is.
        self.perf = time.perf_counter
        #: CPU time of the calling thread (s): tells a cycle that computed past its
        #: period from one whose thread was off the CPU (preempted; not a VM pause).
        self.cpu_now = time.thread_time

    @staticmethod
    def usage() -> tuple[int, int, int, int]:
        """The calling thread's (involuntary, voluntary context switches, minor, major
        page faults)."""
        r = resource.getrusage(_RUSAGE_THREAD)
        return r.ru_nivcsw, r.ru_nvcsw, r.ru_minflt, r.ru_majflt

    def sleep_until(self, deadline: float) -> None:
        now = time.monotonic
        rest = deadline - now() - self.spin_s
        if rest > 0:
            time.sleep(rest)
        while now() < deadline:
            # sched_yield releases the GIL, so a thread waiting for it (the watchdog)
            # runs now rather than after the interpreter's 5 ms switch interval, in
            # the middle of the next cycle; it returns in about a microsecond without
            # letting the CPU idle (time.sleep(0) would sleep the timer slack, ~80 us)
            yield_cpu()


class ManualClock:
    """A clock that moves only when told: lockstep runs and deterministic tests."""

    kind = "lockstep"

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def perf(self) -> float:
        """Compute is timed on the lockstep clock too: zero unless the clock moves."""
        return self.t

    def cpu_now(self) -> float:
        """Lockstep time charges no CPU time: compute is zero by construction."""
        return 0.0

    @staticmethod
    def usage() -> tuple[int, int, int, int]:
        return 0, 0, 0, 0

    def advance(self, dt: float) -> float:
        self.t += float(dt)
        return self.t

    def sleep_until(self, deadline: float) -> None:
        if deadline > self.t:
            self.t = float(deadline)
