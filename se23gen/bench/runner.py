"""The orchestration of ``se23gen bench``: every row of one (config, N), the whole run, main.

:func:`bench_one` does, for one configuration at horizon N: the generated code
(:mod:`~se23gen.bench.library`), the closed-loop recording
(:mod:`~se23gen.bench.recording`), the rows of the whole step and the QPs the
step built (:mod:`~se23gen.bench.steps`), the QP-level rows of
:data:`~se23gen.bench.solvers.QP_ROWS` on those QPs and on the active-bound
set, the peer rows (:mod:`~se23gen.bench.peers`), then the tight reference
and every row's score (:mod:`~se23gen.bench.scoring`); :func:`bench_state_rows`
does the same for the state-row problem (:mod:`~se23gen.bench.state_rows`).  :func:`run` sets up
the peers' environments, calls it for every (config, N), adds the real-time
measurements (:mod:`~se23gen.bench.realtime`) and assembles the JSON document
(:mod:`~se23gen.bench.table`); :func:`main` prints the table and writes the JSON.
"""

from __future__ import annotations

import dataclasses
import os
import time
from functools import partial

import numpy as np

from se23gen import __version__
from se23gen.bench import paired
from se23gen.bench import rate_lag as rl
from se23gen.bench import state_rows as sr
from se23gen.bench.library import generated_dir, library_dir, with_solver
from se23gen.bench.options import BenchOptions, log, steps_at
from se23gen.bench.peers import (
    ACADOS_ROWS,
    PEER_ROWS,
    PEERS,
    PeerBlocks,
    PeerProblem,
    PeerSkip,
    ensure_peer_env,
    peer_inputs,
    peer_rows,
    serve_peer,
)
from se23gen.bench.realtime import realtime_factor, sim_subprocess
from se23gen.bench.recording import (
    QPSet,
    Recording,
    active_bound_set,
    du0_of_u,
    extract_qps,
    record_closed_loop,
)
from se23gen.bench.scoring import (
    active_bounds_entry,
    best_of_row,
    reference_solutions,
    scored_row,
    skipped_row,
)
from se23gen.bench.solvers import QP_ROWS, STATE_ROWS_SKIP, SolverContext
from se23gen.bench.steps import StepReplays, checked_harness, run_harness
from se23gen.bench.table import growth, machine, print_table, settings, targets, write_json
from se23gen.bench.timing import (
    RowData,
    merge_timings,
    quiet_stdout,
    run_qp_solver,
    spread_order,
)
from se23gen.exceptions import Se23genError

#: The computed row: the fastest right acados configuration at each (config, N).
ACADOS_BEST = "acados_best"
#: Row names of the JSON, in table order: the whole step from C and through ctypes,
#: the QP-level rows, the peers (``acados_best`` after the acados configurations).
ROW_NAMES = (
    "generated_c",
    "generated_ctypes",
    *(row.name for row in QP_ROWS),
    *ACADOS_ROWS,
    ACADOS_BEST,
    *(peer.name for peer in PEER_ROWS if peer.name not in ACADOS_ROWS),
)
#: The rows whose answers seed the certified polish of the reference (the last one
#: present wins: DAQP's answer where it ran, else the generated QP's, else the OCP
#: solver's, which covers every step at every N).
SEED_ROWS = ("ocp_riccati", "generated_qp_only", "daqp")
#: The row whose growth is also timed paired (se23gen.bench.paired): the Riccati solver.
PAIRED_ROW = "ocp_riccati"


def _step_rows(lib_dir, N: int, rec: Recording, opts: BenchOptions, tag: str, cfg=None):
    """([generated_c, generated_ctypes], the library's sizes, the QPs the step built, the
    C harness, its :class:`~se23gen.bench.steps.StepReplays`: the caller replays again
    after the QP rows and after the peers, then merges).

    Both rows are compared by du_0, which needs the QPs' rate boxes; their extras
    check that the replays agree (the harness with ctypes, ctypes with the QP replay)."""
    exe, sizes = checked_harness(lib_dir, N, opts.work, tag)
    log(f"{tag}: generated_c (C harness), generated_ctypes (replay 1 of {opts.step_replays})")
    replays = StepReplays(exe, lib_dir, rec, opts.work, tag, opts.step_replays)
    hr, c_row, ctypes_row = replays.first()
    qps, u_step = extract_qps(lib_dir, rec, cfg)
    du0_step = du0_of_u(u_step, rec, qps)
    c_row.U = du0_of_u(hr["u"], rec, qps)
    c_row.extra["max_abs_u_vs_ctypes"] = float(np.max(np.abs(hr["u"] - ctypes_row.U)))
    ctypes_row.U = du0_of_u(ctypes_row.U, rec, qps)
    ctypes_row.extra["max_abs_u_vs_qp_replay"] = float(np.max(np.abs(du0_step - ctypes_row.U)))
    return [c_row, ctypes_row], sizes, qps, exe, replays


