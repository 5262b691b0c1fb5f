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
from conftest import StallWatch, flight_controller, free_port, spawn_se23gen, stop

from firmware_bridge import mavlink_io as mio

PERIOD = 0.002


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


@pytest.mark.slow
@pytest.mark.integration
def test_circle_over_udp_seen_from_a_ground_station(tmp_path):
    from se23gen import reference, runs
    from se23gen.sim import scenarios

    controller, backend = flight_controller(PERIOD)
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
    watch = StallWatch()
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
        assert fly.poll() == 0, f"{watch.describe()}\n" + (tmp_path / "fly.out").read_text()[-2000:]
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
    assert len(G) > 0.8 * 50 * duration, watch.describe()  # LOCAL_POSITION_NED at 50 Hz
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
    stalls = f"companion stalls {s['stalls']} (max {s['stall_max_ms']:.0f} ms); {watch.describe()}"
    assert abs(radius - 1.0) <= 0.05, (radius, stalls)
    assert radial_rms <= 0.03, (radial_rms, stalls)
    assert abs(height - 1.0) <= 0.05, (height, stalls)

    # ground truth against the simulation-only run of the same scenario
    T = _truth(truth)
    sel = (T["t_mono"] >= t0) & (T["t_mono"] < t1)
    params = scenarios.make("realistic").controller_params
    ref = reference.named("circle", params, duration)
    R = ref.stages(T["t_mono"][sel] - t0)
    P = np.column_stack([T["px"][sel], T["py"][sel], T["pz"][sel]])
    flown = float(np.sqrt(np.mean(np.sum((P - R[:, 0:3]) ** 2, axis=1))))
    sim = runs.run_named(controller, "circle", "realistic", duration, 0, backend).metrics()[
        "pos_err_rms_m"
    ]
    print(f"ground truth RMS {flown:.4f} m vs simulation {sim:.4f} m ({controller}, {backend})")
    assert flown <= 2.0 * sim, (flown, sim, stalls)


#: The most stall the kill checks absorb (the issue's bound: 2 s of steal).
MAX_STALL_S = 2.0


def kill_verdict(events, t_kill: float, t_dead: float, stall_s: float, loss_timeout: float = 1.0):
    """What is wrong with a kill's outcome (an empty list: nothing), from the SITL's events.

    ``t_kill`` / ``t_dead``: monotonic times just before SIGKILL and once the
    process was reaped; ``stall_s``: the stall measured over the window (steal,
    the SITL's own real-time slips, the test's own gaps), which widens each
    real-time bound by that much, up to :data:`MAX_STALL_S`.
    """
    problems = []
    if stall_s > MAX_STALL_S:
        return [f"the machine stalled {stall_s:.2f} s, more than the {MAX_STALL_S:g} s tolerated"]
    fs = [e for e in events if e["event"] == "offboard_loss_failsafe"]
    if len(fs) != 1:
        return [f"{len(fs)} offboard-loss failsafes, expected exactly 1"]
    t_last = fs[0]["t_last_setpoint"]
    if not (t_kill - 0.05 - stall_s < t_last <= t_dead + 2 * PERIOD + stall_s):
        problems.append(
            f"last setpoint {1e3 * (t_last - t_kill):+.1f} ms after the kill (process gone "
            f"{1e3 * (t_dead - t_kill):+.1f} ms): the stream did not stop with the process"
        )
    delay = fs[0]["t_mono"] - t_last
    if abs(delay - loss_timeout) > 0.05 + stall_s:
        problems.append(
            f"failsafe {1e3 * delay:.1f} ms after the last setpoint: COM_OF_LOSS_T = "
            f"{loss_timeout:g} s +- {50 + 1e3 * stall_s:.0f} ms expected"
        )
    modes = [e["new"] for e in events if e["event"] == "mode"]
    if not modes or modes[-1] != "POSCTL":
        problems.append(f"final mode {modes[-1:]}: position hold (COM_OBL_RC_ACT = 0) expected")
    return problems


