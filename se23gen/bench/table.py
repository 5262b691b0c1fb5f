"""The bench's report: the JSON document's parts besides the rows, and the readable table.

* :func:`targets` -- the project's targets (``generated_c`` N = 10 median <=
  10 us, the generated QP no slower than DAQP's, >= 4x faster than acados at
  N = 10, >= 3x faster than ``acados_best`` -- the fastest right acados
  configuration -- at every N, with and without active bounds, >= 20x real
  time, ``se23gen sim`` under 3.5 s, the generated rows right; on the
  state-row problem ``NAME+tube``: >= 3x faster than its ``acados_best`` with
  and without active state rows, ``generated_c`` N = 50 <= 200 us with them and
  <= 60 us with no active constraint), each ``{target, value, limit, met}``;
* :func:`growth` -- each row's growth ratio t(N_max) / t(N_prev) of the two
  largest horizons of the run (t(100) / t(50) by default), median and p99,
  also with active bounds; the targets hold ``ocp_riccati``'s to <= 2.3, and also
  its *paired* growth (the document's ``paired_growth``, :mod:`se23gen.bench.paired`:
  the two horizons timed interleaved, which this VM's drift cannot split) and, at the
  packaged horizon of an ``auto`` config, the chosen step no slower than the other
  solver's, paired (``runs[].auto_choice``);
* :func:`machine` and :func:`settings` -- what ran, where;
* :func:`verdict` -- a row's last column: ``ok``, ``WRONG on the run`` and / or
  ``WRONG with active bounds`` (with the counts), or ``skipped: why``;
* :func:`print_table` -- the table, then the real-time lines, the peers, the
  reference of every run and the targets;
* :func:`write_json` -- the document as JSON (NaN allowed).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

from se23gen.bench.options import BOUND_TOL, ERR_TOL, steps_at

#: The rows of the project's generated code, which must be right.
GENERATED_ROWS = ("generated_c", "generated_ctypes", "generated_qp_only", "ocp_riccati")

# --------------------------------------------------------------------------------------
# The document
# --------------------------------------------------------------------------------------


def targets(results: list[dict], doc: dict) -> list[dict]:
    """The targets the run's numbers are held to (reported, not asserted)."""

    def get(name, N, config="mpc"):
        for r in results:
            if r["name"] == name and r["N"] == N and r.get("config") == config:
                return r if r.get("median_us") is not None else None
        return None

    out = []

    def add(what, value, limit, met):
        out.append({"target": what, "value": value, "limit": limit, "met": bool(met)})

    for name, limit in (("generated_c", 10.0), ("generated_ctypes", 15.0)):
        r = get(name, 10)
        if r:
            med = r["median_us"]
            add(f"{name} N=10 median <= {limit:g} us", med, limit, med <= limit)
    for N in sorted({r["N"] for r in results}):
        q, d = get("generated_qp_only", N), get("daqp", N)
        if q and d:
            qm, dm = q["median_us"], d["median_us"]
            add(f"generated_qp_only N={N} median <= daqp's", qm, dm, qm <= dm)
        c, a = get("generated_c", N), get("acados", N)
        if c and a and N == 10:
            cm, am = c["median_us"], a["median_us"]
            what = f"generated_c N={N} >= 4x faster than acados (median)"
            add(what, am / cm, 4.0, am >= 4.0 * cm)
        _acados_best_targets(get, add, N, "mpc")
    for config in sorted({r["config"] for r in results if str(r.get("config")).endswith("+lag")}):
        for N in sorted({r["N"] for r in results if r.get("config") == config}):
            _acados_best_targets(get, add, N, config)
    _state_row_targets(get, add, results)
    _growth_targets(results, doc, add)
    rt = doc.get("realtime") or {}
    if "realtime_factor" in rt:
        f = rt["realtime_factor"]
        add("paper 30 s circle, C backend: >= 20x real time", f, 20.0, f >= 20.0)
    sp_ = doc.get("sim_subprocess") or {}
    if sp_.get("returncode") == 0:
        what = f"se23gen sim --backend c --duration {sp_['duration_s']:g}: wall < 3.5 s"
        add(what, sp_["wall_s"], 3.5, sp_["wall_s"] < 3.5)
    for r in results:
        if r["name"] in GENERATED_ROWS and r.get("max_err") is not None:
            what = f"{r['name']} {r['config']} N={r['N']} max_err <= 1e-6"
            add(what, r["max_err"], ERR_TOL, not r["wrong"])
    return out


