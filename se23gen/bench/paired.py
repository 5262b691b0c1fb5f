"""The paired growth of the stage-wise solver: t(N_b) / t(N_a), the two horizons interleaved.

Why: the table's growth t(100) / t(50) (:func:`se23gen.bench.table.growth`)
divides two rows timed minutes apart, and this VM's speed drifts up to 4x with
load and stalls between them: two runs of the same code gave 3.38 and 1.85,
where the instruction counts grow 2.10 (``python tests/ocp_callgrind.py``).  So
the bench also times the two horizons' ``ocp_riccati`` solvers *against each
other*: each replays its own recorded sequence (warm, in order, as its row does)
in alternating blocks of :data:`BLOCK` solves, ``rounds`` pairs of blocks, the
order within a pair alternating; each block gives its median, each pair the
ratio of its two medians, and the growth is the median of those ratios (with
its 10th and 90th percentiles).  A stall or a change of load then falls inside
one pair, and moves one ratio of many, not one horizon's whole row.

:class:`Replay` is one horizon's solver with a light copy of the QPs it replays
(no condensed Hessians: the stage-wise solver reads the stage data, x0 and the
boxes); :func:`paired_growth` times two of them.  The runner keeps a Replay of
every horizon's ``ocp_riccati`` (the run's QPs and, where there are some, the
active-bound sequence) and pairs the two largest horizons of each configuration.

The same holds for the ``[qp] solver = "auto"`` choice of the packaged horizon
(N = 10 for ``mpc``: the Riccati step, chosen by the flop model): "no slower than the
condensed step" is a ratio of two whole steps, so :func:`paired_steps` replays the
recording through both generated steps' C harnesses in turn, :data:`STEP_PAIRS`
times, and takes the median ratio of the runs' medians.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from se23gen.bench.recording import QPSet
from se23gen.bench.timing import no_gc

#: solves per block (its median is one side of a pair's ratio).
BLOCK = 50
#: the QPs a Replay keeps (its sequence wraps after them).
KEEP = 2000


def _ratio_summary(ratios: np.ndarray) -> dict:
    """The paired ratios' median and 10th / 90th percentiles."""
    return {
        "ratio_median": float(np.median(ratios)),
        "ratio_p10": float(np.percentile(ratios, 10)),
        "ratio_p90": float(np.percentile(ratios, 90)),
    }


def light_qps(qps: QPSet, keep: int = KEEP) -> QPSet:
    """The first ``keep`` QPs of ``qps`` without their condensed Hessians (H empty):
    what a stage-wise adapter's ``prepare`` reads."""
    k = min(int(keep), len(qps))
    return QPSet(
        H=np.empty((k, 0, 0)),
        g=qps.g[:k].copy(),
        lb=qps.lb[:k].copy(),
        ub=qps.ub[:k].copy(),
        xi0=qps.xi0[:k].copy(),
        step=None if qps.step is None else qps.step[:k].copy(),
    )


@dataclass
class Replay:
    """One horizon's solver adapter and the QPs it replays, in order, wrapping."""

    N: int
    solver: object  # prepare(qps, i) untimed, solve(args) timed (se23gen.bench.timing)
    qps: QPSet
    next: int = 0
    failures: int = 0  # solves whose adapter reported no success
    clock: Callable[[], int] = time.perf_counter_ns  # ns; injected by the tests

    def block(self, n: int) -> np.ndarray:
        """The times (us) of the next ``n`` solves of the sequence."""
        perf = self.clock
        out = np.empty(n)
        K = len(self.qps)
        for j in range(n):
            args = self.solver.prepare(self.qps, self.next)
            a = perf()
            self.solver.solve(args)
            b = perf()
            out[j] = (b - a) * 1e-3
            self.failures += not self.solver.result()[1]
            self.next = (self.next + 1) % K
        return out


def _interleaved(a, b, rounds: int, block: int) -> tuple[np.ndarray, np.ndarray]:
    """Each side's block medians (us) over ``rounds`` pairs of ``block`` solves, the
    order within a pair alternating (``a``, ``b``: anything with ``block(n)``)."""
    med_a = np.empty(rounds)
    med_b = np.empty(rounds)
    with no_gc():
        for r in range(rounds):
            if r % 2 == 0:  # which goes first alternates
                ta, tb = a.block(block), b.block(block)
            else:
                tb, ta = b.block(block), a.block(block)
            med_a[r], med_b[r] = np.median(ta), np.median(tb)
    return med_a, med_b


