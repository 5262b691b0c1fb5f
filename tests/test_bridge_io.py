"""firmware_bridge.mavlink_io: frames, thrust map, parameters, modes, signing, parsing, fuzz."""

from __future__ import annotations

import hashlib
import math
import os
import random
import struct

import numpy as np
import pytest

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink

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


# --------------------------------------------------------------------------------------
# signing: keys, timestamps, the guard
# --------------------------------------------------------------------------------------

KEY = hashlib.sha256(b"test key").digest()


def test_signing_key_file_must_be_owner_only(tmp_path):
    p = tmp_path / "key"
    p.write_bytes(KEY)
    os.chmod(p, 0o644)
    with pytest.raises(mio.SigningError) as exc:
        mio.load_signing_key(p)
    assert "0644" in str(exc.value) and KEY.hex() not in str(exc.value)
    os.chmod(p, 0o600)
    assert mio.load_signing_key(p) == KEY
    os.chmod(p, 0o640)
    with pytest.raises(mio.SigningError):
        mio.load_signing_key(p)
    with pytest.raises(mio.SigningError):
        mio.load_signing_key(tmp_path)  # a directory
    with pytest.raises(mio.SigningError):
        mio.load_signing_key(tmp_path / "missing")


def test_signing_key_formats(tmp_path):
    hexfile = tmp_path / "hex"
    hexfile.write_text(KEY.hex() + "\n")
    os.chmod(hexfile, 0o600)
    assert mio.load_signing_key(hexfile) == KEY
    phrase = tmp_path / "phrase"
    phrase.write_text("correct horse battery staple\n")
    os.chmod(phrase, 0o600)
    assert mio.load_signing_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    cfg = mio.SigningConfig.from_file(hexfile)
    assert KEY.hex() not in repr(cfg) and str(KEY) not in repr(cfg)


def test_signing_timestamps_persist(tmp_path):
    store = mio.SigningTimestampStore(tmp_path / "ts")
    assert store.timestamp == 0
    big = mio.signing_timestamp_now() + 10**9  # a stored timestamp ahead of the clock
    assert store.save(big, {(1, 2, 3): 42})
    assert (os.stat(tmp_path / "ts").st_mode & 0o777) == 0o600
    again = mio.SigningTimestampStore(tmp_path / "ts")
    assert again.timestamp == big and again.streams == {(1, 2, 3): 42}
    assert again.initial_timestamp() == big + 1  # never reuse a timestamp


def _pair(signing_tx=True, signing_rx=True, key_tx=KEY):
    clock = mio.ManualClock()
    a = mio.SigningConfig(key=key_tx, link_id=1) if signing_tx else None
    b = mio.SigningConfig(key=KEY, link_id=2) if signing_rx else None
    return mio.memory_link_pair((1, 1), (1, 191), clock=clock, a_signing=a, b_signing=b)


def _hb(custom_mode=0):
    return mavlink.MAVLink_heartbeat_message(2, 12, 0, custom_mode, 3, 3)


def _types(rxs):
    return [r.msg.get_type() for r in rxs]


def test_signed_link_accepts_genuine_and_rejects_each_attack():
    tx, rx = _pair()
    assert tx.send(_hb(1))
    assert _types(rx.poll()) == ["HEARTBEAT"]
    # unsigned
    plain = mio.packer(1, 1)
    rx.transport.inject(mio.frame(plain, _hb(2)))
    # wrongly signed
    wrong = mio.packer(1, 1, mio.SigningConfig(key=hashlib.sha256(b"other").digest()))
    rx.transport.inject(mio.frame(wrong, _hb(3)))
    # replayed genuine frame
    genuine = tx.pack(_hb(4))
    rx.transport.inject(genuine)
    rx.transport.inject(genuine)
    got = rx.poll()
    assert [r.msg.custom_mode for r in got] == [4]
    c = rx.counters
    assert c["rejected_unsigned"] == 1
    assert c["rejected_bad_signature"] == 1
    assert c["rejected_replay"] == 1
    # unsigned RADIO_STATUS is allowed (MAVLink's rule)
    rs = mavlink.MAVLink_radio_status_message(200, 190, 50, 30, 20, 0, 0)
    rx.transport.inject(mio.frame(plain, rs))
    assert _types(rx.poll()) == ["RADIO_STATUS"]


def test_forged_future_timestamp_does_not_lock_out_the_sender():
    tx, rx = _pair()
    tx.send(_hb(1))
    assert len(rx.poll()) == 1
    forged = bytearray(tx.pack(_hb(666)))
    future = tx.mav.signing.timestamp + 365 * 24 * 3600 * 100_000
    forged[-12:-6] = struct.pack("<Q", future)[:6]
    rx.transport.inject(bytes(forged))
    assert rx.poll() == []
    assert rx.counters["rejected_bad_signature"] == 1
    for k in range(5):
        tx.send(_hb(10 + k))
    assert [r.msg.custom_mode for r in rx.poll()] == [10, 11, 12, 13, 14]
    assert mio.signing_guard_selftest()


