"""Robust parsing: MAVLink frames found in bytes, decoded, and every failure counted.

pymavlink's ``MAVLink.decode`` does the CRC, signature and payload work.
Unlike pymavlink's ``parse_char``, a frame that fails its CRC or length check
does not swallow the bytes after its start marker: the scan resumes one byte
after the bad marker, as the MAVLink C library does, so garbage in front of a
valid frame cannot hide it.  On datagram transports every datagram is parsed
on its own (a truncated frame at the end of one datagram never joins the next).
"""

from __future__ import annotations

from firmware_bridge.wire.dialect import mavlink

_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_MAX_BUFFER = 4096
#: :meth:`FrameParser._frame_length` of a v2 header whose incompat_flags are not ours.
_INVALID_FLAGS = 0


class FrameParser:
    """Finds MAVLink frames in bytes and decodes them with pymavlink's ``MAVLink.decode``.

    ``feed(data, datagram)`` returns the decoded messages; bad frames are
    counted (``bad_frames``, by reason in ``decode_errors``), skipped bytes
    counted (``garbage_bytes``) and the scan resumes one byte after a bad
    frame's start marker.  Frames of message ids outside the dialect are
    dropped the same way (``unknown_frames``): pymavlink decodes those before
    any CRC check, so they cannot be trusted to delimit anything.  With
    ``datagram=True`` the data is one datagram: an incomplete frame at its end
    is discarded; otherwise it is kept (bounded) for the next call.
    Never raises.
    """

    def __init__(self, mav) -> None:
        self.mav = mav
        self.buf = bytearray()
        self.bad_frames = 0
        self.garbage_bytes = 0
        self.unknown_frames = 0
        self.decode_errors: dict[str, int] = {}

    def _bad(self, reason: str) -> None:
        self.bad_frames += 1
        key = reason.split(" ", 3)[:3]
        k = " ".join(key)
        if len(self.decode_errors) < 64 or k in self.decode_errors:
            self.decode_errors[k] = self.decode_errors.get(k, 0) + 1

    def feed(self, data, datagram: bool = True) -> list:
        out: list = []
        if datagram:
            buf = bytearray(data)
        else:
            self.buf += data
            buf = self.buf
        n = len(buf)
        i = 0
        while i < n:
            if buf[i] != _V2 and buf[i] != _V1:
                i = self._skip_to_marker(buf, i, n)
                continue
            length = self._frame_length(buf, i, n)
            if length is None:  # the header itself is cut off
                if datagram:
                    self.garbage_bytes += n - i
                    i = n
                break
            if length == _INVALID_FLAGS:
                self.garbage_bytes += 1
                i += 1
                continue
            if n - i < length:
                if not datagram:
                    break  # wait for the rest of the frame
                # a datagram holds whole frames: this marker is not a frame start
                self.garbage_bytes += 1
                i += 1
                continue
            msg = self._decode(buf[i : i + length])
            if msg is None:  # not a frame after all: resync one byte past its marker
                self.garbage_bytes += 1
                i += 1
                continue
            out.append(msg)
            i += length
        self._finish(buf, i, n, datagram)
        return out

    def _skip_to_marker(self, buf, i: int, n: int) -> int:
        """Index of the next start marker after ``i`` (or ``n``); the bytes skipped are garbage."""
        j = i + 1
        while j < n and buf[j] != _V2 and buf[j] != _V1:
            j += 1
        self.garbage_bytes += j - i
        return j

    def _frame_length(self, buf, i: int, n: int) -> int | None:
        """Length of the frame whose marker is at ``i``, from its header; None when the
        header is not all there, ``_INVALID_FLAGS`` (counted) for unknown v2 flags."""
        if buf[i] == _V2:
            if n - i < 3:
                return None
            length = buf[i + 1] + 12
            flags = buf[i + 2]
            if flags & _SIGNED:
                length += 13
            if flags & ~_SIGNED:
                self._bad("invalid incompat_flags")
                return _INVALID_FLAGS
            return length
        if n - i < 2:
            return None
        return buf[i + 1] + 8

    def _decode(self, frame):
        """The message in ``frame``, or None (counted) when it fails to decode or its
        message id is outside the dialect."""
        try:
            msg = self.mav.decode(frame)
        except mavlink.MAVError as exc:
            self._bad(str(getattr(exc, "message", exc)))
            return None
        except Exception as exc:  # noqa: BLE001 - the receive path must survive anything
            self._bad(f"exception {type(exc).__name__}")
            return None
        if msg.get_type().startswith("UNKNOWN"):
            # pymavlink returns ids it does not know before checking any CRC: such a
            # "frame" proves nothing about where frames are
            self.unknown_frames += 1
            return None
        return msg

    def _finish(self, buf, i: int, n: int, datagram: bool) -> None:
        """Count what a datagram left unread; keep a stream's tail (bounded) for later."""
        if datagram:
            if i < n:
                self.garbage_bytes += n - i
        else:
            del buf[:i]
            if len(buf) > _MAX_BUFFER:
                self.garbage_bytes += len(buf)
                buf.clear()
