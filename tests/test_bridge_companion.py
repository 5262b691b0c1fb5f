"""The companion loop against the SITL in lockstep: engagement, fault injection, failsafes, signing.

Every flight here is deterministic (one manual clock, in-memory links) and
runs several times faster than real time.  Defaults (firmware_bridge.harness):
the Python LQR, 4 s of the circle, PX4 profile, realistic scenario.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from firmware_bridge import companion as fc
from firmware_bridge import mavlink_io as mio
from firmware_bridge.harness import (
    PoseFault,
    SecondSender,
    WatcherActor,
    corrupt_timestamp,
    lockstep_flight,
)
from firmware_bridge.mavlink_io import mavlink

M = mavlink


def _events(sitl, kind):
    return [e for e in sitl.events if e["event"] == kind]


def _modes(sitl):
    return [e["new"] for e in _events(sitl, "mode")]


def _truth_track_error(comp, sitl):
    """Ground-truth position error against the reference over the track phase (RMS, m)."""
    T = np.array([row[:4] for row in sitl.truth])
    t0, t1 = comp.t_track
    sel = (T[:, 0] >= t0) & (T[:, 0] < t1)
    ref = comp.ref.stages(T[sel, 0] - t0)
    e = np.linalg.norm(T[sel, 1:4] - ref[:, 0:3], axis=1)
    return float(np.sqrt(np.mean(e**2)))


@pytest.fixture(scope="module")
def nominal():
    return lockstep_flight(sitl={"record": True, "log": None})


@pytest.mark.slow
def test_staged_engagement_and_a_complete_flight(nominal):
    comp, sitl, _, _ = nominal
    s = comp.summary()
    assert s["state"] == "done" and s["exit_code"] == 0, s["exit_reason"]
    assert s["mode_requests"] == 1 and s["failsafe_events"] == 0
    assert isinstance(s["failsafe_events"], int)
    first = _events(sitl, "first_setpoint")[0]["t_mono"]
    mode = _events(sitl, "mode")[0]
    armed = _events(sitl, "armed")[0]["t_mono"]
    assert mode["new"] == "OFFBOARD" and mode["t_mono"] - first >= 1.0  # stream precedes
    assert armed > mode["t_mono"]  # arm after the mode is confirmed
    assert _events(sitl, "disarmed")[0]["reason"] == "command"
    assert sitl.landed and not sitl.armed
    # the flight's phases happened in order and the track lasted its duration
    assert comp.t_track[1] - comp.t_track[0] == pytest.approx(4.0, abs=0.01)
    assert comp.t_track[0] - comp.t_mission0 == pytest.approx(3.0, abs=0.01)  # 2 s up, 1 s hover
    assert s["interval_p99_ms"] == pytest.approx(2.0, abs=1e-6)  # lockstep: exact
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


@pytest.mark.slow
def test_tracking_matches_the_simulation(nominal):
    """Ground truth over the track phase within 2x of the simulator's run of the same setup."""
    from se23gen import runs

    comp, sitl, _, _ = nominal
    sim = runs.run_named("lqr", "circle", "realistic", 4.0, 0).metrics()["pos_err_rms_m"]
    flown = _truth_track_error(comp, sitl)
    assert flown < 2.0 * sim, (flown, sim)
    assert comp.summary()["pos_err_rms_m"] < 2.0 * sim


@pytest.mark.slow
def test_integral_is_frozen_on_the_ground():
    comp, sitl, ls, _ = lockstep_flight(run=False)
    ls.run(60.0, until=lambda: comp.state == fc.FLYING)
    pid = comp.mission.pid
    ls.run(0.3)  # armed, thrust rising, still on the ground
    assert sitl.landed
    assert pid.freeze_integral and np.all(pid.integral == 0.0)
    ls.run(3.0)
    assert not sitl.landed and not pid.freeze_integral


