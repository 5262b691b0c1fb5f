"""MAVLink links, frames and signing: everything the bridge says on the wire goes through here.

This module is the bridge's one face onto MAVLink (pymavlink 2.4.50, MAVLink 2,
the ``common`` dialect); ``import firmware_bridge.mavlink_io as mio`` and use
``mio.NAME``.  The code lives in the small modules of
:mod:`firmware_bridge.wire`, one concern each, and every name below is
re-exported from there unchanged:

=============================================  ===========================================
where                                          what
=============================================  ===========================================
:mod:`~firmware_bridge.wire.dialect`           ``mavlink`` (the dialect module), ``DIALECT``;
                                               the ids: autopilot 1/1, companion 1/191
                                               (``MAV_COMP_ID_ONBOARD_COMPUTER``), ground
                                               station 255/190
:mod:`~firmware_bridge.wire.clock`             ``MonotonicClock`` (sleeps to deadlines, then
                                               spins), ``ManualClock`` (lockstep)
:mod:`~firmware_bridge.wire.frames`            NED/FRD <-> world/FLU (docs/CONVENTIONS.md,
                                               at this boundary only): ``T_WORLD``,
                                               ``T_BODY``, ``ned_from_world`` and inverses,
                                               rotations, Hamilton quaternions (w, x, y, z)
:mod:`~firmware_bridge.wire.thrust`            ``ThrustMap``: newtons <-> the normalised
                                               [0, 1] thrust of SET_ATTITUDE_TARGET
:mod:`~firmware_bridge.wire.params`            PX4's bytewise INT32 encoding and ArduPilot's
                                               C cast (``encode_param``, ``decode_param``)
:mod:`~firmware_bridge.wire.modes`             PX4 custom modes (main mode in bits 16-23,
                                               sub mode in bits 24-31), ArduCopter modes
:mod:`~firmware_bridge.wire.signing`           MAVLink 2 signing material:
                                               ``load_signing_key`` (owner-only key files),
                                               ``SigningTimestampStore`` (timestamps
                                               persisted), ``SigningConfig``
:mod:`~firmware_bridge.wire.signing_guard`     ``install_signing`` with the guard against
                                               pymavlink 2.4.50's timestamp-before-signature
                                               check (a forged packet would lock the sender
                                               out), ``signing_guard_selftest``
:mod:`~firmware_bridge.wire.parser`            ``FrameParser``: frames found and decoded,
                                               resync one byte past a bad marker, every
                                               failure counted by reason
:mod:`~firmware_bridge.wire.transports`        UDP, TCP / serial (non-blocking writes through
                                               a bounded queue of whole frames,
                                               ``STREAM_TX_QUEUE_MAX``), in-process memory
:mod:`~firmware_bridge.wire.urls`              ``check_url``, ``LinkError``: a link URL
                                               checked before anything is opened
:mod:`~firmware_bridge.wire.link`              ``Link`` (never blocks unless asked, never
                                               raises from ``poll`` / ``send``, stamps on
                                               receipt, counts), ``Received``,
                                               ``open_link``, ``memory_link_pair``,
                                               ``packer``, ``frame``
=============================================  ===========================================

``firmware_bridge.wire.dialect`` sets ``MAVLINK20=1`` before pymavlink is first
imported, so importing this module (or any of ``wire``) picks MAVLink 2.
"""

from __future__ import annotations

