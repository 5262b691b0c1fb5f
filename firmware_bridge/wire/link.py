"""The MAVLink connection: one endpoint that packs and sends, receives and decodes.

:func:`open_link` connects by pymavlink URL (``udpin:``, ``udpout:``,
``tcp:``, ``tcpin:``, a serial device ``/dev/ttyX[,baud]``; checked first by
:func:`~firmware_bridge.wire.urls.check_url`) and wraps the transport
(:mod:`firmware_bridge.wire.transports`) in a :class:`Link`;
:func:`memory_link_pair` gives two in-process endpoints for lockstep tests.
A :class:`Link` never blocks unless asked to (:meth:`Link.wait` has a
timeout), never raises from :meth:`Link.poll` or :meth:`Link.send`, stamps
every received message with the injectable monotonic clock
(:mod:`firmware_bridge.wire.clock`) on receipt, parses with the
:class:`~firmware_bridge.wire.parser.FrameParser` and counts every failure
(bad frames, garbage, signing rejections, blocked, failed or dropped sends).
:func:`packer` and :func:`frame` build frames without a link (tests, injectors).
"""

from __future__ import annotations

import contextlib
import io
import select
import time
from dataclasses import dataclass, field
from typing import Any

from firmware_bridge.wire.clock import ManualClock, MonotonicClock
from firmware_bridge.wire.dialect import DIALECT, mavlink, mavutil
from firmware_bridge.wire.parser import FrameParser
from firmware_bridge.wire.signing import SigningConfig, signing_timestamp_now
from firmware_bridge.wire.signing_guard import install_signing
from firmware_bridge.wire.transports import _MemoryTransport, _StreamTransport, _UdpTransport
from firmware_bridge.wire.urls import LinkError, check_url


@dataclass
class Received:
    """A decoded message with its monotonic receipt time and (datagram) source address."""

    msg: Any
    t_rx: float
    addr: Any = None


class _NullFile:
    def write(self, buf) -> None:  # MAVLink.send is never used; packing only
        pass


@dataclass
class Link:
    """One MAVLink endpoint: pack and send, receive and decode, counted and stamped.

    Use :func:`open_link` or :func:`memory_link_pair` to make one.  Counters
    (``counters``): ``rx_datagrams``, ``rx_bytes``, ``rx_messages``,
    ``rx_bad_frames``, ``rx_garbage_bytes``, ``rejected_address`` (datagrams
    from a peer other than the locked one), the signing rejections
    (``rejected_unsigned``, ``rejected_bad_signature``, ``rejected_replay``),
    ``tx_messages``, ``tx_errors``, ``tx_blocked``, ``tx_dropped`` (a stream
    link's frames dropped whole because the peer did not keep up).
    """

    url: str
    transport: Any
    mav: Any
    clock: Any
    signing: SigningConfig | None = None
    counters: dict = field(default_factory=dict)
    sends_blocked: bool = False

    def __post_init__(self) -> None:
        for k in (
            "rx_datagrams",
            "rx_bytes",
            "rx_messages",
            "rx_bad_frames",
            "rx_garbage_bytes",
            "rejected_address",
            "tx_messages",
            "tx_errors",
            "tx_blocked",
            "tx_dropped",
        ):
            self.counters.setdefault(k, 0)
        self.parser = FrameParser(self.mav)
        if self.signing is not None:
            install_signing(self.mav, self.signing, self.counters)

    # -- receive ---------------------------------------------------------------------

    def poll(self, max_reads: int = 256) -> list[Received]:
        """Everything that has arrived (non-blocking), decoded and stamped on receipt."""
        out: list[Received] = []
        tr = self.transport
        c = self.counters
        now = self.clock.now
        for _ in range(max_reads):
            got = tr.recv()
            if got is None:
                break
            data, addr = got
            t_rx = now()
            c["rx_datagrams"] += 1
            c["rx_bytes"] += len(data)
            if tr.locked_peer is not None and addr is not None and addr != tr.locked_peer:
                c["rejected_address"] += 1
                continue
            bad0, gb0 = self.parser.bad_frames, self.parser.garbage_bytes
            msgs = self.parser.feed(data, tr.datagram)
            c["rx_bad_frames"] += self.parser.bad_frames - bad0
            c["rx_garbage_bytes"] += self.parser.garbage_bytes - gb0
            for m in msgs:
                out.append(Received(m, t_rx, addr))
            c["rx_messages"] += len(msgs)
        return out

    def feed(self, data: bytes, addr=None) -> list[Received]:
        """Decode bytes as if received now (tests; the fuzz harness)."""
        t_rx = self.clock.now()
        msgs = self.parser.feed(data, True)
        return [Received(m, t_rx, addr) for m in msgs]

    def wait(self, timeout: float) -> bool:
        """Block until data may be readable or ``timeout`` s pass (always bounded)."""
        fd = self.transport.fileno()
        timeout = max(0.0, min(float(timeout), 1.0))
        if fd is None:
            if isinstance(self.transport, _MemoryTransport) and self.transport.inbox:
                return True
            time.sleep(timeout)
            return False
        try:
            r, _, _ = select.select([fd], [], [], timeout)
            return bool(r)
        except (OSError, ValueError):
            time.sleep(timeout)
            return False

    def lock_peer(self, addr) -> None:
        """Accept datagrams only from ``addr`` and send only to it (udpin links)."""
        if addr is not None and getattr(self.transport, "datagram", False):
            self.transport.locked_peer = addr

    # -- send ------------------------------------------------------------------------

    def pack(self, msg) -> bytes:
        """Bytes of a message (sequence number advanced; signed when signing is on)."""
        return frame(self.mav, msg)

    def send(self, msg) -> bool:
        """Pack and send; False (counted) when blocked or the transport failed."""
        if self._blocked():  # before packing: a blocked link's sequence stands still
            return False
        try:
            buf = self.pack(msg)
        except Exception:  # noqa: BLE001 - a bad field value must not kill the loop
            self.counters["tx_errors"] += 1
            return False
        return self.send_bytes(buf)

    def send_bytes(self, buf: bytes) -> bool:
        if self._blocked():
            return False
        ok = self.transport.send(buf)
        if ok:
            self.counters["tx_messages"] += 1
        elif getattr(self.transport, "last_dropped", False):
            self.counters["tx_dropped"] += 1
        else:
            self.counters["tx_errors"] += 1
        return ok

    def _blocked(self) -> bool:
        """True, and counted, once the watchdog has stopped this link's sends."""
        if self.sends_blocked:
            self.counters["tx_blocked"] += 1
        return self.sends_blocked

    def block_sends(self) -> None:
        """Stop every further send (the watchdog's stop): irreversible for this link."""
        self.sends_blocked = True

    def refresh_signing_time(self) -> None:
        """Keep our signing timestamp at least the wall clock (call about once a second)."""
        if self.signing is not None:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, signing_timestamp_now())

    def save_signing_state(self) -> None:
        if self.signing is not None and self.signing.store is not None:
            s = self.mav.signing
            self.signing.store.save(s.timestamp, s.stream_timestamps)

    def close(self) -> None:
        self.save_signing_state()
        self.transport.close()


