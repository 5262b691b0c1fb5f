"""Accuracy: the tight reference U* of every QP, and the scores of a row against it.

**The reference.**  Every row's answer is compared with the tight reference U*
of the same QP: :func:`se23gen.controllers.mpc.solve_box_qp` with
``tight=True, polish=True`` (Clarabel at 1e-12, polished on its active set and
certified by the KKT conditions).  Where that takes more than
``reference_budget_s`` of wall time (N = 100: 0.3-0.5 s a QP), it runs on as
many steps as fit, spread evenly over the run, and the other steps take the
same KKT-certified active-set polish
(:func:`se23gen.qp_reference.active_set_polish`) seeded from DAQP's
answer; a step whose polish is not certified gets the tight solve too, and the
JSON reports how many steps took which path and the largest difference
between the two where both ran (:func:`reference_solutions`).

**The scores.**  ``max_err`` is max over steps and entries of |U - U*| /
(ub - lb) (the generated step and its ctypes call return u, i.e. du_0 =
(f_r - f, dR w_r - w), so their rows compare du_0); ``bound_violation`` the
largest excursion outside [lb, ub] relative to the same range.  A row is
``wrong`` when max_err > ERR_TOL (1e-6), a bound is violated by more than
BOUND_TOL (1e-9) of its range, or an answer is not finite; ``wrong_steps``
counts the steps (:func:`score`).

**Active bounds.**  The circle's QPs may have no active bound at all (then
every exact solver agrees and the accuracy column says little about
constraint handling).  So the first ``active_qps`` recorded QPs are also
solved as a sequence with the initial error scaled until input bounds bind
on every one
(:func:`se23gen.bench.recording.active_bound_set`), timed as the run is;
every QP-level row and peer reports ``active_bounds`` = {median_us, p99_us,
steps, qps, max_err, bound_violation, wrong, wrong_steps, nonfinite_steps}
against the tight reference of those QPs, and the table's verdict names both.

:func:`scored_row` is a row's JSON entry,
:func:`active_bounds_entry` its ``active_bounds`` part, :func:`skipped_row`
the entry of a row that could not run, :func:`best_of_row` a computed row: the
fastest right row of a group (``acados_best``: the fastest acados
configuration at that N, which the targets compare with).
"""

from __future__ import annotations

import math
import time

import numpy as np

from se23gen.bench.options import BOUND_TOL, ERR_TOL
from se23gen.bench.recording import QPSet
from se23gen.bench.timing import RowData, spread_order

# --------------------------------------------------------------------------------------
# The tight reference
# --------------------------------------------------------------------------------------

#: The QPs (and polish seeds) the forked workers of _map read: set by
#: reference_solutions for its duration, so that only step indices cross processes.
_REF_DATA: dict = {}


def _tight_one(i: int):
    from se23gen.controllers.mpc import solve_box_qp

    d = _REF_DATA
    r = solve_box_qp(d["H"][i], d["g"][i], d["lb"][i], d["ub"][i], tight=True, polish=True)
    U = r.U if r.usable else np.full(d["g"].shape[1], np.nan)
    return U, bool(r.kkt_certified)


def certified_polish(H, g, lb, ub, seed) -> np.ndarray | None:
    """The KKT-certified active-set polish of se23gen.controllers.mpc (as solve_box_qp
    runs it, on the problem scaled by 1 / max diag H), seeded with the active set of
    ``seed``; None when it is not certified (or unavailable)."""
    from se23gen.qp_reference import active_set_polish as polish

    if seed is None or not np.all(np.isfinite(seed)):
        return None
    s = float(np.max(np.abs(np.diag(H))))
    s = s if (math.isfinite(s) and s > 0) else 1.0
    span = np.maximum(ub - lb, 1e-300)
    act_lo = seed <= lb + 1e-9 * span
    act_up = (seed >= ub - 1e-9 * span) & ~act_lo
    try:
        U, ok, _ = polish(H / s, g / s, lb, ub, act_lo, act_up)
    except Exception:  # noqa: BLE001 - any failure means: not certified
        return None
    return np.asarray(U, float) if ok else None


