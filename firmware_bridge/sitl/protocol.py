"""What the SITL does with each message it receives: :data:`HANDLERS`, name -> handler.

A handler is ``f(sitl, msg, link, now)`` (``now``: the receive time on the
SITL's clock); the autopilot (:mod:`firmware_bridge.sitl.autopilot`) looks it
up by ``msg.get_type()`` and ignores the other messages.  Messages addressed
to another system or component are ignored.

* SET_ATTITUDE_TARGET: the latest setpoint (non-finite ones rejected);
* COMMAND_LONG / COMMAND_INT: :data:`COMMANDS`, MAV_CMD -> handler, each
  answered by COMMAND_ACK (unknown commands UNSUPPORTED).  A NaN in a float
  parameter a sender may omit means "default / unused", as in PX4 and
  ArduPilot (MAVSDK sends NaN for them); a NaN where the spec requires a
  value, or an infinity, is DENIED (:func:`optional`, :func:`required`);
* SET_MODE; the parameter protocol (PARAM_REQUEST_LIST, PARAM_REQUEST_READ by
  name or index, PARAM_SET echoed on every link) in the profile's encoding;
  MISSION_REQUEST_LIST (an empty mission); MAVFTP (every request NAKed, so a
  ground station falls back to the parameter protocol at once); HEARTBEAT
  (the peers seen); TIMESYNC requests (answered with the SITL's clock).
"""

from __future__ import annotations

import math

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.sitl import telemetry

__all__ = ["COMMANDS", "HANDLERS", "optional", "required"]

A = mavlink
FORCE_DISARM_MAGIC = 21196
# MAVFTP (mavlink.io/en/services/ftp.html): payload = seq u16, session u8, opcode u8,
# size u8, req_opcode u8, burst_complete u8, padding u8, offset u32, data[239]
_FTP_NAK = 129
_FTP_ERR_UNKNOWN_COMMAND = 7


def optional(value, default: float) -> float:
    """A command's optional float parameter: NaN means "default / unused" (MAVLink);
    an infinity is refused (ValueError, so the command is DENIED)."""
    x = float(value)
    if math.isnan(x):
        return float(default)
    if math.isinf(x):
        raise ValueError(f"parameter {x}: not finite")
    return x


def required(value) -> float:
    """A command's required float parameter: finite (else ValueError: DENIED)."""
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"parameter {x}: required")
    return x


def _for_us(sitl, msg) -> bool:
    ts = getattr(msg, "target_system", sitl.cfg.sysid)
    tc = getattr(msg, "target_component", 0)
    return ts in (sitl.cfg.sysid, 0) and tc in (sitl.cfg.compid, 0)


def ack(link, msg, command: int, result: int) -> None:
    link.send(
        A.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
    )


# ---- setpoints, peers, time -----------------------------------------------------------


def on_heartbeat(sitl, msg, link, now) -> None:
    sitl.peers[(msg.get_srcSystem(), msg.get_srcComponent())] = now


def on_timesync(sitl, msg, link, now) -> None:
    if msg.tc1 == 0:  # a request: answer with our clock (ns), as PX4 does
        link.send(A.MAVLink_timesync_message(int(sitl.t_sim * 1e9), msg.ts1))


