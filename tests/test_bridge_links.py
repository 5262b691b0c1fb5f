"""``se23gen sitl`` + ``se23gen fly`` over the stream transports: TCP and serial.

The UDP flights are in ``test_bridge_udp.py``; these fly the same mission, in
real time, over ``tcpin:``/``tcp:`` and over a serial line.  What is asserted
holds under stalls of the machine (the flight completes, frames are intact);
every wait is on live time (``conftest.StallWatch``) and says how much of it
the machine stalled.  The serial line is
two pseudo-terminals joined by a relay in this process (what a USB-serial
cable between the companion and the autopilot's TELEM port is to the two
programs): the relay hands bytes over in small, irregular chunks, so frames
arrive split across reads as they do on a real UART.  Ports are ephemeral.
"""

from __future__ import annotations

import json
import os
import random
import select
import socket
import threading
import tty

import pytest
from conftest import StallWatch, flight_controller, free_port, spawn_se23gen, stop

pytestmark = [pytest.mark.slow, pytest.mark.integration]


def _fly(tmp_path, sitl_url, fly_url, name):
    """Fly 2 s of circle between a SITL and a companion process (the generated C MPC
    where it is built: the transport is under test, not the controller's speed)."""
    controller, backend = flight_controller()
    sitl_log = open(tmp_path / f"{name}-sitl.out", "w")
    fly_log = open(tmp_path / f"{name}-fly.out", "w")
    js = tmp_path / f"{name}.json"
    sitl = spawn_se23gen(["sitl", "--mavlink", sitl_url, "--no-realtime"], sitl_log)
    fly = None
    watch = StallWatch()
    sitl_out = tmp_path / f"{name}-sitl.out"
    try:
        # its links are open (the listening socket / port) once it prints them
        watch.wait_until(
            lambda: "links:" in sitl_out.read_text(),
            30.0,
            "the SITL's links",
            poll=0.05,
            alive=lambda: sitl.poll() is None,
        )
        fly = spawn_se23gen(
            [
                "fly",
                "--connect",
                fly_url,
                "--controller",
                controller,
                "--backend",
                backend,
                "--duration",
                "2",
                "--no-realtime",
                "--log",
                "",
                "--json",
                str(js),
            ],
            fly_log,
        )
        watch.wait_until(lambda: fly.poll() is not None, 90.0, "the flight", poll=0.1)
        rc = fly.returncode
    finally:
        if fly is not None:
            stop(fly)
        stop(sitl)
        sitl_log.close()
        fly_log.close()
    out = (tmp_path / f"{name}-fly.out").read_text() + f"\n(test: {watch.describe()})"
    assert js.exists(), out
    return rc, json.loads(js.read_text()), out


def _check(rc, s, out):
    assert rc == 0 and s["state"] == "done", out
    assert s["exit_reason"] == "flight complete", out
    assert s["pos_err_rms_m"] < 0.1, out
    assert s["link"]["rx_bad_frames"] == 0 and s["link"]["tx_errors"] == 0, out
    assert s["pose_accepted"] > 300, out  # 100 Hz pose over the whole flight


def test_flight_over_tcp(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    rc, s, out = _fly(tmp_path, f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}", "tcp")
    _check(rc, s, out)


class _SerialLine:
    """Two pseudo-terminals joined by a relay thread: a null-modem serial cable."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = random.Random(seed)
        self.ends = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)  # no line discipline: every byte passes as it is
            self.ends.append((master, slave, os.ttyname(slave)))
        self.stop = threading.Event()
        self.relayed = [0, 0]
        self.thread = threading.Thread(target=self._relay, daemon=True)
        self.thread.start()

    @property
    def paths(self):
        return self.ends[0][2], self.ends[1][2]

    def _relay(self) -> None:
        m0, m1 = self.ends[0][0], self.ends[1][0]
        other = {m0: m1, m1: m0}
        index = {m0: 0, m1: 1}
        while not self.stop.is_set():
            ready, _, _ = select.select([m0, m1], [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:  # the far end is not open (yet / any more)
                    continue
                i = 0
                while i < len(data):  # irregular chunks: frames split across reads
                    n = self.rng.randint(1, 64)
                    try:
                        os.write(other[fd], data[i : i + n])
                    except OSError:
                        break
                    i += n
                self.relayed[index[fd]] += len(data)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        for master, slave, _ in self.ends:
            for fd in (master, slave):
                try:
                    os.close(fd)
                except OSError:
                    pass


def test_flight_over_a_serial_line(tmp_path):
    line = _SerialLine(seed=1)
    try:
        a, b = line.paths
        rc, s, out = _fly(tmp_path, f"{a},921600", f"{b},921600", "serial")
    finally:
        line.close()
    _check(rc, s, out)
    assert min(line.relayed) > 10_000  # both directions carried the flight
