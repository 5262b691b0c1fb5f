"""The autopilot as the companion sees it, and what the companion asks of it.

What it says (only the configured autopilot, default 1/1, is listened to):
HEARTBEAT (its kind -- PX4 or ArduPilot, fixed by the first one -- mode and
arming), PARAM_VALUE, COMMAND_ACK, EXTENDED_SYS_STATE (landed state) and
STATUSTEXT, each handler dispatched on ``msg.get_type()`` (:meth:`Autopilot.handlers`).

What it is asked: COMMAND_LONG commands (OFFBOARD / GUIDED through
MAV_CMD_DO_SET_MODE -- PX4: custom-mode flag, main mode 6; ArduPilot: mode 4
--, arm, disarm, land, message intervals) and parameter reads, each counted.
The setpoint stream itself is the loop's (:mod:`firmware_bridge.companion`).
"""

from __future__ import annotations

import math

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink

__all__ = ["Autopilot", "ids_of"]

#: The landed state counts only while this fresh (s): EXTENDED_SYS_STATE comes at 1 Hz or more.
LANDED_STATE_FRESH_S = 1.0
#: The safety parameters read before flight, per autopilot (failsafe timeout and
#: action, hover thrust); the last one sets the thrust map.
SAFETY_PARAMS = {
    "px4": ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER"),
    "ardupilot": ("GUID_TIMEOUT", "GUID_OPTIONS", "MOT_THST_HOVER"),
}


def ids_of(msg) -> tuple[int, int]:
    """(system, component) of a message's sender."""
    return msg.get_srcSystem(), msg.get_srcComponent()


class Autopilot:
    """The configured autopilot over ``link``: what it told us (module docstring) and the
    commands we send it.  ``kind`` is ``"px4"`` / ``"ardupilot"`` once its HEARTBEAT came."""

    def __init__(self, link, target: tuple) -> None:
        self.link = link
        self.target = tuple(target)
        self.kind: str | None = None
        self.mode: int | None = None
        self.armed = False
        self.t_hb = -math.inf
        self.landed_state: int | None = None
        self.t_landed_state = -math.inf
        self.params: dict = {}
        # what the autopilot acknowledged and said, kept for a person inspecting a flight
        self.acks: dict = {}
        self.statustexts: list = []
        self.mode_requests = 0
        self.arm_requests = 0
        self.disarm_requests = 0
        self.land_requests = 0

    # ---- what it says -----------------------------------------------------------------

    def handlers(self) -> dict:
        """{message type: handler(msg, rx)} for the loop's receive dispatch."""
        return {
            "HEARTBEAT": self._on_heartbeat,
            "PARAM_VALUE": self._on_param_value,
            "COMMAND_ACK": self._on_command_ack,
            "EXTENDED_SYS_STATE": self._on_extended_sys_state,
            "STATUSTEXT": self._on_statustext,
        }

    def is_sender(self, msg) -> bool:
        return ids_of(msg) == self.target

    def _on_heartbeat(self, msg, rx) -> None:
        if not self.is_sender(msg):
            return
        if self.kind is None:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                self.kind = "px4"
            elif msg.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
                self.kind = "ardupilot"
            else:
                return
            self.link.lock_peer(rx.addr)
        self.mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.t_hb = rx.t_rx

    def _on_param_value(self, msg, rx) -> None:
        if not self.is_sender(msg) or self.kind is None:
            return
        name = mio.param_id_str(msg.param_id)
        self.params[name] = mio.decode_param(msg.param_value, msg.param_type, self.kind == "px4")

    def _on_command_ack(self, msg, rx) -> None:
        if self.is_sender(msg):
            self.acks[int(msg.command)] = (int(msg.result), rx.t_rx)

    def _on_extended_sys_state(self, msg, rx) -> None:
        if self.is_sender(msg):
            self.landed_state = int(msg.landed_state)
            self.t_landed_state = rx.t_rx

    def _on_statustext(self, msg, rx) -> None:
        if self.is_sender(msg) and len(self.statustexts) < 100:
            self.statustexts.append(str(msg.text)[:50])

    def in_offboard(self) -> bool:
        """In OFFBOARD (PX4) / GUIDED (ArduPilot), by its last HEARTBEAT."""
        if self.mode is None:
            return False
        if self.kind == "px4":
            return mio.px4_mode_of(self.mode)[0] == mio.PX4_MAIN_OFFBOARD
        return self.mode == mio.APM_GUIDED

    def landed(self, now: float) -> bool:
        """It says it is on the ground (a fresh landed state)."""
        return (
            self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            and now - self.t_landed_state < LANDED_STATE_FRESH_S
        )

    def reports_landed_state(self) -> bool:
        return self.landed_state is not None

    def safety_params(self) -> tuple:
        return SAFETY_PARAMS["px4" if self.kind == "px4" else "ardupilot"]

    def hover_thrust(self) -> float:
        """Its hover thrust parameter (normalised), once read."""
        return self.params[self.safety_params()[2]]

    # ---- what it is asked -------------------------------------------------------------

    def command(self, cmd: int, *p) -> None:
        """COMMAND_LONG ``cmd`` with params ``p`` (the rest zero)."""
        ps = list(p) + [0.0] * (7 - len(p))
        self.link.send(
            mavlink.MAVLink_command_long_message(self.target[0], self.target[1], cmd, 0, *ps)
        )

    def request_mode(self) -> None:
        """Ask for OFFBOARD (PX4) / GUIDED (ArduPilot)."""
        self.mode_requests += 1
        flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = mio.PX4_MAIN_OFFBOARD if self.kind == "px4" else mio.APM_GUIDED
        self.command(mavlink.MAV_CMD_DO_SET_MODE, flag, mode, 0)

    def arm(self) -> None:
        self.arm_requests += 1
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def disarm(self) -> None:
        self.disarm_requests += 1
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    def land(self) -> None:
        self.land_requests += 1
        self.command(mavlink.MAV_CMD_NAV_LAND)

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz)

    def request_params(self, names) -> None:
        for n in names:
            self.link.send(
                mavlink.MAVLink_param_request_read_message(
                    self.target[0], self.target[1], n.encode("ascii"), -1
                )
            )
