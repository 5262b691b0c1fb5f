"""Flight modes: PX4 custom modes (main mode in bits 16-23, sub mode in bits 24-31),
ArduCopter mode numbers, and their names for logs and summaries."""

from __future__ import annotations

from firmware_bridge.wire.dialect import mavlink

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

PX4_MODE_NAMES = {
    (PX4_MAIN_MANUAL, 0): "MANUAL",
    (PX4_MAIN_ALTCTL, 0): "ALTCTL",
    (PX4_MAIN_POSCTL, 0): "POSCTL",
    (PX4_MAIN_ACRO, 0): "ACRO",
    (PX4_MAIN_OFFBOARD, 0): "OFFBOARD",
    (PX4_MAIN_STABILIZED, 0): "STABILIZED",
    (PX4_MAIN_AUTO, PX4_AUTO_READY): "AUTO.READY",
    (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    (PX4_MAIN_AUTO, PX4_AUTO_LOITER): "AUTO.LOITER",
    (PX4_MAIN_AUTO, PX4_AUTO_MISSION): "AUTO.MISSION",
    (PX4_MAIN_AUTO, PX4_AUTO_RTL): "AUTO.RTL",
    (PX4_MAIN_AUTO, PX4_AUTO_LAND): "AUTO.LAND",
}

#: COM_OBL_RC_ACT (PX4 offboard-loss action) -> the (main, sub) mode it switches to.
PX4_OFFBOARD_LOSS_ACTIONS = {
    0: (PX4_MAIN_POSCTL, 0),  # Position mode
    1: (PX4_MAIN_ALTCTL, 0),  # Altitude mode
    2: (PX4_MAIN_MANUAL, 0),  # Manual
    3: (PX4_MAIN_AUTO, PX4_AUTO_RTL),  # Return
    4: (PX4_MAIN_AUTO, PX4_AUTO_LAND),  # Land
    5: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),  # Hold
    6: None,  # Terminate
    7: None,  # Disarm
}

APM_STABILIZE = 0
APM_ALT_HOLD = 2
APM_AUTO = 3
APM_GUIDED = 4
APM_LOITER = 5
APM_RTL = 6
APM_LAND = 9
APM_BRAKE = 17
APM_MODE_NAMES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode word: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def px4_mode_of(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode word."""
    c = int(custom_mode)
    return (c >> 16) & 0xFF, (c >> 24) & 0xFF


def mode_name(autopilot: int, custom_mode: int) -> str:
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = px4_mode_of(custom_mode)
        return PX4_MODE_NAMES.get((main, sub if main == PX4_MAIN_AUTO else 0), f"PX4({main},{sub})")
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return APM_MODE_NAMES.get(int(custom_mode), f"APM({custom_mode})")
    return f"mode({custom_mode})"
