"""A flight beside busy processes: the 500 Hz loop's deadlines on a loaded computer.

``python -m firmware_bridge.loaded_flight --busy 2 --nice 0 --duration 60`` (``make
flight-loaded``) starts ``--busy`` processes that keep a core busy each (at
``--nice``), ``se23gen sitl`` and ``se23gen fly`` against it, waits for the flight,
stops everything and prints one row of the table of the "loop under load" issue:
cycles, missed deadlines (count and share), p99 send interval (ms and periods),
the C step's p50, missed solves, stalled solves (late on the wall clock only: the
machine took the CPU mid-step) and failsafe events, with the load it ran beside.
``--quiet-too`` flies once more with no busy process first, so the row's "step
p50 / quiet" ratio is measured in the same run (the machine's speed drifts).

Nothing here is a test: the numbers depend on the machine; the table says what
was measured and how (the command line is printed with it).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROG = "python -m firmware_bridge.loaded_flight"
#: what a busy process runs, by ``--kind``: ``cpu`` keeps one core busy; ``io`` is a
#: logger that never stops (formats lines in Python, writes them, fsyncs every 256 KiB:
#: the interpreter, the page cache and the block layer all busy) -- until it is killed
BUSY_CODE = {
    "cpu": "while True:\n    pass\n",
    "io": (
        "import os, tempfile, time\n"
        "fd, path = tempfile.mkstemp(prefix='se23gen-busy-log-')\n"
        "os.unlink(path)\n"
        "n = 0\n"
        "while True:\n"
        "    line = ('%.6f %d ' % (time.monotonic(), n) + 'x' * 100 + '\\n').encode()\n"
        "    n += os.write(fd, line)\n"
        "    if n >= 1 << 18:\n"
        "        os.fsync(fd)\n"
        "        os.lseek(fd, 0, 0)\n"
        "        n = 0\n"
    ),
}
#: seconds the SITL gets to start listening before the companion connects
SITL_START_S = 2.0

COLUMNS = (
    ("load", "{:>24}"),
    ("cycles", "{:>8}"),
    ("missed deadlines", "{:>18}"),
    ("p99 interval", "{:>18}"),
    ("C step p50", "{:>11}"),
    ("/ quiet", "{:>8}"),
    ("missed solves", "{:>14}"),
    ("stalled solves", "{:>15}"),
    ("failsafe events", "{:>16}"),
)


def table_row(load: str, s: dict, quiet_step_us: float | None = None) -> list[str]:
    """The table's cells for one flight summary (``se23gen fly --json``)."""
    cycles = int(s["cycles"])
    missed = int(s["missed_deadlines"])
    period_ms = 1e3 / float(s["rate_hz"])
    share = 100.0 * missed / cycles if cycles else float("nan")
    p99 = float(s["interval_p99_ms"])
    step = float(s["solve_us_p50"])
    ratio = "-" if not quiet_step_us else f"{step / quiet_step_us:.2f}x"
    return [
        load,
        f"{cycles}",
        f"{missed} ({share:.2f} %)",
        f"{p99:.2f} ms ({p99 / period_ms:.2f} T)",
        f"{step:.0f} us",
        ratio,
        f"{int(s['missed_solves'])}",
        f"{int(s.get('stalled_solves', 0))}",
        _failsafes(s),
    ]


def _failsafes(s: dict) -> str:
    """The failsafe events' count, and their kinds when there are any (``1 (stale-pose)``)."""
    kinds = s.get("failsafe_kinds") or {}
    named = ", ".join(f"{k}" if int(v) == 1 else f"{k} x{int(v)}" for k, v in sorted(kinds.items()))
    return f"{int(s['failsafe_events'])}" + (f" ({named})" if named else "")


def format_table(rows: list[list[str]]) -> str:
    head = " ".join(fmt.format(name) for name, fmt in COLUMNS)
    lines = [head, "-" * len(head)]
    lines += [" ".join(fmt.format(c) for (_, fmt), c in zip(COLUMNS, r)) for r in rows]
    return "\n".join(lines)


def _se23gen(*args: str) -> list[str]:
    return [sys.executable, "-m", "se23gen", *args]


