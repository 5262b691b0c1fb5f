"""firmware_bridge.sitl: the MAVLink vehicle, in lockstep on a manual clock (and one UDP test)."""

from __future__ import annotations

import json
import math
import random
import re

import numpy as np
import pytest

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.sitl import Lockstep, Sitl, SitlActor, SitlConfig

M = mavlink


class Rig:
    """A SITL and a ground-station end on one manual clock."""

    def __init__(self, **cfg):
        self.clock = mio.ManualClock(50.0)
        self.veh, self.gcs = mio.memory_link_pair((1, 1), (255, 190), clock=self.clock)
        cfg.setdefault("urls", ())
        self.sitl = Sitl(SitlConfig(**cfg), links=[self.veh], clock=self.clock)
        self.seen: list = []

    def run(self, s: float, feed=None):
        """Step s seconds of plant periods; ``feed()`` (if given) runs before each step."""
        dt = self.sitl.dt
        for _ in range(int(round(s / dt))):
            if feed is not None:
                feed()
            self.sitl.step()
            self.clock.advance(dt)
        self.seen += self.gcs.poll(100000)

    def of(self, name):
        return [r.msg for r in self.seen if r.msg.get_type() == name]

    def send(self, msg):
        self.gcs.send(msg)

    def cmd(self, command, *p):
        ps = list(p) + [0.0] * (7 - len(p))
        self.send(M.MAVLink_command_long_message(1, 1, command, 0, *ps))

    def acks(self, command):
        return [m.result for m in self.of("COMMAND_ACK") if m.command == command]


def _setpoint(thrust, rates=(0.0, 0.0, 0.0), mask=128):
    return M.MAVLink_set_attitude_target_message(0, 1, 1, mask, [1, 0, 0, 0], *rates, thrust)


