"""A MAVSDK client flight against ``se23gen sitl`` (run by ``test_bridge_mavsdk.py`` as a
child process, so that MAVSDK's C++ threads never share pytest's process).

``python tests/mavsdk_client.py PORT`` listens on udpin 127.0.0.1:PORT (where the
SITL sends), and flies with MAVSDK's own plugins only: discover the autopilot,
read telemetry, arm (Action), stream attitude-rate setpoints and start offboard
(Offboard: its setpoints, its mode switch), climb, stop offboard, land (Action)
and wait for the autopilot's auto-disarm.  Every step prints one JSON line
``{"step": ..., "ok": ..., ...}``; every wait is bounded and polls state, so a
stalled machine only makes it slower, never wrong.  Exit 0 when all steps passed.
Not a test module (no ``test_`` prefix).
"""

from __future__ import annotations

import json
import sys
import time

import mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import AttitudeRate, Offboard
from mavsdk.plugins.telemetry import Telemetry


def say(step: str, ok: bool, **data) -> None:
    print(json.dumps({"step": step, "ok": bool(ok), **data}), flush=True)


def wait_for(pred, timeout: float, period: float = 0.05):
    """pred() until truthy or ``timeout`` s (monotonic) pass; the last value."""
    t_end = time.monotonic() + timeout
    value = pred()
    while not value and time.monotonic() < t_end:
        time.sleep(period)
        value = pred()
    return value


def main(port: int) -> int:
    cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    sdk = mavsdk.Mavsdk(cfg)
    result = sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    say("connect", result == mavsdk.ConnectionResult.SUCCESS, result=str(result))
    system = None
    t_end = time.monotonic() + 30.0
    while system is None and time.monotonic() < t_end:
        system = sdk.first_autopilot(2.0)
    say("discover", system is not None)
    if system is None:
        return 1
    tel, action, offboard = Telemetry(system), Action(system), Offboard(system)

    def pos():
        try:
            return tel.position()
        except Exception:  # noqa: BLE001 - no sample yet
            return None

    p0 = wait_for(pos, 20.0)
    say("telemetry", p0 is not None, rel_alt=None if p0 is None else p0.relative_altitude_m)
    if p0 is None:
        return 1

    def armed():
        try:
            return tel.armed()
        except Exception:  # noqa: BLE001
            return None

    # Arm: COMMAND_LONG 400 with MAVSDK's NaN in param2 (force: unused).
    try:
        action.arm()
        err = ""
    except Exception as exc:  # noqa: BLE001
        err = str(exc)
    say("arm", not err and wait_for(lambda: armed() is True, 10.0), error=err)
    if err:
        return 1

    # Offboard: a setpoint before start (PX4 needs a stream), then start.
    offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.0))
    time.sleep(0.5)  # MAVSDK resends the setpoint at its own rate meanwhile
    try:
        offboard.start()
        err = ""
    except Exception as exc:  # noqa: BLE001
        err = str(exc)
    say("offboard_start", not err, error=err, mode=str(_mode(tel)))
    if err:
        return 1
    offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.62))  # climb (hover ~0.43)
    climbed = wait_for(lambda: (pos() or p0).relative_altitude_m > 1.0, 30.0)
    alt = (pos() or p0).relative_altitude_m
    say("climb", bool(climbed), rel_alt=alt)
    offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.43))
    try:
        offboard.stop()  # PX4: hold
        err = ""
    except Exception as exc:  # noqa: BLE001
        err = str(exc)
    say("offboard_stop", not err, error=err, mode=str(_mode(tel)))

    try:
        action.land()
        err = ""
    except Exception as exc:  # noqa: BLE001
        err = str(exc)
    say("land", not err, error=err)
    disarmed = wait_for(lambda: armed() is False, 60.0)
    say("auto_disarm", bool(disarmed), rel_alt=(pos() or p0).relative_altitude_m)
    sdk.destroy()
    return 0 if (climbed and disarmed) else 1


def _mode(tel):
    try:
        return tel.flight_mode()
    except Exception:  # noqa: BLE001
        return None


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
