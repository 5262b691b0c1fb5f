"""``firmware_bridge/safety.py`` on its own: validation, staleness, ladder, limits, fence,
watchdog and the live clock, each on numbers handed in or on a manual clock.

The watchdog and :class:`~firmware_bridge.safety.LiveClock` tests are the
proof that a stalled machine is told from a hung loop or a failed link
without any wall-clock luck: every time is injected.  The companion-level
consequences (a flight survives a stall, a hung loop still stops the stream)
are in ``test_bridge_companion.py``.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from firmware_bridge import mavlink_io as mio
from firmware_bridge import safety as sf


class _Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _sample(t, p=(0.0, 0.0, 1.0), v=(0.0, 0.0, 0.0), R=None, q_norm=1.0, source=(1, 1)):
    return sf.PoseSample(
        t_rx=t,
        t_src=t,
        p=np.asarray(p, float),
        R=np.eye(3) if R is None else np.asarray(R, float),
        q_norm=q_norm,
        v=np.asarray(v, float),
        source=source,
    )


# --------------------------------------------------------------------------------------
# staleness, pose validation, ladder, limiter, fence, parameters
# --------------------------------------------------------------------------------------


def test_staleness_levels():
    T = 0.01
    assert sf.staleness_level(0.02, T) == sf.FRESH
    assert sf.staleness_level(0.031, T) == sf.DEGRADED
    assert sf.staleness_level(0.51, T) == sf.HOVER
    assert sf.staleness_level(2.01, T) == sf.LAND
    assert sf.staleness_level(math.nan, T) == sf.LAND
    assert sf.staleness_level(math.inf, T) == sf.LAND


def test_pose_validator_rejects_each_class_and_counts_it():
    val = sf.PoseValidator(source=(1, 1))
    assert val.check(_sample(1.00)) == (True, "ok")
    cases = [
        (_sample(1.01, source=(2, 1)), "foreign_source"),
        (_sample(1.02, p=(math.nan, 0, 1)), "non_finite"),
        (_sample(1.03, q_norm=1.01), "quat_not_unit"),
        (_sample(1.04, p=(0, 0, 101.0)), "out_of_range"),
        (_sample(1.05, v=(21.0, 0, 0)), "out_of_range"),
        (_sample(0.99, p=(0, 0, 1.001)), "out_of_order"),
        (_sample(1.06), "stuck"),  # the same pose again, later
    ]
    for s, reason in cases:
        assert val.check(s) == (False, reason), reason
    assert val.accepted == 1
    assert val.rejected == {
        "foreign_source": 1,
        "non_finite": 1,
        "quat_not_unit": 1,
        "out_of_range": 2,
        "out_of_order": 1,
        "stuck": 1,
    }
    # a jump against the prediction, then a consistent sample
    pred = (np.array([0.0, 0.0, 1.0]), np.zeros(3), np.eye(3), 1.07)
    assert val.check(_sample(1.07, p=(0.5, 0, 1)), pred) == (False, "position_jump")
    assert val.check(_sample(1.07, p=(0.01, 0, 1)), pred) == (True, "ok")
    th = math.radians(40)
    Rz = [[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]]
    pred = (np.array([0.01, 0.0, 1.0]), np.zeros(3), np.eye(3), 1.08)
    assert val.check(_sample(1.08, p=(0.02, 0, 1), R=Rz), pred) == (False, "attitude_jump")


def test_fallback_ladder_climbs_on_time_and_one_good_cycle_returns():
    lad = sf.FallbackLadder(shift_s=0.02, hover_s=1.0)
    assert lad.update(True, 0.0) == (sf.RUNG_NONE, False)
    assert lad.update(False, 0.0, "status") == (sf.RUNG_SHIFTED, True)
    assert lad.update(False, 0.01, "status") == (sf.RUNG_SHIFTED, False)
    assert lad.update(False, 0.03, "nan") == (sf.RUNG_HOVER, True)
    assert lad.update(True, 0.04) == (sf.RUNG_NONE, False)  # recovered
    assert lad.update(False, 0.05) == (sf.RUNG_SHIFTED, True)  # the clock restarts
    assert lad.update(False, 1.2) == (sf.RUNG_LAND, True)
    assert lad.update(True, 1.3) == (sf.RUNG_LAND, False)  # land is latched
    assert lad.entries == {sf.RUNG_SHIFTED: 2, sf.RUNG_HOVER: 1, sf.RUNG_LAND: 1}
    assert lad.reasons == {"status": 2, "nan": 1}


def test_limits_keep_every_setpoint_finite_and_bounded():
    from se23gen.sim.scenarios import realistic

    p = realistic().controller_params
    lim = sf.SetpointLimiter(p, tilt_max_deg=35.0)
    rng = np.random.default_rng(3)
    for _ in range(2000):
        q = rng.standard_normal(4)
        R = mio.rot_from_quat(q / np.linalg.norm(q))
        u = rng.standard_normal(4) * rng.choice([1.0, 100.0, 1e9])
        if rng.random() < 0.1:
            u[rng.integers(4)] = rng.choice([np.nan, np.inf, -np.inf])
        out = lim.limit(u, R)
        assert np.all(np.isfinite(out))
        assert p.thrust_min <= out[0] <= p.thrust_max
        assert np.all(np.abs(out[1:]) <= np.asarray(p.rate_max) + 1e-12)
    # beyond the tilt limit a tilt-increasing command becomes a levelling one
    tilt = math.radians(40)
    R = np.array(
        [[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]]
    )
    out = lim.limit(np.array([10.0, 1.0, 0.0, 0.0]), R)  # rolling further
    assert out[1] < 0
    assert lim.level(np.full((3, 3), np.nan))[0] == pytest.approx(p.mass * p.g)


def test_geofence_contains_clamps_and_wraps_a_path():
    fence = sf.Geofence.around([[0, 0, 1], [2, 1, 1]], margin_xy=1.0, margin_up=1.0, floor=-0.5)
    np.testing.assert_allclose(fence.lo, [-1, -1, -0.5])
    np.testing.assert_allclose(fence.hi, [3, 2, 2])
    assert fence.contains([0, 0, 0]) and not fence.contains([3.1, 0, 1])
    assert fence.contains([3.1, 0, 1], margin=0.2)
    np.testing.assert_allclose(fence.clamp([5, -5, 1], inset=0.1), [2.9, -0.9, 1])


@pytest.mark.parametrize(
    "autopilot, params, words",
    [
        ("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0, "MPC_THR_HOVER": 0.5}, []),
        ("px4", {"COM_OF_LOSS_T": 10.0, "COM_OBL_RC_ACT": 0, "MPC_THR_HOVER": 0.5}, ["(0, 3]"]),
        ("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 6, "MPC_THR_HOVER": 0.5}, ["terminate"]),
        ("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0}, ["MPC_THR_HOVER: not read"]),
        ("ardupilot", {"GUID_TIMEOUT": 1.0, "GUID_OPTIONS": 8, "MOT_THST_HOVER": 0.4}, []),
        ("ardupilot", {"GUID_TIMEOUT": 1.0, "GUID_OPTIONS": 0, "MOT_THST_HOVER": 0.4}, ["bit 3"]),
        (
            "ardupilot",
            {"GUID_TIMEOUT": math.nan, "GUID_OPTIONS": 8, "MOT_THST_HOVER": 0.4},
            ["not read"],
        ),
        ("other", {}, ["unknown"]),
    ],
)
def test_autopilot_parameter_check(autopilot, params, words):
    problems = sf.check_autopilot_params(autopilot, params, 3.0)
    if not words:
        assert problems == []
    for w in words:
        assert any(w in p for p in problems), problems


def test_failsafe_counter_counts_kinds():
    c = sf.FailsafeCounter()
    c.add("geofence", 1.0, p=[0, 0, 0])
    c.add("geofence", 2.0)
    c.add("pose_stale_hover", 3.0)
    assert c.count == 3 and c.kinds == {"geofence": 2, "pose_stale_hover": 1}
    assert c.log[0] == {"kind": "geofence", "t": 1.0, "p": [0, 0, 0]}


def test_machine_steal_reads_proc_stat():
    a = sf.machine_steal_s()
    if not sys.platform.startswith("linux"):
        assert math.isnan(a)
        return
    assert math.isfinite(a) and a >= 0.0
    assert sf.machine_steal_s() >= a  # a counter: never goes back


# --------------------------------------------------------------------------------------
# the watchdog: a hung loop trips, a stalled machine is counted (manual clock)
# --------------------------------------------------------------------------------------


def _watchdog(steal=None, timeout=0.2):
    clk = _Clock()
    trips, stalls = [], []
    wd = sf.Watchdog(timeout, trips.append, clock=clk, steal=steal, on_stall=stalls.append)
    wd.start(thread=False)  # the test is the watcher thread: wd.watch() on schedule
    wd.arm()
    return clk, wd, trips, stalls


def _watch_for(clk, wd, seconds, step=0.05):
    for _ in range(round(seconds / step)):
        clk.t += step
        wd.watch()


def test_watchdog_trips_when_the_loop_hangs_while_the_watcher_runs():
    clk, wd, trips, stalls = _watchdog()
    _watch_for(clk, wd, 0.15)
    assert not trips
    _watch_for(clk, wd, 0.10)  # 0.25 s of watched time without a kick
    assert len(trips) == 1 and trips[0] == pytest.approx(0.25)
    assert wd.check() and stalls == []


@pytest.mark.parametrize("first", ["loop", "watcher"])
def test_a_stall_of_the_whole_process_is_counted_not_tripped(first):
    """Loop and watcher stopped together for 1 s (every clock shows the gap)."""
    clk, wd, trips, stalls = _watchdog()
    _watch_for(clk, wd, 0.1)
    wd.kick()
    clk.t += 1.0  # nobody ran
    if first == "watcher":
        assert not wd.watch()
    assert not wd.check()  # the loop's own check at the start of its cycle
    wd.kick()
    assert not trips and stalls == [pytest.approx(1.0)]
    assert wd.stalls == 1 and wd.stall_max_s == pytest.approx(1.0)
    # the loop runs on: normal kicks, the watcher on schedule, nothing more
    for _ in range(20):
        clk.t += 0.05
        wd.watch()
        wd.kick()
    assert not trips and wd.stalls == 1


def test_a_hang_after_a_stall_still_trips():
    clk, wd, trips, _ = _watchdog()
    _watch_for(clk, wd, 0.1)
    wd.kick()
    clk.t += 1.0  # machine stall: not watched
    wd.watch()
    _watch_for(clk, wd, 0.15)
    assert not trips
    _watch_for(clk, wd, 0.1)  # the loop never came back: 0.25 s watched
    assert len(trips) == 1 and trips[0] == pytest.approx(0.25)


def test_steal_that_explains_a_gap_excuses_it_and_no_steal_does_not():
    steal = [5.0]
    clk, wd, trips, stalls = _watchdog(steal=lambda: steal[0])
    _watch_for(clk, wd, 0.1)
    wd.kick()
    clk.t += 0.05
    wd.watch()  # the watcher samples the steal after the kick
    for _ in range(8):  # 0.4 s more, on schedule; 0.35 s of it taken by the hypervisor
        clk.t += 0.05
        steal[0] += 0.04375
        wd.watch()
    assert not trips
    wd.kick()
    assert wd.stalls == 1 and stalls[0] == pytest.approx(0.45)
    # the same gap with no steal is a hang
    clk2, wd2, trips2, _ = _watchdog(steal=lambda: 5.0)
    _watch_for(clk2, wd2, 0.1)
    wd2.kick()
    _watch_for(clk2, wd2, 0.45)
    assert len(trips2) == 1


def test_without_a_watcher_every_gap_is_watched():
    """No thread (the lockstep harness): the loop's own check trips, as before."""
    clk = _Clock()
    trips = []
    wd = sf.Watchdog(0.2, trips.append, clock=clk)
    wd.arm()
    clk.t += 0.3
    assert wd.check() and trips == [pytest.approx(0.3)]


