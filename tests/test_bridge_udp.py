"""``se23gen sitl`` + ``se23gen fly`` as real processes on loopback UDP, in real time.

* the circle, seen by a separate ground-station link: fitted radius within 5 cm
  of 1 m, radial RMS error <= 3 cm, height within 5 cm; ground-truth tracking
  within 2x of the simulation-only run of the same scenario;
* killing the companion mid-flight: the setpoint stream stops within two
  periods and the SITL's offboard-loss failsafe engages at COM_OF_LOSS_T +- 50 ms.

Ports are ephemeral (bound to port 0 by the test's own sockets).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from bridge_procs import free_port, spawn_se23gen, stop

from firmware_bridge import mavlink_io as mio

pytestmark = [pytest.mark.slow, pytest.mark.integration]

PERIOD = 0.002


def _controller():
    """The generated C MPC when it loads, else the Python LQR (fast enough for 500 Hz)."""
    from se23gen import simulate

    try:
        from se23gen.runtime import make_c_controller

        params = simulate.make_scenario("realistic").controller_params
        ref = simulate.make_reference("circle", params, 30.0)
        make_c_controller("mpc", ref, params, dt=PERIOD, duration=30.0)
        return "mpc", "c"
    except Exception:  # noqa: BLE001
        return "lqr", "python"


def _events(path):
    p = Path(str(path) + ".events.jsonl")
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


def _truth(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    data = np.array([[float(v) for v in r] for r in rows[1:] if len(r) == len(head)])
    return {k: data[:, i] for i, k in enumerate(head)}


def test_circle_over_udp_seen_from_a_ground_station(tmp_path):
    from se23gen import simulate

    controller, backend = _controller()
    duration = 30.0
    gcs = mio.open_link("udpin:127.0.0.1:0", 255, 190)
    p_gcs = gcs.transport.sock.getsockname()[1]
    p_comp = free_port()
    truth = tmp_path / "truth.csv"
    out = tmp_path / "fly.json"
    # the gust of the realistic scenario at mid-track, as in the simulation:
    # take-off 1.875 * 1 m / 0.6 m/s = 3.125 s, hover 2 s, then half the duration
    gust_at = 3.125 + 2.0 + duration / 2
    flog = open(tmp_path / "fly.out", "w")  # noqa: SIM115
    slog = open(tmp_path / "sitl.out", "w")  # noqa: SIM115
    fly = spawn_se23gen(
        [
            "fly",
            "--connect",
            f"udpin:127.0.0.1:{p_comp}",
            "--controller",
            controller,
            "--backend",
            backend,
            "--trajectory",
            "circle",
            "--duration",
            str(duration),
            "--json",
            str(out),
            "--log",
            str(tmp_path / "fly.npz"),
        ],
        flog,
    )
    sitl = spawn_se23gen(
        [
            "sitl",
            "--mavlink",
            f"udpout:127.0.0.1:{p_comp}",
            "--mavlink",
            f"udpout:127.0.0.1:{p_gcs}",
            "--log",
            str(truth),
            "--gust-after-arm",
            str(gust_at),
        ],
        slog,
    )
    seen = []  # (t_rx, x, y, z) NED from LOCAL_POSITION_NED
    modes = []
    try:
        t_end = time.monotonic() + duration + 60.0
        while fly.poll() is None and time.monotonic() < t_end:
            gcs.wait(0.05)
            for r in gcs.poll(1000):
                m = r.msg
                if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 1:
                    seen.append((r.t_rx, m.x, m.y, m.z))
                elif m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                    modes.append(mio.px4_mode_of(m.custom_mode)[0])
        assert fly.poll() == 0, (tmp_path / "fly.out").read_text()[-2000:]
    finally:
        stop(fly)
        stop(sitl)
        gcs.close()
        flog.close()
        slog.close()
    s = json.loads(out.read_text())
    for k in (
        "cycles",
        "interval_p50_ms",
        "interval_p99_ms",
        "interval_max_ms",
        "missed_deadlines",
        "solve_us_p50",
        "solve_us_p99",
        "failsafe_events",
        "pos_err_rms_m",
    ):
        assert k in s
    assert s["state"] == "done" and s["mode_requests"] == 1
    assert isinstance(s["failsafe_events"], int)
    assert s["interval_p50_ms"] == pytest.approx(2.0, abs=0.1)
    assert mio.PX4_MAIN_OFFBOARD in modes  # the ground station saw the mode

    # the ground station's view of the tracked circle
    t0, t1 = s["t_track_start_mono"], s["t_track_end_mono"]
    G = np.array([row for row in seen if t0 <= row[0] <= t1])
    assert len(G) > 0.8 * 50 * duration  # LOCAL_POSITION_NED at 50 Hz
    east, north, up = G[:, 2], G[:, 1], -G[:, 3]
    A = np.column_stack([east, north, np.ones_like(east)])
    sol, *_ = np.linalg.lstsq(A, east**2 + north**2, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    radius = float(np.sqrt(sol[2] + cx**2 + cy**2))
    radial_rms = float(np.sqrt(np.mean((np.hypot(east, north) - 1.0) ** 2)))
    height = float(np.mean(up))
    print(
        f"\nground station: radius {radius:.4f} m, radial RMS {radial_rms:.4f} m, "
        f"height {height:.4f} m; send p99 {s['interval_p99_ms']:.3f} ms"
    )
    assert abs(radius - 1.0) <= 0.05, radius
    assert radial_rms <= 0.03, radial_rms
    assert abs(height - 1.0) <= 0.05, height

    # ground truth against the simulation-only run of the same scenario
    T = _truth(truth)
    sel = (T["t_mono"] >= t0) & (T["t_mono"] < t1)
    params = simulate.make_scenario("realistic").controller_params
    ref = simulate.make_reference("circle", params, duration)
    R = ref.stages(T["t_mono"][sel] - t0)
    P = np.column_stack([T["px"][sel], T["py"][sel], T["pz"][sel]])
    flown = float(np.sqrt(np.mean(np.sum((P - R[:, 0:3]) ** 2, axis=1))))
    sim = simulate.run_named(controller, "circle", "realistic", duration, 0, backend).metrics()[
        "pos_err_rms_m"
    ]
    print(f"ground truth RMS {flown:.4f} m vs simulation {sim:.4f} m ({controller}, {backend})")
    assert flown <= 2.0 * sim, (flown, sim)


def test_killing_the_companion_stops_the_stream_and_the_failsafe_engages(tmp_path):
    controller, backend = _controller()
    p_comp = free_port()
    p_gcs = free_port()
    truth = tmp_path / "truth.csv"
    flog = open(tmp_path / "fly.out", "w")  # noqa: SIM115
    slog = open(tmp_path / "sitl.out", "w")  # noqa: SIM115
    fly = spawn_se23gen(
        [
            "fly",
            "--connect",
            f"udpin:127.0.0.1:{p_comp}",
            "--controller",
            controller,
            "--backend",
            backend,
            "--duration",
            "20",
            "--log",
            str(tmp_path / "f.npz"),
        ],
        flog,
    )
    sitl = spawn_se23gen(
        [
            "sitl",
            "--mavlink",
            f"udpout:127.0.0.1:{p_comp}",
            "--mavlink",
            f"udpout:127.0.0.1:{p_gcs}",
            "--log",
            str(truth),
        ],
        slog,
    )
    try:
        t_end = time.monotonic() + 40.0
        armed = None
        while time.monotonic() < t_end and fly.poll() is None:
            time.sleep(0.05)
            ev = [e for e in _events(truth) if e["event"] == "armed"]
            if ev:
                armed = ev[0]["t_mono"]
                break
        assert armed is not None, (tmp_path / "fly.out").read_text()[-2000:]
        while time.monotonic() < armed + 4.0:  # airborne, in the hover / track phases
            time.sleep(0.01)
        t_kill = time.monotonic()
        os.kill(fly.pid, signal.SIGKILL)
        fly.wait(5)
        time.sleep(1.8)
    finally:
        stop(fly)
        stop(sitl)
        flog.close()
        slog.close()
    ev = _events(truth)
    fs = [e for e in ev if e["event"] == "offboard_loss_failsafe"]
    assert len(fs) == 1, ev[-5:]
    t_last = fs[0]["t_last_setpoint"]
    assert t_kill - 0.05 < t_last <= t_kill + 2 * PERIOD  # the stream stopped with the process
    print(
        f"\nlast setpoint {1e3 * (t_last - t_kill):+.2f} ms after the kill; failsafe "
        f"{1e3 * (fs[0]['t_mono'] - t_last):.1f} ms after the last setpoint"
    )
    assert fs[0]["t_mono"] - t_last == pytest.approx(1.0, abs=0.05)  # COM_OF_LOSS_T +- 50 ms
    modes = [e["new"] for e in ev if e["event"] == "mode"]
    assert modes[-1] == "POSCTL"  # COM_OBL_RC_ACT = 0: position hold, in HEARTBEAT
    T = _truth(truth)
    after = T["t_mono"] > fs[0]["t_mono"] + 0.5
    assert np.all(T["armed"][after] == 1) and np.all(T["pz"][after] > 0.3)  # holding, airborne