def test_starts_landed_disarmed_under_the_trajectory_start():
    r = Rig()
    r.run(1.0)
    hb = r.of("HEARTBEAT")[-1]
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert mio.px4_mode_of(hb.custom_mode) == (mio.PX4_MAIN_POSCTL, 0)
    assert r.of("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    lp = r.of("LOCAL_POSITION_NED")[-1]
    # the circle starts at world (1, 0, 1): ground point (1, 0, 0) = NED (0, 1, 0)
    assert abs(lp.x) < 0.01 and abs(lp.y - 1.0) < 0.01 and abs(lp.z) < 0.01
    od = r.of("ODOMETRY")[-1]
    assert od.frame_id == M.MAV_FRAME_LOCAL_NED and od.child_frame_id == M.MAV_FRAME_BODY_FRD
    for name in (
        "ATTITUDE_QUATERNION",
        "HIGHRES_IMU",
        "SYS_STATUS",
        "GLOBAL_POSITION_INT",
        "GPS_GLOBAL_ORIGIN",
        "HOME_POSITION",
        "AUTOPILOT_VERSION",
    ):
        assert r.of(name), name
    # realistic rates over the second
    assert 95 <= len(r.of("ODOMETRY")) <= 101
    assert 45 <= len(r.of("LOCAL_POSITION_NED")) <= 51
    assert 1 <= len(r.of("HEARTBEAT")) <= 2
    # the vehicle rests on z = 0
    assert r.sitl.x[2] == 0.0 and r.sitl.landed


def test_parameter_protocol_px4_bytewise():
    r = Rig()
    r.send(M.MAVLink_param_request_list_message(1, 1))
    r.run(0.01)
    pv = {mio.param_id_str(m.param_id): m for m in r.of("PARAM_VALUE")}
    assert len(pv) == pv["COM_OF_LOSS_T"].param_count == len(r.sitl.param_names)
    assert pv["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    m = pv["COM_OBL_RC_ACT"]
    assert m.param_type == M.MAV_PARAM_TYPE_INT32
    assert mio.decode_param(m.param_value, m.param_type, True) == 0
    sa = pv["SYS_AUTOSTART"]
    assert mio.decode_param(sa.param_value, sa.param_type, True) == 4001  # bytewise
    assert 0.3 < pv["MPC_THR_HOVER"].param_value < 0.5
    # read by name and by index, set (echoed), bytewise INT32 on the way in
    r.send(M.MAVLink_param_request_read_message(1, 1, b"MPC_THR_HOVER", -1))
    r.send(M.MAVLink_param_request_read_message(1, 1, b"", 0))
    carried = mio.encode_param(4, M.MAV_PARAM_TYPE_INT32, True)
    r.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", carried, M.MAV_PARAM_TYPE_INT32))
    r.seen.clear()
    r.run(0.01)
    names = [mio.param_id_str(m.param_id) for m in r.of("PARAM_VALUE")]
    assert names == ["MPC_THR_HOVER", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"]
    assert r.sitl.params["COM_OBL_RC_ACT"] == 4


def test_empty_mission_and_commands():
    r = Rig()
    r.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    r.cmd(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    r.cmd(31337)
    r.run(0.01)
    assert [m.count for m in r.of("MISSION_COUNT")] == [0]
    assert r.acks(M.MAV_CMD_REQUEST_MESSAGE) == [M.MAV_RESULT_ACCEPTED]
    assert r.acks(31337) == [M.MAV_RESULT_UNSUPPORTED]
    av = r.of("AUTOPILOT_VERSION")[-1]
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    # arm, disarm on the ground
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(1.2)
    assert r.acks(M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_ACCEPTED]
    assert r.of("HEARTBEAT")[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert r.of("HEARTBEAT")[-1].system_status == M.MAV_STATE_ACTIVE
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    r.run(1.2)
    assert not r.sitl.armed


def test_get_home_position_is_answered_with_home_position():
    """MAV_CMD_GET_HOME_POSITION (MAVProxy's ``gethome``, its fallback for a missing home)."""
    r = Rig()
    r.run(1.0)  # past the first periodic HOME_POSITION; the next is due at 2 s
    r.seen.clear()
    r.cmd(M.MAV_CMD_GET_HOME_POSITION)
    r.run(0.01)
    assert r.acks(M.MAV_CMD_GET_HOME_POSITION) == [M.MAV_RESULT_ACCEPTED]
    home = r.of("HOME_POSITION")
    assert len(home) == 1
    assert (home[0].x, home[0].y, home[0].z) == pytest.approx((0.0, 1.0, 0.0))  # NED


def test_mavftp_requests_are_refused_with_a_nak():
    """No file system: OpenFileRO of the parameter file is NAKed (UnknownCommand, 7)
    with the reply's sequence number one past the request's, for our ids only."""
    import struct

    r = Rig()
    r.run(0.1)
    r.seen.clear()
    path = b"@PARAM/param.pck?withdefaults=1"
    req = struct.pack("<HBBBBBBI", 41, 0, 4, len(path), 0, 0, 0, 0) + path  # 4: OpenFileRO
    payload = list(req) + [0] * (251 - len(req))
    r.send(M.MAVLink_file_transfer_protocol_message(0, 1, 1, payload))
    r.send(M.MAVLink_file_transfer_protocol_message(0, 7, 1, payload))  # another system
    r.run(0.01)
    (nak,) = r.of("FILE_TRANSFER_PROTOCOL")
    seq, session, opcode, size, req_opcode = struct.unpack("<HBBBB", bytes(nak.payload[:6]))
    assert (seq, session, opcode, size, req_opcode) == (42, 0, 129, 1, 4)
    assert nak.payload[12] == 7
    assert (nak.target_system, nak.target_component) == (255, 190)


def test_offboard_needs_a_stream_and_falls_back_after_the_loss_timeout():
    r = Rig()
    setmode = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mio.PX4_MAIN_OFFBOARD)
    r.cmd(*setmode)
    r.run(0.05)
    assert r.acks(M.MAV_CMD_DO_SET_MODE) == [M.MAV_RESULT_TEMPORARILY_REJECTED]
    hover = r.sitl.nominal.mass * r.sitl.nominal.g / r.sitl.F_max
    streaming = {"on": True}

    def feed():
        if streaming["on"]:
            r.send(_setpoint(0.0 if not r.sitl.armed else hover * 1.15))

    r.run(1.0, feed)  # the stream precedes the switch
    r.cmd(*setmode)
    r.run(0.1, feed)
    assert r.acks(M.MAV_CMD_DO_SET_MODE)[-1] == M.MAV_RESULT_ACCEPTED
    assert r.sitl.in_offboard()
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(2.0, feed)
    assert r.sitl.armed and not r.sitl.landed and r.sitl.x[2] > 0.2  # it climbs
    streaming["on"] = False
    t_stop = r.clock.now()
    r.run(2.2)  # a heartbeat after the switch
    fs = [e for e in r.sitl.events if e["event"] == "offboard_loss_failsafe"]
    assert len(fs) == 1
    assert fs[0]["t_mono"] - fs[0]["t_last_setpoint"] == pytest.approx(1.0, abs=0.004)
    assert fs[0]["t_last_setpoint"] < t_stop
    hb = r.of("HEARTBEAT")[-1]
    assert mio.px4_mode_of(hb.custom_mode)[0] == mio.PX4_MAIN_POSCTL  # COM_OBL_RC_ACT = 0
    assert hb.system_status == M.MAV_STATE_CRITICAL
    assert r.sitl.armed  # holding position


@pytest.mark.slow
def test_offboard_loss_action_land_lands_and_disarms():
    r = Rig(params={"COM_OBL_RC_ACT": 4})
    hover = r.sitl.nominal.mass * r.sitl.nominal.g / r.sitl.F_max
    on = {"v": True}

    def feed():
        if on["v"]:
            r.send(_setpoint(hover * 1.2 if r.sitl.armed else 0.0))

    r.run(1.0, feed)
    r.cmd(M.MAV_CMD_DO_SET_MODE, 1, mio.PX4_MAIN_OFFBOARD)
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(1.5, feed)
    on["v"] = False
    r.run(8.0)
    modes = [e["new"] for e in r.sitl.events if e["event"] == "mode"]
    assert modes[-1] == "AUTO.LAND"
    assert r.sitl.landed and not r.sitl.armed


def test_ground_contact_and_landed_state():
    r = Rig()
    r.run(1.0, lambda: r.send(_setpoint(0.0)))
    r.cmd(M.MAV_CMD_DO_SET_MODE, 1, mio.PX4_MAIN_OFFBOARD)
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(1.0, lambda: r.send(_setpoint(0.3)))  # below weight: stays on the ground
    assert r.sitl.landed and r.sitl.x[2] == 0.0 and np.all(r.sitl.x[3:6] == 0.0)
    r.run(1.0, lambda: r.send(_setpoint(0.8)))
    assert not r.sitl.landed and r.sitl.x[2] > 0.1
    r.seen.clear()
    r.run(0.6, lambda: r.send(_setpoint(0.8)))
    assert r.of("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_IN_AIR


def test_ardupilot_profile_guided_climb_rate_and_timeout():
    r = Rig(autopilot="ardupilot")
    r.run(0.5)
    hb = r.of("HEARTBEAT")[-1]
    assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    r.send(M.MAVLink_param_request_read_message(1, 1, b"GUID_OPTIONS", -1))
    r.cmd(M.MAV_CMD_DO_SET_MODE, 1, mio.APM_GUIDED)  # GUIDED needs no stream
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(0.1)
    pv = r.of("PARAM_VALUE")[-1]
    assert mio.param_id_str(pv.param_id) == "GUID_OPTIONS" and pv.param_value == 0.0  # C cast
    assert r.sitl.custom_mode == mio.APM_GUIDED and r.sitl.armed
    # thrust read as a climb rate: 0.7 -> (0.7 - 0.5) * 2 * 2.5 m/s = 1 m/s up
    r.run(3.0, lambda: r.send(_setpoint(0.7)))
    assert r.sitl.x[5] == pytest.approx(1.0, abs=0.15)
    r.run(1.0, lambda: r.send(_setpoint(0.5)))
    assert abs(r.sitl.x[5]) < 0.15  # 0.5 holds the altitude
    z = r.sitl.x[2]
    r.run(4.0)  # no setpoints: GUID_TIMEOUT (3 s) -> level, zero climb; mode stays GUIDED
    assert any(e["event"] == "guided_timeout" for e in r.sitl.events)
    assert r.sitl.custom_mode == mio.APM_GUIDED
    assert abs(r.sitl.x[2] - z) < 0.3 and r.sitl.x[14] > 0.99
    # with GUID_OPTIONS bit 3 the thrust is thrust
    r2 = Rig(autopilot="ardupilot", params={"GUID_OPTIONS": 8})
    r2.cmd(M.MAV_CMD_DO_SET_MODE, 1, mio.APM_GUIDED)
    r2.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r2.run(1.0, lambda: r2.send(_setpoint(0.3)))  # 7.2 N < weight: stays down
    assert r2.sitl.landed


def test_ardupilot_takeoff_in_guided_then_guided_setpoints_take_over():
    r = Rig(autopilot="ardupilot", params={"GUID_OPTIONS": 8})
    r.run(0.5)
    r.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)  # not armed, not GUIDED: refused
    r.run(0.05)
    assert r.acks(M.MAV_CMD_NAV_TAKEOFF) == [M.MAV_RESULT_DENIED]
    r.cmd(M.MAV_CMD_DO_SET_MODE, 1, mio.APM_GUIDED)
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(0.05)
    r.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float("nan"))  # no altitude: refused
    r.cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)
    r.run(6.0)
    assert r.acks(M.MAV_CMD_NAV_TAKEOFF)[1:] == [M.MAV_RESULT_DENIED, M.MAV_RESULT_ACCEPTED]
    assert r.sitl.custom_mode == mio.APM_GUIDED and r.sitl.armed and not r.sitl.landed
    assert r.sitl.x[2] == pytest.approx(1.5, abs=0.05) and abs(r.sitl.x[5]) < 0.05
    kinds = [e["event"] for e in r.sitl.events]
    assert "guided_timeout" not in kinds[kinds.index("guided_takeoff") :]
    # a guided setpoint takes over from the take-off: below-weight thrust descends
    r.run(0.5, lambda: r.send(_setpoint(0.2)))
    assert r.sitl.x[5] < -0.3


def test_ardupilot_profile_reports_no_fence_breach():
    """ArduPilot sets the GEOFENCE health bit while no fence is breached, with no fence too.

    MAVProxy announces "fence breach" when the bit is missing from the health mask.
    """
    fence = M.MAV_SYS_STATUS_GEOFENCE
    r = Rig(autopilot="ardupilot")
    r.run(1.1)
    st = r.of("SYS_STATUS")[-1]
    assert st.onboard_control_sensors_health & fence
    assert not st.onboard_control_sensors_present & fence  # there is no fence
    assert st.onboard_control_sensors_health & ~fence == st.onboard_control_sensors_present


def test_ground_truth_log_and_events(tmp_path):
    log = tmp_path / "truth.csv"
    r = Rig(log=str(log))
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    r.run(0.5)
    r.sitl.close()
    lines = log.read_text().splitlines()
    assert lines[0].startswith("t_mono,t_sim,armed")
    assert len(lines) - 1 == 250
    row = [float(v) for v in lines[-1].split(",")]
    assert row[2] == 1.0  # armed
    events = [json.loads(s) for s in (tmp_path / "truth.csv.events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events][:2] == ["boot", "armed"]


def test_fuzzed_commands_never_break_the_vehicle():
    """30,000 CRC-valid mutated GCS frames into the vehicle: no handler error, still flying."""
    from test_bridge_io import _crc_valid_mutant, _templates  # noqa: PLC0415

    r = Rig()
    rng = random.Random(99)
    gcs = mio.packer(255, 190)
    bases = [mio.frame(gcs, m) for m in _templates()]
    bases.append(mio.frame(gcs, M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 1.0, 9)))
    bases.append(mio.frame(gcs, M.MAVLink_set_mode_message(1, 1, 6 << 16)))
    for k in range(30_000):
        r.veh.transport.inject(_crc_valid_mutant(rng, rng.choice(bases)))
        if k % 100 == 0:
            r.run(r.sitl.dt)
    r.run(0.1)
    assert not [e for e in r.sitl.events if e["event"] == "handler_error"]
    assert all(math.isfinite(v) for v in r.sitl.x)


def test_every_udp_link_sees_the_same_vehicle():
    """Two real UDP links (ephemeral ports): the same heartbeats; a command on one shows on both."""
    clock = mio.ManualClock(0.0)
    gcs1 = mio.open_link("udpin:127.0.0.1:0", 255, 190, clock=clock)
    gcs2 = mio.open_link("udpin:127.0.0.1:0", 254, 190, clock=clock)
    p1 = gcs1.transport.sock.getsockname()[1]
    p2 = gcs2.transport.sock.getsockname()[1]
    cfg = SitlConfig(urls=(f"udpout:127.0.0.1:{p1}", f"udpout:127.0.0.1:{p2}"))
    sitl = Sitl(cfg, clock=clock)
    ls = Lockstep(clock, [SitlActor(sitl)])

    def run(seconds):  # poll often: lockstep outruns the sockets' receive buffers
        a, b = [], []
        for _ in range(int(seconds / 0.01)):
            ls.run(0.01)
            a += [r.msg for r in gcs1.poll(10000)]
            b += [r.msg for r in gcs2.poll(10000)]
        return a, b

    try:
        a, b = run(1.1)
        hb_a = [(m.custom_mode, m.base_mode) for m in a if m.get_type() == "HEARTBEAT"]
        hb_b = [(m.custom_mode, m.base_mode) for m in b if m.get_type() == "HEARTBEAT"]
        assert hb_a and hb_a == hb_b
        assert len(a) == len(b)
        gcs2.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        a, b = run(1.1)
        armed = M.MAV_MODE_FLAG_SAFETY_ARMED
        assert [m for m in a if m.get_type() == "HEARTBEAT"][-1].base_mode & armed
        assert [m for m in b if m.get_type() == "HEARTBEAT"][-1].base_mode & armed
        assert [m.result for m in b if m.get_type() == "COMMAND_ACK"] == [0]
        assert not [m for m in a if m.get_type() == "COMMAND_ACK"]  # the ACK goes to its asker
    finally:
        sitl.close()
        gcs1.close()
        gcs2.close()


def test_every_link_numbers_its_messages_without_gaps():
    """MAVLink sequence numbers count per link, replies included: no gap on any link.

    A ground station counts a gap as lost packets: MAVProxy on the second link
    reported 7-10 % loss when the telemetry carried the first link's numbers
    and the replies (parameters, acks) the second link's own.
    """
    clock = mio.ManualClock(50.0)
    veh_a, gcs_a = mio.memory_link_pair((1, 1), (255, 190), clock=clock)
    veh_b, gcs_b = mio.memory_link_pair((1, 1), (254, 190), clock=clock)
    sitl = Sitl(SitlConfig(urls=()), links=[veh_a, veh_b], clock=clock)
    gcs_a.send(
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    )
    gcs_b.send(M.MAVLink_param_request_list_message(1, 1))
    gcs_b.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    for _ in range(int(round(0.5 / sitl.dt))):
        sitl.step()
        clock.advance(sitl.dt)
    got_a = [r.msg for r in gcs_a.poll(100000)]
    got_b = [r.msg for r in gcs_b.poll(100000)]
    assert [m.command for m in got_a if m.get_type() == "COMMAND_ACK"] == [400]
    assert len([m for m in got_b if m.get_type() == "PARAM_VALUE"]) == len(sitl.param_names)
    for got in (got_a, got_b):
        steps = {(b.get_seq() - a.get_seq()) % 256 for a, b in zip(got, got[1:])}
        assert steps == {1}, steps


def test_nan_in_an_optional_command_parameter_means_default():
    """MAVLink: NaN in a float parameter a sender may omit is "default / unused" (issue 11:
    MAVSDK's arm, param2 = NaN, was DENIED); NaN where a value is required is DENIED."""
    nan = float("nan")
    r = Rig()
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, nan, nan, nan, nan, nan, nan)  # MAVSDK's arm
    r.run(0.05)
    assert r.acks(M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_ACCEPTED] and r.sitl.armed
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, nan)  # arm or disarm: required
    r.run(0.05)
    assert r.acks(M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_DENIED and r.sitl.armed
    r.cmd(M.MAV_CMD_DO_SET_MODE, 1, mio.PX4_MAIN_ALTCTL, nan)  # sub mode omitted -> 0
    r.cmd(M.MAV_CMD_DO_SET_MODE, 1, nan, 0)  # the mode itself: required
    r.cmd(M.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan)  # every parameter unused
    r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, float("inf"))  # an infinity is never a default
    r.run(0.05)
    assert r.acks(M.MAV_CMD_DO_SET_MODE) == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED]
    assert any(e.get("new") == "ALTCTL" for e in r.sitl.events)
    assert r.acks(M.MAV_CMD_NAV_LAND) == [M.MAV_RESULT_ACCEPTED]
    assert r.acks(M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_DENIED
    r.cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, nan)  # interval required
    r.cmd(M.MAV_CMD_REQUEST_MESSAGE, nan)
    r.run(0.05)
    assert r.acks(M.MAV_CMD_SET_MESSAGE_INTERVAL) == [M.MAV_RESULT_DENIED]
    assert r.acks(M.MAV_CMD_REQUEST_MESSAGE) == [M.MAV_RESULT_DENIED]