def _replay_steps(replays, part: str, tag: str, row_replays=()) -> None:
    """The whole step's replays of one part of the section ("middle" or "last"), and as
    many timings again of the QP-level rows of ``row_replays``."""
    before = len(replays.c)
    getattr(replays, part)()
    if len(replays.c) > before:
        names = ", ".join(["generated_c", "generated_ctypes"] + [r.rd.name for r in row_replays])
        log(f"{tag}: {names} (replays {before + 1}..{len(replays.c)})")
        for r in row_replays:
            for _ in range(len(replays.c) - before):
                r.again()


def _qp_rows(
    ctx: SolverContext,
    qps: QPSet,
    aq: QPSet,
    budget_s: float,
    N: int,
    config: str,
    tag: str,
    state_rows: bool = False,
    replays: dict | None = None,
    row_replays: list | None = None,
) -> list[RowData | dict]:
    """Every row of QP_ROWS on the run's QPs and on the active-bound sequence, each
    timed with the same budget (warm rows in order, cold ones in spread order);
    ``state_rows``: the state-row problem's (``QPRow.make_rows``; rows without skipped);
    ``replays``: {sequence: Replay} receives fresh ``ocp_riccati`` solvers on light
    copies of the run's QPs ("run") and the active-bound sequence ("active") for the
    paired growth (:mod:`~se23gen.bench.paired`); ``row_replays`` receives the
    ``ocp_riccati`` row's :class:`_RowReplays` (it is timed again later in the section,
    as the whole step is)."""

    def order(solver, K):
        return np.arange(K) if solver.warm else spread_order(K)

    out: list[RowData | dict] = []
    for row in QP_ROWS:
        make = row.make_rows if state_rows else row.make
        if make is None:
            out.append(skipped_row(row.name, N, config, STATE_ROWS_SKIP))
            continue
        if row.max_N is not None and N > row.max_N:
            why = f"N = {N} > {row.max_N}: too slow for the bench's time budget (QPRow.max_N)"
            out.append(skipped_row(row.name, N, config, why))
            continue
        try:
            with quiet_stdout():
                solver = make(ctx, qps)
        except Exception as exc:  # noqa: BLE001 - a solver that cannot be set up is a skip
            if row.required:
                raise
            out.append(skipped_row(row.name, N, config, f"set-up failed: {exc}"))
            continue
        log(f"{tag}: {row.name}")
        with quiet_stdout():
            rd = run_qp_solver(solver, qps, order(solver, len(qps)), budget_s)
            if row.active_bounds and len(aq):
                # a fresh instance on the active-bound sequence, timed the same way
                a = row.make(ctx, aq)
                ra = run_qp_solver(a, aq, order(a, len(aq)), budget_s)
                rd.U_active, rd.active_idx, rd.active_times_us = ra.U, ra.idx, ra.times_us
            if replays is not None and row.name == PAIRED_ROW:
                for sequence, q in (("run", qps), ("active", aq)):
                    if len(q):
                        light = paired.light_qps(q)
                        replays[sequence] = paired.Replay(N, make(ctx, light), light)
        if row_replays is not None and row.name == PAIRED_ROW:
            active = partial(row.make, ctx, aq) if rd.active_times_us is not None else None
            row_replays.append(_RowReplays(rd, partial(make, ctx, qps), qps, active, aq))
        out.append(rd)
    return out