def _paired_entry(b: dict, name: str, sequence: str = "run") -> dict | None:
    """The paired t(acados_best) / t(name) of ``b`` (the ``acados_best`` row) on
    ``sequence`` (:func:`se23gen.bench.runner._pair_with_best`), or None."""
    p = (b or {}).get("paired") or {}
    e = p.get(name)
    if name == "ocp_riccati":
        e = (e or {}).get(sequence)
    return e if e and e.get("ratio_median") is not None else None


def _speedup_target(add, name: str, at: str, c_med, b: dict, b_med, best_of, sequence="run",
                    what_more="") -> None:  # fmt: skip
    """``name`` >= 3x faster than ``acados_best``: the paired ratio where it was measured
    (the two timed in turn, :mod:`se23gen.bench.peers.server`; the rows' ratio beside),
    else the ratio of the rows' medians."""
    e = _paired_entry(b, name, sequence)
    rows_ratio = b_med / c_med
    if e is not None:
        what = (
            f"{name} {at}{what_more} >= 3x faster than acados_best ({e['peer']}; paired, "
            f"median of {e['pairs']} pairs; the rows' medians give {rows_ratio:.1f}x)"
        )
        v = e["ratio_median"]
        add(what, v, 3.0, v >= 3.0)
        return
    what = f"{name} {at}{what_more} >= 3x faster than acados_best ({best_of}, median)"
    add(what, rows_ratio, 3.0, b_med >= 3.0 * c_med)


def _acados_best_targets(get, add, N: int, config: str) -> None:
    """``generated_c`` and ``ocp_riccati`` >= 3x faster than ``acados_best`` at N on the
    run's QPs, and ``ocp_riccati`` on the active-bound sequence (``config`` named in the
    target unless it is the ``mpc`` run's)."""
    at = f"N={N}" if config == "mpc" else f"{config} N={N}"
    b = get("acados_best", N, config)
    for name in ("generated_c", "ocp_riccati"):
        c = get(name, N, config)
        if c and b:
            _speedup_target(add, name, at, c["median_us"], b, b["median_us"], b["best_of"])
    qa = ((get("ocp_riccati", N, config) or {}).get("active_bounds") or {}).get("median_us")
    ba = ((b or {}).get("active_bounds") or {}).get("median_us")
    if qa and ba:
        _speedup_target(add, "ocp_riccati", at, qa, b, ba, b["active_bounds"]["best_of"],
                        "active", " with active bounds")  # fmt: skip


#: the Riccati solver's growth t(100) / t(50) may be at most this.
GROWTH_LIMIT = 2.3


def _growth_targets(results: list[dict], doc: dict, add) -> None:
    """``ocp_riccati``'s growth t(N_max) / t(N_prev) <= GROWTH_LIMIT, paired (the two
    horizons interleaved, :mod:`se23gen.bench.paired`), for every configuration and
    sequence; and each run's auto choice no slower than the other solver (paired,
    ``runs[].auto_choice``).  The growth of the rows' medians (timed minutes apart)
    is printed in the growth table, not held to the limit: on this VM it moves with
    the load between the two rows (4.31 and 2.33 where the paired growth of the same
    run was <= 1.98)."""
    for run_ in doc.get("runs") or []:
        a = run_.get("auto_choice")
        if a:
            what = (
                f"generated_c {run_['config']} N={a['N']}: the auto choice ({a['chosen']}) no "
                f"slower than {a['other']} (t ratio, paired, median of {a['pairs']} runs)"
            )
            add(what, a["ratio_median"], 1.0, a["ratio_median"] <= 1.0)
    for config, by_sequence in (doc.get("paired_growth") or {}).items():
        for sequence, p in by_sequence.items():
            what = (
                f"ocp_riccati {config} t({p['to_N']}) / t({p['from_N']}) <= {GROWTH_LIMIT:g} "
                f"(paired, {sequence} QPs, median of {p['rounds']} pairs)"
            )
            v = p["ratio_median"]
            add(what, v, GROWTH_LIMIT, v <= GROWTH_LIMIT)


