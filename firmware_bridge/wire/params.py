"""Parameter values on the wire: PX4's bytewise INT32 encoding and ArduPilot's C cast.

PARAM_VALUE and PARAM_SET carry every value in a float; how an integer
parameter gets there depends on the autopilot (``bytewise``: PX4).
"""

from __future__ import annotations

import math
import struct
from typing import Any

from firmware_bridge.wire.dialect import mavlink

_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param(value: float, param_type: int, bytewise: bool) -> float:
    """The float that carries ``value`` in PARAM_VALUE / PARAM_SET.

    PX4 (``bytewise``) puts an integer's bytes into the float's bytes (the
    MAVLink bytewise encoding); ArduPilot casts the integer to float.
    """
    if param_type in _INT_TYPES and bytewise:
        fmt = _INT_TYPES[param_type]
        raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
        return struct.unpack("<f", raw)[0]
    return float(value)


def decode_param(carried: float, param_type: int, bytewise: bool) -> float:
    """Inverse of :func:`encode_param`: the parameter's value."""
    if param_type in _INT_TYPES:
        if bytewise:
            raw = struct.pack("<f", float(carried))
            fmt = _INT_TYPES[param_type]
            return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])
        return float(int(round(carried))) if math.isfinite(carried) else math.nan
    return float(carried)


def param_id_str(param_id: Any) -> str:
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0]