# --------------------------------------------------------------------------------------
# The parts: profiles, handler and builder tables, the telemetry schedule
# --------------------------------------------------------------------------------------


def test_profiles_hold_what_differs_between_px4_and_ardupilot():
    from firmware_bridge.sitl import profiles

    px4, apm = profiles.profile("px4"), profiles.profile("ardupilot")
    with pytest.raises(ValueError, match=re.escape("allowed 'px4' | 'ardupilot'")):
        profiles.profile("inav")
    assert px4.bytewise and not apm.bytewise
    assert px4.mav_autopilot == M.MAV_AUTOPILOT_PX4
    assert apm.mav_autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    offboard = mio.px4_custom_mode(mio.PX4_MAIN_OFFBOARD)
    assert px4.is_offboard(offboard) and apm.is_offboard(mio.APM_GUIDED)
    assert px4.requested_mode(mio.PX4_MAIN_OFFBOARD, 3) == offboard  # sub mode dropped
    assert px4.requested_mode(99, 0) is None and apm.requested_mode(99, 0) is None
    assert px4.mode_fields(px4.land_mode) == (mio.PX4_MAIN_AUTO, mio.PX4_AUTO_LAND)
    assert apm.mode_fields(mio.APM_GUIDED) == (mio.APM_GUIDED, 0)
    for prof in (px4, apm):
        assert prof.flight_kind(prof.land_mode) == "land"
        assert prof.flight_kind(prof.rtl_mode) == "rtl"
        assert prof.flight_kind(prof.initial_mode) == "hold"
    assert px4.flight_kind(px4.takeoff_mode) == "takeoff"
    # the parameter roles read each profile's own parameters
    p4 = {k: float(v) for k, (v, _) in px4.params(0.4).items()}
    pa = {k: float(v) for k, (v, _) in apm.params(0.4).items()}
    assert px4.land_speed(p4) == 0.7 and apm.land_speed(pa) == 0.5
    assert px4.disarm_landed_s(p4) == 2.0 and apm.disarm_landed_s(pa) == 10.0
    assert px4.params(0.4)[px4.loss_timeout_param][0] == 1.0
    assert apm.params(0.4)[apm.loss_timeout_param][0] == 3.0


