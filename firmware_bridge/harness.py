"""Deterministic lockstep flights with fault injection: SITL + companion in one process.

:func:`lockstep_flight` wires a :class:`~firmware_bridge.sitl.Sitl` and a
:class:`~firmware_bridge.companion.Companion` through an in-memory link pair on
one :class:`~firmware_bridge.mavlink_io.ManualClock` and runs them with
:class:`~firmware_bridge.sitl.lockstep.Lockstep`: the same inputs give the same flight,
bit for bit, and a minute of flight takes seconds.  :func:`run_lockstep_fly`
is ``se23gen fly --lockstep``: the command line's flight, in lockstep, with
the same summary, JSON and log as a real-time flight (the summary's ``clock``
says ``lockstep``; its timing figures are then those of the manual clock).

Faults act on the vehicle -> companion direction (:class:`FaultTap`, installed
as the SITL end's transmit filter) during ``[t0, t1)`` seconds after the
companion's mission start (arming), on the pose messages (ODOMETRY by default):

* ``dropout``   -- pose frames are dropped;
* ``stuck``     -- the last pose frame before t0 is sent again instead of each new one;
* ``nan``       -- the position becomes NaN;
* ``delay``     -- pose frames are held back ``value`` s (released in order);
* ``jump``      -- the position is offset by ``value`` m along x;
* ``garbage``   -- random bytes (with MAVLink start markers) around every frame;
* ``quat``      -- the quaternion is scaled by ``value`` (not unit).

A modified frame is re-packed by an attacker who does not hold the signing key
(unsigned, or signed with ``attacker_key``), so with signing on every modified
frame must be rejected.  :class:`SecondSender` adds a foreign pose stream
(another system id, or the autopilot's ids from another address).
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass, field

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.sitl.telemetry import POSE_MESSAGES

__all__ = [
    "FaultTap",
    "PoseFault",
    "SecondSender",
    "WatcherActor",
    "lockstep_flight",
    "run_lockstep_fly",
]


@dataclass
class PoseFault:
    kind: str
    t0: float
    t1: float
    value: float = 0.0


@dataclass
class FaultTap:
    """The SITL end's transmit filter (module docstring)."""

    clock: object
    faults: list
    mission_t0: callable  # () -> mission start on the clock, or None before arming
    sysid: int = 1
    compid: int = 1
    attacker_key: bytes | None = None
    types: frozenset = frozenset({"ODOMETRY"})
    seed: int = 1
    counts: dict = field(default_factory=dict)
    captured: list = field(default_factory=list)  # genuine frames, for replay attacks

    def __post_init__(self) -> None:
        self.reader = mio.mavlink.MAVLink(None)  # no key: decodes signed frames unverified
        self.attacker = mio.packer(self.sysid, self.compid)
        if self.attacker_key is not None:
            self.attacker.signing.secret_key = self.attacker_key
            self.attacker.signing.sign_outgoing = True
            self.attacker.signing.link_id = 0
            self.attacker.signing.timestamp = mio.signing_timestamp_now() + 10**9
        self.rng = random.Random(self.seed)
        self.last_pose: bytes | None = None
        self.held: list = []  # (release time, frame)

    def _active(self):
        t0 = self.mission_t0()
        if t0 is None:
            return None
        t = self.clock.now() - t0
        for f in self.faults:
            if f.t0 <= t < f.t1:
                return f
        return None

    def _repack(self, msg) -> bytes:
        return mio.frame(self.attacker, msg)

    def __call__(self, buf: bytes):
        out = []
        now = self.clock.now()
        while self.held and self.held[0][0] <= now:
            out.append(self.held.pop(0)[1])
        try:
            msg = self.reader.decode(bytearray(buf))
        except Exception:  # noqa: BLE001
            return out + [buf]
        name = msg.get_type()
        if len(self.captured) < 2000 and name in POSE_MESSAGES:
            self.captured.append(buf)
        f = self._active()
        is_pose = name in self.types
        if f is None or (not is_pose and f.kind != "garbage"):
            if is_pose:
                self.last_pose = buf
            if f is None and self.held:  # a delay fault ended: keep the order
                self.held.append((now, buf))
                return out
            return out + [buf]
        self.counts[f.kind] = self.counts.get(f.kind, 0) + 1
        k = f.kind
        if k == "dropout":
            return out
        if k == "stuck":
            return out + [self.last_pose or buf]
        if k == "delay":
            self.held.append((now + f.value, buf))
            return out
        if k == "garbage":
            junk = bytes(
                self.rng.choice((0xFD, 0xFE, self.rng.randrange(256)))
                for _ in range(self.rng.randrange(1, 40))
            )
            return out + [junk + buf + junk[: self.rng.randrange(len(junk) + 1)]]
        if k == "nan":
            _set_position(msg, math.nan)
            return out + [self._repack(msg)]
        if k == "jump":
            _set_position(msg, f.value, add=True)
            return out + [self._repack(msg)]
        if k == "quat":
            if hasattr(msg, "q"):
                msg.q = [c * f.value for c in msg.q]
            return out + [self._repack(msg)]
        raise ValueError(f"unknown fault kind {k!r}")