from firmware_bridge.wire.clock import ManualClock, MonotonicClock
from firmware_bridge.wire.dialect import (
    AUTOPILOT_COMPID,
    AUTOPILOT_SYSID,
    COMPANION_COMPID,
    COMPANION_SYSID,
    DIALECT,
    GCS_COMPID,
    GCS_SYSID,
    mavlink,
)
from firmware_bridge.wire.frames import (
    T_BODY,
    T_WORLD,
    body_from_frd,
    frd_from_body,
    ned_from_world,
    quat_from_rot,
    quat_ned_frd_from_world,
    rot_from_quat,
    rot_ned_frd_from_world,
    rot_world_from_ned_frd,
    world_from_ned,
    world_rot_from_quat_ned_frd,
)
from firmware_bridge.wire.link import (
    Link,
    Received,
    frame,
    memory_link_pair,
    open_link,
    packer,
)
from firmware_bridge.wire.modes import (
    APM_ALT_HOLD,
    APM_AUTO,
    APM_BRAKE,
    APM_GUIDED,
    APM_LAND,
    APM_LOITER,
    APM_MODE_NAMES,
    APM_RTL,
    APM_STABILIZE,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_MISSION,
    PX4_AUTO_READY,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_STABILIZED,
    PX4_MODE_NAMES,
    PX4_OFFBOARD_LOSS_ACTIONS,
    mode_name,
    px4_custom_mode,
    px4_mode_of,
)
from firmware_bridge.wire.params import decode_param, encode_param, param_id_str
from firmware_bridge.wire.parser import FrameParser
from firmware_bridge.wire.signing import (
    DEFAULT_ALLOW_UNSIGNED,
    SIGNING_EPOCH,
    SigningConfig,
    SigningError,
    SigningTimestampStore,
    load_signing_key,
    signing_timestamp_now,
)
from firmware_bridge.wire.signing_guard import (
    NEW_STREAM_WINDOW,
    install_signing,
    signing_guard_selftest,
)
from firmware_bridge.wire.thrust import ThrustMap
from firmware_bridge.wire.transports import STREAM_TX_QUEUE_MAX
from firmware_bridge.wire.transports import (  # for tests that build a Link by hand
    _MemoryTransport as _MemoryTransport,
)
from firmware_bridge.wire.urls import URL_SCHEMES, LinkError, check_url

__all__ = [
    # dialect and ids
    "DIALECT",
    "mavlink",
    "AUTOPILOT_COMPID",
    "AUTOPILOT_SYSID",
    "COMPANION_COMPID",
    "COMPANION_SYSID",
    "GCS_COMPID",
    "GCS_SYSID",
    # clocks
    "ManualClock",
    "MonotonicClock",
    # frames and quaternions
    "T_BODY",
    "T_WORLD",
    "body_from_frd",
    "frd_from_body",
    "ned_from_world",
    "quat_from_rot",
    "quat_ned_frd_from_world",
    "rot_from_quat",
    "rot_ned_frd_from_world",
    "rot_world_from_ned_frd",
    "world_from_ned",
    "world_rot_from_quat_ned_frd",
    # thrust, parameters, modes
    "ThrustMap",
    "decode_param",
    "encode_param",
    "param_id_str",
    "APM_ALT_HOLD",
    "APM_AUTO",
    "APM_BRAKE",
    "APM_GUIDED",
    "APM_LAND",
    "APM_LOITER",
    "APM_MODE_NAMES",
    "APM_RTL",
    "APM_STABILIZE",
    "PX4_AUTO_LAND",
    "PX4_AUTO_LOITER",
    "PX4_AUTO_MISSION",
    "PX4_AUTO_READY",
    "PX4_AUTO_RTL",
    "PX4_AUTO_TAKEOFF",
    "PX4_MAIN_ACRO",
    "PX4_MAIN_ALTCTL",
    "PX4_MAIN_AUTO",
    "PX4_MAIN_MANUAL",
    "PX4_MAIN_OFFBOARD",
    "PX4_MAIN_POSCTL",
    "PX4_MAIN_STABILIZED",
    "PX4_MODE_NAMES",
    "PX4_OFFBOARD_LOSS_ACTIONS",
    "mode_name",
    "px4_custom_mode",
    "px4_mode_of",
    # signing
    "DEFAULT_ALLOW_UNSIGNED",
    "NEW_STREAM_WINDOW",
    "SIGNING_EPOCH",
    "SigningConfig",
    "SigningError",
    "SigningTimestampStore",
    "install_signing",
    "load_signing_key",
    "signing_guard_selftest",
    "signing_timestamp_now",
    # parsing, transports, links
    "FrameParser",
    "STREAM_TX_QUEUE_MAX",
    "URL_SCHEMES",
    "Link",
    "LinkError",
    "Received",
    "check_url",
    "frame",
    "memory_link_pair",
    "open_link",
    "packer",
]