def test_every_message_handled_and_built_is_in_a_table():
    from firmware_bridge.sitl import protocol, telemetry

    assert set(telemetry.BUILDERS) == set(telemetry.MSG_IDS)
    assert set(telemetry.DEFAULT_RATES) <= set(telemetry.BUILDERS)
    assert telemetry.POSE_MESSAGES <= set(telemetry.DEFAULT_RATES)
    assert protocol.HANDLERS["COMMAND_INT"] is protocol.HANDLERS["COMMAND_LONG"]
    r = Rig()
    for name, msg_id in telemetry.MSG_IDS.items():
        msg = telemetry.build(r.sitl, name)
        assert msg.get_type() == name and msg.get_msgId() == msg_id
    assert telemetry.build(r.sitl, "NO_SUCH_MESSAGE") is None


def test_schedule_staggers_and_set_interval_changes_the_period():
    from firmware_bridge.sitl.telemetry import Schedule

    s = Schedule({"ATTITUDE": 0.0, "VFR_HUD": 8.0})
    assert s.periods["ATTITUDE"] is None and s.periods["VFR_HUD"] == 0.125
    assert sorted(s.next_due.values()) == [0.0005 * i for i in range(len(s.next_due))]
    s.set_interval("ATTITUDE", 20000, 3.0, 0.002)
    assert s.periods["ATTITUDE"] == 0.02 and s.next_due["ATTITUDE"] == 3.0
    s.set_interval("ATTITUDE", 100, 3.0, 0.002)  # never faster than the plant
    assert s.periods["ATTITUDE"] == 0.002
    s.set_interval("VFR_HUD", 0, 3.0, 0.002)  # the default: the configured rate
    assert s.periods["VFR_HUD"] == 0.125
    s.set_interval("VFR_HUD", -1, 3.0, 0.002)
    assert s.periods["VFR_HUD"] is None