def _polish_one(i: int):
    d = _REF_DATA
    seed = d["seeds"][i] if d["seeds"] is not None else None
    return certified_polish(d["H"][i], d["g"][i], d["lb"][i], d["ub"][i], seed)


def _map(fn, items, workers: int, budget_s: float = 0.0, min_items: int = 0):
    """[fn(i) for i in items] on ``workers`` forked processes, in order; with a budget,
    stops once ``budget_s`` s of wall time have passed (after ``min_items``)."""
    items = list(items)
    t0 = time.perf_counter()

    def over(done: int) -> bool:
        return budget_s > 0 and done >= min_items and time.perf_counter() - t0 > budget_s

    out = []
    pool = None
    if workers > 1 and len(items) >= 8:
        import multiprocessing as mp

        try:
            pool = mp.get_context("fork").Pool(workers)
        except (ValueError, OSError):
            pool = None
    if pool is None:
        for i in items:
            out.append(fn(i))
            if over(len(out)):
                break
        return out
    try:
        chunk = 1 if budget_s > 0 else max(1, len(items) // (8 * workers))
        for r in pool.imap(fn, items, chunksize=chunk):
            out.append(r)
            if over(len(out)):
                break
    finally:
        pool.terminate()
        pool.join()
    return out


def _polish_elsewhere(qps: QPSet, Ustar, from_tight, workers: int):
    """The certified polish of every seeded QP: U* where no tight solve ran (filled into
    ``Ustar``), a cross-check where one did.  (largest polish-vs-tight difference,
    steps the polish resolved, steps left for a tight solve)."""
    check = 0.0
    n_cert = 0
    fallback = []
    all_idx = np.arange(len(qps))
    pol = _map(_polish_one, all_idx, workers)
    span = np.maximum(qps.ub - qps.lb, 1e-300)
    for i, U in zip(all_idx, pol):
        if from_tight[i]:
            if U is not None and np.all(np.isfinite(Ustar[i])):
                check = max(check, float(np.max(np.abs(U - Ustar[i]) / span[i])))
            continue
        if U is None:
            fallback.append(i)
        else:
            Ustar[i] = U
            n_cert += 1
    return check, n_cert, fallback


def reference_solutions(
    qps: QPSet, seeds: np.ndarray | None, budget_s: float, workers: int = 2
) -> tuple[np.ndarray, dict]:
    """U* (K, n) of every QP and how it was obtained (see the module docstring).

    ``budget_s``: wall seconds of tight solves (spread over the steps) before the
    others take the certified polish from ``seeds`` (0, or no seeds: all tight)."""
    global _REF_DATA
    K, n = len(qps), qps.n
    _REF_DATA = {"H": qps.H, "g": qps.g, "lb": qps.lb, "ub": qps.ub, "seeds": seeds}
    t0 = time.perf_counter()
    try:
        # Tight solves in spread order until the (wall) budget is spent; without
        # seeds for the certified polish, every QP gets one.
        order = spread_order(K)
        limit = budget_s if seeds is not None else 0.0
        tight = _map(_tight_one, order, workers, limit, min(K, 20))
        tight_idx = order[: len(tight)]
        est = (time.perf_counter() - t0) * min(workers, 2) / max(1, len(tight))
        Ustar = np.full((K, n), np.nan)
        from_tight = np.zeros(K, dtype=bool)
        uncertified = 0
        for i, (U, cert) in zip(tight_idx, tight):
            Ustar[i] = U
            from_tight[i] = True
            uncertified += int(not cert)
        check, n_cert, fallback = 0.0, 0, []
        if seeds is not None:
            check, n_cert, fallback = _polish_elsewhere(qps, Ustar, from_tight, workers)
        for i, (U, cert) in zip(fallback, _map(_tight_one, fallback, workers)):
            Ustar[i] = U
            uncertified += int(not cert)
    finally:
        _REF_DATA = {}
    span = np.maximum(qps.ub - qps.lb, 1e-300)
    with np.errstate(invalid="ignore"):
        near = (Ustar <= qps.lb + 1e-9 * span) | (Ustar >= qps.ub - 1e-9 * span)
    info = {
        "method": "solve_box_qp(tight=True, polish=True) (Clarabel 1e-12 + KKT-certified polish); "
        "elsewhere the same certified polish seeded from DAQP's answer",
        "tight_steps": int(len(tight_idx) + len(fallback)),
        "certified_polish_steps": int(n_cert),
        "tight_not_kkt_certified": int(uncertified),
        "max_polish_vs_tight": float(check),
        "unresolved_steps": int(np.count_nonzero(~np.all(np.isfinite(Ustar), axis=1))),
        "active_bound_steps": int(np.count_nonzero(np.any(near, axis=1))),
        "active_first_input_steps": int(np.count_nonzero(np.any(near[:, :4], axis=1))),
        "tight_ms_per_qp": est * 1e3,
        "wall_s": time.perf_counter() - t0,
    }
    return Ustar, info


# --------------------------------------------------------------------------------------
# The scores
# --------------------------------------------------------------------------------------


def accuracy(U, Ustar, lb, ub) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step: (max |U - U*| / (ub - lb), max bound excursion / (ub - lb), finite).

    All arrays are (steps, m) (m = 4N, or 4 for du_0); a non-finite U gives
    err = viol = inf and finite = False.  Steps without a reference (U* not
    finite) give err = nan.
    """
    U = np.atleast_2d(np.asarray(U, float))
    Us = np.atleast_2d(np.asarray(Ustar, float))
    lb = np.atleast_2d(np.asarray(lb, float))
    ub = np.atleast_2d(np.asarray(ub, float))
    span = ub - lb
    span = np.where(span > 0, span, 1.0)
    finite = np.all(np.isfinite(U), axis=1)
    with np.errstate(invalid="ignore"):
        err = np.max(np.abs(U - Us) / span, axis=1)
        viol = np.max(np.maximum(np.maximum(lb - U, U - ub), 0.0) / span, axis=1)
    err = np.where(finite, err, np.inf)
    viol = np.where(finite, viol, np.inf)
    noref = ~np.all(np.isfinite(Us), axis=1)
    err = np.where(noref & finite, np.nan, err)
    return err, viol, finite


def score(U, Ustar, lb, ub) -> dict:
    """max_err, bound_violation, wrong, wrong_steps of a row's answers (see accuracy)."""
    err, viol, finite = accuracy(U, Ustar, lb, ub)
    with np.errstate(invalid="ignore"):
        bad = (~finite) | (err > ERR_TOL) | (viol > BOUND_TOL)
    fe = err[np.isfinite(err)]
    fv = viol[np.isfinite(viol)]
    return {
        "max_err": float(np.max(fe)) if fe.size else float("nan"),
        "bound_violation": float(np.max(fv)) if fv.size else float("nan"),
        "wrong": bool(np.any(bad)),
        "wrong_steps": int(np.count_nonzero(bad)),
        "nonfinite_steps": int(np.count_nonzero(~finite)),
        "unreferenced_steps": int(np.count_nonzero(np.isnan(err))),
    }


def scored_row(rd: RowData, N: int, config: str, Ustar, qps: QPSet) -> dict:
    """The JSON row of ``rd``: its times, its score against U* on the steps it did, and
    what it says of itself (``active_bounds`` is None until the caller scores those)."""
    idx = rd.idx
    if rd.du0_only:
        sc = score(rd.U, Ustar[idx, :4], qps.lb[idx, :4], qps.ub[idx, :4])
    else:
        sc = score(rd.U, Ustar[idx], qps.lb[idx], qps.ub[idx])
    t = rd.times_us
    row = {
        "name": rd.name,
        "N": int(N),
        "median_us": float(np.median(t)),
        "p99_us": float(np.percentile(t, 99)),
        "max_err": sc["max_err"],
        "config": config,
        "steps": int(t.size),
        "mean_us": float(np.mean(t)),
        "max_us": float(np.max(t)),
        **{k: v for k, v in sc.items() if k != "max_err"},
        "compared": "du_0 (the applied input)" if rd.du0_only else "U (all N inputs)",
        "timing": rd.timing,
    }
    if rd.iterations is not None and rd.iterations.size:
        row["iterations_median"] = float(np.median(rd.iterations))
        row["iterations_max"] = int(np.max(rd.iterations))
    if rd.solver_ok is not None and rd.solver_ok.size:
        row["solver_reported_ok_steps"] = int(np.count_nonzero(rd.solver_ok))
    if rd.note:
        row["note"] = rd.note
    row.update(rd.extra)
    row["active_bounds"] = None
    return row


def active_bounds_entry(U, Ustar, aq: QPSet, idx=None, times_us=None) -> dict:
    """A row's ``active_bounds``: its score on the active-bound QPs ``idx`` it answered
    (default all), and its median / p99 / steps there when it was timed."""
    idx = np.arange(len(aq)) if idx is None else np.asarray(idx)
    sc = score(U, Ustar[idx], aq.lb[idx], aq.ub[idx])
    timed = {}
    if times_us is not None and len(times_us):
        t = np.asarray(times_us, float)
        timed = {
            "median_us": float(np.median(t)),
            "p99_us": float(np.percentile(t, 99)),
            "steps": int(t.size),
        }
    return {
        **timed,
        "qps": int(idx.size),
        "max_err": sc["max_err"],
        "bound_violation": sc["bound_violation"],
        "wrong": sc["wrong"],
        "wrong_steps": sc["wrong_steps"],
        "nonfinite_steps": sc["nonfinite_steps"],
    }


def skipped_row(name: str, N: int, config: str, reason: str) -> dict:
    """The JSON row of a row that did not run, and why."""
    return {
        "name": name,
        "N": int(N),
        "median_us": None,
        "p99_us": None,
        "max_err": None,
        "config": config,
        "steps": 0,
        "wrong": None,
        "skipped": reason,
    }


def best_of_row(rows: list[dict], names, name: str, N: int, config: str) -> dict:
    """The computed row ``name``: a copy of the row of ``names`` with the lowest median
    among those that ran and are right on the run, with ``best_of`` naming it and
    ``candidates`` every one's median (None: skipped or wrong on the run), and as
    ``active_bounds`` that of the row fastest on the active-bound sequence (its own
    ``best_of``); a skipped row when none qualifies.  A row wrong only on a few
    active-bound QPs still competes (its ``active_bounds.wrong`` says so): acados at
    its default HPIPM tolerances leaves 1-4 of 2000 of them 2-3e-6 of the range off,
    and the fastest acados is the stricter peer to be measured against."""
    cands = {}
    for r in rows:
        if r["name"] not in names:
            continue
        right = r.get("median_us") is not None and r.get("wrong") is False
        cands[r["name"]] = r["median_us"] if right else None
    ok = {k: v for k, v in cands.items() if v is not None}
    if not ok:
        out = skipped_row(name, N, config, f"no right row among {', '.join(names)}")
        out["candidates"] = cands
        return out
    best = min(ok, key=ok.get)
    src = next(r for r in rows if r["name"] == best)
    out = {k: v for k, v in src.items() if k not in ("peer",)}
    out.update(name=name, best_of=best, candidates=cands)
    # with active bounds, the fastest there (it may be another configuration)
    act = {
        r["name"]: r["active_bounds"]
        for r in rows
        if r["name"] in ok and (r.get("active_bounds") or {}).get("median_us") is not None
    }
    if act:
        a = min(act, key=lambda k: act[k]["median_us"])
        out["active_bounds"] = {**act[a], "best_of": a}
    return out