class _RowReplays:
    """A QP-level row timed again later in its section (the ``ocp_riccati`` row, whose
    targets are the bench's): fresh solvers replay exactly the steps the first timing
    did, on the run's QPs and on the active-bound sequence; :meth:`finish` sets each
    step's time to its median over every timing, as
    :class:`~se23gen.bench.steps.StepReplays` does for the whole step (the extras say
    ``replays``, ``replay_medians_us``, ``p99_pooled_us``, ``replays_identical``)."""

    def __init__(self, rd: RowData, make_run, qps: QPSet, make_active, aq: QPSet):
        self.rd, self.make_run, self.qps, self.make_active, self.aq = (
            rd, make_run, qps, make_active, aq,
        )  # fmt: skip
        self.run = [rd.times_us]
        self.active = [rd.active_times_us] if make_active is not None else []
        self.same = True

    def again(self) -> None:
        rd = self.rd
        with quiet_stdout():
            r = run_qp_solver(self.make_run(), self.qps, rd.idx, 0.0)
            self.same &= bool(np.array_equal(r.U, rd.U))
            self.run.append(r.times_us)
            if self.make_active is not None:
                a = run_qp_solver(self.make_active(), self.aq, _active_idx(rd, len(self.aq)), 0.0)
                self.same &= bool(np.array_equal(a.U, rd.U_active))
                self.active.append(a.times_us)

    def finish(self) -> None:
        rd = self.rd
        if self.active:
            rd.active_times_us = np.median(np.stack(self.active), axis=0)
        merge_timings(rd, np.stack(self.run), self.same)


def _active_idx(rd: RowData, m: int) -> np.ndarray:
    """The active-bound QPs ``rd.U_active`` answers (all of them, in order, by default)."""
    if rd.active_idx is not None:
        return rd.active_idx
    return np.arange(min(m, rd.U_active.shape[0]))


def _references(qps: QPSet, aq: QPSet, a_scale, by_name: dict, opts: BenchOptions, tag: str):
    """(U*, its info, U* of the active-bound QPs, its info) -- the last two None without
    active-bound QPs."""
    K = len(qps)
    seeds = np.full((K, qps.n), np.nan)
    for src in SEED_ROWS:
        rd = by_name.get(src)
        if rd is not None:
            seeds[rd.idx] = rd.U
    log(f"{tag}: tight reference of {K} QPs")
    Ustar, ref_info = reference_solutions(qps, seeds, opts.reference_budget_s, opts.workers)
    if not len(aq):
        return Ustar, ref_info, None, None
    log(f"{tag}: tight reference of {len(aq)} active-bound QPs")
    a_seeds = np.full((len(aq), qps.n), np.nan)
    for src in SEED_ROWS:
        rd = by_name.get(src)
        if rd is not None and rd.U_active is not None:
            a_seeds[_active_idx(rd, len(aq))] = rd.U_active
    Ua, a_ref = reference_solutions(aq, a_seeds, opts.reference_budget_s, opts.workers)
    a_ref["scale_min"] = float(np.min(a_scale))
    a_ref["scale_max"] = float(np.max(a_scale))
    return Ustar, ref_info, Ua, a_ref


def _active_bounds_of(Ua, aq: QPSet, a_ref):
    """A row's ``active_bounds`` on the active-bound sequence (None: not run there)."""

    def entry(r: RowData):
        if r.U_active is None or a_ref is None:
            return None
        idx = _active_idx(r, len(aq))
        return active_bounds_entry(r.U_active, Ua, aq, idx, r.active_times_us)

    return entry


def _scored_rows(rows, N: int, config: str, Ustar, qps: QPSet, active_of) -> list:
    """The JSON rows, scored (``active_of(RowData)``: the row's ``active_bounds``, or
    None), with their speed-up over the Python reference, in table order."""
    out = []
    for r in rows:
        if isinstance(r, dict):
            out.append(r)
            continue
        row = scored_row(r, N, config, Ustar, qps)
        act = active_of(r)
        if act is not None:
            row["active_bounds"] = act
        out.append(row)
    if any(r["name"] in ACADOS_ROWS for r in out):
        out.append(best_of_row(out, ACADOS_ROWS, ACADOS_BEST, N, config))
    by = {r["name"]: r for r in out}
    py_med = (by.get("python_reference") or {}).get("median_us")
    for r in out:
        if r.get("median_us") and py_med:
            r["speedup_vs_python"] = py_med / r["median_us"]
    order = {n: i for i, n in enumerate(ROW_NAMES)}
    out.sort(key=lambda r: order.get(r["name"], 99))
    return out