def test_watchdog_thread_trips_on_a_real_hang():
    """The real thread and clock: a loop that never kicks trips it (bounded wait).

    Only that it trips, within 2 s, is asserted: a stall of the machine can
    delay the trip (it is not watched time) but not prevent it.
    """
    import time

    tripped = []
    wd = sf.Watchdog(0.05, lambda gap: tripped.append(gap))
    wd.arm()
    wd.start()

    def a_loop_that_hangs_here():
        t0 = time.monotonic()
        while not tripped and time.monotonic() - t0 < 2.0:
            time.sleep(0.005)

    a_loop_that_hangs_here()
    wd.stop()
    assert tripped and tripped[0] > 0.05
    assert "a_loop_that_hangs_here" in wd.trip_where  # where the loop was, for the log


# --------------------------------------------------------------------------------------
# the live clock of the peer-wait timeouts
# --------------------------------------------------------------------------------------


def test_live_clock_counts_running_time_and_not_a_stall():
    live = sf.LiveClock(cap_s=0.02)
    t = 0.0
    live.advance(t)
    for _ in range(500):  # 1 s of 2 ms cycles
        t += 0.002
        live.advance(t)
    assert live.t == pytest.approx(1.0) and live.excluded_s == pytest.approx(0.0, abs=1e-12)
    t += 3.8  # the machine stopped
    live.advance(t)
    assert live.t == pytest.approx(1.02) and live.excluded_s == pytest.approx(3.78)