def test_the_sitl_flies_the_one_vehicle_of_the_simulator():
    """Its state is the vehicle's; a disarmed vehicle gets no thrust; the ground holds it."""
    from se23gen.sim import Vehicle

    r = Rig()
    v = r.sitl.vehicle
    assert isinstance(v, Vehicle) and v.ground and r.sitl.x is v.x
    assert v.delay.n == r.sitl.scenario.delay_steps
    r.run(0.2)
    assert np.all(v.u == 0.0) and v.x[2] == 0.0
    assert v.pose.period_s == pytest.approx(0.01)  # the scenario's 100 Hz motion capture


def test_the_gust_after_arming_acts_on_the_vehicle_over_its_window(tmp_path):
    """``gust_after_arm_s``: the scenario's gust (1 N along x for 1 s) pushes the vehicle,
    on exactly the plant periods of its window, and the log shows the force applied."""

    def flight(**cfg):
        r = Rig(**cfg)
        r.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        r.cmd(M.MAV_CMD_NAV_TAKEOFF)
        r.run(4.5)
        return r

    calm = flight()
    log = tmp_path / "truth.csv"
    gusty = flight(gust_after_arm_s=3.0, log=str(log))
    gusty.sitl.close()
    assert not calm.sitl.landed and not gusty.sitl.landed
    push = gusty.sitl.x[0] - calm.sitl.x[0]
    assert push > 0.02, push  # pushed along +x, the autopilot holding position against it
    rows = np.loadtxt(log, delimiter=",", skiprows=1)
    cols = log.read_text().splitlines()[0].split(",")
    fex = rows[:, cols.index("fex")]
    t_sim = rows[:, cols.index("t_sim")]
    t_arm = next(e["t_sim"] for e in gusty.sitl.events if e["event"] == "armed")
    window = (t_sim >= t_arm + 3.0 - 1e-9) & (t_sim < t_arm + 4.0 - 1e-9)
    assert np.count_nonzero(window) == 500
    assert np.all(fex[window] == 1.0) and np.all(fex[~window] == 0.0)
