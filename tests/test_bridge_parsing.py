"""firmware_bridge.mavlink_io receive and send paths: parser resync, fuzz, blocked sends,
a stream link that never blocks."""

from __future__ import annotations

import random

import pytest
from mavlink_fuzz import crc_valid_mutant, templates

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink


def _hb(custom_mode=0):
    return mavlink.MAVLink_heartbeat_message(2, 12, 0, custom_mode, 3, 3)


# --------------------------------------------------------------------------------------
# sending: blocked links, stream links that never block
# --------------------------------------------------------------------------------------


def test_blocked_link_sends_nothing():
    tx, rx = mio.memory_link_pair((1, 1), (1, 191), clock=mio.ManualClock())  # unsigned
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
    bases = [mio.frame(sender, m) for m in templates()]
    marker = mavlink.MAVLink_heartbeat_message(2, 12, 0, 4242, 3, 3)
    n_mut = 0
    n_valid = 0
    batch = 0
    while n_mut < 100_000:
        f = crc_valid_mutant(rng, rng.choice(bases))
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
        stream += crc_valid_mutant(rng, rng.choice(bases))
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
    bases = [mio.frame(sender, m) for m in templates()]
    marks = 0
    seen = 0
    for k in range(5000):
        rx.transport.inject(crc_valid_mutant(rng, rng.choice(bases)))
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
