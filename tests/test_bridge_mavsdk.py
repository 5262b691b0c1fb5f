"""MAVSDK, a standard MAVLink client library, against ``se23gen sitl`` (PX4 profile) on
loopback UDP (issue 11: MAVSDK's arm, COMMAND_LONG 400 with param2 = NaN, was DENIED).

MAVSDK 4.x (pip ``mavsdk``) is the C++ core loaded through ctypes (no separate
server process); it works offline.  ``tests/mavsdk_client.py`` flies in a child
process with MAVSDK's own plugins: discover the autopilot, telemetry, arm
(Action), attitude-rate setpoints and the offboard mode switch (Offboard),
climb above 1 m, stop offboard (PX4: hold), land (Action), the autopilot's
auto-disarm.  Asserted: every client step in order, and the SITL's own event
log (armed, OFFBOARD by command, LOITER, LAND, touchdown, disarmed by the
auto-disarm).  Every wait is bounded and waits for a state, never a time.

Skipped only when MAVSDK is not installed (the ``dev`` extra installs it).
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port, spawn_se23gen, stop

pytestmark = pytest.mark.integration

if importlib.util.find_spec("mavsdk") is None:
    pytest.skip(
        "MAVSDK is not installed (pip install -e '.[dev]' installs it)", allow_module_level=True
    )

STEPS = [
    "connect",
    "discover",
    "telemetry",
    "arm",
    "offboard_start",
    "climb",
    "offboard_stop",
    "land",
    "auto_disarm",
]


def _events(path: Path, timeout: float) -> list[dict]:
    """The SITL's events once it has logged the disarm (bounded wait for its flush)."""
    t_end = time.monotonic() + timeout
    while True:
        evs = []
        if path.is_file():
            for line in path.read_text().splitlines():
                try:
                    evs.append(json.loads(line))
                except ValueError:
                    pass  # a line being written
        if any(e["event"] == "disarmed" for e in evs) or time.monotonic() > t_end:
            return evs
        time.sleep(0.1)


@pytest.mark.slow
def test_mavsdk_arms_flies_offboard_rates_lands_and_is_disarmed(tmp_path):
    port = free_port()
    truth = tmp_path / "truth.csv"
    with open(tmp_path / "sitl.out", "w") as log:
        sitl = spawn_se23gen(
            [
                "sitl",
                "--mavlink",
                f"udpout:127.0.0.1:{port}",
                "--no-realtime",
                "--duration",
                "300",
                "--log",
                str(truth),
            ],
            log,
        )
        try:
            client = subprocess.run(
                [sys.executable, str(ROOT / "tests" / "mavsdk_client.py"), str(port)],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=240,
            )
            events = _events(Path(str(truth) + ".events.jsonl"), 30.0)
        finally:
            stop(sitl)
    steps = []
    for line in client.stdout.splitlines():
        if line.startswith("{"):
            steps.append(json.loads(line))
    detail = client.stdout[-3000:] + client.stderr[-2000:]
    assert [s["step"] for s in steps] == STEPS, detail
    assert all(s["ok"] for s in steps), detail
    assert client.returncode == 0, detail
    climb = next(s for s in steps if s["step"] == "climb")
    assert climb["rel_alt"] > 1.0
    kinds = [(e["event"], e.get("new"), e.get("reason")) for e in events]
    order = [
        ("armed", None, None),
        ("mode", "OFFBOARD", "command"),
        ("mode", "AUTO.LOITER", "command"),
        ("mode", "AUTO.LAND", "command"),
        ("touchdown", None, None),
        ("disarmed", None, "auto_disarm_landed"),
    ]
    pos = [kinds.index(k) for k in order]  # ValueError names a missing event
    assert pos == sorted(pos), kinds
    assert not [e for e in events if e["event"] in ("offboard_denied", "handler_error")]