def _stall_in(events, t0: float, t1: float) -> float:
    """Seconds the SITL's own loop fell behind (its realtime_slip events) in [t0, t1]."""
    return sum(
        e["behind_s"] for e in events if e["event"] == "realtime_slip" and t0 <= e["t_mono"] <= t1
    )


def _kill_flight(tmp_path, sitl_args=(), pause_sitl_s: float = 0.0):
    """Fly, SIGKILL the companion 4 s after arming (hover / track), watch the SITL.

    ``pause_sitl_s``: SIGSTOP the SITL right after the kill for that long (an
    injected stall of the vehicle's process).  Returns (events, t_kill, t_dead,
    stall_s, truth) with ``stall_s`` as :func:`kill_verdict` takes it.
    """
    controller, backend = flight_controller(PERIOD)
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
            *sitl_args,
        ],
        slog,
    )
    watch = StallWatch()
    try:
        ev = watch.wait_until(
            lambda: [e for e in _events(truth) if e["event"] == "armed"],
            40.0,
            "the SITL armed",
            poll=0.05,
            alive=lambda: fly.poll() is None,
        )
        armed = ev[0]["t_mono"]
        watch.wait_until(lambda: time.monotonic() >= armed + 4.0, 10.0, "airborne", poll=0.01)
        window = StallWatch()
        t_kill = time.monotonic()
        os.kill(fly.pid, signal.SIGKILL)
        fly.wait(5)
        t_dead = time.monotonic()
        if pause_sitl_s > 0:
            sitl.send_signal(signal.SIGSTOP)
            time.sleep(pause_sitl_s)
            sitl.send_signal(signal.SIGCONT)
        # the failsafe fires COM_OF_LOSS_T after the last setpoint; the events are
        # flushed twice a second: wait (live time) for it, then 0.6 s more of hold
        window.wait_until(
            lambda: [e for e in _events(truth) if e["event"] == "offboard_loss_failsafe"],
            4.0,
            "the offboard-loss failsafe in the event log",
            poll=0.05,
        )
        window.wait_until(lambda: _held(truth), 3.0, "0.6 s of ground truth past the failsafe")
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{(tmp_path / 'fly.out').read_text()[-2000:]}") from None
    finally:
        stop(fly)
        stop(sitl)
        flog.close()
        slog.close()
    ev = _events(truth)
    fs = [e for e in ev if e["event"] == "offboard_loss_failsafe"]
    t_end = fs[0]["t_mono"] if fs else time.monotonic()
    stall = max(window.steal_s(), window.live.excluded_s, _stall_in(ev, t_kill - 0.2, t_end + 0.1))
    return ev, t_kill, t_dead, stall, truth


def _held(truth) -> bool:
    """The ground truth reaches 0.6 s past the failsafe (the hold can be judged)."""
    fs = [e for e in _events(truth) if e["event"] == "offboard_loss_failsafe"]
    if not fs:
        return False
    try:
        T = _truth(truth)
    except (OSError, ValueError, IndexError):
        return False
    return T["t_mono"].size > 0 and T["t_mono"][-1] > fs[0]["t_mono"] + 0.6


def _check_hold(ev, truth):
    fs = [e for e in ev if e["event"] == "offboard_loss_failsafe"]
    T = _truth(truth)
    after = T["t_mono"] > fs[0]["t_mono"] + 0.5
    assert after.any()
    assert np.all(T["armed"][after] == 1) and np.all(T["pz"][after] > 0.3)  # holding, airborne


@pytest.mark.slow
@pytest.mark.integration
def test_killing_the_companion_stops_the_stream_and_the_failsafe_engages(tmp_path):
    ev, t_kill, t_dead, stall, truth = _kill_flight(tmp_path)
    problems = kill_verdict(ev, t_kill, t_dead, stall)
    fs = [e for e in ev if e["event"] == "offboard_loss_failsafe"]
    if fs:
        print(
            f"\nlast setpoint {1e3 * (fs[0]['t_last_setpoint'] - t_kill):+.2f} ms after the "
            f"kill; failsafe {1e3 * (fs[0]['t_mono'] - fs[0]['t_last_setpoint']):.1f} ms after "
            f"the last setpoint; stall measured {1e3 * stall:.0f} ms"
        )
    assert problems == [], f"{problems} (stall measured over the window: {stall:.3f} s)"
    _check_hold(ev, truth)


