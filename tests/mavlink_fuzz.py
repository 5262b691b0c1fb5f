"""Fuzz material for the MAVLink receive paths: frame templates and CRC-valid mutants.

Used by tests/test_bridge_parsing.py (the link's parser) and
tests/test_bridge_sitl.py (the vehicle's handlers); pytest puts this folder on
``sys.path`` (see tests/conftest.py).
"""

from __future__ import annotations

import math
import random
import struct

from firmware_bridge.mavlink_io import mavlink


def templates() -> list:
    """One message of each type the bridge reads or writes, with plausible fields."""
    nan21 = [math.nan] + [0.0] * 20
    M = mavlink
    return [
        M.MAVLink_odometry_message(
            123456,
            1,
            12,
            1.0,
            2.0,
            -1.0,
            [1, 0, 0, 0],
            0.1,
            0.2,
            0.3,
            0.01,
            0.02,
            0.03,
            nan21,
            nan21,
            0,
            6,
            100,
        ),
        M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3),
        M.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -1.0, 0.1, 0.2, 0.3),
        M.MAVLink_attitude_quaternion_message(
            1000, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0, 0, 0, 0]
        ),
        M.MAVLink_highres_imu_message(
            1000, 0, 0, -9.81, 0.1, 0.2, 0.3, 0, 0, 0, 1013, 0, 0, 25, 0x1FFF, 0
        ),
        M.MAVLink_att_pos_mocap_message(1000, [1, 0, 0, 0], 1.0, 2.0, -1.0, nan21),
        M.MAVLink_param_value_message(b"COM_OF_LOSS_T", 1.0, 9, 24, 0),
        M.MAVLink_command_ack_message(176, 0, 0, 0, 1, 191),
        M.MAVLink_extended_sys_state_message(0, 1),
        M.MAVLink_statustext_message(6, b"hello", 0, 0),
        M.MAVLink_set_attitude_target_message(10, 1, 1, 128, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.4),
        M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
    ]


#: Float bit patterns a mutant writes into payloads (NaN, infinities, extremes).
SPECIAL_FLOATS = [struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf, 3e38, -3e38, 1e-45)]


def crc_valid_mutant(rng: random.Random, base: bytes) -> bytes:
    """A mutant of the v2 frame ``base`` whose CRC is valid again: another message id,
    a shorter or longer payload, flipped bytes, special floats, unknown flags, another
    source; what is left to catch it is the decoder and the handlers."""
    b = bytearray(base[:-2])  # header + payload, CRC dropped
    n_pay = b[1]
    r = rng.random()
    if r < 0.15:  # another message id (CRC made valid for it)
        mid = (
            rng.choice(list(mavlink.mavlink_map)) if rng.random() < 0.9 else rng.randrange(1 << 24)
        )
        b[7:10] = struct.pack("<I", mid)[:3]
    if rng.random() < 0.2:  # truncate or extend the payload
        new = max(1, min(255, n_pay + rng.randint(-n_pay + 1, 40)))
        pay = bytes(b[10:]) + bytes(rng.randrange(256) for _ in range(max(0, new - n_pay)))
        b = b[:10] + bytearray(pay[:new])
        b[1] = new
        n_pay = new
    for _ in range(rng.randint(1, 6)):  # byte flips and special floats in the payload
        if rng.random() < 0.5 and n_pay >= 4:
            i = 10 + 4 * rng.randrange(n_pay // 4)
            b[i : i + 4] = rng.choice(SPECIAL_FLOATS)
        else:
            b[10 + rng.randrange(n_pay)] = rng.randrange(256)
    if rng.random() < 0.03:
        b[2] = rng.choice((0x02, 0x80))  # unknown incompat flag
    if rng.random() < 0.05:
        b[5], b[6] = rng.randrange(256), rng.randrange(256)  # another source
    mid = b[7] | (b[8] << 8) | (b[9] << 16)
    extra = mavlink.mavlink_map[mid].crc_extra if mid in mavlink.mavlink_map else rng.randrange(256)
    crc = mavlink.x25crc(bytes(b[1:]) + bytes([extra]))
    return bytes(b) + struct.pack("<H", crc.crc)
