"""MAVLink 2 signing on a pymavlink ``MAVLink`` object, with the guard against a lockout.

pymavlink 2.4.50's ``MAVLink.check_signature`` (in
``pymavlink/dialects/v20/common.py``) reads the packet's timestamp, compares it
with ``signing.stream_timestamps[(link_id, sysid, compid)]`` and **stores it
there before comparing the HMAC**.  A single forged packet carrying the
legitimate sender's ids and a timestamp far in the future therefore fails its
signature check but leaves the stream's recorded timestamp in the future, and
every later genuine packet is rejected as "old timestamp": the legitimate
sender is locked out.  :func:`install_signing` replaces ``check_signature`` on
the ``MAVLink`` instance with :func:`_guarded_check_signature`, which verifies
the SHA-256 signature first and touches the timestamp table only for packets
whose signature is valid (then applies the same replay rules: a stream's
timestamps must increase; a new stream must not be more than one minute older
than our own timestamp).  :func:`signing_guard_selftest` proves the guard on
the installed pymavlink (tests run it).

The key, the timestamps and the config come from :mod:`firmware_bridge.wire.signing`.
"""

from __future__ import annotations

import hashlib
import struct
import types

from firmware_bridge.wire.dialect import mavlink
from firmware_bridge.wire.signing import SigningConfig, SigningError, signing_timestamp_now

#: A new stream may be at most this far (10 us units) behind our timestamp (1 minute).
NEW_STREAM_WINDOW = 6000 * 1000


def _signature(key: bytes, msgbuf) -> bytes:
    h = hashlib.sha256()
    h.update(key)
    h.update(msgbuf[:-6])
    return h.digest()[:6]


def _guarded_check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
    """``MAVLink.check_signature`` with the HMAC verified before any timestamp is stored.

    Same acceptance rules as pymavlink's (a stream's timestamps must increase;
    a new stream may be at most one minute behind our timestamp), but a packet
    whose signature is wrong changes no state.  The reason of a rejection is
    left in ``self._se23_sigfail`` for the link's counters.
    """
    signing = self.signing
    key = signing.secret_key
    if key is None or len(msgbuf) < 13:
        self._se23_sigfail = "bad_signature"
        return False
    if _signature(key, msgbuf) != bytes(msgbuf[-6:]):
        self._se23_sigfail = "bad_signature"
        return False
    tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    stream_key = (msgbuf[-13], srcSystem, srcComponent)
    last = signing.stream_timestamps.get(stream_key)
    if last is not None:
        if timestamp <= last:
            self._se23_sigfail = "replay"
            return False
    elif timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        self._se23_sigfail = "replay"
        return False
    signing.stream_timestamps[stream_key] = timestamp
    if timestamp > signing.timestamp:
        signing.timestamp = timestamp
    return True


def install_signing(mav, config: SigningConfig, counters: dict | None = None) -> None:
    """Enable MAVLink 2 signing on a pymavlink ``MAVLink`` object, with the guard.

    ``counters`` (a dict) receives ``rejected_unsigned``, ``rejected_bad_signature``
    and ``rejected_replay`` counts.
    """
    if not isinstance(config.key, (bytes, bytearray)) or len(config.key) != 32:
        raise SigningError("signing key: must be 32 bytes")
    counters = {} if counters is None else counters
    for k in ("rejected_unsigned", "rejected_bad_signature", "rejected_replay"):
        counters.setdefault(k, 0)
    s = mav.signing
    s.secret_key = bytes(config.key)
    s.sign_outgoing = bool(config.sign_outgoing)
    s.link_id = int(config.link_id) & 0xFF
    if config.store is not None:
        s.timestamp = config.store.initial_timestamp()
        s.stream_timestamps = dict(config.store.streams)
    else:
        s.timestamp = signing_timestamp_now()
    allow = frozenset(config.allow_unsigned)

    def allow_unsigned(m, msg_id) -> bool:
        reason = getattr(m, "_se23_sigfail", None) or "unsigned"
        m._se23_sigfail = None
        if reason == "unsigned" and msg_id in allow:
            return True
        counters["rejected_" + reason] = counters.get("rejected_" + reason, 0) + 1
        return False

    s.allow_unsigned_callback = allow_unsigned
    mav._se23_sigfail = None
    mav.check_signature = types.MethodType(_guarded_check_signature, mav)


def signing_guard_selftest() -> bool:
    """True when the guard stops a forged future-timestamp packet from locking out a sender.

    Builds a signed sender and a receiver with the same key, delivers one forged
    packet (sender's ids, wrong signature, timestamp a year ahead) and then a
    genuine packet; the genuine one must be accepted.
    """
    key = hashlib.sha256(b"se23gen-selftest").digest()
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tx.signing.secret_key = key
    tx.signing.sign_outgoing = True
    tx.signing.link_id = 3
    tx.signing.timestamp = signing_timestamp_now()
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    install_signing(rx, SigningConfig(key=key))
    good1 = bytearray(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx))
    forged = bytearray(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx))
    future = tx.signing.timestamp + 365 * 24 * 3600 * 100_000
    forged[-12:-6] = struct.pack("<Q", future)[:6]
    good2 = bytearray(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx))
    accepted = [_decodes(rx, buf) for buf in (good1, forged, good2)]
    return accepted == [True, False, True]


def _decodes(mav, buf) -> bool:
    """True when ``mav`` accepts the frame ``buf`` (its signature checks included)."""
    try:
        mav.decode(buf)
    except mavlink.MAVError:
        return False
    return True