def bench_one(
    config: str, N: int, opts: BenchOptions, envs: dict, replays: dict | None = None
) -> tuple[list[dict], dict]:
    """Every row of one configuration at horizon N; (rows, info).  ``replays`` (a dict)
    receives this horizon's ``ocp_riccati`` replays by sequence (see :func:`_qp_rows`)."""
    lib_dir, cfg, origin = library_dir(config, N, opts.work)
    return _bench_problem(config, config, cfg, lib_dir, origin, N, opts.steps, opts, envs, replays)


def bench_rate_lag(
    config: str, N: int, opts: BenchOptions, envs: dict, replays: dict | None = None
) -> tuple[list[dict], dict]:
    """The rows of the rate-lag problem of one configuration at horizon N (rows, info):
    ``config`` with the rate loop in its model (:mod:`~se23gen.bench.rate_lag`), flown
    and replayed as :func:`bench_one` does, on ``--lag-steps`` steps; its rows'
    ``config`` is ``CONFIG+lag``."""
    _, base, _ = library_dir(config, N, opts.work)
    cfg = rl.lag_config(base)
    lib_dir, origin = generated_dir(cfg, opts.work)
    label = rl.problem_label(config)
    return _bench_problem(config, label, cfg, lib_dir, origin, N, opts.lag_steps, opts, envs,
                          replays)  # fmt: skip


def _bench_problem(
    config: str, label: str, cfg, lib_dir, origin: str, N: int, steps: int,
    opts: BenchOptions, envs: dict, replays: dict | None,
) -> tuple[list[dict], dict]:  # fmt: skip
    """The rows of ``cfg`` (generated in ``lib_dir``) at horizon N, labelled ``label``:
    the closed loop on the `paper` circle, the whole step, the QP-level rows on its QPs
    and the active-bound sequence, the peers, the tight reference; the auto choice when
    ``label`` is the packaged ``config`` itself."""
    from se23gen import build

    tag = f"{label}-n{N}"
    t_start = time.perf_counter()
    build.ensure_built(lib_dir)
    steps = steps_at(steps, N)
    log(f"{tag}: {origin}; recording {steps} closed-loop steps")
    rec = record_closed_loop(lib_dir, steps, opts.seed)
    rows, sizes, qps, exe, steps_replays = _step_rows(lib_dir, N, rec, opts, tag, cfg)
    auto = _auto_choice(config, cfg, exe, sizes, N, rec, opts, tag) if label == config else None
    aq, a_idx, a_scale = active_bound_set(qps, opts.active_qps)
    ctx = SolverContext(cfg=cfg, lib_dir=lib_dir, sizes=sizes, rec=rec, work=opts.work)
    again: list = []
    rows += _qp_rows(ctx, qps, aq, opts.row_budget_s, N, label, tag, replays=replays,
                     row_replays=again)  # fmt: skip
    _replay_steps(steps_replays, "middle", tag, again)
    if envs:
        rows += peer_rows(cfg, label, rec, qps, opts, envs, tag, (aq, a_idx))
    _replay_steps(steps_replays, "last", tag, again)
    steps_replays.finish(rows[0], rows[1])
    for r in again:
        r.finish()
    by_name = {r.name: r for r in rows if isinstance(r, RowData)}
    Ustar, ref_info, Ua, a_ref = _references(qps, aq, a_scale, by_name, opts, tag)
    out = _scored_rows(rows, N, label, Ustar, qps, _active_bounds_of(Ua, aq, a_ref))
    problem = PeerProblem(cfg, rec, qps, aq, a_idx)
    _pair_with_best(out, problem, opts, envs, tag, _whole_step(exe, rec, opts, tag), replays)
    info = {
        "config": label,
        "N": N,
        "library": origin,
        "steps_recorded": len(rec),
        "reference": ref_info,
        "active_bound_qps": a_ref,
        "auto_choice": auto,
        "wall_s": time.perf_counter() - t_start,
    }
    if label != config:
        info["rate_lag"] = {"nx": cfg.nx, "rate_time_constant_s": cfg.params.rate_time_constant}
    return out, info


