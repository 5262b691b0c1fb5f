"""firmware_bridge.loaded_flight: the loop-under-load table (rows from flight
summaries, the options' ranges); the flights themselves are a benchmark, not a test."""

from __future__ import annotations

import pytest

from firmware_bridge import loaded_flight as lf


def _summary(**kw):
    s = dict(cycles=30000, rate_hz=500.0, missed_deadlines=30, interval_p99_ms=2.5,
             solve_us_p50=40.0, missed_solves=1, stalled_solves=2, failsafe_events=0)  # fmt: skip
    s.update(kw)
    return s


def test_a_row_states_shares_periods_and_the_ratio_to_the_quiet_step():
    row = lf.table_row("2 busy at nice 0", _summary(), quiet_step_us=20.0)
    assert row == [
        "2 busy at nice 0", "30000", "30 (0.10 %)", "2.50 ms (1.25 T)", "40 us", "2.00x",
        "1", "2", "0",
    ]  # fmt: skip
    assert lf.table_row("quiet", _summary())[5] == "-"
    text = lf.format_table([row])
    assert text.splitlines()[0].split() == [
        "load", "cycles", "missed", "deadlines", "p99", "interval", "C", "step", "p50",
        "/", "quiet", "missed", "solves", "stalled", "solves", "failsafe", "events",
    ]  # fmt: skip
    assert "0.10 %" in text.splitlines()[2]
    # a failsafe says which kind it was
    kinds = {"stale-pose": 1, "shifted-previous": 2}
    assert lf.table_row("x", _summary(failsafe_events=3, failsafe_kinds=kinds))[8] == (
        "3 (shifted-previous x2, stale-pose)"
    )


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--busy", "-1"], "--busy"),
        (["--nice", "20"], "--nice"),
        (["--duration", "0"], "--duration"),
        (["--kind", "gpu"], "--kind"),
        (["--controller", "mpcc"], "--controller"),
        (["--scenario", "windy"], "--scenario"),
    ],
)
def test_options_out_of_range_name_the_field(argv, field, capsys):
    with pytest.raises(SystemExit) as exc:
        lf._args(argv)
    assert exc.value.code == 2
    assert field in capsys.readouterr().err


def test_fly_options_pass_through_after_the_separator():
    a = lf._args(["--busy", "0", "--", "--spin", "--rate", "250"])
    assert a.fly_args == ["--spin", "--rate", "250"]


def test_each_kind_of_load_is_a_program_that_runs_until_killed():
    import subprocess
    import sys
    import time

    assert set(lf.BUSY_CODE) == {"cpu", "io"}
    for kind, code in lf.BUSY_CODE.items():
        p = subprocess.Popen([sys.executable, "-c", code])
        try:
            time.sleep(0.5)
            assert p.poll() is None, kind  # still running: no exception, no exit
        finally:
            p.kill()
            p.wait()