def _set_position(msg, value: float, add: bool = False) -> None:
    for name in ("x",):
        if hasattr(msg, name):
            setattr(msg, name, (getattr(msg, name) + value) if add else value)


class SecondSender:
    """A foreign pose source: ODOMETRY at ``rate`` Hz far from the vehicle, on the clock.

    ``ids`` (sysid, compid) and ``addr`` (the datagram source) say who it
    pretends to be; it writes straight into the companion's receive queue.
    """

    def __init__(
        self,
        target_transport,
        clock,
        ids=(2, 1),
        addr=("intruder", 0),
        rate=100.0,
        key: bytes | None = None,
        offset_m: float = 3.0,
    ) -> None:
        self.tr = target_transport
        self.clock = clock
        self.addr = addr
        self.period = 1.0 / rate
        self.mav = mio.packer(*ids)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = mio.signing_timestamp_now() + 10**9
        self.offset = offset_m
        self.sent = 0
        self.t0 = clock.now()

    def tick(self) -> None:
        t = self.clock.now() - self.t0
        nan21 = [math.nan] + [0.0] * 20
        msg = mavlink.MAVLink_odometry_message(
            int(1e6 * (t + 1000.0)),
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_BODY_FRD,
            self.offset,
            self.offset,
            -2.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            nan21,
            nan21,
            0,
            mavlink.MAV_ESTIMATOR_TYPE_MOCAP,
            100,
        )
        self.tr.inject(mio.frame(self.mav, msg), self.addr)
        self.sent += 1