def _auto_choice(
    config: str, cfg, exe, sizes, N: int, rec: Recording, opts: BenchOptions, tag: str
):
    """At the packaged horizon of a ``[qp] solver = "auto"`` config (where
    :func:`~se23gen.bench.library.library_dir` gives the packaged config itself): its
    chosen step (the harness ``exe`` of the step rows) against the same config generated
    with the other solver, paired
    (:func:`~se23gen.bench.paired.paired_steps`); None elsewhere or with
    ``--paired-rounds 0``."""
    from se23gen import build

    if not opts.paired_rounds or cfg.qp.solver != "auto" or cfg.name != config:
        return None
    chosen = sizes.get("qp_solver")
    other = {"riccati": "condensed", "condensed": "riccati"}.get(chosen)
    if other is None:
        return None
    other_dir, _ = generated_dir(with_solver(cfg, other), opts.work)
    build.ensure_built(other_dir)
    other_tag = f"{cfg.name}-{other}"
    exe_o, _ = checked_harness(other_dir, N, opts.work, other_tag)
    log(f"{tag}: the auto choice ({chosen}) against {other}, {paired.STEP_PAIRS} paired runs")

    def replay(harness, t):
        def once():
            h = run_harness(harness, rec, opts.work, t)
            return h["ns"], h["u"]

        return once

    p = paired.paired_steps(replay(exe, tag), replay(exe_o, other_tag))
    return {"chosen": chosen, "other": other, "N": N, **p}


def bench_state_rows(
    config: str, N: int, opts: BenchOptions, envs: dict, replays: dict | None = None
):
    """The rows of the state-row problem of one configuration at horizon N (rows, info):
    ``config`` plus the tube of :mod:`~se23gen.bench.state_rows`, flown on its own
    recording; the rows' ``config`` is ``CONFIG+tube`` and their ``active_bounds`` is
    their score and time on the QPs with an active state row; ``replays`` as
    :func:`bench_one`'s (the run's QPs only)."""
    from se23gen import build
    from se23gen.bench.peers.stage_data import stage_params
    from se23gen.controllers.mpc import _state_rows

    label = sr.problem_label(config)
    tag = f"{config}-tube-n{N}"
    t_start = time.perf_counter()
    _, base, _ = library_dir(config, N, opts.work)
    cfg = sr.tube_config(base)
    lib_dir, origin = generated_dir(cfg, opts.work)
    build.ensure_built(lib_dir)
    steps = steps_at(opts.state_steps, N)
    where = f"{sr.TRAJECTORY} ({sr.SCENARIO}, estimator {sr.ESTIMATOR})"
    log(f"{tag}: {origin}; recording {steps} steps of {where}")
    flown = record_closed_loop(
        lib_dir, steps + sr.EXTRA_STEPS, opts.seed, sr.scenario(), sr.TRAJECTORY
    )
    window = sr.binding_window(flown, steps)
    rec = sr.trimmed(flown, window)
    rows, sizes, qps, exe, steps_replays = _step_rows(lib_dir, N, rec, opts, tag)
    none = active_bound_set(qps, 0)[0]
    ctx = SolverContext(cfg=cfg, lib_dir=lib_dir, sizes=sizes, rec=rec, work=opts.work)
    budget = min(opts.row_budget_s, sr.STATE_ROW_BUDGET_S)
    again: list = []
    rows += _qp_rows(ctx, qps, none, budget, N, label, tag, state_rows=True, replays=replays,
                     row_replays=again)  # fmt: skip
    _replay_steps(steps_replays, "middle", tag, again)
    if envs:
        popts = dataclasses.replace(opts, row_budget_s=budget)
        rows += peer_rows(cfg, label, rec, qps, popts, envs, tag)
    _replay_steps(steps_replays, "last", tag, again)
    steps_replays.finish(rows[0], rows[1])
    for r in again:
        r.finish()
    seed_row = next((r for r in rows if isinstance(r, RowData) and r.name == "ocp_riccati"), None)
    seeds = None
    if seed_row is not None:
        seeds = np.full((len(qps), qps.n), np.nan)
        seeds[seed_row.idx] = seed_row.U
    log(f"{tag}: tight reference of {len(qps)} QPs with the state rows")
    rows_ocp = _state_rows(cfg.qp.state_bounds, N, cfg.nx)
    stage = stage_params(cfg, rec)
    Ustar, ref_info, act = sr.reference_with_rows(
        qps, rows_ocp, stage, seeds, opts.reference_budget_s, opts.workers
    )
    out = _scored_rows(rows, N, label, Ustar, qps, sr.active_rows_entry(Ustar, qps, act))
    pairing = dataclasses.replace(opts, row_budget_s=budget)
    _pair_with_best(out, PeerProblem(cfg, rec, qps), pairing, envs, tag,
                    _whole_step(exe, rec, opts, tag), replays)  # fmt: skip
    info = {
        "config": label,
        "N": N,
        "library": origin,
        "steps_recorded": len(rec),
        "reference": ref_info,
        "active_bound_qps": None,
        "state_rows": {
            **sr.describe(cfg),
            "recorded_steps": [window.start, window.stop],
            "row_budget_s": budget,
        },
        "wall_s": time.perf_counter() - t_start,
    }
    return out, info