@pytest.mark.slow
def test_deterministic_in_lockstep():
    a = lockstep_flight(fly={"duration": 2.0})[0].log
    b = lockstep_flight(fly={"duration": 2.0})[0].log
    cols = [fc.LOG_COLUMNS.index(c) for c in ("px", "py", "pz", "f", "ux", "thrust_norm")]
    n = min(len(a), len(b))
    assert np.array_equal(a[:n, cols], b[:n, cols], equal_nan=True)


# --------------------------------------------------------------------------------------
# fault injection on the pose stream
# --------------------------------------------------------------------------------------

FAULT_CASES = {
    # name: (faults, expected state, failsafe kinds expected, rejected reason expected)
    "dropout_short": ([PoseFault("dropout", 4.0, 4.2)], "done", {}, None),
    "dropout_1s": ([PoseFault("dropout", 4.0, 5.0)], "done", {"pose_stale_hover": 1}, None),
    "stuck": ([PoseFault("stuck", 4.0, 5.0)], "done", {"pose_stale_hover": 1}, "out_of_order"),
    "nan": ([PoseFault("nan", 4.0, 4.3)], "done", {}, "non_finite"),
    "delayed": ([PoseFault("delay", 4.0, 6.0, 0.1)], "done", {}, None),
    "jump": ([PoseFault("jump", 4.0, 4.3, 1.0)], "done", {}, "position_jump"),
    "garbage": ([PoseFault("garbage", 2.0, 8.0)], "done", {}, None),
    "quaternion": ([PoseFault("quat", 4.0, 4.3, 1.1)], "done", {}, "quat_not_unit"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(FAULT_CASES))
def test_pose_fault_ends_in_the_expected_state(name):
    faults, state, kinds, reason = FAULT_CASES[name]
    comp, sitl, _, tap = lockstep_flight(faults=faults, sitl={"record": True})
    s = comp.summary()
    assert sum(tap.counts.values()) > 0  # the fault was applied
    assert s["state"] == state, s["exit_reason"]
    assert s["failsafe_kinds"] == kinds
    assert s["failsafe_events"] == sum(kinds.values())
    if reason:
        assert s["pose_rejected"].get(reason, 0) > 0
    assert sitl.landed and not sitl.armed
    assert s["mode_requests"] == 1
    if name == "garbage":
        assert s["link"]["rx_garbage_bytes"] > 1000
    # the flight stayed close to the reference (ground truth)
    assert _truth_track_error(comp, sitl) < (0.15 if kinds else 0.10)


@pytest.mark.slow
def test_permanent_pose_loss_hovers_then_lands_through_the_autopilot():
    comp, sitl, _, _ = lockstep_flight(faults=[PoseFault("dropout", 4.0, 1e9)])
    s = comp.summary()
    assert s["failsafe_kinds"] == {"pose_stale_hover": 1, "pose_stale_land": 1}
    assert comp.land_requests == 1
    assert "AUTO.LAND" in _modes(sitl)  # the autopilot took over and landed
    assert s["state"] == "done" and "failsafe land" in s["exit_reason"]
    assert sitl.landed and not sitl.armed
    # hover started 0.5 s and land 2 s after the last pose (same cycle, 2 ms resolution)
    log = comp.failsafes.log
    t_last = comp.t_mission0 + 4.0
    assert log[0]["t"] - t_last == pytest.approx(0.5, abs=0.015)
    assert log[1]["t"] - t_last == pytest.approx(2.0, abs=0.015)


@pytest.mark.slow
def test_second_sender_is_ignored():
    def foreign(comp, sitl, clock):  # another system behind the vehicle's address (a router)
        return SecondSender(comp.link.transport, clock, ids=(2, 1), addr=("a", 0))

    def spoofed(comp, sitl, clock):  # the autopilot's ids, another address
        return SecondSender(comp.link.transport, clock, ids=(1, 1), addr=("spoof", 9))

    comp, sitl, ls, _ = lockstep_flight(extra_actors=[foreign, spoofed], sitl={"record": True})
    s = comp.summary()
    assert s["state"] == "done" and s["failsafe_events"] == 0
    assert s["pose_rejected"].get("foreign_source", 0) > 100
    assert s["link"]["rejected_address"] > 100
    assert _truth_track_error(comp, sitl) < 0.10


# --------------------------------------------------------------------------------------
# engagement refusals and pilot override
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "sitl_cfg, words",
    [
        ({"params": {"COM_OBL_RC_ACT": 7}}, "COM_OBL_RC_ACT"),
        ({"params": {"COM_OF_LOSS_T": 10.0}}, "COM_OF_LOSS_T"),
        ({"autopilot": "ardupilot"}, "GUID_OPTIONS"),
        (
            {"autopilot": "ardupilot", "params": {"GUID_OPTIONS": 8, "GUID_TIMEOUT": 9.0}},
            "GUID_TIMEOUT",
        ),
    ],
)
def test_unsafe_autopilot_parameters_are_refused(sitl_cfg, words):
    comp, sitl, _, _ = lockstep_flight(sitl=sitl_cfg, seconds=20)
    s = comp.summary()
    assert s["state"] == "aborted" and words in s["exit_reason"]
    assert sitl.sp is None and not _events(sitl, "armed")  # nothing streamed, never armed