def test_unguarded_pymavlink_2_4_50_has_the_lockout():
    """Documents why the guard exists: pymavlink's own check stores the forged timestamp."""
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tx.signing.secret_key, tx.signing.sign_outgoing = KEY, True
    tx.signing.link_id, tx.signing.timestamp = 1, mio.signing_timestamp_now()
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    rx.signing.secret_key, rx.signing.timestamp = KEY, mio.signing_timestamp_now()
    rx.decode(bytearray(_hb().pack(tx)))
    forged = bytearray(_hb().pack(tx))
    forged[-12:-6] = struct.pack("<Q", tx.signing.timestamp + 10**12)[:6]
    with pytest.raises(mavlink.MAVError):
        rx.decode(forged)
    with pytest.raises(mavlink.MAVError):  # the genuine sender is now locked out
        rx.decode(bytearray(_hb().pack(tx)))


def test_persisted_stream_timestamps_stop_replays_after_restart(tmp_path):
    store = mio.SigningTimestampStore(tmp_path / "ts")
    clock = mio.ManualClock()
    tx, rx = mio.memory_link_pair(
        (1, 1),
        (1, 191),
        clock=clock,
        a_signing=mio.SigningConfig(key=KEY, link_id=1),
        b_signing=mio.SigningConfig(key=KEY, link_id=2, store=store),
    )
    old = tx.pack(_hb(1))
    rx.transport.inject(old)
    assert len(rx.poll()) == 1
    rx.save_signing_state()
    # "restart" the receiver with the persisted state; replay the captured frame
    store2 = mio.SigningTimestampStore(tmp_path / "ts")
    _, rx2 = mio.memory_link_pair(
        (1, 1),
        (1, 191),
        clock=clock,
        b_signing=mio.SigningConfig(key=KEY, link_id=2, store=store2),
    )
    rx2.transport.inject(old)
    assert rx2.poll() == [] and rx2.counters["rejected_replay"] == 1
    rx2.transport.inject(tx.pack(_hb(2)))
    assert len(rx2.poll()) == 1


def test_blocked_link_sends_nothing():
    tx, rx = _pair(False, False)
    tx.block_sends()
    assert not tx.send(_hb())
    assert rx.poll() == [] and tx.counters["tx_blocked"] == 1


def test_a_serial_peer_that_does_not_read_never_blocks_the_sender_and_gets_whole_frames():
    """Nobody reads the far end of a serial line: every send returns at once (the
    test would hang on the first blocking write), frames beyond the bounded
    queue are dropped whole and counted, and what the peer then reads parses
    without a single bad frame."""
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    os.set_blocking(master, False)
    try:
        link = mio.open_link(f"{os.ttyname(slave)},921600", 1, 191)
        sent = 0
        for _ in range(3000):  # about 150 kB: far more than the pty and the queue hold
            sent += link.send(_hb())
        c = link.counters
        assert c["tx_dropped"] > 0 and c["tx_errors"] == 0
        assert c["tx_messages"] == sent and sent + c["tx_dropped"] == 3000
        # the peer drains the line, then the queue is flushed by later sends
        rx = mio.Link("rx", mio._MemoryTransport("rx"), mio.packer(255, 190), mio.MonotonicClock())
        got = bytearray()
        for _ in range(200):
            try:
                got += os.read(master, 65536)
            except BlockingIOError:
                pass
            link.send(_hb())
            if not link.transport._txq:
                break
        while True:
            try:
                chunk = os.read(master, 65536)
            except (BlockingIOError, OSError):
                break
            if not chunk:
                break
            got += chunk
        rx.transport.inject(bytes(got))
        msgs = rx.poll(100_000)
        assert rx.counters["rx_bad_frames"] == 0 and rx.counters["rx_garbage_bytes"] == 0
        assert len(msgs) >= sent
        link.close()
    finally:
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


# --------------------------------------------------------------------------------------
# parsing and fuzz
# --------------------------------------------------------------------------------------