def _whole_step(exe, rec: Recording, opts: BenchOptions, tag: str):
    """One replay of ``rec`` through the harness ``exe``: ns per step (paired runs)."""

    def once() -> np.ndarray:
        return run_harness(exe, rec, opts.work, tag)["ns"]

    return once


def _pair_with_best(
    out: list[dict], problem: PeerProblem, opts: BenchOptions, envs: dict, tag: str,
    whole_step, replays: dict | None,
) -> None:  # fmt: skip
    """``acados_best`` timed in turn with the generated code (:mod:`~se23gen.bench.peers.
    server`): its configuration on the run's QPs (and the one fastest on the
    active-bound sequence there) rebuilt in ``--serve`` mode, then
    :func:`~se23gen.bench.paired.paired_speedup` of the ``ocp_riccati`` replays of
    ``replays`` against it per sequence, and :func:`~se23gen.bench.paired.
    paired_step_speedup` of the whole step (``whole_step()``) on the run; into the
    ``acados_best`` row's ``paired`` ({row: entry} / {row: {sequence: entry}}, with
    ``skipped`` reasons).  Nothing without peers or with ``--paired-rounds 0``."""
    best = next((r for r in out if r["name"] == ACADOS_BEST and r.get("best_of")), None)
    py = (envs.get("acados") or (None,))[0]
    if best is None or py is None or not opts.paired_rounds:
        return
    by = {r["name"]: r for r in out}
    ours = replays or {}
    wanted = {"run": best["best_of"]}
    a_best = (best.get("active_bounds") or {}).get("best_of")
    if a_best and "active" in ours:
        wanted["active"] = a_best
    paired_: dict = {}
    for name in dict.fromkeys(wanted.values()):
        peer = next(p for p in PEER_ROWS if p.name == name)
        cond_n = by[name].get("qp_solver_cond_N")
        sequences = [sq for sq, n in wanted.items() if n == name]
        log(f"{tag}: {name} served, paired with {PAIRED_ROW} ({', '.join(sequences)})"
            + (" and generated_c" if "run" in sequences else ""))  # fmt: skip
        try:
            inputs = peer_inputs(peer, problem, opts.row_budget_s)
            with serve_peer(peer, py, inputs, opts.work, tag, cond_n) as server:
                for sequence in sequences:
                    mine = ours.get(sequence)
                    if mine is not None:
                        blocks = PeerBlocks(server, sequence, len(mine.qps))
                        e = paired.paired_speedup(mine, blocks, opts.paired_rounds)
                        paired_.setdefault(PAIRED_ROW, {})[sequence] = {"peer": name, **e}
                    if sequence == "run":
                        K = len(problem.qps)
                        whole = PeerBlocks(server, "run", K)
                        e = paired.paired_step_speedup(whole_step, whole, K, paired.STEP_PAIRS)
                        paired_["generated_c"] = {"peer": name, **e}
        except (Se23genError, PeerSkip) as exc:
            paired_.setdefault("skipped", {})[name] = str(exc)
            log(f"{tag}: pairing with {name} skipped: {exc}")
    best["paired"] = paired_


def _paired_horizons(opts: BenchOptions) -> tuple:
    """The two largest horizons, whose ``ocp_riccati`` growth is also timed paired."""
    return tuple(sorted(set(opts.horizons))[-2:]) if len(set(opts.horizons)) >= 2 else ()


