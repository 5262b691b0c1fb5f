"""The rows of the whole control step, on the recorded inputs.

* ``generated_c`` -- the C harness (``harness.c`` beside this file: a ``main()``
  linked to the configuration's ``libse23_mpc.so``) reads the recorded inputs,
  calls ``se23_mpc_step`` from ``se23_mpc_create`` on, and times each call with
  ``clock_gettime(CLOCK_MONOTONIC)``.
* ``generated_ctypes`` -- the same replay through :class:`se23gen.runtime.CMPC`
  (the simulator's ``--backend c``), timed around ``CMPC.step`` with
  ``time.perf_counter_ns``.
* ``python_reference`` -- :class:`se23gen.controllers.mpc.SE23MPC` (CasADi
  model + numpy condensing + Clarabel + polish) on the recorded states and
  windows; its integral state is set to the C's before each step, so it solves
  the same QP.  It is an adapter of :func:`se23gen.bench.timing.run_qp_solver`
  (:class:`PythonReference`), listed with the QP solvers in
  :data:`se23gen.bench.solvers.QP_ROWS`.

The first two return u, so their rows are compared by du_0
(:func:`se23gen.bench.recording.du0_of_u`).  Both replay the recording
``--step-replays`` times, spread over their section of the run
(:class:`StepReplays`: the first replay before the QP rows, the others after the
QP rows and after the peers); a row's time of a step is that step's median over
its replays, so a slow spell of the VM during one replay moves one sample of a
step, not the row.  The replays are the same computation: their inputs and
iterations must agree exactly (``replays_identical``).
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np

from se23gen.bench.recording import QPSet, Recording
from se23gen.bench.timing import RowData, merge_timings, no_gc
from se23gen.exceptions import Se23genError

#: The C source of the harness (package data).
HARNESS_SOURCE = Path(__file__).resolve().with_name("harness.c")


def build_harness(lib_dir: Path, work: Path, tag: str) -> Path:
    """Compile the harness against ``lib_dir``'s headers and link its libse23_mpc.so."""
    from se23gen import build

    lib_dir = Path(lib_dir).resolve()
    d = Path(work) / "harness" / tag
    d.mkdir(parents=True, exist_ok=True)
    exe = d / "se23_bench_harness"
    libdir = build.library_path(lib_dir).parent
    pfx = build.prefix_of(build.read_manifest(lib_dir))
    cmd = [
        build.compiler(),
        build.OPT_LEVEL,
        "-std=c99",
        "-Wall",
        "-Wextra",
        f"-DSE23_PREFIX={pfx}",
        f"-DSE23_PREFIX_UPPER={pfx.upper()}",
        f"-I{lib_dir}",
        "-o",
        str(exe),
        str(HARNESS_SOURCE),
        f"-L{libdir}",
        "-lse23_mpc",
        f"-Wl,-rpath,{libdir}",
        "-lm",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise Se23genError(f"bench: building the C harness failed ({' '.join(cmd)}):\n{p.stderr}")
    return exe


def harness_sizes(exe: Path) -> dict:
    """The compile-time sizes of the library the harness links (``harness --sizes``)."""
    p = subprocess.run([str(exe), "--sizes"], capture_output=True, text=True, check=True)
    return json.loads(p.stdout)


def checked_harness(lib_dir: Path, N: int, work: Path, tag: str) -> tuple[Path, dict]:
    """(harness, sizes), after checking that the library is of horizon N in doubles."""
    exe = build_harness(lib_dir, work, tag)
    sizes = harness_sizes(exe)
    if sizes["N"] != N or sizes["real_bytes"] != 8:
        raise Se23genError(
            f"bench: {lib_dir} is N = {sizes['N']}, se23_real {sizes['real_bytes']} B"
        )
    return exe, sizes


def run_harness(exe: Path, rec: Recording, work: Path, tag: str) -> dict:
    """Replay ``rec`` through the harness: ns (K,), u (K, 4), status, iterations."""
    K = len(rec)
    d = Path(work) / "harness" / tag
    rows = np.concatenate(
        [rec.state[:, :18], rec.dt[:, None], rec.window.reshape(K, -1)], axis=1
    ).astype(np.float64)
    inp, out = d / "in.bin", d / "out.bin"
    rows.tofile(inp)
    p = subprocess.run([str(exe), str(inp), str(out), str(K)], capture_output=True, text=True)
    if p.returncode != 0:
        raise Se23genError(f"bench: the C harness failed ({p.returncode}): {p.stderr.strip()}")
    raw = out.read_bytes()
    ns = np.frombuffer(raw, dtype=np.int64, count=K, offset=0)
    off = 8 * K
    u = np.frombuffer(raw, dtype=np.float64, count=4 * K, offset=off).reshape(K, 4)
    off += 32 * K
    status = np.frombuffer(raw, dtype=np.int32, count=K, offset=off)
    iters = np.frombuffer(raw, dtype=np.int32, count=K, offset=off + 4 * K)
    inp.unlink()
    out.unlink()
    return {"ns": ns.copy(), "u": u.copy(), "status": status.copy(), "iterations": iters.copy()}


def harness_row(hr: dict) -> RowData:
    """The ``generated_c`` row of a harness replay (its U, du_0, is set once the QPs are
    known: :func:`se23gen.bench.recording.du0_of_u` needs their rate boxes)."""
    K = hr["ns"].size
    return RowData(
        name="generated_c",
        idx=np.arange(K),
        times_us=hr["ns"] * 1e-3,
        U=None,
        du0_only=True,
        iterations=hr["iterations"].astype(np.int64),
        solver_ok=hr["status"] == 0,
        timing="clock_gettime(CLOCK_MONOTONIC) around se23_mpc_step in a C main()",
    )


def time_ctypes(lib_dir: Path, rec: Recording) -> RowData:
    """The recorded inputs through CMPC.step (the runtime wrapper), from reset.

    Its own loop rather than an adapter of run_qp_solver: the timed region is the
    bare ``CMPC.step`` call the simulator makes, with no adapter call around it."""
    from se23gen.runtime import CMPC

    c = CMPC(directory=lib_dir)
    K = len(rec)
    times = np.empty(K)
    U = np.empty((K, 4))
    iters = np.empty(K, dtype=np.int64)
    ok = np.empty(K, dtype=bool)
    perf = time.perf_counter_ns
    step = c.step
    t, state, window = rec.t, rec.state, rec.window
    c.reset()
    with no_gc():
        for i in range(K):
            a = perf()
            u, info = step(t[i], state[i], window[i])
            b = perf()
            times[i] = (b - a) * 1e-3
            U[i] = u
            iters[i] = info.iterations
            ok[i] = int(info.status) == 0
    c.close()
    return RowData(
        name="generated_ctypes",
        idx=np.arange(K),
        times_us=times,
        U=U,
        du0_only=True,
        iterations=iters,
        solver_ok=ok,
        timing="se23gen.runtime.CMPC.step (time.perf_counter_ns)",
    )


class PythonReference:
    """SE23MPC.step on the recorded inputs (integral state set to the C's each step)."""

    name = "python_reference"
    warm = False
    timing = (
        "se23gen.controllers.mpc.SE23MPC.step (CasADi model, numpy condensing, Clarabel + polish)"
    )

    def __init__(self, cfg, rec: Recording, n: int) -> None:
        from se23gen.controllers.mpc import SE23MPC

        mc = cfg.mpc
        self.py = SE23MPC(mc, cfg.params, mc.step, name=cfg.name)
        self.integral = bool(mc.integral)
        self.rec = rec
        self.n = int(n)
        self.info = None

    def prepare(self, qps: QPSet, i: int):
        if self.integral:
            self.py.xi_int = qps.xi0[i, 9:12].copy()
        return i

    def solve(self, i: int) -> None:
        rec = self.rec
        _u, self.info = self.py.step(rec.t[i], rec.state[i], rec.window[i])

    def result(self):
        res = self.py.last_result
        U = res.U if res is not None and res.usable else np.full(self.n, np.nan)
        return U, int(self.info.status) == 0, self.info.iterations


class StepReplays:
    """The whole-step rows (``generated_c``, ``generated_ctypes``) of one section, from
    ``replays`` replays of its recording spread over the section.

    :meth:`first` replays once and returns the two rows; :meth:`middle` (after the QP
    rows) replays ceil((R - 1) / 2) more, :meth:`last` (after the peers) the rest;
    :meth:`finish` sets each row's times to the per-step median over every replay and
    adds, in its extras, ``replays``, ``replay_medians_us`` (each replay's own median,
    in order), ``p99_pooled_us`` (the 99th percentile of every replay's samples pooled:
    the stalls the per-step median removes stay in it) and ``replays_identical`` (u and
    iterations equal to the first replay's, bit for bit)."""

    def __init__(
        self, exe: Path, lib_dir: Path, rec: Recording, work: Path, tag: str, replays: int
    ):
        self.exe, self.lib_dir, self.rec, self.work, self.tag = exe, lib_dir, rec, work, tag
        self.replays = int(replays)
        #: per replay: (times_us, u, iterations) of the harness, then of ctypes
        self.c: list[tuple] = []
        self.py: list[tuple] = []

    def _replay(self, n: int) -> None:
        for _ in range(max(0, n)):
            hr = run_harness(self.exe, self.rec, self.work, self.tag)
            self.c.append((hr["ns"] * 1e-3, hr["u"], hr["iterations"]))
            row = time_ctypes(self.lib_dir, self.rec)
            self.py.append((row.times_us, row.U.copy(), row.iterations))
            if len(self.c) == 1:
                self._first = (hr, row)

    def first(self) -> tuple[dict, RowData, RowData]:
        """(the first harness replay, its generated_c row, the generated_ctypes row)."""
        self._replay(1)
        hr, row = self._first
        return hr, harness_row(hr), row

    def middle(self) -> None:
        self._replay(-(-(self.replays - 1) // 2))

    def last(self) -> None:
        self._replay(self.replays - len(self.c))

    def finish(self, c_row: RowData, ctypes_row: RowData) -> None:
        """Merge every replay into the two rows (their U stays the first replay's)."""
        for row, reps in ((c_row, self.c), (ctypes_row, self.py)):
            samples = np.stack([t for t, _, _ in reps])
            same = all(
                np.array_equal(u, reps[0][1]) and np.array_equal(it, reps[0][2])
                for _, u, it in reps
            )
            merge_timings(row, samples, same)