def lockstep_flight(
    fly: dict | None = None,
    sitl: dict | None = None,
    faults: list | None = None,
    *,
    extra_actors: list | None = None,
    seconds: float = 120.0,
    signing_key: bytes | None = None,
    attacker_key: bytes | None = None,
    fault_types=frozenset({"ODOMETRY"}),
    t0: float = 1000.0,
    run: bool = True,
):
    """Fly a whole mission in lockstep; returns ``(companion, sitl, lockstep, tap)``.

    ``fly`` / ``sitl``: keyword overrides of :class:`FlyConfig` / :class:`SitlConfig`
    (defaults here: the Python LQR, 4 s of circle, 1 s hover, brisk take-off and
    landing, no log files).
    ``extra_actors``: callables ``f(companion, sitl, clock) -> actor`` (e.g. a
    :class:`SecondSender`).  ``signing_key``: both ends sign with it.
    """
    from firmware_bridge.companion import ABORTED, DONE, Companion, FlyConfig
    from firmware_bridge.sitl import Lockstep, Sitl, SitlActor, SitlConfig

    clock = mio.ManualClock(t0)
    sa = ca = None
    if signing_key is not None:
        sa = mio.SigningConfig(key=signing_key, link_id=1)
        ca = mio.SigningConfig(key=signing_key, link_id=2)
    a, b = mio.memory_link_pair((1, 1), (1, 191), clock=clock, a_signing=sa, b_signing=ca)
    scfg = SitlConfig(urls=(), log=None)
    for k, v in (sitl or {}).items():
        setattr(scfg, k, v)
    vehicle = Sitl(scfg, links=[a], clock=clock)
    fcfg = FlyConfig(
        controller="lqr",
        backend="python",
        duration=4.0,
        log_path=None,
        json_path=None,
        watchdog_thread=False,
        quiet=True,
        overrun_check=False,
        hover_s=1.0,
        takeoff_speed=1.0,
        land_speed=1.0,
    )
    for k, v in (fly or {}).items():
        setattr(fcfg, k, v)
    comp = Companion(fcfg, link=b, clock=clock)
    tap = FaultTap(
        clock,
        list(faults or []),
        lambda: comp.t_mission0,
        attacker_key=attacker_key,
        types=fault_types,
    )
    a.transport.tx_filter = tap
    actors = [SitlActor(vehicle), comp]
    for make in extra_actors or []:
        actors.append(make(comp, vehicle, clock))
    ls = Lockstep(clock, actors)
    if run:
        ls.run(seconds, until=lambda: comp.state in (DONE, ABORTED))
    return comp, vehicle, ls, tap


class WatcherActor:
    """The companion's watchdog thread as a lockstep actor: :meth:`Watchdog.watch`
    every check period, on the manual clock (``extra_actors=[WatcherActor]``)."""

    def __init__(self, comp, vehicle, clock) -> None:
        self.watchdog = comp.watchdog
        self.period = self.watchdog.check_period_s
        self.watchdog.start(thread=False)

    def tick(self) -> None:
        self.watchdog.watch()


def corrupt_timestamp(frame: bytes, timestamp: int) -> bytes:
    """A signed frame with its signing timestamp replaced (the signature no longer matches)."""
    b = bytearray(frame)
    b[-12:-6] = struct.pack("<Q", timestamp)[:6]
    return bytes(b)


def run_lockstep_fly(cfg, sitl: dict | None = None, seconds: float | None = None) -> int:
    """``se23gen fly --lockstep``: fly ``cfg`` against an in-process SITL on one manual clock.

    ``cfg`` is the command line's :class:`~firmware_bridge.companion.FlyConfig`
    (``connect`` is unused; ``signing_key`` is a key file, and both ends sign
    with it); ``sitl``: :class:`~firmware_bridge.sitl.SitlConfig` overrides.
    Real-time-only machinery (watchdog thread, overrun check, scheduling) is off:
    the manual clock's time is not the machine's.  Prints the summary, writes the
    JSON and log as configured; returns the flight's exit code (2 on refusal).
    """
    from dataclasses import fields

    from firmware_bridge.companion import FlyError, report_flight
    from firmware_bridge.fly_config import refuse

    key = None
    if cfg.signing_key:
        try:
            key = mio.load_signing_key(cfg.signing_key)
        except (mio.SigningError, OSError) as exc:
            return refuse(exc)
    fly = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    fly.update(signing_key=None, watchdog_thread=False, overrun_check=False, realtime=False)
    if seconds is None:
        seconds = cfg.duration + cfg.hover_s + 300.0  # take-off, landing and every timeout
    try:
        comp, vehicle, _, _ = lockstep_flight(fly=fly, sitl=sitl, seconds=seconds, signing_key=key)
    except (FlyError, ValueError) as exc:  # the companion's refusals, the SITL's bad options
        return refuse(exc)
    vehicle.close()  # flushes its ground-truth log
    summary = comp.summary()
    report_flight(comp, summary, cfg)
    return int(summary["exit_code"])