def test_parser_resyncs_after_garbage_and_bad_frames():
    mav = mio.packer(1, 1)
    good = mio.frame(mav, _hb(7))
    bad = bytearray(mio.frame(mav, _hb(8)))
    bad[12] ^= 0xFF  # CRC now wrong
    # a start marker with a length that swallows the next frame, then the frame
    datagram = b"\x00\x01" + b"\xfd\x40\x00" + bytes(bad) + good + b"\xfd\x09"
    parser = mio.FrameParser(mio.packer(1, 191))
    msgs = parser.feed(datagram, datagram=True)
    assert [m.custom_mode for m in msgs] == [7]
    assert parser.bad_frames >= 1 and parser.garbage_bytes > 0
    # stream mode (more bytes keep coming): split anywhere, the frames still come out
    stream = datagram[:-2] + b"".join(mio.frame(mav, _hb(9)) for _ in range(4))
    for cut in range(1, len(stream)):
        p = mio.FrameParser(mio.packer(1, 191))
        out = p.feed(stream[:cut], datagram=False) + p.feed(stream[cut:], datagram=False)
        assert [m.custom_mode for m in out] == [7, 9, 9, 9, 9]


def _templates():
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


_SPECIAL = [struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf, 3e38, -3e38, 1e-45)]


def _crc_valid_mutant(rng: random.Random, base: bytes) -> bytes:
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
            b[i : i + 4] = rng.choice(_SPECIAL)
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


@pytest.mark.slow
def test_fuzz_100k_crc_valid_mutants_through_the_receive_path():
    """>= 100,000 CRC-valid mutated frames into the companion's receive path: no exception."""
    from firmware_bridge.companion import Companion, FlyConfig

    rng = random.Random(12345)
    clock = mio.ManualClock(10.0)
    vehicle, link = mio.memory_link_pair((1, 1), (1, 191), clock=clock)
    comp = Companion(
        FlyConfig(controller="pid", backend="python", log_path=None, quiet=True),
        link=link,
        clock=clock,
    )
    sender = mio.packer(1, 1)
    bases = [mio.frame(sender, m) for m in _templates()]
    marker = mavlink.MAVLink_heartbeat_message(2, 12, 0, 4242, 3, 3)
    n_mut = 0
    n_valid = 0
    batch = 0
    while n_mut < 100_000:
        f = _crc_valid_mutant(rng, rng.choice(bases))
        link.transport.inject(f)
        n_mut += 1
        if n_mut % 10 == 0:
            link.transport.inject(mio.frame(sender, marker))
            n_valid += 1
        batch += 1
        if batch == 200:
            clock.advance(0.002)
            comp.cycle()  # the loop's own receive + handlers
            batch = 0
    clock.advance(0.002)
    comp.cycle()
    assert comp.state in (0, 1)  # connect / params: nothing raised, nothing aborted
    assert comp.exit_code == 0
    assert comp.validator.rejected.get("handler_error", 0) == 0
    assert comp.validator.rejected.get("non_finite", 0) > 0  # NaNs reached the validator
    c = link.counters
    assert c["rx_datagrams"] == n_mut + n_valid
    assert c["rx_bad_frames"] > 1000  # many mutants were rejected ...
    assert c["rx_messages"] > n_valid  # ... and many decoded and went to the handlers

    # the valid frames: all decoded, also in stream mode with random chunking
    parser = mio.FrameParser(mio.packer(1, 191))
    stream = bytearray()
    n_marks = 0
    for k in range(20_000):
        stream += _crc_valid_mutant(rng, rng.choice(bases))
        if k % 10 == 0:
            stream += mio.frame(sender, marker)
            n_marks += 1
    got = 0
    i = 0
    while i < len(stream):
        j = i + rng.randint(1, 300)
        for m in parser.feed(bytes(stream[i:j]), datagram=False):
            if m.get_type() == "HEARTBEAT" and m.custom_mode == 4242:
                got += 1
        i = j
    assert got >= n_marks  # every valid frame (mutants may also decode to the marker)


def test_fuzz_valid_frames_decoded_at_link_level():
    rng = random.Random(7)
    clock = mio.ManualClock()
    tx, rx = mio.memory_link_pair((1, 1), (1, 191), clock=clock)
    sender = mio.packer(1, 1)
    bases = [mio.frame(sender, m) for m in _templates()]
    marks = 0
    seen = 0
    for k in range(5000):
        rx.transport.inject(_crc_valid_mutant(rng, rng.choice(bases)))
        if k % 5 == 0:
            rx.transport.inject(
                mio.frame(sender, mavlink.MAVLink_heartbeat_message(2, 12, 0, 777, 3, 3))
            )
            marks += 1
        if k % 100 == 99:
            for r in rx.poll():
                if r.msg.get_type() == "HEARTBEAT" and r.msg.custom_mode == 777:
                    seen += 1
    for r in rx.poll():
        if r.msg.get_type() == "HEARTBEAT" and r.msg.custom_mode == 777:
            seen += 1
    assert seen >= marks


# --------------------------------------------------------------------------------------
# signing state files (issue 11, case 6)
# --------------------------------------------------------------------------------------


def _key(d, data=KEY, mode=0o600):
    d.mkdir(exist_ok=True)
    p = d / "key"
    p.write_bytes(data)
    os.chmod(p, mode)
    return p


