"""Transports under a :class:`~firmware_bridge.wire.link.Link`: bytes in and out, never blocking.

* :class:`_UdpTransport` -- a pymavlink UDP socket read and written directly
  (one datagram at a time, with its peer's address; ``udpin:`` answers every
  client until the link locks onto one).
* :class:`_StreamTransport` -- TCP (``tcp:``, ``tcpin:``) and serial
  (``/dev/ttyX[,baud]``): reads through the pymavlink mavfile, writes
  non-blocking through a bounded queue of whole frames
  (:data:`STREAM_TX_QUEUE_MAX`).
* :class:`_MemoryTransport` -- one end of an in-process datagram pipe
  (lockstep tests, fault injection).

Each has ``datagram``, ``locked_peer``, ``fileno()``, ``recv()`` (``(bytes,
addr)`` or None), ``send(buf)`` (False on failure, never raises) and
``close()``.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable


class _UdpTransport:
    """A pymavlink UDP socket read and written directly (datagrams, peer addresses)."""

    datagram = True

    def __init__(self, conn) -> None:
        self.conn = conn
        self.sock = conn.port
        self.server = bool(conn.udp_server)
        self.dest = None if self.server else conn.destination_addr
        self.peers: list = []  # udpin: who to answer (pymavlink answers every client)
        self.locked_peer = None

    def fileno(self):
        return self.sock.fileno()

    def recv(self):
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            return None
        if self.server and self.locked_peer is None and addr not in self.peers:
            if len(self.peers) < 16:
                self.peers.append(addr)
        return data, addr

    def send(self, buf) -> bool:
        try:
            if self.server:
                targets = [self.locked_peer] if self.locked_peer else self.peers
                for a in targets:
                    self.sock.sendto(buf, a)
                return bool(targets)
            self.sock.sendto(buf, self.dest)
            return True
        except OSError:
            return False

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


#: Bytes a stream link may hold back when the peer does not keep up (about 0.3 s
#: of the companion's stream); a frame that would overflow it is dropped whole.
STREAM_TX_QUEUE_MAX = 16384


class _StreamTransport:
    """TCP or serial through the pymavlink mavfile's own recv; writes of our own.

    A real-time loop must never block on a write: the descriptor is made
    non-blocking and what the kernel does not take at once waits in a bounded
    queue (whole frames; a partly written frame is finished first), flushed
    at every send.  A frame that would overflow the queue is dropped whole and
    counted (``dropped``; the link's ``tx_dropped``), so the peer's parser
    never sees a torn frame and the loop never waits for a slow peer.
    """

    datagram = False

    def __init__(self, conn) -> None:
        self.conn = conn
        self.locked_peer = None
        self._txq = bytearray()
        self.dropped = 0
        self.last_dropped = False
        self._fd: int | None = None  # the descriptor made non-blocking (tcpin: per client)

    def _write_fd(self) -> int | None:
        """The descriptor to write to, non-blocking; None: use the mavfile's write;
        -1: a listening TCP link with no client yet (nothing to write to)."""
        if getattr(self.conn, "listen", None) is not None and self.conn.port is None:
            return -1
        fd = self.fileno()
        if fd != self._fd:
            self._txq.clear()  # a new peer (tcpin) never starts mid-frame
            self._fd = fd
            if fd is not None:
                try:
                    os.set_blocking(fd, False)
                except OSError:
                    self._fd = None
        return self._fd

    def fileno(self):
        try:
            return self.conn.fd if self.conn.fd is not None else self.conn.port.fileno()
        except Exception:  # noqa: BLE001
            return None

    def recv(self):
        try:
            data = self.conn.recv(4096)
        except Exception:  # noqa: BLE001 - a dead port reads as no data
            return None
        if not data:
            return None
        if isinstance(data, str):
            data = data.encode("latin-1")
        return bytes(data), None

    def send(self, buf) -> bool:
        self.last_dropped = False
        fd = self._write_fd()
        if fd == -1:
            return True  # as a datagram to a port nobody listens on
        if fd is None:
            try:
                self.conn.write(buf)
                return True
            except Exception:  # noqa: BLE001
                return False
        if len(self._txq) + len(buf) > STREAM_TX_QUEUE_MAX:
            self.flush()
            if len(self._txq) + len(buf) > STREAM_TX_QUEUE_MAX:
                self.dropped += 1
                self.last_dropped = True
                return False
        self._txq += buf
        return self.flush()

    def flush(self) -> bool:
        """Write what the kernel takes now; False on a hard error (a dead port)."""
        while self._txq:
            try:
                n = os.write(self._fd, self._txq)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            if n <= 0:
                return True
            del self._txq[:n]
        return True

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001
            pass


class _MemoryTransport:
    """One end of an in-process datagram pipe (lockstep tests, fault injection)."""

    datagram = True

    def __init__(self, name: str) -> None:
        self.name = name
        self.inbox: deque = deque()
        self.peer: _MemoryTransport | None = None
        self.locked_peer = None
        self.closed = False
        #: Optional filter on what this end sends: f(bytes) -> bytes | list[bytes] | None.
        self.tx_filter: Callable | None = None

    def fileno(self):
        return None

    def recv(self):
        if self.inbox:
            return self.inbox.popleft()
        return None

    def inject(self, data: bytes, addr=("inject", 0)) -> None:
        """Deliver bytes to this end as if they came from ``addr``."""
        self.inbox.append((bytes(data), addr))

    def send(self, buf) -> bool:
        if self.closed or self.peer is None or self.peer.closed:
            return False
        out = self.tx_filter(bytes(buf)) if self.tx_filter is not None else bytes(buf)
        if out is None:
            return True
        for d in out if isinstance(out, list) else [out]:
            self.peer.inbox.append((d, (self.name, 0)))
        return True

    def close(self) -> None:
        self.closed = True