def fly_once(
    busy: int,
    nice: int,
    duration: float,
    fly_args: list[str],
    work: Path,
    kind: str = "cpu",
    flight: tuple = ("mpc", "circle", "realistic"),
) -> dict:
    """One flight beside ``busy`` busy processes of ``kind``; returns the companion's summary."""
    hogs = [
        subprocess.Popen([sys.executable, "-c", BUSY_CODE[kind]], preexec_fn=lambda: os.nice(nice))
        for _ in range(busy)
    ]
    sitl = None
    try:
        with open(work / "sitl.out", "w") as out:
            controller, trajectory, scenario = flight
            sitl = subprocess.Popen(
                _se23gen(
                    "sitl", "--log", str(work / "truth.csv"),
                    "--scenario", scenario, "--trajectory", trajectory,
                ),
                stdout=out, stderr=out,
            )  # fmt: skip
        time.sleep(SITL_START_S)
        summary = work / "fly.json"
        cmd = _se23gen(
            "fly", "--controller", controller, "--trajectory", trajectory, "--scenario", scenario,
            "--duration", f"{duration:g}", "--json", str(summary),
            "--log", str(work / "fly.npz"), *fly_args,
        )  # fmt: skip
        rc = subprocess.run(cmd).returncode
        if rc != 0 or not summary.exists():
            raise SystemExit(f"loaded_flight: se23gen fly exited {rc} (see {work})")
        return json.loads(summary.read_text())
    finally:
        for p in [*hogs, sitl]:
            if p is not None:
                p.kill()
                p.wait()


def _args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog=PROG)
    ap.add_argument("--busy", type=int, default=2, help="busy processes (default 2)")
    ap.add_argument("--nice", type=int, default=0, help="their niceness, 0..19 (default 0)")
    ap.add_argument(
        "--kind", choices=tuple(BUSY_CODE), default="cpu",
        help="what they do: cpu (a busy loop) or io (a logger: format, write, fsync)",
    )  # fmt: skip
    ap.add_argument("--duration", type=float, default=60.0, help="tracked s (default 60)")
    ap.add_argument("--quiet-too", action="store_true", help="fly quiet first, same run")
    from se23gen.controllers.registry import CONTROLLERS
    from se23gen.reference import TRAJECTORIES
    from se23gen.sim.scenarios import SCENARIOS

    ap.add_argument("--controller", choices=CONTROLLERS, default="mpc", help="(default mpc)")
    ap.add_argument(
        "--trajectory", choices=tuple(TRAJECTORIES), default="circle", help="(default circle)"
    )
    ap.add_argument(
        "--scenario", choices=tuple(SCENARIOS), default="realistic",
        help="the SITL's plant and the controller's params (default realistic)",
    )  # fmt: skip
    ap.add_argument("--json", metavar="FILE", help="also write the summaries as JSON")
    ap.add_argument("fly_args", nargs=argparse.REMAINDER, help="after --: more fly options")
    a = ap.parse_args(argv)
    if not 0 <= a.busy <= 64:
        ap.error(f"--busy = {a.busy}: allowed 0..64")
    if not 0 <= a.nice <= 19:
        ap.error(f"--nice = {a.nice}: allowed 0..19")
    if not 0 < a.duration <= 3600:
        ap.error(f"--duration = {a.duration:g}: allowed (0, 3600] s")
    a.fly_args = [x for x in a.fly_args if x != "--"]
    return a


def main(argv=None) -> int:
    a = _args(argv)
    flight = (a.controller, a.trajectory, a.scenario)
    rows, out = [], {}
    quiet_step = None
    with tempfile.TemporaryDirectory(prefix="se23gen-loaded-") as tmp:
        work = Path(tmp)
        if a.quiet_too:
            s = fly_once(0, 0, a.duration, a.fly_args, work, flight=flight)
            quiet_step = float(s["solve_us_p50"])
            rows.append(table_row("quiet", s))
            out["quiet"] = s
        s = fly_once(a.busy, a.nice, a.duration, a.fly_args, work, a.kind, flight)
        load = f"{a.busy} {a.kind} at nice {a.nice}" if a.busy else "quiet"
        rows.append(table_row(load, s, quiet_step))
        out["loaded"] = s
    print(format_table(rows))
    given = " ".join(sys.argv[1:] if argv is None else argv)
    rate = out["loaded"]["rate_hz"]
    print(f"({a.duration:g} s flights at {rate:g} Hz; {PROG} {given})")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