def _pair(replays: dict, opts: BenchOptions, into: dict) -> None:
    """The paired growth (:func:`~se23gen.bench.paired.paired_growth`) of every
    (config, sequence) kept at both paired horizons, into ``into[config][sequence]``."""
    for (config, sequence), by_N in replays.items():
        if len(by_N) < 2:
            continue
        a, b = (by_N[N] for N in sorted(by_N)[-2:])
        log(f"{config}: paired growth of {PAIRED_ROW}, {sequence}, N = {a.N} -> {b.N}")
        into.setdefault(config, {})[sequence] = paired.paired_growth(a, b, opts.paired_rounds)


def _peer_environments(opts: BenchOptions) -> tuple[dict, dict]:
    """(envs: name -> (python or None, info), the document's ``peers``)."""
    if opts.skip_peers:
        peers_info = {n: {"status": "skipped", "reason": "--skip-peers"} for n in PEERS}
        envs = {n: (None, {"reason": "--skip-peers"}) for n in PEERS}
        return envs, peers_info
    envs: dict = {}
    peers_info: dict = {}
    for name in PEERS:
        log(f"peer environment {name} (install limit {opts.peer_install_timeout_s:g} s)")
        py, info = ensure_peer_env(name, opts.work, opts.peer_install_timeout_s)
        envs[name] = (py, info)
        peers_info[name] = {"status": "ok" if py else "skipped", **info}
        if py is None:
            log(f"{name}: skipped: {info['reason']}")
    return envs, peers_info


def _add_realtime(doc: dict, opts: BenchOptions) -> None:
    """The document's ``realtime_factor``, ``realtime`` and ``sim_subprocess``."""
    if opts.realtime_duration_s > 0:
        log(f"real-time factor: {opts.realtime_duration_s:g} s paper circle, C backend")
        rt = realtime_factor(opts.realtime_duration_s, opts.seed, opts.work)
        doc["realtime_factor"] = rt["realtime_factor"]
        doc["realtime"] = rt
    else:
        doc["realtime_factor"] = None
    if opts.sim_duration_s > 0:
        log(f"se23gen sim --backend c --duration {opts.sim_duration_s:g} as a subprocess")
        doc["sim_subprocess"] = sim_subprocess(opts.sim_duration_s)


def run(opts: BenchOptions) -> dict:
    """The whole benchmark; returns the JSON document."""
    t0 = time.perf_counter()
    opts.work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    envs, peers_info = _peer_environments(opts)
    results: list[dict] = []
    runs: list[dict] = []
    pairs: dict = {}
    paired_at = _paired_horizons(opts) if opts.paired_rounds else ()

    def problem(bench, config: str, label: str, horizons) -> None:
        """Every horizon of one problem (``bench``: :func:`bench_one` or
        :func:`bench_state_rows`), then the paired growth of its two largest."""
        replays: dict = {}
        for N in horizons:
            keep: dict = {}  # this horizon's ocp_riccati replays (paired with acados_best)
            rows, info = bench(config, N, opts, envs, keep)
            results.extend(rows)
            runs.append(info)
            for sequence, r in keep.items():
                if N in paired_at:
                    replays.setdefault((label, sequence), {})[N] = r
        _pair(replays, opts, pairs)

    for config in opts.configs:
        problem(bench_one, config, config, opts.horizons)
        tube_horizons = opts.horizons if opts.state_steps else ()
        problem(bench_state_rows, config, sr.problem_label(config), tube_horizons)
        lag_horizons = opts.horizons if opts.lag_steps else ()
        problem(bench_rate_lag, config, rl.problem_label(config), lag_horizons)
    doc: dict = {"results": results, "growth": growth(results), "paired_growth": pairs}
    _add_realtime(doc, opts)
    doc["runs"] = runs  # the targets read its auto choices
    doc["targets"] = targets(results, doc)
    doc["peers"] = peers_info
    doc["settings"] = settings(opts)
    doc["machine"] = {**machine(), "loadavg_start": load0, "loadavg_end": os.getloadavg()}
    doc["se23gen"] = __version__
    doc["wall_s"] = time.perf_counter() - t0
    return doc


def main(argv_opts: BenchOptions, json_path: str | None = None) -> int:
    """Run, print the table, write the JSON; 0 (the numbers are reported, not asserted)."""
    doc = run(argv_opts)
    print_table(doc)
    if json_path:
        p = write_json(doc, json_path)
        print(f"wrote {p}")
    return 0
