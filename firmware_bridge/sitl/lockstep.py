"""Lockstep: a SITL and a companion (and any other actor) on one manual clock.

:class:`Lockstep` drives actors on a :class:`~firmware_bridge.mavlink_io.ManualClock`,
alternately and deterministically, so a whole flight gives the same result bit
for bit and runs faster than real time; ``firmware_bridge/harness.py`` builds
its flights on it.  An actor is anything with a ``period`` (s) and a
``tick()``: the companion is one, a SITL is one through :class:`SitlActor`
(one plant step a tick).  The real-time driver is
:func:`firmware_bridge.sitl.realtime.run_realtime`.
"""

from __future__ import annotations

from firmware_bridge import mavlink_io as mio

__all__ = ["Lockstep", "SitlActor"]


class Lockstep:
    """Drive actors on one :class:`~firmware_bridge.mavlink_io.ManualClock`, deterministically.

    Each actor has a ``period`` (s) and a ``tick()``; :meth:`run` advances the
    clock to the earliest due actor and ticks it (ties in the order given, so a
    SITL listed first steps before the companion in the same instant).
    ``until(fn)`` stops early when ``fn()`` is true after a tick.
    """

    def __init__(self, clock: mio.ManualClock, actors: list) -> None:
        self.clock = clock
        self.actors = list(actors)
        t = clock.now()
        self.due = [t for _ in self.actors]

    def run(self, seconds: float, until=None) -> float:
        t_end = self.clock.now() + seconds
        while True:
            i = min(range(len(self.actors)), key=lambda j: (self.due[j], j))
            t = self.due[i]
            if t > t_end:
                break
            if t > self.clock.now():
                self.clock.t = t
            self.actors[i].tick()
            self.due[i] = t + self.actors[i].period
            if until is not None and until():
                break
        return self.clock.now()


class SitlActor:
    """A SITL as a lockstep actor (period = its dt)."""

    def __init__(self, sitl) -> None:
        self.sitl = sitl
        self.period = sitl.dt

    def tick(self) -> None:
        self.sitl.step()