def open_link(
    url: str,
    source_system: int,
    source_component: int,
    *,
    clock=None,
    signing: SigningConfig | None = None,
    baud: int = 921600,
) -> Link:
    """A :class:`Link` for a pymavlink URL (``udpin:``/``udpout:``/``tcp:``/serial).

    The URL is checked first (:func:`check_url`); a URL that is malformed or
    cannot be opened (a refused TCP connection, a missing device) raises
    :class:`LinkError` with one line saying why.

    pymavlink opens the transport (``robust_parsing=True``); the link parses
    with :class:`FrameParser`.  Serial URLs: ``/dev/ttyACM0`` or
    ``/dev/ttyACM0,57600``.
    """
    check_url(url)
    clock = MonotonicClock() if clock is None else clock
    dev = url
    if "," in url and not url.startswith(("udp", "tcp")):
        dev, b = url.rsplit(",", 1)
        baud = int(b)
    try:
        # pymavlink prints its own connection errors; the LinkError below says it once
        with contextlib.redirect_stdout(io.StringIO()):
            conn = mavutil.mavlink_connection(
                dev,
                baud=baud,
                source_system=source_system,
                source_component=source_component,
                robust_parsing=True,
                dialect=DIALECT,
                autoreconnect=False,
            )
    except Exception as exc:  # noqa: BLE001 - socket / serial errors of every kind
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise LinkError(f"link {url}: cannot open ({reason})") from None
    conn.robust_parsing = True
    conn.mav.robust_parsing = True
    if isinstance(conn, mavutil.mavudp):
        transport = _UdpTransport(conn)
    else:
        transport = _StreamTransport(conn)
    return Link(url=url, transport=transport, mav=conn.mav, clock=clock, signing=signing)


def memory_link_pair(
    a_ids: tuple[int, int],
    b_ids: tuple[int, int],
    *,
    clock=None,
    a_signing: SigningConfig | None = None,
    b_signing: SigningConfig | None = None,
) -> tuple[Link, Link]:
    """Two connected in-process links (ids (sysid, compid) of each end)."""
    clock = ManualClock() if clock is None else clock
    ta, tb = _MemoryTransport("a"), _MemoryTransport("b")
    ta.peer, tb.peer = tb, ta
    return _memory_link(ta, a_ids, clock, a_signing), _memory_link(tb, b_ids, clock, b_signing)


def _memory_link(transport, ids: tuple[int, int], clock, signing) -> Link:
    return Link(
        url=f"memory:{transport.name}",
        transport=transport,
        mav=packer(*ids),
        clock=clock,
        signing=signing,
    )


def packer(sysid: int, compid: int, signing: SigningConfig | None = None):
    """A bare pymavlink ``MAVLink`` object for building frames (tests, injectors)."""
    mav = mavlink.MAVLink(_NullFile(), srcSystem=sysid, srcComponent=compid)
    if signing is not None:
        install_signing(mav, signing)
    return mav


def frame(mav, msg) -> bytes:
    """Pack ``msg`` with ``mav`` (sequence advanced; signed when ``mav`` signs)."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return bytes(buf)