@pytest.mark.slow
def test_ardupilot_guided_flight():
    comp, sitl, _, _ = lockstep_flight(
        sitl={"autopilot": "ardupilot", "params": {"GUID_OPTIONS": 8}, "record": True}
    )
    s = comp.summary()
    assert s["state"] == "done" and s["autopilot"] == "ardupilot"
    assert _modes(sitl)[0] == "GUIDED"
    assert _truth_track_error(comp, sitl) < 0.10


@pytest.mark.slow
@pytest.mark.parametrize("source, rates", [("local", {}), ("mocap", {"ATT_POS_MOCAP": 100.0})])
def test_other_pose_sources(source, rates):
    comp, sitl, _, _ = lockstep_flight(
        fly={"pose_source": source}, sitl={"rates": rates, "record": True}
    )
    s = comp.summary()
    assert s["state"] == "done" and s["pose_accepted"] > 500
    assert _truth_track_error(comp, sitl) < 0.10


def test_mode_not_confirmed_aborts_within_one_second():
    comp, sitl, ls, _ = lockstep_flight(run=False)
    sitl._request_mode = lambda *a, **k: M.MAV_RESULT_DENIED
    ls.run(30.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "aborted" and "not confirmed" in s["exit_reason"]
    assert s["mode_requests"] == 1 and not sitl.armed


def test_no_heartbeat_times_out():
    clock = mio.ManualClock(5.0)
    _, link = mio.memory_link_pair((1, 1), (1, 191), clock=clock)
    comp = fc.Companion(
        fc.FlyConfig(
            controller="pid", backend="python", log_path=None, quiet=True, heartbeat_timeout_s=1.0
        ),
        link=link,
        clock=clock,
    )
    for _ in range(600):
        clock.advance(0.002)
        comp.cycle()
    assert comp.state == fc.ABORTED and "HEARTBEAT" in comp.exit_reason


@pytest.mark.slow
def test_pilot_takes_over_and_the_companion_never_asks_again():
    comp, sitl, ls, _ = lockstep_flight(run=False, fly={"override_wait_s": 2.0})
    ls.run(60.0, until=lambda: comp.mission is not None and comp.mission.index == 2)
    ls.run(1.0)
    gcs = mio.packer(255, 190)
    cmd = M.MAVLink_command_long_message(
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, mio.PX4_MAIN_POSCTL, 0, 0, 0, 0, 0
    )
    sitl.links[0].transport.inject(mio.frame(gcs, cmd))
    ls.run(1.1, until=lambda: comp.state == fc.OVERRIDE)  # seen in the next HEARTBEAT
    assert comp.state == fc.OVERRIDE
    n_sp = sitl.sp_count
    ls.run(3.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    assert sitl.sp_count == n_sp  # not a single setpoint after the take-over
    assert comp.mode_requests == 1
    assert _modes(sitl) == ["OFFBOARD", "POSCTL"]
    assert sitl.armed and not sitl.landed  # the autopilot holds it
    assert comp.state == fc.DONE


def test_geofence_refuses_a_flight_that_leaves_it():
    comp, sitl, _, _ = lockstep_flight(fly={"fence": (0.0, 2.0, -0.5, 0.5, -1.0, 3.0)}, seconds=20)
    assert comp.state == fc.ABORTED and "geofence" in comp.exit_reason
    assert not _events(sitl, "armed")


# --------------------------------------------------------------------------------------
# fallback ladder, watchdog
# --------------------------------------------------------------------------------------


class _Failing:
    """Wraps a controller; fails (status 3, or NaN output) in a window of mission time."""

    def __init__(self, inner, comp, t0, t1, mode="status"):
        self.inner, self.comp, self.t0, self.t1, self.mode = inner, comp, t0, t1, mode
        self.name, self.n_stages, self.window_step = inner.name, inner.n_stages, inner.window_step

    def reset(self):
        self.inner.reset()

    @property
    def freeze_integral(self):
        return getattr(self.inner, "freeze_integral", False)

    @freeze_integral.setter
    def freeze_integral(self, v):
        self.inner.freeze_integral = v

    def step(self, t, x, w):
        from se23gen.controllers.base import Status, StepInfo

        u, info = self.inner.step(t, x, w)
        if self.comp.t_mission0 is None:
            return u, info
        tm = self.comp.clock.now() - self.comp.t_mission0
        if self.t0 <= tm < self.t1:
            if self.mode == "nan":
                return np.full(4, np.nan), info
            return u, StepInfo(Status.SOLVER_FAILED, info.solve_time_s, 0)
        return u, info


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["status", "nan"])
def test_fallback_ladder_shifted_then_level_hover_then_recovers(mode):
    comp, sitl, ls, _ = lockstep_flight(run=False, sitl={"record": True})
    comp.ctrl = _Failing(comp.ctrl, comp, 4.0, 4.5, mode)
    ls.run(120.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "done"
    assert s["ladder_entries"] == {"shifted-previous": 1, "level-hover": 1, "land": 0}
    assert s["failsafe_events"] == 2
    assert np.all(
        np.isfinite(
            comp.log[: comp.n_log, fc.LOG_COLUMNS.index("thrust_norm")][
                comp.log[: comp.n_log, 2] == fc.FLYING
            ]
        )
    )


@pytest.mark.slow
def test_fallback_ladder_lands_when_the_controller_keeps_failing():
    comp, sitl, ls, _ = lockstep_flight(run=False)
    comp.ctrl = _Failing(comp.ctrl, comp, 4.0, 1e9)
    ls.run(120.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["ladder_entries"]["land"] == 1
    assert "AUTO.LAND" in _modes(sitl) and sitl.landed and not sitl.armed


def _stall_once(fn, comp, at, stall, cpu_clock, cpu):
    """``fn`` that, the first time it runs ``at`` s into the mission or later, takes
    ``stall`` s of (lockstep) clock time, ``cpu`` s of it charged as CPU time."""
    done = []

    def wrapped(*a, **k):
        out = fn(*a, **k)
        if not done and comp.t_mission0 is not None and comp.clock.now() - comp.t_mission0 >= at:
            done.append(1)
            comp.clock.advance(stall)
            cpu_clock[0] += cpu
        return out

    return wrapped


@pytest.mark.parametrize(
    "where, stall, cpu, deadlines, solves",
    [
        ("receive", 1.6, 1.3, 1, 0),
        ("receive", 0.8, 0.7, 0, 0),
        ("solve", 1.2, 1.2, 1, 1),
        ("solve", 0.6, 0.6, 0, 0),
    ],
    ids=["stall-outside-solve", "late-but-in-time", "slow-solve", "solve-in-time"],
)
@pytest.mark.slow
def test_missed_deadlines_and_missed_solves_are_counted_apart(where, stall, cpu, deadlines, solves):
    comp, sitl, ls, _ = lockstep_flight(run=False)
    cpu_clock = [0.0]
    comp._cpu_now = lambda: cpu_clock[0]  # the thread's CPU clock, injected
    T = comp.period
    if where == "receive":
        comp._receive = _stall_once(comp._receive, comp, 4.0, stall * T, cpu_clock, cpu * T)
    else:
        comp.ctrl.step = _stall_once(comp.ctrl.step, comp, 4.0, stall * T, cpu_clock, cpu * T)
    ls.run(120.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "done"
    assert (s["missed_deadlines"], s["missed_solves"]) == (deadlines, solves)
    assert s["compute_max_ms"] == pytest.approx(stall * T * 1e3, rel=1e-6)
    assert s["compute_cpu_max_ms"] == pytest.approx(cpu * T * 1e3, rel=1e-9)
    col = comp.log[: comp.n_log, fc.LOG_COLUMNS.index("compute_cpu_us")]
    assert np.nanmax(col) == pytest.approx(cpu * T * 1e6, rel=1e-9)
    assert s["solve_us_max"] == pytest.approx(stall * T * 1e6 if where == "solve" else 0.0)


@pytest.mark.parametrize(
    "cpu, ladder, stalled",
    [(0.9, 1, 0), (0.1, 0, 1)],
    ids=["slow-step-overruns", "stalled-step-is-no-overrun"],
)
@pytest.mark.slow
def test_an_overrun_needs_the_step_to_use_the_time_not_only_to_wait(cpu, ladder, stalled):
    """A step past overrun_frac of the period climbs the ladder only if its thread's CPU
    clock says it computed that long; a step the machine stalled is counted apart."""
    comp, sitl, ls, _ = lockstep_flight(run=False, fly={"overrun_check": True})
    cpu_clock = [0.0]
    comp._cpu_now = lambda: cpu_clock[0]  # the thread's CPU clock, injected
    T = comp.period
    assert comp.cfg.overrun_frac < 0.9  # the stall below is past the budget on the wall clock
    comp.ctrl.step = _stall_once(comp.ctrl.step, comp, 4.0, 0.9 * T, cpu_clock, cpu * T)
    ls.run(120.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "done"
    assert s["ladder_entries"]["shifted-previous"] == ladder
    assert s["failsafe_events"] == ladder
    assert s["stalled_solves"] == stalled
    assert s["solve_us_max"] == pytest.approx(0.9 * T * 1e6)


@pytest.mark.parametrize("per_reading_ms, refused", [(1.5, True), (0.0, False)])
def test_the_preflight_step_timing_runs_on_the_companions_timer(per_reading_ms, refused):
    """The pre-flight check (a step's p90 past half the period refuses the flight) times
    the controller on the companion's compute timer: injected here, 1.5 ms a reading
    refuses the flight naming the p90; in lockstep the manual clock's timer does not
    move, so a loaded machine cannot make a lockstep flight fail it."""
    comp, sitl, ls, _ = lockstep_flight(run=False, fly={"overrun_check": True})
    t = [0.0]

    def fake_perf():
        t[0] += per_reading_ms * 1e-3
        return t[0]

    comp._perf = fake_perf
    ls.run(8.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED) or comp.mission is not None)
    if refused:
        assert comp.state == fc.ABORTED and "per step (p90)" in comp.exit_reason
    else:
        assert comp.mission is not None and comp.state != fc.ABORTED


def test_spin_mode_busy_waits_and_stays_out_of_sched_fifo(monkeypatch):
    import subprocess
    import sys
    import time

    comp = fc.Companion(
        fc.FlyConfig(spin=True, connect="udpin:127.0.0.1:0", backend="python", log_path=None)
    )
    try:
        assert comp.clock.spin_s == math.inf
        monkeypatch.setattr(time, "sleep", lambda s: pytest.fail("slept in --spin mode"))
        yields = []
        # the spin hands over the GIL with yield_cpu, in the module MonotonicClock lives in
        clock_module = sys.modules[mio.MonotonicClock.__module__]
        monkeypatch.setattr(clock_module, "yield_cpu", lambda: yields.append(1))
        t = [1000.0]  # an injected clock: 0.1 ms per reading, so the count is exact

        def fake_monotonic():
            t[0] += 1e-4
            return t[0]

        monkeypatch.setattr(time, "monotonic", fake_monotonic)
        comp.clock.sleep_until(1000.003)
        assert t[0] >= 1000.003 and len(yields) >= 25  # spun, yielding, to the deadline
    finally:
        monkeypatch.undo()  # subprocess.run below waits with time.sleep
        comp.link.close()
    # (in a child process: the priority it asks for must not change the test run's own)
    code = (
        "from firmware_bridge.safety import realtime_priority;"
        "print(realtime_priority(fifo=False, lock_memory=False))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "SCHED_FIFO" not in out.stdout and out.stdout.strip()


def _heartbeat_frame():
    return mio.frame(mio.packer(1, 1), mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))


@pytest.mark.parametrize("spin", [False, True])
def test_the_wait_for_a_deadline_decodes_what_arrives_so_the_cycle_does_not(spin, monkeypatch):
    """Companion.wait_receiving on a real UDP link and an injected clock (0.1 ms a
    reading): a HEARTBEAT that arrives before the deadline is decoded while waiting
    (blocking on the socket, then polling in the spin window; --spin: polling only),
    so the cycle's own receive finds nothing, and its log row still counts it."""
    import socket

    comp = fc.Companion(
        fc.FlyConfig(spin=spin, connect="udpin:127.0.0.1:0", backend="python", log_path=None,
                     quiet=True, realtime=False)
    )  # fmt: skip
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        t = [1000.0]

        def fake_now():
            t[0] += 1e-4
            return t[0]

        monkeypatch.setattr(comp.clock, "now", fake_now)
        tx.sendto(_heartbeat_frame(), comp.link.transport.sock.getsockname())
        deadline = t[0] + 0.002
        comp.wait_receiving(deadline)
        assert t[0] >= deadline - fc.RX_LAST_S
        assert comp._rx_ahead == 1  # decoded while waiting
        comp.cycle()
        assert comp._rx_count == 1 and comp._rx_ahead == 0
        rec = comp.recorder
        assert rec.log[rec.n_log - 1, fc.LOG_COLUMNS.index("rx_messages")] == 1
    finally:
        tx.close()
        comp.link.close()


def test_on_a_manual_clock_the_wait_only_sleeps_and_the_cycle_receives():
    clock = mio.ManualClock(5.0)
    _, link = mio.memory_link_pair((1, 1), (1, 191), clock=clock)
    comp = fc.Companion(
        fc.FlyConfig(controller="pid", backend="python", log_path=None, quiet=True),
        link=link,
        clock=clock,
    )
    link.transport.inject(_heartbeat_frame())
    comp.wait_receiving(5.002)
    assert clock.now() == 5.002 and comp._rx_ahead == 0
    comp.cycle()
    assert comp._rx_count == 1


@pytest.mark.slow
def test_watchdog_stops_the_stream_of_a_stalled_loop():
    comp, sitl, ls, _ = lockstep_flight(run=False)
    ls.run(60.0, until=lambda: comp.mission is not None and comp.mission.index == 1)
    # the loop stalls for 0.5 s while the vehicle keeps running
    dt = sitl.dt
    for k in range(250):
        comp.clock.advance(dt)
        sitl.step()
        if k == 0:
            n_sp = sitl.sp_count  # the last setpoint sent before the stall has arrived
    ls.due = [comp.clock.now() + dt, comp.clock.now()]  # [vehicle, companion]
    ls.run(2.0)
    assert comp.state == fc.STOPPED and "watchdog" in comp.exit_reason
    assert comp.link.sends_blocked
    assert sitl.sp_count == n_sp  # nothing after the stall, stale or not
    assert _events(sitl, "offboard_loss_failsafe")  # the autopilot's failsafe took over


def _freeze_companion(comp, sitl, ls, seconds):
    """The companion process (loop and watcher) stopped for ``seconds`` while the
    vehicle -- separate hardware -- flies on; then both resume, the watcher first."""
    dt = sitl.dt
    for _ in range(round(seconds / dt)):
        comp.clock.advance(dt)
        sitl.step()
    now = comp.clock.now()
    ls.due = [now + dt, now, now]  # [vehicle, companion, watcher]; ties: given order
    ls.actors[1], ls.actors[2] = ls.actors[2], ls.actors[1]  # the watcher wakes first
    ls.due[1], ls.due[2] = ls.due[2], ls.due[1]


@pytest.mark.slow
def test_watchdog_stops_the_stream_of_a_loop_that_hangs_while_the_watcher_runs():
    comp, sitl, ls, _ = lockstep_flight(run=False, extra_actors=[WatcherActor])
    ls.run(60.0, until=lambda: comp.mission is not None and comp.mission.index == 1)
    watcher = ls.actors[2]
    dt = sitl.dt
    for k in range(250):  # the loop hangs 0.5 s; the vehicle and the watcher run
        comp.clock.advance(dt)
        sitl.step()
        if k % 25 == 24:
            watcher.tick()
        if k == 0:
            n_sp = sitl.sp_count
    assert comp.link.sends_blocked  # the watcher tripped during the hang
    now = comp.clock.now()
    ls.due = [now + dt, now, now + watcher.period]
    ls.run(2.0)
    assert comp.state == fc.STOPPED and "watchdog: loop hung" in comp.exit_reason
    assert sitl.sp_count == n_sp and comp.watchdog.stalls == 0


@pytest.mark.slow
def test_a_frozen_companion_is_counted_and_the_flight_goes_on():
    comp, sitl, ls, _ = lockstep_flight(run=False, extra_actors=[WatcherActor])
    ls.run(60.0, until=lambda: comp.mission is not None and comp.mission.index == 2)
    _freeze_companion(comp, sitl, ls, 0.5)  # under COM_OF_LOSS_T = 1 s
    ls.run(60.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "done" and s["exit_reason"] == "flight complete"
    assert s["stalls"] == 1 and s["stall_max_ms"] == pytest.approx(500, abs=5)
    assert not _events(sitl, "offboard_loss_failsafe")
    assert not comp.link.sends_blocked


@pytest.mark.slow
def test_a_companion_frozen_past_the_loss_timeout_leaves_the_vehicle_to_the_autopilot():
    comp, sitl, ls, _ = lockstep_flight(run=False, extra_actors=[WatcherActor])
    ls.run(60.0, until=lambda: comp.mission is not None and comp.mission.index == 2)
    _freeze_companion(comp, sitl, ls, 1.5)
    n_sp = sitl.sp_count
    ls.run(3.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    assert len(_events(sitl, "offboard_loss_failsafe")) == 1  # the autopilot took over
    # the companion stopped commanding and waits for the pilot / autopilot to land
    assert comp.state == fc.OVERRIDE and comp.watchdog.stalls == 1
    assert _modes(sitl)[-1] == "POSCTL" and sitl.armed  # holding, not fought over
    # the resumed loop stopped at the first HEARTBEAT that showed the mode (1 Hz)
    assert sitl.sp_count - n_sp <= 1.0 / comp.period + 2
    assert comp.mode_requests == 1


@pytest.mark.slow
def test_a_machine_stall_while_waiting_for_the_pose_is_not_a_lost_pose():
    """Everything stops for 8 s as the companion starts waiting for the pose (a
    stall of the whole VM); the companion resumes first.  Against the clock the
    5 s pose timeout has passed; against the time the loop ran it has not."""
    comp, sitl, ls, _ = lockstep_flight(run=False)
    ls.run(60.0, until=lambda: comp.state == fc.WAIT_POSE)
    comp.clock.advance(8.0)
    now = comp.clock.now()
    ls.due = [now + 0.03, now]  # [vehicle, companion]: the pose comes 30 ms later
    ls.run(60.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "done", s["exit_reason"]
    assert s["live_excluded_ms"] == pytest.approx(8000, abs=30)


@pytest.mark.slow
def test_a_vehicle_whose_clock_stalled_still_gives_a_fresh_pose():
    """The vehicle process (its simulated clock with it) stops for 3 s after
    its first two pose samples and resumes where it stopped; the companion ran all
    along.  Its samples are dated by their own recent latency, so they are fresh
    again at once, and the flight goes on."""
    comp, sitl, ls, _ = lockstep_flight(run=False)
    ls.run(60.0, until=lambda: comp.state == fc.WAIT_POSE and comp.validator.accepted >= 2)
    for _ in range(1500):  # 3 s of companion cycles, no vehicle step
        comp.clock.advance(comp.period)
        comp.cycle()
    now = comp.clock.now()
    ls.due = [now, now + comp.period]
    ls.run(60.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["state"] == "done", s["exit_reason"]


def test_a_pose_that_never_comes_still_aborts_after_the_timeout():
    comp, sitl, ls, _ = lockstep_flight(run=False, sitl={"rates": {"ODOMETRY": 0.0}})
    ls.run(60.0, until=lambda: comp.state == fc.WAIT_POSE)
    t0 = comp.clock.now()
    ls.run(60.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    assert comp.state == fc.ABORTED and "no valid pose within 5 s" in comp.exit_reason
    assert comp.clock.now() - t0 == pytest.approx(5.0, abs=0.01)
    assert not sitl.armed


# --------------------------------------------------------------------------------------
# signing end to end
# --------------------------------------------------------------------------------------

KEY = hashlib.sha256(b"flight key").digest()
EVIL = hashlib.sha256(b"not the key").digest()


@pytest.mark.slow
@pytest.mark.parametrize("attacker_key", [None, EVIL], ids=["unsigned", "wrong-key"])
def test_signed_flight_rejects_every_injected_class(attacker_key):
    faults = [
        PoseFault("nan", 3.5, 3.7),
        PoseFault("jump", 4.0, 4.2, 1.0),
        PoseFault("quat", 4.5, 4.7, 1.1),
        PoseFault("garbage", 5.0, 5.2),
    ]

    def intruder(comp, sitl, clock):  # the autopilot's ids and address, without the key
        return SecondSender(comp.link.transport, clock, ids=(1, 1), addr=("a", 0), key=attacker_key)

    comp, sitl, ls, tap = lockstep_flight(
        faults=faults,
        signing_key=KEY,
        attacker_key=attacker_key,
        extra_actors=[intruder],
        sitl={"record": True},
    )
    s = comp.summary()
    link = s["link"]
    rejected = link["rejected_unsigned"] + link["rejected_bad_signature"]
    assert rejected >= sum(v for k, v in tap.counts.items() if k != "garbage")
    assert s["state"] == "done" and s["failsafe_events"] == 0
    assert s["pose_rejected"] == {}  # nothing forged ever reached the validator
    assert _truth_track_error(comp, sitl) < 0.10


@pytest.mark.slow
def test_signed_flight_rejects_replays_and_survives_forged_future_timestamps():
    box = {}

    class Attacker:
        period = 0.01

        def __init__(self, comp, sitl, clock):
            self.comp, self.tap, self.n = comp, box["tap"], 0

        def tick(self):
            if self.comp.t_mission0 is None or not self.tap.captured:
                return
            tr = self.comp.link.transport
            old = self.tap.captured[max(0, len(self.tap.captured) - 50)]
            tr.inject(old, ("a", 0))  # a replay of a genuine frame
            future = mio.signing_timestamp_now() * 2
            tr.inject(corrupt_timestamp(self.tap.captured[-1], future), ("a", 0))
            self.n += 1

    comp, sitl, ls, tap = lockstep_flight(signing_key=KEY, run=False, sitl={"record": True})
    box["tap"] = tap
    ls.actors.append(Attacker(comp, sitl, comp.clock))
    ls.due.append(comp.clock.now())
    ls.run(120.0, until=lambda: comp.state in (fc.DONE, fc.ABORTED))
    s = comp.summary()
    assert s["link"]["rejected_replay"] > 100
    assert s["link"]["rejected_bad_signature"] > 100
    assert s["state"] == "done" and s["failsafe_events"] == 0  # never locked out
    assert _truth_track_error(comp, sitl) < 0.10
