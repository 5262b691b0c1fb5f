"""firmware_bridge.mavlink_io: the facade, frames, thrust map, parameters, modes.

Signing is tested in tests/test_bridge_signing.py, the receive and send paths
(parser, fuzz, blocked and non-blocking sends) in tests/test_bridge_parsing.py.
"""

from __future__ import annotations

import importlib
import math
import struct

import numpy as np
import pytest

# tests/test_bridge_sitl.py imports the fuzz helpers from here (their home: mavlink_fuzz.py)
from mavlink_fuzz import crc_valid_mutant as _crc_valid_mutant  # noqa: F401
from mavlink_fuzz import templates as _templates  # noqa: F401

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink

# --------------------------------------------------------------------------------------
# the facade
# --------------------------------------------------------------------------------------

#: Every module of firmware_bridge.wire the facade's docstring maps.
WIRE_MODULES = (
    "dialect",
    "clock",
    "frames",
    "thrust",
    "params",
    "modes",
    "signing",
    "signing_guard",
    "parser",
    "transports",
    "urls",
    "link",
)


def test_the_facade_re_exports_each_name_from_the_module_its_docstring_names():
    for name in mio.__all__:
        assert hasattr(mio, name), name
    homes = {}
    for short in WIRE_MODULES:
        module = importlib.import_module(f"firmware_bridge.wire.{short}")
        assert f":mod:`~firmware_bridge.wire.{short}`" in mio.__doc__, short
        for name in mio.__all__:
            if name in vars(module) and getattr(mio, name) is vars(module)[name]:
                homes.setdefault(name, short)
    assert set(homes) == set(mio.__all__)  # nothing in the facade is defined by it
    assert mio.mavlink.MAVLINK_MSG_ID_HEARTBEAT == 0 and mio.DIALECT == "common"


# --------------------------------------------------------------------------------------
# frames and quaternions
# --------------------------------------------------------------------------------------


def _random_rotation(rng):
    q = rng.standard_normal(4)
    return mio.rot_from_quat(q / np.linalg.norm(q))


def test_frame_maps_follow_conventions():
    T = mio.T_WORLD
    Tb = mio.T_BODY
    assert np.allclose(T @ T, np.eye(3)) and np.allclose(Tb @ Tb, np.eye(3))
    p = np.array([1.0, 2.0, 3.0])
    assert np.allclose(mio.ned_from_world(p), [2.0, 1.0, -3.0])
    assert np.allclose(mio.world_from_ned(mio.ned_from_world(p)), p)
    w = np.array([0.1, 0.2, 0.3])
    assert np.allclose(mio.frd_from_body(w), [0.1, -0.2, -0.3])
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = _random_rotation(rng)
        Rn = mio.rot_ned_frd_from_world(R)
        assert np.allclose(Rn, T @ R @ Tb)
        assert np.allclose(Rn.T @ Rn, np.eye(3)) and np.linalg.det(Rn) > 0
        assert np.allclose(mio.rot_world_from_ned_frd(Rn), R)
        # a body vector maps consistently: (R_ned_frd)(T_b v_b) = T (R v_b)
        v = rng.standard_normal(3)
        assert np.allclose(Rn @ (Tb @ v), T @ (R @ v))


def test_level_vehicle_facing_world_x_is_yaw_90_in_ned():
    # world x (east) forward, level: NED yaw = +90 deg
    q = mio.quat_ned_frd_from_world(np.eye(3))
    assert np.allclose(q, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])


def test_quaternion_roundtrip_and_branches():
    rng = np.random.default_rng(1)
    for _ in range(200):
        R = _random_rotation(rng)
        q = mio.quat_from_rot(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(mio.rot_from_quat(q), R, atol=1e-12)
    # 180 deg rotations (trace = -1) hit every Shepperd branch
    for axis in np.eye(3):
        R = 2.0 * np.outer(axis, axis) - np.eye(3)
        assert np.allclose(mio.rot_from_quat(mio.quat_from_rot(R)), R)
    assert np.all(np.isnan(mio.rot_from_quat([0, 0, 0, 0])))
    assert np.all(np.isnan(mio.rot_from_quat([math.nan, 0, 0, 1])))


# --------------------------------------------------------------------------------------
# thrust map, parameters, modes
# --------------------------------------------------------------------------------------


def test_thrust_map_hover_linear_and_clamped():
    tm = mio.ThrustMap("hover", hover_thrust_norm=0.4, weight_n=9.81)
    assert tm.to_normalised(9.81) == pytest.approx(0.4)
    assert tm.to_normalised(0.0) == 0.0
    assert tm.to_normalised(-5.0) == 0.0
    assert tm.to_normalised(1e6) == 1.0
    assert tm.to_normalised(math.nan) == 0.0
    assert tm.to_normalised(math.inf) == 1.0
    for f in (0.5, 3.0, 9.81, 20.0):
        assert tm.to_newtons(tm.to_normalised(f)) == pytest.approx(f)
    with pytest.raises(ValueError):
        mio.ThrustMap("hover", hover_thrust_norm=1.5)


def test_thrust_map_polynomial():
    tm = mio.ThrustMap("poly", coeffs=(0.02, 0.03, 0.0005), weight_n=9.81, f_max=30.0)
    for f in (0.0, 1.0, 9.81, 20.0):
        u = tm.to_normalised(f)
        assert 0.0 <= u <= 1.0
        assert tm.to_newtons(u) == pytest.approx(f, abs=1e-6)
    with pytest.raises(ValueError):
        mio.ThrustMap("poly", coeffs=(0.5, -0.1), f_max=10.0)  # decreasing


def test_param_encodings():
    # PX4 bytewise: the integer's bytes in the float
    carried = mio.encode_param(4001, mavlink.MAV_PARAM_TYPE_INT32, True)
    assert struct.pack("<f", carried) == struct.pack("<i", 4001)
    assert mio.decode_param(carried, mavlink.MAV_PARAM_TYPE_INT32, True) == 4001
    assert (
        mio.decode_param(
            mio.encode_param(-7, mavlink.MAV_PARAM_TYPE_INT32, True),
            mavlink.MAV_PARAM_TYPE_INT32,
            True,
        )
        == -7
    )
    # ArduPilot: C cast
    assert mio.encode_param(8, mavlink.MAV_PARAM_TYPE_INT32, False) == 8.0
    assert mio.decode_param(8.0, mavlink.MAV_PARAM_TYPE_INT32, False) == 8
    assert mio.decode_param(1.5, mavlink.MAV_PARAM_TYPE_REAL32, True) == 1.5


def test_px4_custom_modes():
    assert mio.px4_custom_mode(6) == 6 << 16
    assert mio.px4_mode_of(mio.px4_custom_mode(4, 6)) == (4, 6)
    assert mio.mode_name(mavlink.MAV_AUTOPILOT_PX4, 6 << 16) == "OFFBOARD"
    assert mio.mode_name(mavlink.MAV_AUTOPILOT_PX4, mio.px4_custom_mode(4, 6)) == "AUTO.LAND"
    assert mio.mode_name(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 4) == "GUIDED"