def on_set_attitude_target(sitl, msg, link, now) -> None:
    if not _for_us(sitl, msg):
        return
    vals = [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust, *msg.q]
    if not all(math.isfinite(v) for v in vals):
        sitl._event("setpoint_rejected", reason="non-finite")
        return
    sitl.receive_setpoint(
        now,
        int(msg.type_mask),
        tuple(msg.q),
        (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
        float(msg.thrust),
    )


# ---- commands -------------------------------------------------------------------------


def on_command(sitl, msg, link, now) -> None:
    if not _for_us(sitl, msg):
        return
    cmd = int(msg.command)
    handler = COMMANDS.get(cmd)
    try:
        result = A.MAV_RESULT_UNSUPPORTED if handler is None else handler(sitl, msg, link, now)
    except (ValueError, OverflowError):  # NaN / inf / absurd parameters
        result = A.MAV_RESULT_DENIED
    if result is not None:  # None: the handler acked and answered itself
        ack(link, msg, cmd, result)


def _arm_disarm(sitl, msg, link, now) -> int:
    force = round(optional(msg.param2, 0.0)) == FORCE_DISARM_MAGIC
    return sitl._arm_disarm(required(msg.param1) > 0.5, force)


def _do_set_mode(sitl, msg, link, now) -> int:
    sub = optional(msg.param3, 0.0)  # custom sub mode
    return sitl._request_mode(int(required(msg.param1)), required(msg.param2), sub, now, "command")


def _nav_land(sitl, msg, link, now) -> int:
    return sitl._request_land()


def _nav_return_to_launch(sitl, msg, link, now) -> int:
    if not (sitl.armed and not sitl.landed):
        return A.MAV_RESULT_DENIED
    sitl._set_mode(sitl.profile.rtl_mode, "command")
    return A.MAV_RESULT_ACCEPTED


def _nav_takeoff(sitl, msg, link, now) -> int:
    return sitl.profile.takeoff(sitl, msg, now)


def _set_message_interval(sitl, msg, link, now) -> int:
    name = telemetry.name_of_id(int(required(msg.param1)))
    if name is None or name == "AUTOPILOT_VERSION":
        return A.MAV_RESULT_DENIED
    us = required(msg.param2)  # -1 off, 0 default; NaN has no meaning here
    sitl.telemetry.set_interval(name, us, sitl.t_sim, sitl.dt)
    return A.MAV_RESULT_ACCEPTED


def _answer(link, msg, reply) -> None:
    ack(link, msg, int(msg.command), A.MAV_RESULT_ACCEPTED)
    link.send(reply)


def _request_message(sitl, msg, link, now) -> int | None:
    name = telemetry.name_of_id(int(required(msg.param1)))
    reply = None if name is None else telemetry.build(sitl, name)
    if reply is None:
        return A.MAV_RESULT_DENIED
    _answer(link, msg, reply)
    return None


def _get_home_position(sitl, msg, link, now) -> None:
    # superseded by REQUEST_MESSAGE, still sent by ground stations (MAVProxy)
    # and answered by PX4 and ArduPilot alike
    _answer(link, msg, telemetry.home_position(sitl))


def _request_autopilot_capabilities(sitl, msg, link, now) -> None:
    _answer(link, msg, telemetry.autopilot_version(sitl))


#: MAV_CMD -> handler ``f(sitl, msg, link, now) -> MAV_RESULT`` (None: acked and answered).
COMMANDS = {
    A.MAV_CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    A.MAV_CMD_DO_SET_MODE: _do_set_mode,
    A.MAV_CMD_NAV_LAND: _nav_land,
    A.MAV_CMD_NAV_RETURN_TO_LAUNCH: _nav_return_to_launch,
    A.MAV_CMD_NAV_TAKEOFF: _nav_takeoff,
    A.MAV_CMD_SET_MESSAGE_INTERVAL: _set_message_interval,
    A.MAV_CMD_REQUEST_MESSAGE: _request_message,
    A.MAV_CMD_GET_HOME_POSITION: _get_home_position,
    A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_autopilot_capabilities,
}


def on_set_mode(sitl, msg, link, now) -> None:
    if msg.target_system not in (sitl.cfg.sysid, 0):
        return
    p2, p3 = sitl.profile.mode_fields(msg.custom_mode)
    sitl._request_mode(int(msg.base_mode), p2, p3, now, "set_mode")


# ---- parameters, missions, files ------------------------------------------------------


def param_value(sitl, name: str):
    t = sitl.param_types[name]
    carried = mio.encode_param(sitl.params[name], t, sitl.profile.bytewise)
    return A.MAVLink_param_value_message(
        name.encode("ascii"), carried, t, len(sitl.param_names), sitl.param_names.index(name)
    )


def on_param_request_list(sitl, msg, link, now) -> None:
    if not _for_us(sitl, msg):
        return
    for name in sitl.param_names:
        link.send(param_value(sitl, name))


def on_param_request_read(sitl, msg, link, now) -> None:
    if not _for_us(sitl, msg):
        return
    name = None
    if msg.param_index >= 0:
        if msg.param_index < len(sitl.param_names):
            name = sitl.param_names[msg.param_index]
    else:
        name = mio.param_id_str(msg.param_id)
    if name in sitl.params:
        link.send(param_value(sitl, name))


def on_param_set(sitl, msg, link, now) -> None:
    if not _for_us(sitl, msg):
        return
    name = mio.param_id_str(msg.param_id)
    if name not in sitl.params:
        return
    value = mio.decode_param(msg.param_value, sitl.param_types[name], sitl.profile.bytewise)
    if not math.isfinite(value):
        return
    old = sitl.params[name]
    sitl.params[name] = value
    sitl._event("param_set", name=name, old=old, new=value)
    sitl._send_all(param_value(sitl, name))


def on_mission_request_list(sitl, msg, link, now) -> None:
    if not _for_us(sitl, msg):
        return
    link.send(
        A.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
        )
    )


def on_file_transfer(sitl, msg, link, now) -> None:
    """MAVFTP: no file system here, so every request gets a NAK (UnknownCommand).

    Ground stations try MAVFTP first for the parameter file
    (``@PARAM/param.pck``); an explicit NAK makes them fall back to the
    parameter protocol at once instead of after their FTP timeout.
    """
    if not _for_us(sitl, msg):
        return
    req = bytes(msg.payload)
    if len(req) < 12:
        return
    payload = bytearray(251)
    seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF  # a reply is request + 1
    payload[0:2] = seq.to_bytes(2, "little")
    payload[2] = req[2]  # session
    payload[3] = _FTP_NAK
    payload[4] = 1  # data size: one error byte
    payload[5] = req[3]  # the opcode refused
    payload[12] = _FTP_ERR_UNKNOWN_COMMAND
    link.send(
        A.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)
        )
    )


#: Message name -> handler ``f(sitl, msg, link, now)``.
HANDLERS = {
    "SET_ATTITUDE_TARGET": on_set_attitude_target,
    "COMMAND_LONG": on_command,
    "COMMAND_INT": on_command,
    "SET_MODE": on_set_mode,
    "PARAM_REQUEST_LIST": on_param_request_list,
    "PARAM_REQUEST_READ": on_param_request_read,
    "PARAM_SET": on_param_set,
    "MISSION_REQUEST_LIST": on_mission_request_list,
    "FILE_TRANSFER_PROTOCOL": on_file_transfer,
    "HEARTBEAT": on_heartbeat,
    "TIMESYNC": on_timesync,
}
