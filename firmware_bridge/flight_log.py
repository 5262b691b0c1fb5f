"""What a flight leaves behind: the per-cycle log, the timing figures and the summary.

One log row per cycle (:data:`LOG_COLUMNS`; ``.npz`` with the summary and the
configuration in its ``meta``) that ``se23gen plot-log`` turns into the
paper's figures and the late-cycle table: the state and phase, the pose's
staleness, the ladder's rung, the controller's status and solve time, the
cycle's compute (wake to send, and its thread's CPU time) split into receive,
control and send, the estimate and the reference (world frame,
``docs/CONVENTIONS.md``), the setpoint sent, and the cycle's context switches
and page faults.

Timing definitions: a cycle whose compute exceeds the period is a *missed
deadline*; a controller step that takes longer than the period is a *missed
solve* (the step is timed on its own).  Send intervals are measured between
consecutive sends.  On hardware a missed deadline with little CPU time is a
preemption; under a hypervisor the time a vCPU was paused is charged as CPU
time too, so there it cannot separate a stall from slow code.

At exit the summary (:func:`summary_of`: cycles, send-interval
p50/p99/p99.9/max, missed deadlines, solve time p50/p99/max of the controller
under test -- the track phase; the take-off / landing PIV separately --,
failsafe events, position error, ...) is printed and written as JSON
(:func:`report_flight`).  Its fields and the log's format are what
``se23gen plot-log`` reads: they do not change.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from firmware_bridge import safety as sf
from firmware_bridge.engagement import STATE_NAMES, STREAMING
from firmware_bridge.mission import PHASES

__all__ = ["LOG_COLUMNS", "FlightRecorder", "print_summary", "report_flight", "summary_of"]

LOG_COLUMNS = (
    [
        "t",
        "t_mission",
        "state",
        "phase",
        "staleness",
        "rung",
        "status",
        "solve_us",
        "compute_us",
        "interval_ms",
        "pose_age_ms",
        "thrust_norm",
    ]
    + ["px", "py", "pz", "vx", "vy", "vz"]
    + [f"R{i}{j}" for i in range(3) for j in range(3)]
    + ["wx", "wy", "wz"]
    + ["rpx", "rpy", "rpz", "rvx", "rvy", "rvz"]
    + [f"rR{i}{j}" for i in range(3) for j in range(3)]
    + ["rf", "rwx", "rwy", "rwz"]
    + ["f", "ux", "uy", "uz"]
    + ["compute_cpu_us", "iterations"]
    + ["receive_us", "control_us", "send_us"]  # where each cycle's compute went
    + ["rx_messages"]  # messages decoded this cycle
    # this cycle's involuntary / voluntary context switches (preempted / blocked: a lock,
    # the GIL, a blocking call) and page faults
    + ["preemptions", "blocked", "page_faults"]
)
_NCOL = len(LOG_COLUMNS)
_COL = {c: i for i, c in enumerate(LOG_COLUMNS)}
#: Rows kept at most: the flight, its take-off and landing, and every timeout after it.
ROWS_MAX = 2_000_000
#: Beyond the track and the hover, rows for the take-off, landing and waits (s).
ROWS_MARGIN_S = 60.0 + 120.0


class FlightRecorder:
    """The log rows and the timing figures of one flight (module docstring), preallocated."""

    def __init__(self, cfg) -> None:
        n_max = int((cfg.duration + cfg.hover_s + ROWS_MARGIN_S) * cfg.rate_hz)
        self.log = np.full((min(n_max, ROWS_MAX), _NCOL), np.nan)
        self.n_log = 0
        self.intervals = np.zeros(self.log.shape[0])
        self.n_int = 0
        self.solve_us = np.zeros(self.log.shape[0])  # the controller under test (track phase)
        self.n_solve = 0
        self.solve_aux_us = np.zeros(self.log.shape[0])  # the take-off / hover / landing PIV
        self.n_solve_aux = 0
        self.t_last_send: float | None = None
        self.t_stream0: float | None = None  # the first setpoint sent
        self.missed_deadlines = 0
        self.missed_solves = 0
        self.stalled_solves = 0  # late on the wall clock, not in CPU time (firmware_bridge.flight)
        self.skipped_slots = 0
        self.compute_max = 0.0
        self.compute_cpu_max = 0.0
        self.machine_steal_s = math.nan  # hypervisor steal over run() (both vCPUs)

    def record_send(self, t: float) -> None:
        """A setpoint went out at ``t``."""
        if self.t_stream0 is None:
            self.t_stream0 = t
        if self.t_last_send is not None and self.n_int < self.intervals.shape[0]:
            self.intervals[self.n_int] = t - self.t_last_send
            self.n_int += 1
        self.t_last_send = t

    def sends(self) -> int:
        return self.n_int + (1 if self.t_last_send is not None else 0)

    def record_solve(self, track: bool, solve: float, period: float) -> None:
        """A controller step of ``solve`` s (``track``: the controller under test)."""
        if solve > period:
            self.missed_solves += 1
        if track:
            if self.n_solve < self.solve_us.shape[0]:
                self.solve_us[self.n_solve] = solve * 1e6
                self.n_solve += 1
        elif self.n_solve_aux < self.solve_aux_us.shape[0]:
            self.solve_aux_us[self.n_solve_aux] = solve * 1e6
            self.n_solve_aux += 1

    def record_compute(self, compute: float, compute_cpu: float, period: float) -> None:
        """A streaming cycle's compute (wake to send) and its thread's CPU time (s)."""
        if compute > period:
            self.missed_deadlines += 1
        self.compute_max = max(self.compute_max, compute)
        self.compute_cpu_max = max(self.compute_cpu_max, compute_cpu)

    def row(
        self,
        *,
        t,
        t_mission,
        state,
        phase,
        staleness,
        out,
        compute,
        age,
        thr,
        x18,
        u,
        compute_cpu,
        sections,
        rx_messages,
        usage,
    ) -> None:
        """One cycle's row (:data:`LOG_COLUMNS`; ``out``: its CycleOutput, ``u``: the
        setpoint sent, ``x18`` the estimate or None); past the last row, nothing."""
        i = self.n_log
        if i >= self.log.shape[0]:
            return
        row = self.log[i]
        iv = self.intervals[self.n_int - 1] * 1e3 if self.n_int else math.nan
        row[0:12] = (
            t,
            t_mission,
            state,
            phase,
            staleness,
            out.rung,
            out.status,
            out.solve * 1e6,
            compute * 1e6,
            iv,
            age * 1e3,
            thr,
        )
        if x18 is not None:
            row[12:30] = x18
        if out.ref_stage is not None:
            row[30:49] = out.ref_stage
        if u is not None:
            row[49:53] = u
        row[_COL["compute_cpu_us"]] = compute_cpu * 1e6
        row[_COL["iterations"]] = out.iterations
        rx, ctl, tx = sections
        row[_COL["receive_us"]] = rx * 1e6
        row[_COL["control_us"]] = ctl * 1e6
        row[_COL["send_us"]] = tx * 1e6
        row[_COL["rx_messages"]] = rx_messages
        row[_COL["preemptions"]], row[_COL["blocked"]], row[_COL["page_faults"]] = usage
        self.n_log = i + 1

    def write(self, path, summary: dict, config: dict) -> None:
        """The ``.npz`` log: rows, ``meta`` (columns, summary, phases, states, config),
        the send intervals and the solve times."""
        meta = {
            "columns": LOG_COLUMNS,
            "summary": summary,
            "phases": PHASES,
            "streaming_states": sorted(STREAMING),
            "states": STATE_NAMES,
            "config": config,
        }
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            log=self.log[: self.n_log],
            meta=json.dumps(meta, default=str),
            intervals_ms=self.intervals[: self.n_int] * 1e3,
            solve_us=self.solve_us[: self.n_solve],
            solve_aux_us=self.solve_aux_us[: self.n_solve_aux],
        )


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else math.nan


def _max(a: np.ndarray) -> float:
    return float(a.max()) if a.size else math.nan


def summary_of(comp) -> dict:
    """The flight's summary (module docstring) of a
    :class:`~firmware_bridge.companion.Companion`."""
    rec = comp.recorder
    cfg = comp.cfg
    eng = comp.engagement
    iv = rec.intervals[: rec.n_int] * 1e3
    sv = rec.solve_us[: rec.n_solve]
    sa = rec.solve_aux_us[: rec.n_solve_aux]
    return {
        "cycles": int(comp.cycles),
        "rate_hz": cfg.rate_hz,
        "interval_p50_ms": _pct(iv, 50),
        "interval_p99_ms": _pct(iv, 99),
        "interval_p999_ms": _pct(iv, 99.9),
        "interval_max_ms": _max(iv),
        "missed_deadlines": int(rec.missed_deadlines),
        "missed_solves": int(rec.missed_solves),
        "stalled_solves": int(rec.stalled_solves),
        "skipped_slots": int(rec.skipped_slots),
        "compute_max_ms": rec.compute_max * 1e3,
        "compute_cpu_max_ms": rec.compute_cpu_max * 1e3,
        "machine_steal_ms": rec.machine_steal_s * 1e3,
        "stalls": int(comp.watchdog.stalls),
        "stall_max_ms": comp.watchdog.stall_max_s * 1e3,
        "stall_total_ms": comp.watchdog.stall_total_s * 1e3,
        "live_excluded_ms": comp.live.excluded_s * 1e3,
        "solve_us_p50": _pct(sv, 50),
        "solve_us_p99": _pct(sv, 99),
        "solve_us_max": _max(sv),
        "solve_aux_us_p50": _pct(sa, 50),
        "solve_aux_us_p99": _pct(sa, 99),
        "solve_aux_us_max": _max(sa),
        "failsafe_events": int(comp.failsafes.count),
        "failsafe_kinds": dict(comp.failsafes.kinds),
        "pos_err_rms_m": comp.flight.pos_err_rms(),
        "pos_err_source": "companion estimate against the reference, track phase",
        "controller": cfg.controller,
        "backend": comp.backend,
        "trajectory": cfg.trajectory,
        "duration": cfg.duration,
        "autopilot": comp.autopilot.kind,
        "state": STATE_NAMES[eng.state],
        "exit_reason": eng.exit_reason,
        "exit_code": int(eng.exit_code),
        "mode_requests": int(comp.autopilot.mode_requests),
        "pose_accepted": int(comp.validator.accepted),
        "pose_rejected": dict(comp.validator.rejected),
        "ladder_entries": {sf.RUNG_NAMES[k]: v for k, v in comp.ladder.entries.items()},
        "tilt_limited": int(comp.limiter.tilt_limited),
        "link": dict(comp.link.counters),
        "t_track_start_mono": comp.flight.t_track[0],
        "t_track_end_mono": comp.flight.t_track[1],
        "sends": int(rec.sends()),
        "clock": getattr(comp.clock, "kind", type(comp.clock).__name__),
    }


def print_summary(s: dict, file=None) -> None:
    file = sys.stdout if file is None else file  # (bound late: stdout may be replaced)
    print(
        f"se23gen fly: {s['state']} ({s['exit_reason'] or 'ok'}): {s['cycles']} cycles at "
        f"{s['rate_hz']:g} Hz; send interval p50 {s['interval_p50_ms']:.3f} ms, p99 "
        f"{s['interval_p99_ms']:.3f} ms, p99.9 {s['interval_p999_ms']:.3f} ms, max "
        f"{s['interval_max_ms']:.3f} ms; missed deadlines {s['missed_deadlines']}, missed "
        f"solves {s['missed_solves']}; solve "
        f"p50 {s['solve_us_p50']:.1f} us, p99 {s['solve_us_p99']:.1f} us, max "
        f"{s['solve_us_max']:.1f} us ({s['controller']}, "
        f"{s['backend']}); failsafe events {s['failsafe_events']}; position error RMS "
        f"{s['pos_err_rms_m']:.4f} m"
        + (
            f"; stalled solves {s['stalled_solves']} (late on the wall clock, not in CPU time)"
            if s.get("stalled_solves")
            else ""
        )
        + (
            f"; stalls {s['stalls']} (max {s['stall_max_ms']:.0f} ms, counted, stream kept)"
            if s.get("stalls")
            else ""
        )
        + (
            f"; hypervisor steal during the flight {s['machine_steal_ms']:.0f} ms"
            if math.isfinite(s.get("machine_steal_ms", math.nan))
            else ""
        ),
        file=file,
        flush=True,
    )


def finite_or_null(x):
    """The summary with NaN / inf as JSON null (strict JSON: what jq and browsers read)."""
    if isinstance(x, dict):
        return {k: finite_or_null(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite_or_null(v) for v in x]
    if isinstance(x, float | np.floating) and not math.isfinite(x):
        return None
    return x


def report_flight(comp, summary: dict, cfg) -> None:
    """Print the exit summary, write it as JSON and write the log (as configured).

    A path that cannot be written after the flight (it was checked before) never
    loses the results: the JSON and the log then go to rescue files in the
    temporary directory, named on standard error.
    """
    print_summary(summary)
    text = json.dumps(finite_or_null(summary), indent=2, default=float, allow_nan=False) + "\n"
    if cfg.json_path:
        try:
            Path(cfg.json_path).parent.mkdir(parents=True, exist_ok=True)
            Path(cfg.json_path).write_text(text)
        except OSError as exc:
            rescued = _rescue("fly.json", text)
            print(
                f"se23gen fly: --json {cfg.json_path}: cannot write ({exc.strerror or exc}); "
                f"the summary was saved to {rescued}",
                file=sys.stderr,
            )
    if cfg.log_path:
        try:
            comp.write_log(cfg.log_path)
            print(f"se23gen fly: log written to {cfg.log_path}", file=sys.stderr)
        except OSError as exc:
            rescued = _rescue("fly.npz")
            comp.write_log(rescued)
            print(
                f"se23gen fly: --log {cfg.log_path}: cannot write ({exc.strerror or exc}); "
                f"the log was saved to {rescued}",
                file=sys.stderr,
            )


def _rescue(suffix: str, text: str | None = None) -> str:
    """A new file in the temporary directory (with ``text`` written to it, if given)."""
    import tempfile

    fd, path = tempfile.mkstemp(prefix="se23gen-rescued-", suffix=f"-{suffix}")
    if text is None:
        os.close(fd)
    else:
        with open(fd, "w") as fh:
            fh.write(text)
    return path
