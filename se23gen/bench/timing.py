"""The timed loop of a row, what a timed row produced (:class:`RowData`), and its helpers.

**Budgets.**  Rows run over all recorded steps unless their loop (timed calls
and the untimed preparation around them) exceeds ``row_budget_s`` of wall
time; then they stop (after at least ``MIN_STEPS`` steps) and report the
number of steps they did in ``steps``.  Warm-started solvers replay the steps
in order; cold ones take them in a spread order (:func:`spread_order`,
bit-reversed), so a cut-off run still samples the whole circle.  The garbage
collector is off inside the timed loops (:func:`no_gc`).

An adapter timed by :func:`run_qp_solver` has ``name``, ``warm`` and
``prepare(qps, i) -> args`` (untimed), ``solve(args)`` (timed) and
``result() -> (U, ok, iterations)`` (untimed); optional ``timing`` and ``note``
strings and an ``extra`` dict go into its JSON row.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from se23gen.bench.options import MIN_STEPS
from se23gen.bench.recording import QPSet


@contextlib.contextmanager
def no_gc():
    """The garbage collector collected, then off for the duration."""
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level stdout (qpOASES prints a banner) for the duration."""
    try:
        sys.stdout.flush()
        fd = os.dup(1)
    except (OSError, ValueError):
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        sys.stdout.flush()
        os.dup2(fd, 1)
        os.close(fd)


def spread_order(K: int) -> np.ndarray:
    """0..K-1 in bit-reversed order: every prefix is spread evenly over the run."""
    if K <= 1:
        return np.arange(K)
    bits = int(math.ceil(math.log2(K)))
    i = np.arange(1 << bits, dtype=np.int64)
    r = np.zeros_like(i)
    for b in range(bits):
        r |= ((i >> b) & 1) << (bits - 1 - b)
    return r[r < K]


@dataclass
class RowData:
    """What a timed row produced (before scoring)."""

    name: str
    idx: np.ndarray  # steps done
    times_us: np.ndarray  # per step done
    U: np.ndarray | None  # (steps, 4N) or (steps, 4) when du0_only
    du0_only: bool = False
    iterations: np.ndarray | None = None
    solver_ok: np.ndarray | None = None  # the solver's own success flag
    timing: str = ""
    note: str = ""
    extra: dict = field(default_factory=dict)
    U_active: np.ndarray | None = None  # answers on the active-bound QPs (those done)
    active_idx: np.ndarray | None = None  # which active-bound QPs (None: all, in order)
    active_times_us: np.ndarray | None = None  # their solve times (None: untimed)


def run_qp_solver(solver, qps: QPSet, order: np.ndarray, budget_s: float) -> RowData:
    """Time ``solver`` (prepare(i) -> args untimed, solve(args) timed, result() untimed)
    over the steps of ``order``; stops after ``budget_s`` s (at least MIN_STEPS steps)."""
    K = len(order)
    n = qps.n
    times = np.empty(K)
    U = np.empty((K, n))
    iters = np.zeros(K, dtype=np.int64)
    ok = np.zeros(K, dtype=bool)
    perf = time.perf_counter_ns
    done = 0
    limit = int(budget_s * 1e9) if budget_s > 0 else 0
    start = perf()
    with no_gc():
        for j in range(K):
            i = int(order[j])
            args = solver.prepare(qps, i)
            a = perf()
            solver.solve(args)
            b = perf()
            times[j] = (b - a) * 1e-3
            U[j], ok[j], iters[j] = solver.result()
            done = j + 1
            if limit and b - start > limit and done >= MIN_STEPS:
                break
    return RowData(
        name=solver.name,
        idx=np.asarray(order[:done], dtype=np.int64),
        times_us=times[:done],
        U=U[:done],
        iterations=iters[:done],
        solver_ok=ok[:done],
        timing=getattr(solver, "timing", ""),
        note=getattr(solver, "note", ""),
        extra=dict(getattr(solver, "extra", {})),
    )


def merge_timings(rd: RowData, samples: np.ndarray, identical: bool) -> None:
    """Set ``rd``'s times to each step's median over ``samples`` (timings, steps) of the
    same computation, with ``replays``, ``replay_medians_us`` (each timing's own median),
    ``p99_pooled_us`` (every sample pooled: the stalls the median removes stay in it)
    and ``replays_identical`` in its extras."""
    rd.times_us = np.median(samples, axis=0)
    rd.extra.update(
        replays=int(samples.shape[0]),
        replay_medians_us=[float(np.median(t)) for t in samples],
        p99_pooled_us=float(np.percentile(samples, 99)),
        replays_identical=bool(identical),
    )
    if samples.shape[0] > 1:
        rd.timing += f"; each step's median over {samples.shape[0]} timings spread over the section"