def paired_growth(a: Replay, b: Replay, rounds: int, block: int = BLOCK) -> dict:
    """t(b.N) / t(a.N) over ``rounds`` interleaved pairs of ``block`` solves each:
    the median over pairs of (median of b's block) / (median of a's block), its 10th
    and 90th percentiles, both horizons' median block medians (us) and counts."""
    med_a, med_b = _interleaved(a, b, rounds, block)
    return {
        "from_N": a.N,
        "to_N": b.N,
        "rounds": int(rounds),
        "block": int(block),
        **_ratio_summary(med_b / med_a),
        "median_us_from": float(np.median(med_a)),
        "median_us_to": float(np.median(med_b)),
        "qps_from": len(a.qps),
        "qps_to": len(b.qps),
        "failed_solves": int(a.failures + b.failures),
    }


def _speedup_summary(med_o: np.ndarray, med_p: np.ndarray) -> dict:
    """t(peer) / t(ours) of the pairs' block medians, and both sides' medians (us)."""
    return {
        **_ratio_summary(med_p / med_o),
        "median_us_ours": float(np.median(med_o)),
        "median_us_peer": float(np.median(med_p)),
    }


def paired_speedup(ours: Replay, peer, rounds: int, block: int = BLOCK) -> dict:
    """t(peer) / t(ours): a QP-level row against a peer (``peer.block(n)``, e.g.
    :class:`~se23gen.bench.peers.server.PeerBlocks`) replaying the same QPs, over
    ``rounds`` interleaved pairs of ``block`` solves; the median ratio of the pairs'
    block medians, its 10th / 90th percentiles and both sides' median block medians."""
    med_o, med_p = _interleaved(ours, peer, rounds, block)
    return {
        "pairs": int(rounds),
        "block": int(block),
        **_speedup_summary(med_o, med_p),
        "failed_solves_ours": int(ours.failures),
        "failed_solves_peer": int(peer.failures),
    }


class _CallBlocks:
    """``block(n)``: one call of ``run()`` (its ns per step, in us); ``n`` is the run's."""

    def __init__(self, run) -> None:
        self.run = run

    def block(self, _n: int) -> np.ndarray:
        return np.asarray(self.run(), float) * 1e-3


class _FromStart:
    """``peer.block(n)`` from its sequence's start each time (a whole replay)."""

    def __init__(self, peer) -> None:
        self.peer = peer

    def block(self, n: int) -> np.ndarray:
        self.peer.next = 0
        return self.peer.block(n)


def paired_step_speedup(run_ours, peer, steps: int, pairs: int) -> dict:
    """t(peer) / t(ours) of the whole step: ``run_ours()`` replays the recording once
    through the generated step's C harness and returns its ns per step; ``peer``
    solves the same ``steps`` QPs once per pair (``peer.block(steps)``, from its
    sequence's start); ``pairs`` interleaved pairs, the ratio of each pair's medians,
    their median and 10th / 90th percentiles, both sides' median per-run medians."""
    med_o, med_p = _interleaved(_CallBlocks(run_ours), _FromStart(peer), pairs, steps)
    return {
        "pairs": int(pairs),
        "steps": int(steps),
        **_speedup_summary(med_o, med_p),
        "failed_solves_peer": int(peer.failures),
    }


# --------------------------------------------------------------------------------------
# The auto choice of the whole step, paired with the other solver
# --------------------------------------------------------------------------------------

#: pairs of whole-recording harness runs comparing the auto choice with the other solver.
STEP_PAIRS = 10


def paired_steps(run_chosen, run_other, pairs: int = STEP_PAIRS) -> dict:
    """t(chosen) / t(other) of two whole steps over ``pairs`` interleaved replays of the
    same recording: ``run_*()`` replays it once through one generated step's C harness
    and returns (ns per step, u); the ratio of each pair's medians, its median, 10th and
    90th percentiles, both steps' median per-run medians (us) and the largest
    difference of their inputs (the same controller, two solvers)."""
    ratios = np.empty(pairs)
    med_c = np.empty(pairs)
    med_o = np.empty(pairs)
    du = 0.0
    for r in range(pairs):
        if r % 2 == 0:  # which goes first alternates
            (nc, uc), (no, uo) = run_chosen(), run_other()
        else:
            (no, uo), (nc, uc) = run_other(), run_chosen()
        med_c[r], med_o[r] = np.median(nc) * 1e-3, np.median(no) * 1e-3
        ratios[r] = med_c[r] / med_o[r]
        du = max(du, float(np.max(np.abs(uc - uo))))
    return {
        "pairs": int(pairs),
        **_ratio_summary(ratios),
        "median_us_chosen": float(np.median(med_c)),
        "median_us_other": float(np.median(med_o)),
        "max_abs_du": du,
    }