def _state_row_targets(get, add, results: list[dict]) -> None:
    """The targets of the state-row problem (configs ``NAME+tube``): ``generated_c`` and
    ``ocp_riccati`` >= 3x faster than that problem's ``acados_best`` at every N, on all
    its steps and on those with an active state row; ``generated_c`` N = 50 <= 60 us
    with no active constraint (the ``mpc`` run's circle) and <= 200 us with active
    state rows (median of the steps with one)."""
    c50 = get("generated_c", 50)
    if c50:
        m = c50["median_us"]
        add("generated_c N=50 median <= 60 us (no active constraint)", m, 60.0, m <= 60.0)
    for config in sorted({r["config"] for r in results if str(r.get("config")).endswith("+tube")}):
        for N in sorted({r["N"] for r in results if r.get("config") == config}):
            b = get("acados_best", N, config)
            ba = (b or {}).get("active_bounds") or {}
            for name in ("generated_c", "ocp_riccati"):
                c = get(name, N, config)
                if not (c and b):
                    continue
                at = f"{config} N={N}"
                _speedup_target(add, name, at, c["median_us"], b, b["median_us"], b["best_of"])
                ca = (c.get("active_bounds") or {}).get("median_us")
                if ca and ba.get("median_us"):
                    what = (
                        f"{name} {config} N={N} with active state rows >= 3x faster than "
                        f"acados_best ({ba['best_of']}, median)"
                    )
                    add(what, ba["median_us"] / ca, 3.0, ba["median_us"] >= 3.0 * ca)
            t50 = (get("generated_c", 50, config) or {}).get("active_bounds") or {}
            if N == 50 and t50.get("median_us"):
                m = t50["median_us"]
                what = f"generated_c {config} N=50 median <= 200 us with active state rows"
                add(what, m, 200.0, m <= 200.0)


def growth(results: list[dict]) -> dict:
    """{config: {row: {from_N, to_N, median, p99, active_median}}}: t(to_N) / t(from_N)
    of the two largest horizons where the row ran at both; also set as the ``growth``
    of the row at to_N."""
    by: dict = {}
    for r in results:
        if r.get("median_us") is not None:
            by.setdefault((r.get("config"), r["name"]), {})[r["N"]] = r
    out: dict = {}
    for (config, name), rows in by.items():
        if len(rows) < 2:
            continue
        a, b = sorted(rows)[-2:]
        ra, rb = rows[a], rows[b]
        aa, ab = ra.get("active_bounds") or {}, rb.get("active_bounds") or {}
        am, bm = aa.get("median_us"), ab.get("median_us")
        g = {
            "from_N": a,
            "to_N": b,
            "median": rb["median_us"] / ra["median_us"],
            "p99": rb["p99_us"] / ra["p99_us"],
            "active_median": bm / am if am and bm else None,
        }
        rb["growth"] = g
        out.setdefault(config, {})[name] = g
    return out


def machine() -> dict:
    """The CPU, cores, platform, versions of the solvers and the compiler."""
    cpu = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    import casadi as ca

    vers = {"python": platform.python_version(), "numpy": np.__version__, "casadi": ca.__version__}
    for mod in ("clarabel", "osqp", "daqp", "scipy"):
        try:
            from importlib.metadata import version

            vers[mod] = version(mod)
        except Exception:  # noqa: BLE001
            pass
    cc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "versions": vers,
        "gcc": (cc.splitlines() or [""])[0],
    }


