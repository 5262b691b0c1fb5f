"""MAVProxy, a real ground-control program, against ``se23gen sitl`` on loopback UDP.

For each autopilot profile a headless MAVProxy (commands on its stdin, its
output read back) connects to the SITL's second link, while a pymavlink
observer on the first link watches the vehicle's HEARTBEAT (armed flag,
custom_mode).  Asserted from MAVProxy's output, from its telemetry log (the
tlog it writes of everything it sent and received) and from the observer:

* MAVProxy recognises the vehicle: its mode name, GPS lock, the position at the
  home point;
* the full parameter list arrives in one pass (MAVProxy re-requests none), its
  integers decoded as the profile encodes them (PX4 bytewise, ArduPilot cast);
* the mission is empty: MISSION_COUNT 0, no item requested, no retry;
* arming, mode changes (PX4: OFFBOARD refused without a setpoint stream) and
  disarming by command;
* every command MAVProxy sent was answered, none UNSUPPORTED; no sequence gaps
  on MAVProxy's link (its packet-loss count).

Skipped only when MAVProxy is not installed (the ``dev`` extra installs it).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from conftest import StallWatch, free_port, stop
from pymavlink import mavutil

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from firmware_bridge.sitl import DEFAULT_HOME, apm_params, px4_params

pytestmark = pytest.mark.integration

if importlib.util.find_spec("MAVProxy") is None:
    pytest.skip(
        "MAVProxy is not installed (pip install -e '.[dev]' installs it)", allow_module_level=True
    )

ROOT = Path(__file__).resolve().parents[1]
M = mavlink
#: The circle trajectory starts at world (1, 0): the vehicle stands 1 m east of the origin.
HOME_EAST_M = 1.0
EARTH_RADIUS_M = 6378137.0


class MavproxyProcess:
    """MAVProxy as a child process: commands written to its stdin, all it prints collected."""

    def __init__(self, port: int, workdir: Path) -> None:
        self.workdir = workdir
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "MAVProxy.mavproxy",
                f"--master=udpin:127.0.0.1:{port}",
                f"--state-basedir={workdir}",
                "--aircraft=se23",
            ],
            cwd=workdir,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            # HOME: no start-up script of the user's; unbuffered: the prompt arrives at once
            env={**os.environ, "HOME": str(workdir), "PYTHONUNBUFFERED": "1"},
        )
        self._chunks: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        # raw reads, not lines: MAVProxy's prompt ("POSCTL> ") ends in no newline
        fd = self.proc.stdout.fileno()
        while True:
            chunk = os.read(fd, 4096)
            if not chunk:
                return
            with self._lock:
                self._chunks.append(chunk.decode("utf-8", errors="replace"))

    @property
    def output(self) -> str:
        with self._lock:
            return "".join(self._chunks)

    def send(self, command: str) -> int:
        """Type one command; returns the output offset from which its answer can appear."""
        start = len(self.output)
        self.proc.stdin.write((command + "\n").encode())
        self.proc.stdin.flush()
        return start

    def stop(self) -> None:
        # End of input is MAVProxy's clean exit (logs closed); SIGTERM only ends its
        # input loop at the next line, so it is the fallback, then SIGKILL.
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(10)
            except (OSError, subprocess.TimeoutExpired):
                pass
        stop(self.proc)
        self._reader.join(5)

    def tlog(self) -> Path:
        logs = sorted(self.workdir.glob("**/flight.tlog"))
        assert len(logs) == 1, logs
        return logs[0]


class Observer:
    """A pymavlink link on one of the SITL's URLs: the vehicle's HEARTBEATs, receipt-stamped."""

    def __init__(self) -> None:
        self.link = mio.open_link("udpin:127.0.0.1:0", 254, 190)
        self.port = self.link.transport.sock.getsockname()[1]
        self.heartbeats: list[tuple[float, object]] = []  # (monotonic receipt time, HEARTBEAT)

    def pump(self, timeout: float) -> None:
        self.link.wait(timeout)
        for r in self.link.poll(10000):
            m = r.msg
            if m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
                self.heartbeats.append((r.t_rx, m))

    @property
    def heartbeat(self):
        return self.heartbeats[-1][1] if self.heartbeats else None

    def heartbeat_after(self, t: float):
        """The first HEARTBEAT received after monotonic time ``t``, or None."""
        return next((m for t_rx, m in self.heartbeats if t_rx > t), None)

    @property
    def armed(self) -> bool | None:
        hb = self.heartbeat
        return None if hb is None else bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def custom_mode(self) -> int | None:
        return None if self.heartbeat is None else self.heartbeat.custom_mode


class GcsRig:
    """MAVProxy on the SITL's second link, the observer on its first; every wait bounded.

    ``start()`` launches the processes, ``close()`` ends whatever was launched.
    """

    def __init__(self, autopilot: str, workdir: Path) -> None:
        self.autopilot = autopilot
        self.workdir = workdir
        self.truth = workdir / "truth.csv"
        self.observer = self.gcs = self.sitl = self.sitl_out = None

    def start(self) -> None:
        autopilot = self.autopilot
        self.observer = Observer()
        port = free_port()
        self.gcs = MavproxyProcess(port, self.workdir)  # first: it binds the SITL's target
        # no auto-disarm before take-off during the test: a disarm seen must be the command's
        no_auto_disarm = "COM_DISARM_PRFLT=60" if autopilot == "px4" else "DISARM_DELAY=60"
        self.sitl_out = open(self.workdir / "sitl.out", "w")  # noqa: SIM115
        self.sitl = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "se23gen",
                "sitl",
                "--autopilot",
                autopilot,
                "--mavlink",
                f"udpout:127.0.0.1:{self.observer.port}",
                "--mavlink",
                f"udpout:127.0.0.1:{port}",
                "--param",
                no_auto_disarm,
                "--log",
                str(self.truth),
                "--no-realtime",
            ],
            cwd=ROOT,
            stdout=self.sitl_out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    def wait(self, condition, timeout: float, what: str):
        """Poll the observer until ``condition()`` is truthy (returned) or ``timeout`` s pass."""
        watch = StallWatch()  # the timeout counts live time only (conftest)
        while watch.elapsed() < timeout:
            self.observer.pump(0.05)
            value = condition()
            if value:
                return value
            if self.gcs.proc.poll() is not None or self.sitl.poll() is not None:
                break
        raise AssertionError(
            f"{what}: not within {timeout} s; {watch.describe()} (MAVProxy exit {self.gcs.proc.poll()}, "
            f"SITL exit {self.sitl.poll()}); MAVProxy printed:\n{self.gcs.output[-3000:]}"
        )

    def expect(self, pattern: str, since: int = 0, timeout: float = 5.0) -> re.Match:
        """Wait for MAVProxy to print ``pattern`` (a regex) after output offset ``since``."""
        rx = re.compile(pattern)
        return self.wait(
            lambda: rx.search(self.gcs.output, since), timeout, f"MAVProxy: {pattern!r}"
        )

    def command(self, command: str, pattern: str, timeout: float = 5.0) -> re.Match:
        return self.expect(pattern, self.gcs.send(command), timeout)

    def events(self, kind: str) -> list[dict]:
        path = Path(str(self.truth) + ".events.jsonl")
        lines = path.read_text().splitlines() if path.exists() else []
        return [e for e in map(json.loads, lines) if e["event"] == kind]

    def close(self) -> None:
        try:
            if self.gcs is not None:
                self.gcs.stop()
        finally:
            if self.sitl is not None:
                stop(self.sitl)
            if self.sitl_out is not None:
                self.sitl_out.close()
            if self.observer is not None:
                self.observer.link.close()


@pytest.fixture
def rig(request, tmp_path):
    r = GcsRig(request.param, tmp_path)
    try:
        r.start()
        yield r
    finally:
        r.close()


def _connect_and_download(rig: GcsRig, initial_mode: str, n_params: int, int_param: tuple) -> None:
    """Recognition, position, parameters and the empty mission, all from MAVProxy's side."""
    rig.expect(r"Detected vehicle 1:1", timeout=20.0)
    rig.expect(rf"Mode {initial_mode}\b")
    rig.expect(r"GPS lock at 488 meters")
    # MAVProxy first tries MAVFTP for the parameters (the SITL has none, and does not
    # advertise it), gives up after three 1 s retries and falls back to PARAM_REQUEST_LIST.
    got = rig.expect(r"Received (\d+) parameters(?! \(ftp\))", timeout=20.0)
    assert int(got.group(1)) == n_params
    name, value = int_param
    rig.command(f"param show {name}", rf"{name}\s+{value}(\.0)?\s")

    rig.command("wp list", r"Requesting 0 waypoints")
    rig.gcs.send("gethome")  # MAVProxy prints no answer: its ack is checked in the tlog

    got = rig.command(
        "status GLOBAL_POSITION_INT",
        r"GLOBAL_POSITION_INT \{[^}]*lat : (-?\d+), lon : (-?\d+), alt : -?\d+, "
        r"relative_alt : (-?\d+)",
    )
    lat0, lon0, _ = DEFAULT_HOME
    east_deg = math.degrees(HOME_EAST_M / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    assert int(got.group(1)) * 1e-7 == pytest.approx(lat0, abs=1e-6)  # 0.11 m
    assert int(got.group(2)) * 1e-7 == pytest.approx(lon0 + east_deg, abs=1e-6)  # 0.08 m
    assert abs(int(got.group(3))) < 50  # mm: on the ground


def _arm(rig: GcsRig) -> None:
    rig.command("arm throttle", r"COMPONENT_ARM_DISARM: ACCEPTED")
    rig.expect(r"\bARMED\b")
    rig.wait(lambda: rig.observer.armed, 3.0, "HEARTBEAT armed")


def _disarm_and_check_the_session(rig: GcsRig) -> None:
    rig.command("disarm", r"COMPONENT_ARM_DISARM: ACCEPTED")
    rig.expect(r"\bDISARMED\b")
    rig.wait(lambda: rig.observer.armed is False, 3.0, "HEARTBEAT disarmed")
    rig.wait(  # the events log is flushed about twice a second
        lambda: [e["reason"] for e in rig.events("disarmed")][-1:] == ["command"],
        3.0,
        "the disarm event, reason command",
    )

    # Before each link numbered its own frames MAVProxy counted 7-10 % loss here.
    got = rig.command("link", r"(\d+) lost, ([\d.]+)% loss")
    assert float(got.group(2)) <= 1.0, got.group(0)

    rig.gcs.stop()  # MAVProxy closes its tlog
    sent, commands, acks, mission_counts = Counter(), [], {}, []
    log = mavutil.mavlink_connection(str(rig.gcs.tlog()), dialect=mio.DIALECT)
    while (m := log.recv_match()) is not None:
        kind = m.get_type()
        if m.get_srcSystem() == 255:  # MAVProxy
            sent[kind] += 1
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                commands.append(m.command)
        elif kind == "COMMAND_ACK":
            acks.setdefault(m.command, []).append(m.result)
        elif kind == "MISSION_COUNT":
            mission_counts.append(m.count)
    assert sent["PARAM_REQUEST_LIST"] == 1 and sent["PARAM_REQUEST_READ"] == 0  # one pass
    assert sent["MISSION_REQUEST_LIST"] == 1 and mission_counts == [0]
    assert sent["MISSION_REQUEST"] == sent["MISSION_REQUEST_INT"] == 0  # no item, no retry
    assert set(commands) == set(acks), (commands, acks)  # every command answered
    assert acks[M.MAV_CMD_GET_HOME_POSITION] == [M.MAV_RESULT_ACCEPTED]
    assert M.MAV_RESULT_UNSUPPORTED not in {r for rs in acks.values() for r in rs}, acks


@pytest.mark.slow
@pytest.mark.parametrize("rig", ["px4"], indirect=True)
def test_mavproxy_connects_arms_switches_modes_and_disarms_px4(rig):
    _connect_and_download(
        rig,
        "POSCTL",
        len(px4_params(0.5)),
        ("SYS_AUTOSTART", 4001),  # INT32, bytewise
    )
    _arm(rig)
    # MAVProxy's own `mode LOITER` cannot reach a PX4 vehicle: it hands pymavlink's
    # (base_mode, main, sub) tuple to set_mode as one number, and the packing fails
    # before anything is sent.  `long DO_SET_MODE` sends what `mode` means to send.
    for name, main, sub in (
        ("LOITER", mio.PX4_MAIN_AUTO, mio.PX4_AUTO_LOITER),
        ("LAND", mio.PX4_MAIN_AUTO, mio.PX4_AUTO_LAND),
    ):
        base = mavutil.px4_map[name][0]
        assert mavutil.px4_map[name][1:] == (main, sub)
        rig.command(f"long DO_SET_MODE {base} {main} {sub}", r"DO_SET_MODE: ACCEPTED")
        want = mio.px4_custom_mode(main, sub)
        rig.wait(lambda: rig.observer.custom_mode == want, 3.0, f"HEARTBEAT {name}")
        rig.expect(rf"\b{name}> ")  # MAVProxy's prompt names the mode of the HEARTBEAT
        assert rig.observer.armed

    # OFFBOARD needs a setpoint stream (by design): refused, the mode stays
    base = mavutil.px4_map["OFFBOARD"][0]
    rig.command(
        f"long DO_SET_MODE {base} {mio.PX4_MAIN_OFFBOARD} 0", r"DO_SET_MODE: TEMPORARILY_REJECTED"
    )
    t_refused = time.monotonic()
    hb = rig.wait(lambda: rig.observer.heartbeat_after(t_refused), 3.0, "a HEARTBEAT")
    assert hb.custom_mode == mio.px4_custom_mode(mio.PX4_MAIN_AUTO, mio.PX4_AUTO_LAND)
    _disarm_and_check_the_session(rig)


@pytest.mark.slow
@pytest.mark.parametrize("rig", ["ardupilot"], indirect=True)
def test_mavproxy_connects_arms_switches_modes_and_disarms_ardupilot(rig):
    _connect_and_download(
        rig,
        "STABILIZE",
        len(apm_params(0.5)),
        ("PILOT_SPEED_UP", 250),  # INT16, cast
    )
    assert "fence breach" not in rig.gcs.output  # ArduPilot reports a healthy (absent) fence
    _arm(rig)
    for name, number in (("LOITER", mio.APM_LOITER), ("GUIDED", mio.APM_GUIDED)):
        rig.command(f"mode {name}", r"DO_SET_MODE: ACCEPTED")
        rig.wait(lambda: rig.observer.custom_mode == number, 3.0, f"HEARTBEAT {name}")
        rig.expect(rf"\b{name}> ")
        assert rig.observer.armed
    # MAVProxy's `takeoff` in GUIDED (ArduCopter's take-off), then LAND brings it back
    rig.command("takeoff 0.5", r"NAV_TAKEOFF: ACCEPTED")
    rig.wait(lambda: rig.events("takeoff"), 5.0, "the SITL leaves the ground")
    assert [e["alt"] for e in rig.events("guided_takeoff")] == [0.5]
    rig.command("mode LAND", r"DO_SET_MODE: ACCEPTED")
    rig.wait(lambda: rig.observer.custom_mode == mio.APM_LAND, 3.0, "HEARTBEAT LAND")
    rig.wait(lambda: rig.events("touchdown"), 8.0, "touchdown")
    # ArduCopter disarms at the end of LAND by itself
    rig.wait(lambda: rig.observer.armed is False, 3.0, "HEARTBEAT disarmed after LAND")
    disarms = rig.wait(lambda: rig.events("disarmed"), 3.0, "the disarm event (log flush)")
    assert [e["reason"] for e in disarms] == ["landed"]
    rig.command("mode LOITER", r"DO_SET_MODE: ACCEPTED")
    rig.wait(lambda: rig.observer.custom_mode == mio.APM_LOITER, 3.0, "HEARTBEAT LOITER")
    _arm(rig)
    _disarm_and_check_the_session(rig)