@pytest.mark.slow
@pytest.mark.integration
def test_the_kill_checks_absorb_a_stalled_vehicle_process(tmp_path):
    """Test of the test: the SITL stopped (SIGSTOP) for 1.5 s right after the kill.

    The failsafe then fires about 1.5 s late, at the SITL's first step after
    the stall; its real-time slip is measured and the checks hold."""
    ev, t_kill, t_dead, stall, truth = _kill_flight(tmp_path, pause_sitl_s=1.5)
    fs = [e for e in ev if e["event"] == "offboard_loss_failsafe"]
    assert fs and fs[0]["t_mono"] - fs[0]["t_last_setpoint"] > 1.3  # the stall happened
    assert 1.3 < stall <= MAX_STALL_S
    assert kill_verdict(ev, t_kill, t_dead, stall) == []
    _check_hold(ev, truth)


@pytest.mark.slow
@pytest.mark.integration
def test_the_kill_checks_catch_a_late_failsafe(tmp_path):
    """Test of the test: a regression injected into the vehicle (its offboard-loss
    timeout 2.5 s instead of 1 s) fails the check, with the reason."""
    ev, t_kill, t_dead, stall, _ = _kill_flight(
        tmp_path, sitl_args=["--param", "COM_OF_LOSS_T=2.5"]
    )
    problems = kill_verdict(ev, t_kill, t_dead, min(stall, 0.5))
    assert any("failsafe" in p and "COM_OF_LOSS_T" in p for p in problems), problems


def _nominal_events(t_kill, delay=1.001, t_last=None):
    t_last = t_kill + 0.001 if t_last is None else t_last
    return [
        {"event": "mode", "t_mono": t_kill - 5.0, "new": "OFFBOARD"},
        {"event": "offboard_loss_failsafe", "t_mono": t_last + delay, "t_last_setpoint": t_last},
        {"event": "mode", "t_mono": t_last + delay, "new": "POSCTL"},
    ]


def test_kill_verdict_passes_the_nominal_outcome_and_fails_each_regression():
    """The checks of the kill test on event logs with each fault written in."""
    t_kill, t_dead = 100.0, 100.004
    assert kill_verdict(_nominal_events(t_kill), t_kill, t_dead, 0.0) == []
    # a stream that goes on after the process died: no failsafe at all
    streaming = [e for e in _nominal_events(t_kill) if e["event"] != "offboard_loss_failsafe"]
    assert "0 offboard-loss failsafes" in kill_verdict(streaming, t_kill, t_dead, 0.0)[0]
    # ... or one that stopped only 0.3 s later
    late_stop = _nominal_events(t_kill, t_last=t_kill + 0.3)
    assert any("did not stop" in p for p in kill_verdict(late_stop, t_kill, t_dead, 0.0))
    # a failsafe that fires late, with no stall to explain it
    late = _nominal_events(t_kill, delay=1.3)
    assert any("failsafe" in p for p in kill_verdict(late, t_kill, t_dead, 0.0))
    # the same lateness under a measured 0.3 s stall passes; 1.9 s of stall is absorbed too
    assert kill_verdict(late, t_kill, t_dead, 0.3) == []
    assert kill_verdict(_nominal_events(t_kill, delay=2.9), t_kill, t_dead, 1.9) == []
    # beyond 2 s of stall the test does not pretend to judge the timing
    assert "more than the 2 s" in kill_verdict(late, t_kill, t_dead, 2.5)[0]
    # the autopilot's loss action: position hold
    wrong = _nominal_events(t_kill)
    wrong[-1]["new"] = "AUTO.LAND"
    assert any("final mode" in p for p in kill_verdict(wrong, t_kill, t_dead, 0.0))