def settings(opts) -> dict:
    """The document's ``settings``: what the run was asked for."""
    return {
        "steps": opts.steps,
        "steps_per_horizon": {str(N): steps_at(opts.steps, N) for N in opts.horizons},
        "active_qps": opts.active_qps,
        "horizons": list(opts.horizons),
        "configs": list(opts.configs),
        "row_budget_s": opts.row_budget_s,
        "reference_budget_s": opts.reference_budget_s,
        "err_tol": ERR_TOL,
        "bound_tol": BOUND_TOL,
        "scenario": "paper",
        "trajectory": "circle",
        "seed": opts.seed,
        "state_steps": opts.state_steps,
        "state_steps_per_horizon": {
            str(N): steps_at(opts.state_steps, N) if opts.state_steps else 0 for N in opts.horizons
        },
    }


def write_json(doc: dict, json_path: str) -> Path:
    """Write ``doc`` to ``json_path`` (its folder created); returns the path."""
    p = Path(json_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n")
    return p


# --------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------


def _fmt(x, spec: str) -> str:
    width = int(spec.split(".")[0] or 0) if spec[:1].isdigit() else 0
    if x is None:
        return "-".rjust(width)
    if isinstance(x, float) and not math.isfinite(x):
        return str(x).rjust(width)
    return format(x, spec)


def verdict(r: dict) -> str:
    """A row's verdict column (see the module docstring; on the state-row problem
    "with active bounds" reads "with active state rows")."""
    if r.get("skipped"):
        v = f"skipped: {r['skipped']}"
        return v if len(v) < 100 else v[:97] + "..."
    parts = []
    if r["wrong"]:
        parts.append(f"WRONG on the run ({r['wrong_steps']}/{r['steps']})")
    a = r.get("active_bounds")
    if a and a["wrong"]:
        what = "state rows" if a.get("subset") else "bounds"
        parts.append(f"WRONG with active {what} ({a['wrong_steps']}/{a['qps']})")
    return "; ".join(parts) or "ok"


def _print_results(results: list[dict], f) -> None:
    head = (
        f"{'config':<9} {'N':>3} {'row':<34} {'median us':>10} {'p99 us':>10} {'max_err':>9} "
        f"{'bound viol':>10} {'steps':>6} {'med@active':>10} {'p99@active':>10} "
        f"{'err@active':>10} {'xPython':>8} {'xAcBest':>7} {'growth':>6}  verdict"
    )
    print(head, file=f)
    print("-" * len(head), file=f)
    last = None
    best = {
        (r.get("config"), r["N"]): r.get("median_us") for r in results if r["name"] == "acados_best"
    }
    for r in results:
        key = (r.get("config"), r["N"])
        if last is not None and key != last:
            print("", file=f)
        last = key
        a = r.get("active_bounds") or {}
        bm, m = best.get(key), r.get("median_us")
        name = r["name"] + (f" <{r['best_of']}>" if r.get("best_of") else "")
        if r.get("qp_solver_cond_N") is not None:  # the partial-condensing row's best cond_N
            name += f" cN={r['qp_solver_cond_N']}"
        print(
            f"{r.get('config', ''):<9} {r['N']:>3} {name:<34} "
            f"{_fmt(m, '10.2f')} {_fmt(r.get('p99_us'), '10.2f')} "
            f"{_fmt(r.get('max_err'), '9.1e')} {_fmt(r.get('bound_violation'), '10.1e')} "
            f"{r.get('steps', 0):>6} {_fmt(a.get('median_us'), '10.2f')} "
            f"{_fmt(a.get('p99_us'), '10.2f')} {_fmt(a.get('max_err'), '10.1e')} "
            f"{_fmt(r.get('speedup_vs_python'), '8.1f')} "
            f"{_fmt(bm / m if bm and m else None, '7.2f')} "
            f"{_fmt((r.get('growth') or {}).get('median'), '6.2f')}  {verdict(r)}",
            file=f,
        )
    print(
        "max_err: max |U - U*| / (ub - lb) on the run's QPs (du_0 for generated_c/_ctypes); "
        "med/p99/err@active: the same rows timed and scored on the active-bound sequence; "
        "xAcBest: acados_best's median / the row's; growth: t(N) / t(previous N) of the "
        "medians (at the largest N); cN: the qp_solver_cond_N the sweep kept; config "
        "NAME+tube: the problem with state rows (a soft position-error tube), its @active "
        "columns the steps where a state row is active",
        file=f,
    )


def _print_realtime_and_peers(doc: dict, f) -> None:
    rt = doc.get("realtime")
    if rt:
        print(
            f"\nreal-time factor: {rt['realtime_factor']:.1f}x ({rt['duration_s']:g} s paper "
            f"circle, C backend, {rt['wall_s']:.2f} s wall; {rt['source']})",
            file=f,
        )
    sp_ = doc.get("sim_subprocess")
    if sp_:
        extra = "" if sp_.get("returncode") == 0 else f" FAILED: {sp_.get('error', '')}"
        print(f"{sp_['cmd']}: {sp_['wall_s']:.2f} s wall, start-up included{extra}", file=f)
    for name, p in (doc.get("peers") or {}).items():
        if p.get("status") == "ok":
            print(
                f"peer {name}: {p.get('package')} {p.get('version', '')} (Python "
                f"{p.get('python', '?')}, {p.get('venv')})",
                file=f,
            )
        else:
            print(f"peer {name}: skipped: {p.get('reason')}", file=f)


def _print_state_rows_run(run_: dict, f) -> None:
    ref, sr = run_["reference"], run_["state_rows"]
    tube = ", ".join(
        f"{b['lower']:g} <= {b['state']} <= {b['upper']:g}" for b in sr["state_bounds"]
    )
    print(
        f"reference {run_['config']} N={run_['N']}: {ref['tight_steps']} tight, "
        f"{ref['certified_polish_steps']} certified-polish steps (max difference where both "
        f"ran {ref['max_polish_vs_tight']:.1e}, {ref['tight_not_kkt_certified']} not "
        f"certified); code: {run_['library']}\n"
        f"  state rows ({tube}, soft, stages 1..N; {sr['trajectory']}, {sr['scenario']}): "
        f"{ref['qps_with_active_rows']} of {run_['steps_recorded']} QPs with an active row "
        f"(the @active columns); active rows per QP of {ref['rows_per_qp']}: median "
        f"{ref['active_rows_median']:g}, mean {ref['active_rows_mean']:.2f}, max "
        f"{ref['active_rows_max']}, median {ref['active_rows_median_where_any']:g} where any",
        file=f,
    )


def _print_references(runs: list[dict], f) -> None:
    for run_ in runs:
        if run_.get("state_rows"):
            _print_state_rows_run(run_, f)
            continue
        ref = run_["reference"]
        print(
            f"reference {run_['config']} N={run_['N']}: {ref['tight_steps']} tight, "
            f"{ref['certified_polish_steps']} certified-polish steps (max difference where "
            f"both ran {ref['max_polish_vs_tight']:.1e}); {ref['active_bound_steps']} of "
            f"{run_['steps_recorded']} with an active bound; code: {run_['library']}",
            file=f,
        )
        a = run_.get("active_bound_qps")
        if a:
            print(
                f"  active-bound QPs: {a['active_bound_steps']} of "
                f"{a['tight_steps'] + a['certified_polish_steps']} with an active bound "
                f"(initial error x{a['scale_min']:.3g} .. x{a['scale_max']:.3g})",
                file=f,
            )


def _print_targets(targets_: list[dict], f) -> None:
    if targets_:
        print("targets:", file=f)
        for t in targets_:
            v = t["value"]
            vs = f"{v:.3g}" if isinstance(v, float) else str(v)
            print(f"  [{'met' if t['met'] else 'MISSED'}] {t['target']}: {vs}", file=f)


def _print_growth(growth_: dict, f) -> None:
    for config, rows in (growth_ or {}).items():
        for name, g in rows.items():
            act = g.get("active_median")
            act_s = f", with active bounds {act:.2f}" if act else ""
            print(
                f"growth {config} {name}: t({g['to_N']}) / t({g['from_N']}) = "
                f"{g['median']:.2f} (median), {g['p99']:.2f} (p99){act_s}",
                file=f,
            )


def _print_paired_growth(pairs: dict, f) -> None:
    for config, by_sequence in (pairs or {}).items():
        for sequence, p in by_sequence.items():
            print(
                f"paired growth {config} ocp_riccati ({sequence} QPs): t({p['to_N']}) / "
                f"t({p['from_N']}) = {p['ratio_median']:.2f} (median of {p['rounds']} pairs "
                f"of {p['block']}-solve blocks; 10-90 %: {p['ratio_p10']:.2f} .. "
                f"{p['ratio_p90']:.2f}; block medians {p['median_us_from']:.1f} / "
                f"{p['median_us_to']:.1f} us; {p['failed_solves']} failed solves)",
                file=f,
            )


def _print_paired_speedups(results: list[dict], f) -> None:
    """Each ``acados_best`` row's paired ratios (:func:`_paired_entry`), absolute beside."""
    for r in results:
        if r["name"] != "acados_best" or not r.get("paired"):
            continue
        at = f"{r['config']} N={r['N']}"
        p = r["paired"]
        entries = [(f"ocp_riccati ({sq} QPs)", e) for sq, e in (p.get("ocp_riccati") or {}).items()]
        if p.get("generated_c"):
            entries.append(("generated_c (whole step)", p["generated_c"]))
        for what, e in entries:
            size = f"{e['block']}-solve blocks" if "block" in e else f"{e['steps']}-step replays"
            print(
                f"paired {at} {e['peer']} / {what} = {e['ratio_median']:.2f} (median of "
                f"{e['pairs']} pairs of {size}; 10-90 %: {e['ratio_p10']:.2f} .. "
                f"{e['ratio_p90']:.2f}; medians {e['median_us_peer']:.1f} / "
                f"{e['median_us_ours']:.1f} us)",
                file=f,
            )
        for name, why in (p.get("skipped") or {}).items():
            print(f"paired {at} {name}: skipped: {why}", file=f)


def _print_auto_choices(runs: list[dict], f) -> None:
    for run_ in runs:
        a = run_.get("auto_choice")
        if a:
            print(
                f"auto choice {run_['config']} N={a['N']}: {a['chosen']} / {a['other']} whole "
                f"step = {a['ratio_median']:.2f} (median of {a['pairs']} paired replays; "
                f"10-90 %: {a['ratio_p10']:.2f} .. {a['ratio_p90']:.2f}; medians "
                f"{a['median_us_chosen']:.1f} / {a['median_us_other']:.1f} us; inputs "
                f"differ by {a['max_abs_du']:.1e} at most)",
                file=f,
            )


def _print_step_replays(results: list[dict], f) -> None:
    """The whole step's replays (se23gen.bench.steps.StepReplays): each one's median."""
    for r in results:
        if r.get("replays", 1) > 1:
            meds = " / ".join(f"{m:.1f}" for m in r["replay_medians_us"])
            same = "identical" if r.get("replays_identical") else "NOT identical"
            print(
                f"{r['name']} {r['config']} N={r['N']}: {r['replays']} replays, medians "
                f"{meds} us (in order; a step's time is its median over them), p99 of every "
                f"sample pooled {r['p99_pooled_us']:.1f} us; the replays' u {same}",
                file=f,
            )


def print_table(doc: dict, file=None) -> None:
    """The readable table of a bench document."""
    f = file or sys.stdout
    _print_results(doc["results"], f)
    _print_step_replays(doc["results"], f)
    _print_growth(doc.get("growth"), f)
    _print_paired_growth(doc.get("paired_growth"), f)
    _print_paired_speedups(doc["results"], f)
    _print_auto_choices(doc.get("runs") or [], f)
    by_flops: dict = {}  # (factor, pass) -> the configs whose structure costs that
    for r in doc["results"]:
        fl = r.get("flops_per_stage")
        if fl:
            names = by_flops.setdefault((fl["factor"], fl["pass"]), [])
            if r["config"] not in names:
                names.append(r["config"])
    for (factor, pass_), names in by_flops.items():
        print(
            f"ocp_riccati flops per stage (ocp_codegen.flops_per_stage) of {', '.join(names)}: "
            f"factorisation {factor}, pass {pass_}",
            file=f,
        )
    _print_realtime_and_peers(doc, f)
    _print_references(doc.get("runs", []), f)
    _print_targets(doc.get("targets") or [], f)
