"""The bridge's commands: ``se23gen fly`` / ``sitl`` / ``plot-log`` and ``python -m firmware_bridge``."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge import companion as fc
from se23gen import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_plot_log_turns_a_flight_log_into_figures(tmp_path):
    from firmware_bridge.harness import lockstep_flight

    comp, _, _, _ = lockstep_flight(fly={"duration": 2.0})
    log = tmp_path / "flight.npz"
    comp.write_log(log)
    data = np.load(log)
    meta = json.loads(str(data["meta"]))
    assert meta["columns"][0] == "t" and data["log"].shape[1] == len(meta["columns"])
    assert meta["summary"]["state"] == "done"
    out = tmp_path / "figs"
    assert cli.main(["plot-log", str(log), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert any(n.startswith("traj3d_") for n in names)
    assert any(n.startswith("xyz_") for n in names)
    assert any(n.startswith("errors_") for n in names)
    assert any(n.startswith("intervals_") for n in names)


@pytest.mark.slow
def test_plot_log_says_where_the_late_cycles_spent_their_time():
    from firmware_bridge.harness import lockstep_flight

    comp, _, _, _ = lockstep_flight(fly={"duration": 1.0})
    log = comp.log[: comp.n_log].copy()
    col = {c: i for i, c in enumerate(fc.LOG_COLUMNS)}
    meta = {"summary": comp.summary(), "streaming_states": sorted(fc.STREAMING)}
    rows = np.where(np.isin(log[:, col["state"]], sorted(fc.STREAMING)))[0]
    base = {"receive_us": 100.0, "control_us": 60.0, "send_us": 20.0, "solve_us": 30.0}
    for c, v in base.items():
        log[rows, col[c]] = v
    log[rows, col["rx_messages"]] = 1
    log[rows, col["compute_us"]] = 180.0
    late = {  # row: (receive, control, solve, send)
        rows[100]: (2500.0, 60.0, 30.0, 20.0),  # a pause while receiving
        rows[200]: (100.0, 2400.0, 2370.0, 20.0),  # inside the controller's step
        rows[300]: (100.0, 2400.0, 30.0, 20.0),  # in the control section, not the step
        rows[400]: (100.0, 60.0, 30.0, 2200.0),  # while sending
    }
    for r, (rx, ctl, sv, tx) in late.items():
        log[r, [col["receive_us"], col["control_us"], col["solve_us"], col["send_us"]]] = (
            rx,
            ctl,
            sv,
            tx,
        )
        log[r, col["compute_us"]] = rx + ctl + tx
    log[rows, col["preemptions"]] = 0
    log[rows, col["page_faults"]] = 0
    log[rows, col["blocked"]] = 0
    log[rows[100], col["preemptions"]] = 1
    log[rows[200], col["blocked"]] = 2
    text = cli._late_cycles(log, col, meta)
    assert f"4 of {rows.size} streaming cycles" in text
    assert "(involuntary context switch): 1; blocked (voluntary" in text
    assert "a blocking call): 1; with a page fault: 0" in text
    assert "receive 100 us, control 60 us, send 20 us, solve 30 us, 1 messages" in text
    assert "the excess fell in: receive 1, control 1, solver 1 (inside" in text
    assert "send 1" in text
    assert cli._late_cycles(log[:, :50], {c: i for c, i in col.items() if i < 50}, meta) is None


def test_fly_refuses_bad_options(capsys, tmp_path):
    assert cli.main(["fly", "--duration", "-1"]) == 2
    key = tmp_path / "key"
    secret = hashlib.sha256(b"s").hexdigest()
    key.write_text(secret)
    os.chmod(key, 0o644)
    rc = cli.main(
        [
            "fly",
            "--controller",
            "pid",
            "--backend",
            "python",
            "--connect",
            "udpin:127.0.0.1:0",
            "--signing-key",
            str(key),
            "--log",
            "",
            "--no-realtime",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "owner only" in err and secret not in err
    assert cli.main(["fly", "--fence", "1,2,3"]) == 2
    assert cli.main(["sitl", "--param", "NOPE"]) == 2


def _lockstep_fly(tmp_path, name, *extra):
    js, log, truth = (tmp_path / f"{name}.{ext}" for ext in ("json", "npz", "csv"))
    argv = ["fly", "--lockstep", "--controller", "lqr", "--backend", "python"]
    argv += ["--duration", "3", "--json", str(js), "--log", str(log), "--sitl-log", str(truth)]
    rc = cli.main(argv + list(extra))
    return rc, json.loads(js.read_text()), log, truth


@pytest.mark.slow
def test_fly_lockstep_flies_the_in_process_sitl_deterministically(tmp_path, capsys):
    rc, s, log, truth = _lockstep_fly(tmp_path, "a")
    assert rc == 0 and s["state"] == "done" and s["clock"] == "lockstep"
    assert s["machine_steal_ms"] is None  # no real time to measure: null, not NaN
    assert s["exit_reason"] == "flight complete" and s["failsafe_events"] == 0
    assert s["pos_err_rms_m"] < 0.05 and s["missed_deadlines"] == 0
    assert "flight complete" in capsys.readouterr().out
    T = np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2)
    assert T.shape[0] > 1000 and T[:, 2].max() == 1 and T[-1, 2] == 0  # armed, then disarmed
    data = np.load(log)
    assert data["log"].shape[0] == s["cycles"]
    cols = json.loads(str(data["meta"]))["columns"]
    solved = np.isfinite(data["log"][:, cols.index("solve_us")])
    assert solved.sum() > 1000
    assert np.isfinite(data["log"][solved, cols.index("iterations")]).all()
    rc2, s2, log2, _ = _lockstep_fly(tmp_path, "b")
    assert rc2 == 0 and s2 == s  # the same flight, figure for figure
    assert np.array_equal(np.load(log)["log"], np.load(log2)["log"], equal_nan=True)


@pytest.mark.slow
def test_fly_lockstep_ardupilot_profile_and_refusals(tmp_path, capsys):
    rc, s, _, _ = _lockstep_fly(tmp_path, "apm", "--autopilot", "ardupilot")
    assert rc == 0 and s["autopilot"] == "ardupilot" and s["state"] == "done"
    # without thrust-as-thrust the companion refuses before arming
    rc, s, _, _ = _lockstep_fly(
        tmp_path, "apm0", "--autopilot", "ardupilot", "--sitl-param", "GUID_OPTIONS=0"
    )
    assert rc != 0 and s["state"] == "aborted" and "GUID_OPTIONS" in s["exit_reason"]
    capsys.readouterr()
    assert cli.main(["fly", "--sitl-log", str(tmp_path / "x.csv")]) == 2
    assert "only with --lockstep" in capsys.readouterr().err
    assert cli.main(["fly", "--lockstep", "--sitl-param", "NOPE=1", "--log", ""]) == 2
    assert "NOPE" in capsys.readouterr().err


def test_sitl_command_runs_and_logs(tmp_path):
    log = tmp_path / "truth.csv"
    rc = cli.main(
        [
            "sitl",
            "--mavlink",
            "udpout:127.0.0.1:9",
            "--duration",
            "0.3",
            "--log",
            str(log),
            "--no-realtime",
        ]
    )
    assert rc == 0
    assert len(log.read_text().splitlines()) > 100
    assert (
        cli.main(
            [
                "sitl",
                "--mavlink",
                "udpout:127.0.0.1:9",
                "--duration",
                "0.1",
                "--param",
                "NOT_A_PARAM=1",
                "--no-realtime",
            ]
        )
        == 2
    )


def test_python_m_firmware_bridge_is_fly():
    r = subprocess.run(
        [sys.executable, "-m", "firmware_bridge", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "--connect" in r.stdout and "--signing-key" in r.stdout


def test_se23gen_does_not_import_the_bridge_eagerly():
    code = (
        "import sys; import se23gen.cli as c; c.build_parser(); "
        "print(any(m.startswith('firmware_bridge') for m in sys.modules))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.stdout.strip() == "False", r.stderr