def test_a_private_key_in_a_directory_others_may_write_is_refused(tmp_path):
    d = tmp_path / "shared"
    p = _key(d)
    os.chmod(d, 0o777)
    with pytest.raises(mio.SigningError, match="0777"):
        mio.load_signing_key(p)
    with pytest.raises(mio.SigningError, match="0777"):
        mio.SigningTimestampStore(d / "key.timestamps")
    os.chmod(d, 0o1777)  # sticky does not help: others may still plant the state file
    with pytest.raises(mio.SigningError):
        mio.load_signing_key(p)
    os.chmod(d, 0o755)
    assert mio.load_signing_key(p) == KEY


@pytest.mark.parametrize(
    "text",
    [
        KEY.hex()[:62],  # a truncated hex key
        KEY.hex()[:63],
        KEY.hex() + "0",
        KEY.hex()[:63] + "g",  # 64 characters, one mistyped
        "deadbeef",  # hex digits only, but not a key
    ],
)
def test_a_key_that_is_almost_hex_is_refused_not_hashed(tmp_path, text):
    p = _key(tmp_path / "k", (text + "\n").encode())
    with pytest.raises(mio.SigningError, match="64 hex digits") as exc:
        mio.load_signing_key(p)
    assert text not in str(exc.value)  # the key never appears


def test_a_symlinked_key_is_refused(tmp_path):
    real = _key(tmp_path / "k")
    link = tmp_path / "k" / "link"
    link.symlink_to(real)
    with pytest.raises(mio.SigningError, match="regular file"):
        mio.load_signing_key(link)


@pytest.mark.parametrize("content", ["", "{}", '{"timestamp": 0, "streams": {}}', "[1]", "{x"])
def test_an_emptied_or_damaged_timestamps_file_is_refused(tmp_path, content):
    ts = tmp_path / "key.timestamps"
    ts.write_text(content)
    os.chmod(ts, 0o600)
    with pytest.raises(mio.SigningError, match="replay protection"):
        mio.SigningTimestampStore(ts)


def test_a_loose_or_linked_timestamps_file_is_refused(tmp_path):
    store = mio.SigningTimestampStore(tmp_path / "ts")
    assert store.save(mio.signing_timestamp_now(), {(1, 1, 1): 5})
    os.chmod(tmp_path / "ts", 0o666)
    with pytest.raises(mio.SigningError, match="0666"):
        mio.SigningTimestampStore(tmp_path / "ts")
    os.chmod(tmp_path / "ts", 0o600)
    (tmp_path / "ts2").symlink_to(tmp_path / "ts")
    with pytest.raises(mio.SigningError, match="regular file"):
        mio.SigningTimestampStore(tmp_path / "ts2")


def test_saving_never_follows_a_planted_tmp_nor_inherits_its_mode(tmp_path):
    ts = tmp_path / "key.timestamps"
    victim = tmp_path / "victim"
    victim.write_text("precious")
    (tmp_path / "key.timestamps.tmp").symlink_to(victim)  # the old fixed temp name
    store = mio.SigningTimestampStore(ts)
    assert store.save(mio.signing_timestamp_now(), {})
    assert victim.read_text() == "precious"
    (tmp_path / "key.timestamps.tmp").unlink()
    loose = tmp_path / "key.timestamps.tmp"
    loose.write_text("{}")
    os.chmod(loose, 0o644)  # a leftover temp file of another mode
    assert store.save(mio.signing_timestamp_now(), {(1, 2, 3): 7})
    assert (os.stat(ts).st_mode & 0o777) == 0o600
    assert mio.SigningTimestampStore(ts).streams == {(1, 2, 3): 7}
    ts.unlink()
    ts.symlink_to(victim)  # a planted symlink at the file itself is replaced, not followed
    with pytest.raises(mio.SigningError):
        mio.SigningTimestampStore(ts)
    assert store.save(mio.signing_timestamp_now(), {})
    assert victim.read_text() == "precious" and not ts.is_symlink()


def test_every_sitl_link_keeps_its_own_timestamps_file(tmp_path):
    from firmware_bridge.sitl import Sitl, SitlConfig

    key = _key(tmp_path / "k")
    urls = ("udpout:127.0.0.1:9", "udpout:127.0.0.1:10")
    sitl = Sitl(SitlConfig(urls=urls, signing_key=str(key)), clock=mio.ManualClock())
    try:
        paths = [link.signing.store.path for link in sitl.links]
        assert len(set(paths)) == 2 and all(p.parent == key.parent for p in paths)
    finally:
        sitl.close()
    assert all(p.is_file() and (os.stat(p).st_mode & 0o777) == 0o600 for p in paths)