def test_live_clock_takes_off_steal_the_capped_gaps_did_not_explain():
    steal = [10.0]
    live = sf.LiveClock(cap_s=0.02, steal=lambda: steal[0], steal_every_s=0.25)
    t = 0.0
    live.advance(t)
    for _ in range(125):  # 0.25 s of cycles, while the peer's vCPU lost 0.1 s
        t += 0.002
        steal[0] += 0.1 / 125
        live.advance(t)
    assert live.t == pytest.approx(0.15) and live.excluded_s == pytest.approx(0.1)
    # steal already excluded by the cap is not taken twice
    steal[0] += 1.0
    t += 1.0
    live.advance(t)
    for _ in range(125):
        t += 0.002
        live.advance(t)
    # the 1 s gap was all steal: none of it counts, the 0.25 s after it does
    assert live.t == pytest.approx(0.15 + 0.25, abs=0.005)


def test_validity_time_follows_a_sender_clock_that_paused():
    """A simulator that stalled 3 s and resumed its own time where it stopped: its
    samples are fresh (age 0), not 3 s old for good (an all-time fastest-sample
    reference would keep them old, and the pose never counts as fresh again)."""
    val = sf.PoseValidator()
    t_rx, t_src = 50.0, 7.0
    for k in range(100):  # 1 s at 100 Hz, 3 ms +- 1 ms of delivery latency
        s = _sample(t_rx, p=(0.0, 0.0, 1.0 + 1e-3 * k))
        s.t_src = t_src - 0.003 + 0.001 * (k % 3 - 1)
        assert val.check(s)[0]
        t_rx, t_src = t_rx + 0.01, t_src + 0.01
    t_rx += 3.0  # the sender stopped; its clock did not move
    for k in range(3):
        s = _sample(t_rx, p=(0.0, 0.0, 1.2 + 1e-3 * k))
        s.t_src = t_src - 0.003
        assert val.check(s)[0]
        assert t_rx - s.t_valid == pytest.approx(0.0, abs=0.003)
        t_rx, t_src = t_rx + 0.01, t_src + 0.01
    # a transport delay of 0.1 s from here on, for 2 s: dated back by it throughout
    t_rx, t_src = t_rx + 0.1, t_src + 0.1
    for k in range(200):
        s = _sample(t_rx, p=(0.0, 0.0, 1.3 + 1e-3 * k))
        s.t_src = t_src - 0.003 - 0.1
        assert val.check(s)[0] and t_rx - s.t_valid == pytest.approx(0.1, abs=0.003)
        t_rx, t_src = t_rx + 0.01, t_src + 0.01


def test_run_queue_wait_grows_when_the_cpu_is_shared():
    """Pinned to one CPU beside a busy process, this thread waits on the run queue."""
    import os
    import subprocess
    import time

    if not sys.platform.startswith("linux"):
        pytest.skip("schedstat is Linux's")
    wait = sf.RunQueueWait()
    before = wait()
    assert math.isfinite(before) and before >= 0.0
    old = os.sched_getaffinity(0)
    cpu = min(old)
    hog = subprocess.Popen(
        [sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{cpu}}})\nwhile True: pass"]
    )
    try:
        os.sched_setaffinity(0, {cpu})
        time.sleep(0.2)  # the hog is running
        t_cpu = time.thread_time()
        while time.thread_time() - t_cpu < 0.2:  # 0.2 s of our own CPU time, shared
            pass
    finally:
        os.sched_setaffinity(0, old)
        hog.kill()
        hog.wait()
    assert wait() - before > 0.05  # (about 0.2 s: the hog had the CPU half the time)
    wait.close()
    assert math.isnan(wait())
