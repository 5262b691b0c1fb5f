"""firmware_bridge.mavlink_io signing: keys, persisted timestamps, the guard, state files."""

from __future__ import annotations

import hashlib
import os
import struct

import pytest

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink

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
