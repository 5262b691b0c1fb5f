"""``se23gen bench``: a tiny run's JSON schema and the accuracy check (no timing assertions).

The tiny run (200 closed-loop steps, N = 10, no peers, short real-time runs; 200
steps of the state-row problem) goes through the CLI into a temporary work
directory; the generated rows must
agree with the tight reference, and a deliberately wrong answer must be
marked wrong by the same scoring the rows use.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from se23gen import bench
from se23gen.cli import main

pytestmark = pytest.mark.integration

REQUIRED = ("name", "N", "median_us", "p99_us", "max_err")
ALWAYS = ("generated_c", "generated_ctypes", "generated_qp_only", "daqp", "osqp")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    out = d / "bench.json"
    argv = [
        "bench", "--json", str(out), "--steps", "200", "--horizons", "10", "--skip-peers",
        "--realtime-duration", "1", "--sim-duration", "0.5", "--work", str(d / "work"),
        "--state-steps", "200", "--lag-steps", "200",
    ]  # fmt: skip
    assert main(argv) == 0
    return json.loads(out.read_text()), d / "work"


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


@pytest.mark.slow
def test_tiny_run_has_the_json_schema_with_finite_numbers(tiny):
    doc, _ = tiny
    assert set(doc) >= {"results", "realtime_factor"}
    assert _finite(doc["realtime_factor"]) and doc["realtime_factor"] > 0
    assert {r["config"] for r in doc["results"]} == {"mpc", "mpc+tube", "mpc+lag"}
    rows = [r for r in doc["results"] if r["config"] == "mpc"]
    names = [r["name"] for r in rows]
    assert set(names) <= set(bench.ROW_NAMES)
    assert len(names) == len(set(names))  # one row per name at N = 10
    for r in rows:
        assert set(REQUIRED) <= set(r), r
        assert r["N"] == 10
        if r.get("skipped"):
            assert isinstance(r["skipped"], str) and r["skipped"]
            continue
        for k in ("median_us", "p99_us", "max_err", "bound_violation"):
            assert _finite(r[k]), (r["name"], k, r[k])
        assert r["median_us"] > 0 and r["p99_us"] >= r["median_us"]
        assert isinstance(r["wrong"], bool)
        assert r["steps"] >= bench.MIN_STEPS
    for name in ALWAYS:
        assert name in names and not rows[names.index(name)].get("skipped"), name
    for r in rows:
        if r.get("skipped") or r["name"] in ("generated_c", "generated_ctypes", "python_reference"):
            continue
        a = r["active_bounds"]  # every QP-level row is also scored with active bounds
        assert a["qps"] > 0 and isinstance(a["wrong"], bool) and _finite(a["max_err"]), r
    ref = doc["runs"][0]["active_bound_qps"]
    assert ref["active_bound_steps"] == a["qps"]  # they do have active bounds
    # the peers were asked to stay out: their rows say so, and acados_best has none
    for name in ("acados", "acados_pcond", "acados_qpoases", "tinympc"):
        assert rows[names.index(name)]["skipped"] == "--skip-peers"
    best = rows[names.index("acados_best")]
    assert best["skipped"].startswith("no right row among acados")
    assert best["candidates"] == dict.fromkeys(("acados", "acados_pcond", "acados_qpoases"))
    if doc["runs"][0]["library"] == "generated/mpc":  # the packaged library is current
        assert doc["sim_subprocess"]["returncode"] == 0, doc["sim_subprocess"]
    assert all(isinstance(t["met"], bool) for t in doc["targets"])
    # the packaged horizon's auto choice (the Riccati step) against the condensed step
    auto = doc["runs"][0]["auto_choice"]
    assert (auto["chosen"], auto["other"], auto["N"]) == ("riccati", "condensed", 10)
    assert auto["max_abs_du"] <= 1e-9 * 24.0  # the same controller, two solvers
    assert _finite(auto["ratio_median"]) and auto["ratio_median"] > 0
    what = ("generated_c mpc N=10: the auto choice (riccati) no slower than condensed "
            "(t ratio, paired, median of 10 runs)")  # fmt: skip
    assert [t["value"] for t in doc["targets"] if t["target"] == what] == [auto["ratio_median"]]


@pytest.mark.slow
def test_generated_rows_agree_with_the_tight_reference(tiny):
    doc, _ = tiny
    for r in doc["results"]:
        if r["name"].startswith("generated_") and r["config"] == "mpc":
            assert r["steps"] == 200
            assert r["max_err"] <= bench.ERR_TOL, r
            assert r["bound_violation"] <= bench.BOUND_TOL, r
            assert r["wrong"] is False and r["wrong_steps"] == 0, r
    c = next(r for r in doc["results"] if r["name"] == "generated_c")
    assert c["max_abs_u_vs_ctypes"] == 0.0  # the harness replays the very same calls
    # the whole step's rows and ocp_riccati, on every problem: 3 timings of one computation
    for r in doc["results"]:
        if r["name"] in ("generated_c", "generated_ctypes", "ocp_riccati"):
            assert r["replays"] == 3 and len(r["replay_medians_us"]) == 3, r
            assert r["replays_identical"] is True, r
            assert r["p99_pooled_us"] >= r["median_us"] > 0, r
    # the generated stage-wise OCP solver: the same QPs, right on the run and with bounds
    o = next(r for r in doc["results"] if r["name"] == "ocp_riccati")
    assert o["steps"] == 200 and not o["wrong"] and o["max_err"] <= bench.ERR_TOL, o
    a = o["active_bounds"]
    assert not a["wrong"] and a["max_err"] <= bench.ERR_TOL and a["steps"] == a["qps"] > 0, a
    assert o["solver_reported_ok_steps"] == 200 and o["flops_per_stage"]["factor"] > 0
    q = next(r for r in doc["results"] if r["name"] == "generated_qp_only")
    assert q["active_bounds"]["max_err"] <= bench.ERR_TOL and not q["active_bounds"]["wrong"]
    assert doc["runs"][0]["reference"]["unresolved_steps"] == 0


@pytest.mark.slow
def test_the_state_row_problem_has_its_rows_right_and_says_what_it_skipped(tiny):
    from se23gen.bench.solvers import STATE_ROWS_SKIP

    doc, _ = tiny
    rows = {r["name"]: r for r in doc["results"] if r["config"] == "mpc+tube"}
    assert list(rows) == list(bench.ROW_NAMES)  # every row, once, in table order
    run = doc["runs"][1]
    ref, info = run["reference"], run["state_rows"]
    assert run["config"] == "mpc+tube" and run["steps_recorded"] == 200
    assert ref["unresolved_steps"] == 0 and ref["tight_not_kkt_certified"] == 0
    assert [b["state"] for b in info["state_bounds"]] == ["p_x", "p_y", "p_z"]
    assert ref["qps_with_active_rows"] > 0 and ref["rows_per_qp"] == 30
    for name in ("generated_c", "generated_ctypes", "ocp_riccati", "daqp"):
        r = rows[name]
        assert r["steps"] == 200 and not r["wrong"] and r["max_err"] <= bench.ERR_TOL, r
        a = r["active_bounds"]  # the steps with an active state row
        assert a["qps"] == a["steps"] == ref["qps_with_active_rows"] and not a["wrong"], a
    for name in ("generated_qp_only", "python_reference", "clarabel", "osqp", "qrqp_codegen"):
        assert rows[name]["skipped"] == STATE_ROWS_SKIP
    assert rows["acados"]["skipped"] == "--skip-peers"
    t = {x["target"] for x in doc["targets"]}
    assert "ocp_riccati mpc+tube N=10 max_err <= 1e-6" in t


@pytest.mark.slow
def test_the_rate_lag_problem_is_the_15_state_model_and_its_rows_are_right(tiny):
    """The rate-lag problem: the generated step of the 15-state model (its QPs condensed
    in Python from the same stage function, since its step never condenses: the step's
    answers agree with their reference, so they are its QPs), and the standalone Riccati
    solver on its generic structure, right on the run and with active bounds."""
    doc, _ = tiny
    run_ = next(r for r in doc["runs"] if r["config"] == "mpc+lag")
    assert run_["rate_lag"]["nx"] == 15 and run_["auto_choice"] is None
    assert run_["library"].endswith("gen/mpc-lag")
    rows = {r["name"]: r for r in doc["results"] if r["config"] == "mpc+lag"}
    for name in ("generated_c", "generated_ctypes", "ocp_riccati", "generated_qp_only", "daqp"):
        r = rows[name]
        assert r["steps"] == 200 and not r["wrong"] and r["max_err"] <= bench.ERR_TOL, r
    assert rows["generated_c"]["replays_identical"] is True
    o = rows["ocp_riccati"]
    a = o["active_bounds"]
    assert not a["wrong"] and a["max_err"] <= bench.ERR_TOL and a["qps"] > 0, a
    mpc = next(r for r in doc["results"] if r["config"] == "mpc" and r["name"] == "ocp_riccati")
    # the rate lag's structure: more work a stage than the 12-state Euler one
    assert o["flops_per_stage"]["factor"] > mpc["flops_per_stage"]["factor"]
    assert "rate-lag model" in o["note"]


@pytest.mark.slow
def test_table_prints_every_row(tiny, capsys):
    doc, _ = tiny
    bench.print_table(doc)
    text = capsys.readouterr().out
    for r in doc["results"]:
        assert r["name"] in text
    assert "real-time factor" in text
    assert "generated_c mpc N=10: 3 replays, medians " in text


# --------------------------------------------------------------------------------------
# The accuracy check on real QPs of the generated code
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def qps(tiny):
    _, work = tiny
    lib_dir, cfg, _ = bench.library_dir("mpc", 10, work)
    rec = bench.record_closed_loop(lib_dir, 60)
    qps, _u = bench.extract_qps(lib_dir, rec)
    Ustar, info = bench.reference_solutions(qps, None, 0.0, workers=1)
    assert info["unresolved_steps"] == 0
    return cfg, rec, qps, Ustar, lib_dir


def test_the_exact_answer_is_right_and_perturbed_answers_are_wrong(qps):
    _, _, q, Ustar, _ = qps
    span = q.ub - q.lb
    ok = bench.score(Ustar, Ustar, q.lb, q.ub)
    assert not ok["wrong"] and ok["max_err"] == 0.0 and ok["wrong_steps"] == 0

    off = Ustar.copy()
    off[7, 5] += 1e-4 * span[7, 5]  # one entry of one step, 100x the tolerance
    s = bench.score(off, Ustar, q.lb, q.ub)
    assert s["wrong"] and s["wrong_steps"] == 1 and math.isclose(s["max_err"], 1e-4, rel_tol=1e-3)

    tiny_off = Ustar + 1e-9 * span * np.sign(0.5 - np.random.default_rng(0).random(span.shape))
    tiny_off = np.clip(tiny_off, q.lb, q.ub)
    assert not bench.score(tiny_off, Ustar, q.lb, q.ub)["wrong"]  # within 1e-6: right

    out = np.clip(Ustar, q.lb, q.ub)
    out[3, 0] = q.ub[3, 0] + 1e-7 * span[3, 0]  # just outside its box: wrong
    s = bench.score(out, Ustar, q.lb, q.ub)
    assert s["wrong"] and s["bound_violation"] >= 1e-7 * 0.99

    nan = Ustar.copy()
    nan[0, 0] = np.nan
    s = bench.score(nan, Ustar, q.lb, q.ub)
    assert s["wrong"] and s["nonfinite_steps"] == 1


class _OffByAPercent(bench.DaqpQP):
    """DAQP's answer with the first input pushed 1 % of its range: a wrong solver."""

    name = "wrong_solver"

    def prepare(self, qps, i):
        self._lb0, self._span0 = qps.lb[i, 0], qps.ub[i, 0] - qps.lb[i, 0]
        return super().prepare(qps, i)

    def result(self):
        x, ok, it = super().result()
        x = np.array(x, float)
        step = 0.01 * self._span0
        x[0] += -step if x[0] - self._lb0 >= step else step  # stays inside the box
        return x, ok, it


def test_a_wrong_solver_row_is_marked_wrong_and_daqp_is_not(qps):
    _, _, q, Ustar, _ = qps
    order = np.arange(len(q))
    right = bench.run_qp_solver(bench.DaqpQP(q), q, order, 0.0)
    wrong = bench.run_qp_solver(_OffByAPercent(q), q, order, 0.0)
    r_right = bench.scored_row(right, 10, "mpc", Ustar, q)
    r_wrong = bench.scored_row(wrong, 10, "mpc", Ustar, q)
    assert r_right["wrong"] is False and r_right["max_err"] <= bench.ERR_TOL
    assert r_wrong["wrong"] is True and r_wrong["wrong_steps"] == len(q)
    assert r_wrong["max_err"] == pytest.approx(0.01, rel=1e-6)


def test_du0_of_u_inverts_the_applied_input(qps):
    from se23gen.runtime import CMPC

    _, rec, q, Ustar, lib_dir = qps
    c = CMPC(directory=lib_dir)
    u = np.empty((len(q), 4))
    for i in range(len(q)):
        u[i], _ = c.step(rec.t[i], rec.state[i], rec.window[i])
    du0 = bench.du0_of_u(u, rec, q)
    assert bench.score(du0, Ustar[:, :4], q.lb[:, :4], q.ub[:, :4])["max_err"] <= 1e-9


def test_peer_model_layout_is_the_python_model(qps):
    cfg, rec, _, _, _ = qps
    two = bench.Recording(rec.t[:2], rec.state[:2], rec.window[:2], rec.dt[:2])
    p, mode, consts = bench.stage_params(cfg, two)
    assert mode == "euler" and p.shape == (2, cfg.mpc.horizon, 27)
    assert bench.check_model_layout(cfg, rec, p, mode, consts) <= 1e-12


def test_a_peer_that_cannot_install_is_a_skipped_row(qps, tmp_path, monkeypatch):
    cfg, rec, q, _, _ = qps
    monkeypatch.setitem(bench.PEERS, "acados", {**bench.PEERS["acados"], "python": (2, 1)})
    py, info = bench.ensure_peer_env("acados", tmp_path, 5.0)
    assert py is None and "Python 2.1" in info["reason"]
    opts = bench.BenchOptions(steps=10, horizons=(10,), skip_peers=True, work=tmp_path)
    rows = bench.peer_rows(cfg, "mpc", rec, q, opts, {"acados": (py, info)}, "t")
    names = ("acados", "acados_pcond", "acados_qpoases")  # every row of that environment
    assert rows == [bench.skipped_row(n, 10, "mpc", info["reason"]) for n in names]


def test_two_benches_take_turns_at_one_peer_environment(tmp_path, monkeypatch):
    """ensure_peer_env holds the environment's lock while it checks or installs: a second
    call (another bench on the same .bench/) waits for the first instead of deleting
    the venv under it, and then goes on; another environment does not wait."""
    import threading

    from se23gen.bench.peers import environments

    inside: dict = {"acados": 0, "tinympc": 0}
    most = dict(inside)
    entered = {k: threading.Event() for k in ("first", "second", "other")}
    release = threading.Event()
    guard = threading.Lock()

    def fake(name, work, timeout_s):
        with guard:
            inside[name] += 1
            most[name] = max(most[name], inside[name])
        who = "other" if name == "tinympc" else ("second" if entered["first"].is_set() else "first")
        entered[who].set()
        if who == "first":
            release.wait(30)
        with guard:
            inside[name] -= 1
        return f"py-{name}", {"reused": who == "second"}

    monkeypatch.setattr(environments, "_ensure_unlocked", fake)
    results = {}

    def call(key, name):
        results[key] = environments.ensure_peer_env(name, tmp_path, 5.0)

    t1 = threading.Thread(target=call, args=("first", "acados"))
    t1.start()
    assert entered["first"].wait(30)
    t2 = threading.Thread(target=call, args=("second", "acados"))
    t2.start()
    t3 = threading.Thread(target=call, args=("other", "tinympc"))
    t3.start()
    assert entered["other"].wait(30)  # another environment's lock: no wait
    t3.join(30)
    # the second waits on the lock while the first holds it (a broken lock lets it in
    # at once; a stall of the VM could only make this pass late, never fail)
    assert not entered["second"].wait(0.3)
    release.set()
    t1.join(30)
    t2.join(30)
    assert entered["second"].is_set() and most == {"acados": 1, "tinympc": 1}
    assert results["second"] == ("py-acados", {"reused": True})
    assert (tmp_path / "venv-acados.lock").is_file()


def test_the_active_bound_sequence_is_consecutive_and_binds_on_every_qp(qps):
    from se23gen.bench.recording import active_bound_set

    _, _, q, _, _ = qps
    aq, idx, scale = active_bound_set(q, 40)
    a = idx[0]
    assert idx.tolist() == list(range(a, a + 40)) and aq.step.tolist() == idx.tolist()
    assert a <= 1 and np.all(np.abs(q.g[:a]) == 0)  # from the first QP that can scale
    assert np.all(scale > 1.0)
    Ua, info = bench.reference_solutions(aq, None, 0.0, workers=1)
    assert info["active_bound_steps"] == len(aq) == 40  # bounds bind on every one
    assert np.array_equal(aq.g, q.g[a : a + 40] * scale[:, None])


def _row(name, N, med, wrong=False, active=None, config="mpc"):
    r = {"name": name, "N": N, "config": config, "median_us": med, "p99_us": 2.0 * med}
    r.update(wrong=wrong, max_err=0.0, active_bounds=active)
    return r


def test_acados_best_is_the_fastest_right_configuration():
    from se23gen.bench.scoring import best_of_row

    names = ("acados", "acados_pcond", "acados_qpoases")
    rows = [
        _row("acados", 50, 300.0, active={"median_us": 900.0, "wrong": False}),
        _row("acados_pcond", 50, 200.0, active={"median_us": 950.0, "wrong": False}),
        _row("acados_qpoases", 50, 100.0, wrong=True),  # fastest, but wrong: not counted
        _row("daqp", 50, 10.0),
    ]
    b = best_of_row(rows, names, "acados_best", 50, "mpc")
    assert (b["name"], b["best_of"], b["median_us"]) == ("acados_best", "acados_pcond", 200.0)
    assert b["candidates"] == {"acados": 300.0, "acados_pcond": 200.0, "acados_qpoases": None}
    assert b["active_bounds"]["best_of"] == "acados" and b["active_bounds"]["median_us"] == 900.0
    # wrong only with active bounds (acados's default tolerances): still the fastest, and
    # the row says so
    rows[1]["active_bounds"]["wrong"] = True
    b = best_of_row(rows, names, "acados_best", 50, "mpc")
    assert b["best_of"] == "acados_pcond" and b["active_bounds"]["best_of"] == "acados"
    rows[1]["wrong"] = True  # wrong on the run: out
    assert best_of_row(rows, names, "acados_best", 50, "mpc")["best_of"] == "acados"


def test_growth_is_the_ratio_of_the_two_largest_horizons_and_targets_use_acados_best():
    from se23gen.bench.table import growth, targets

    res = [
        _row("generated_c", 10, 5.0),
        _row("generated_c", 50, 40.0),
        _row("generated_c", 100, 100.0),
        _row("acados", 50, 100.0),
        _row("acados", 100, 250.0),
        {**_row("acados_best", 100, 250.0), "best_of": "acados"},
        {"name": "osqp", "N": 100, "config": "mpc", "median_us": None, "skipped": "x"},
    ]
    g = growth(res)
    assert g["mpc"]["generated_c"] == {
        "from_N": 50, "to_N": 100, "median": 2.5, "p99": 2.5, "active_median": None,
    }  # fmt: skip
    assert g["mpc"]["acados"]["median"] == 2.5 and "osqp" not in g["mpc"]
    assert res[2]["growth"] is g["mpc"]["generated_c"] and "growth" not in res[1]
    t = {x["target"]: x for x in targets(res, {})}
    hit = t["generated_c N=100 >= 3x faster than acados_best (acados, median)"]
    assert hit["value"] == 2.5 and hit["met"] is False


class _LoadedClock:
    """A ns clock of a machine whose speed drifts: every ``period`` solves it turns 4x
    slower or back, and every 37th solve stalls 3 ms (the VM's habits, on a schedule)."""

    def __init__(self, period=1000):
        self.now, self.solves, self.period = 0, 0, period

    def __call__(self):
        return self.now

    def spend(self, ns):
        slow = 4 if (self.solves // self.period) % 2 else 1
        self.now += ns * slow + (3_000_000 if self.solves % 37 == 36 else 0)
        self.solves += 1


class _FixedCostSolver:
    def __init__(self, clock, ns):
        self.clock, self.ns, self.prepared = clock, ns, []

    def prepare(self, qps, i):
        self.prepared.append(i)

    def solve(self, _args):
        self.clock.spend(self.ns)

    def result(self):
        return None, True, 1


def test_the_paired_growth_is_the_cost_ratio_under_drift_and_stalls():
    """Two horizons whose solves cost 40 and 84 us on a machine that turns 4x slower every
    1000 solves and stalls 3 ms every 37th: the paired growth is 2.1 exactly (median of
    the pairs), where the ratio of two rows timed in different eras is not; each replay
    walks its own sequence in order, wrapping."""
    from se23gen.bench import paired
    from se23gen.bench.recording import QPSet

    def seq(K):
        z = np.zeros((K, 8))
        return QPSet(H=np.empty((K, 0, 0)), g=z, lb=z, ub=z, xi0=np.zeros((K, 12)))

    clock = _LoadedClock()
    a = paired.Replay(50, _FixedCostSolver(clock, 40_000), seq(300), clock=clock)
    b = paired.Replay(100, _FixedCostSolver(clock, 84_000), seq(300), clock=clock)
    p = paired.paired_growth(a, b, rounds=40, block=50)
    assert p["ratio_median"] == pytest.approx(2.1, rel=1e-12)
    assert p["ratio_p10"] <= 2.1 <= p["ratio_p90"]
    assert (p["from_N"], p["to_N"], p["rounds"], p["failed_solves"]) == (50, 100, 40, 0)
    assert a.solver.prepared[:301] == [*range(300), 0]  # in order, wrapping at the end
    # the same two rows timed one after the other, in different eras of the machine
    clock2 = _LoadedClock()
    ta = paired.Replay(50, _FixedCostSolver(clock2, 40_000), seq(300), clock=clock2).block(1000)
    tb = paired.Replay(100, _FixedCostSolver(clock2, 84_000), seq(300), clock=clock2).block(1000)
    assert np.median(tb) / np.median(ta) == pytest.approx(8.4)  # the drift's, not the solver's


def test_the_paired_steps_are_the_cost_ratio_when_the_machine_slows_between_runs():
    """Two whole steps of 9 and 18 us whose replays alternate on a machine that is 4x
    slower on every third replay: the ratio is 0.5 exactly; their inputs' difference is
    reported."""
    from se23gen.bench import paired

    replays = []

    def replay(us, u):
        def once():
            slow = 4.0 if len(replays) % 3 == 2 else 1.0
            replays.append(us)
            return np.full(500, us * slow * 1e3), np.full((500, 4), u)

        return once

    p = paired.paired_steps(replay(9.0, 1.0), replay(18.0, 1.0 + 1e-12), pairs=8)
    assert p["ratio_median"] == pytest.approx(0.5, rel=1e-12)
    assert p["median_us_chosen"] == pytest.approx(9.0) and p["pairs"] == 8
    assert p["max_abs_du"] == pytest.approx(1e-12, rel=1e-3)
    assert replays[:4] == [9.0, 18.0, 18.0, 9.0]  # the order alternates


class _ScriptedReplays(bench.steps.StepReplays):
    """StepReplays whose replays are scripted (times, u, iterations), not run."""

    def __init__(self, replays, script):
        super().__init__(None, None, None, None, "t", replays)
        self.script = list(script)

    def _replay(self, n):
        for _ in range(max(0, n)):
            t, u, it = self.script.pop(0)
            self.c.append((t, u, it))
            self.py.append((2 * t, u, it))


def _rows_of(_replays):
    from se23gen.bench.timing import RowData

    return [RowData(name=n, idx=np.arange(6), times_us=np.zeros(6), U=None) for n in
            ("generated_c", "generated_ctypes")]  # fmt: skip


def test_the_step_replays_are_spread_and_a_slow_replay_moves_one_sample_a_step():
    """Three replays (first, middle, last); the second ran while the VM was 3x slower
    and the third stalled on step 4: each step's time is its median over the replays,
    the stall stays in the pooled p99, and the replays are the same computation."""
    base = np.array([10.0, 11.0, 12.0, 13.0, 14.0, 15.0])
    stalled = base.copy()
    stalled[4] = 5000.0
    u, it = np.ones((6, 4)), np.arange(6)
    r = _ScriptedReplays(3, [(base, u, it), (3 * base, u, it), (stalled, u, it)])
    r._replay(1)
    r.middle()
    assert len(r.c) == 2
    r.last()
    assert len(r.c) == 3 and not r.script
    c, py = _rows_of(r)
    r.finish(c, py)
    # the slow replay moves no step; at the stalled step, where two of the three
    # samples are off, the median is the slow replay's
    expect = base.copy()
    expect[4] = 3 * base[4]
    assert np.array_equal(c.times_us, expect) and np.array_equal(py.times_us, 2 * expect)
    assert c.extra["replays"] == 3 and c.extra["replays_identical"] is True
    assert c.extra["replay_medians_us"] == [12.5, 37.5, 12.5]
    assert c.extra["p99_pooled_us"] > 1000.0  # the stall is still reported
    # one replay that differs (another u) is said
    r2 = _ScriptedReplays(2, [(base, u, it), (base, 2 * u, it)])
    r2._replay(1)
    r2.middle()
    r2.last()
    c, py = _rows_of(r2)
    r2.finish(c, py)
    assert c.extra["replays"] == 2 and c.extra["replays_identical"] is False
    # one replay: the row is that replay, with nothing replayed later
    r1 = _ScriptedReplays(1, [(base, u, it)])
    r1._replay(1)
    r1.middle()
    r1.last()
    c, py = _rows_of(r1)
    r1.finish(c, py)
    assert np.array_equal(c.times_us, base) and c.extra["replays"] == 1


def test_the_growth_target_is_the_paired_growth_and_the_rows_growth_is_only_printed():
    """The rows' growth (timed minutes apart) is no target: only the paired one is."""
    from se23gen.bench.table import targets

    res = [_row("ocp_riccati", 50, 50.0), {**_row("ocp_riccati", 100, 120.0),
           "growth": {"from_N": 50, "to_N": 100, "median": 2.4}}]  # fmt: skip
    doc = {"paired_growth": {"mpc": {"run": {"from_N": 50, "to_N": 100, "rounds": 100,
                                             "ratio_median": 2.1}}}}  # fmt: skip
    t = {x["target"]: x for x in targets(res, doc)}
    assert not [w for w in t if "rows' medians" in w]
    pair = t["ocp_riccati mpc t(100) / t(50) <= 2.3 (paired, run QPs, median of 100 pairs)"]
    assert pair["value"] == 2.1 and pair["met"] is True
    doc["paired_growth"]["mpc"]["run"]["ratio_median"] = 2.35
    t = {x["target"]: x for x in targets(res, doc)}
    assert t["ocp_riccati mpc t(100) / t(50) <= 2.3 (paired, run QPs, median of 100 pairs)"][
        "met"] is False  # fmt: skip


class _ClockedPeer:
    """A peer whose solves cost ``ns`` on the injected clock, answered as PeerBlocks."""

    def __init__(self, clock, ns, length=300):
        self.clock, self.ns, self.length = clock, ns, length
        self.next, self.failures, self.starts = 0, 0, []

    def block(self, n):
        self.starts.append(self.next)
        out = np.empty(n)
        for j in range(n):
            a = self.clock()
            self.clock.spend(self.ns)
            out[j] = (self.clock() - a) * 1e-3
        self.next = (self.next + n) % self.length
        return out


def test_the_paired_speedup_is_the_cost_ratio_under_drift_and_stalls():
    """Ours at 10 us a solve, the peer at 45 us, in turn on a machine that turns 4x
    slower every 1000 solves and stalls 3 ms every 37th: the paired ratio is 4.5
    exactly; both walk their sequences in order."""
    from se23gen.bench import paired
    from se23gen.bench.recording import QPSet

    z = np.zeros((300, 8))
    clock = _LoadedClock()
    ours = paired.Replay(10, _FixedCostSolver(clock, 10_000),
                         QPSet(H=np.empty((300, 0, 0)), g=z, lb=z, ub=z, xi0=np.zeros((300, 12))),
                         clock=clock)  # fmt: skip
    peer = _ClockedPeer(clock, 45_000)
    p = paired.paired_speedup(ours, peer, rounds=40, block=50)
    assert p["ratio_median"] == pytest.approx(4.5, rel=1e-12)
    assert p["ratio_p10"] <= 4.5 <= p["ratio_p90"]
    # the absolute medians carry the drift (half the pairs ran 4x slower), the ratio not
    assert 10.0 <= p["median_us_ours"] <= 40.0 and 45.0 <= p["median_us_peer"] <= 180.0
    assert (p["pairs"], p["block"], p["failed_solves_ours"], p["failed_solves_peer"]) == (
        40, 50, 0, 0)  # fmt: skip
    assert peer.starts[:7] == [0, 50, 100, 150, 200, 250, 0]  # in order, wrapping
    assert ours.solver.prepared[:301] == [*range(300), 0]


def test_the_paired_step_speedup_replays_the_peer_from_its_start_each_pair():
    """Our whole step at 12 us, the peer's solves at 40 us, the machine 4x slower on every
    third call: the ratio is 40 / 12 exactly; the peer starts its sequence over each pair
    and the order within a pair alternates."""
    from se23gen.bench import paired

    calls = []

    class Clock:  # the peer's clock: 4x slower on every third call of either side
        now = 0

        def __call__(self):
            return self.now

        def spend(self, ns):
            self.now += ns * (4 if len(calls) % 3 == 2 else 1)

    clock = Clock()

    def run_ours():
        slow = 4.0 if len(calls) % 3 == 2 else 1.0
        calls.append("ours")
        return np.full(200, 12_000.0 * slow)

    peer = _ClockedPeer(clock, 40_000, length=500)
    inner = peer.block

    def peer_block(n):
        out = inner(n)
        calls.append("peer")
        return out

    peer.block = peer_block
    p = paired.paired_step_speedup(run_ours, peer, steps=200, pairs=6)
    assert p["ratio_median"] == pytest.approx(40.0 / 12.0, rel=1e-12)
    assert (p["pairs"], p["steps"]) == (6, 200)
    assert peer.starts == [0] * 6  # a whole replay each time, never the wrapped rest
    assert calls[:4] == ["ours", "peer", "peer", "ours"]


def test_the_speedup_targets_take_the_paired_ratio_where_it_was_measured():
    """Where acados_best was paired with a row the target is the paired ratio (its
    text says so and gives the rows' ratio beside); elsewhere the rows' medians."""
    from se23gen.bench.table import targets

    b = {**_row("acados_best", 10, 31.0, active={"median_us": 90.0, "best_of": "acados"}),
         "best_of": "acados_pcond"}  # fmt: skip
    b["paired"] = {
        "generated_c": {"peer": "acados_pcond", "pairs": 10, "ratio_median": 2.8},
        "ocp_riccati": {"run": {"peer": "acados_pcond", "pairs": 100, "ratio_median": 3.6},
                        "active": {"peer": "acados", "pairs": 100, "ratio_median": 3.2}},
    }  # fmt: skip
    res = [_row("generated_c", 10, 10.0), {**_row("ocp_riccati", 10, 12.0),
           "active_bounds": {"median_us": 20.0}}, b]  # fmt: skip
    t = {x["target"]: x for x in targets(res, {})}
    c = t["generated_c N=10 >= 3x faster than acados_best (acados_pcond; paired, median of 10 "
          "pairs; the rows' medians give 3.1x)"]  # fmt: skip
    assert c["value"] == 2.8 and c["met"] is False  # the rows' 3.1x does not decide
    r = t["ocp_riccati N=10 >= 3x faster than acados_best (acados_pcond; paired, median of 100 "
          "pairs; the rows' medians give 2.6x)"]  # fmt: skip
    assert r["value"] == 3.6 and r["met"] is True
    a = t["ocp_riccati N=10 with active bounds >= 3x faster than acados_best (acados; paired, "
          "median of 100 pairs; the rows' medians give 4.5x)"]  # fmt: skip
    assert a["value"] == 3.2 and a["met"] is True
    del b["paired"]  # not paired (no peers' venv, --paired-rounds 0): the rows' medians
    t = {x["target"]: x for x in targets(res, {})}
    c = t["generated_c N=10 >= 3x faster than acados_best (acados_pcond, median)"]
    assert c["value"] == pytest.approx(3.1) and c["met"] is True
    a = t["ocp_riccati N=10 with active bounds >= 3x faster than acados_best (acados, median)"]
    assert a["value"] == pytest.approx(4.5)


@pytest.mark.slow
def test_a_two_horizon_run_times_the_paired_growth_of_every_sequence(tmp_path):
    """Two small horizons: the paired growth of ocp_riccati on the run's QPs, the
    active-bound sequence, the state-row problem's run and the rate-lag problem's two,
    each with its target (the numbers are the machine's; what is checked is that they
    are there and sound)."""
    out = tmp_path / "bench.json"
    argv = [
        "bench", "--json", str(out), "--steps", "200", "--horizons", "4,8", "--skip-peers",
        "--realtime-duration", "0", "--sim-duration", "0", "--work", str(tmp_path / "work"),
        "--state-steps", "200", "--active-qps", "100", "--paired-rounds", "6", "--lag-steps", "200",
        "--row-budget", "1", "--reference-budget", "5",
    ]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    pairs = doc["paired_growth"]
    assert {k: sorted(v) for k, v in pairs.items()} == {
        "mpc": ["active", "run"], "mpc+tube": ["run"], "mpc+lag": ["active", "run"],
    }  # fmt: skip
    for config, by_sequence in pairs.items():
        for sequence, p in by_sequence.items():
            assert (p["from_N"], p["to_N"], p["rounds"], p["block"]) == (4, 8, 6, 50)
            assert p["failed_solves"] == 0
            assert all(_finite(p[k]) and p[k] > 0 for k in ("ratio_median", "median_us_from",
                                                              "median_us_to"))  # fmt: skip
            assert p["ratio_p10"] <= p["ratio_median"] <= p["ratio_p90"]
            what = (f"ocp_riccati {config} t(8) / t(4) <= 2.3 (paired, {sequence} QPs, "
                    f"median of 6 pairs)")  # fmt: skip
            assert [t["value"] for t in doc["targets"] if t["target"] == what] == [
                p["ratio_median"]
            ]


def test_the_cond_n_sweep_is_clipped_and_deduplicated():
    assert bench.peers.cond_n_candidates(1) == [1]
    assert bench.peers.cond_n_candidates(20) == [1, 2, 5, 10, 20]
    assert bench.peers.cond_n_candidates(50) == [1, 2, 5, 10, 12, 25, 50]
    assert bench.peers.cond_n_candidates(100) == [1, 2, 5, 10, 25, 50, 100]


def test_spread_order_is_a_permutation_whose_prefixes_spread():
    for K in (1, 2, 7, 200, 1000):
        o = bench.spread_order(K)
        assert sorted(o.tolist()) == list(range(K))
    o = bench.spread_order(1000)[:10]
    assert np.max(np.diff(np.sort(o))) <= 200  # the first ten cover the whole run


def test_options_are_validated():
    from se23gen.exceptions import Se23genError

    with pytest.raises(Se23genError, match="--steps"):
        bench.BenchOptions(steps=3)
    with pytest.raises(Se23genError, match="--horizons"):
        bench.BenchOptions(horizons=(0,))
    with pytest.raises(Se23genError, match="--configs"):
        bench.BenchOptions(configs=("nope",))
    with pytest.raises(Se23genError, match="--paired-rounds"):
        bench.BenchOptions(paired_rounds=-1)
    with pytest.raises(Se23genError, match="--lag-steps"):
        bench.BenchOptions(lag_steps=5)
    for bad in (0, 102, 2.5, True):
        with pytest.raises(
            Se23genError, match=r"--step-replays .* allowed an integer in \[1, 101\]"
        ):
            bench.BenchOptions(step_replays=bad)
    assert main(["bench", "--horizons", "10,x"]) == 2


# --------------------------------------------------------------------------------------
# The registries: rows are added in one place
# --------------------------------------------------------------------------------------


def test_the_registries_give_the_table_order_and_find_their_files():
    assert bench.ROW_NAMES == (
        "generated_c", "generated_ctypes", "generated_qp_only", "python_reference",
        "clarabel", "osqp", "daqp", "qpoases", "qrqp", "qrqp_codegen", "ocp_riccati",
        "acados", "acados_pcond", "acados_qpoases", "acados_best", "tinympc",
    )  # fmt: skip
    from se23gen.bench import peers, steps

    for peer in bench.PEER_ROWS:
        assert peer.env in bench.PEERS and (peers.PEERS_DIR / peer.script).is_file(), peer.name
    assert steps.HARNESS_SOURCE.is_file() and steps.HARNESS_SOURCE.suffix == ".c"


class _NoSetUp:
    def __init__(self, *_a):
        raise RuntimeError("not installed here")


def test_a_qp_row_that_cannot_be_set_up_is_skipped_unless_required(qps, monkeypatch):
    from se23gen.bench import runner, solvers
    from se23gen.bench.recording import active_bound_set

    cfg, rec, q, _, lib_dir = qps
    ctx = solvers.SolverContext(cfg=cfg, lib_dir=lib_dir, sizes={}, rec=rec, work=None)
    aq, _idx, _scale = active_bound_set(q, 5)
    registry = (
        solvers.QPRow("daqp", lambda c, qq: bench.DaqpQP(qq), required=True),
        solvers.QPRow("absent", lambda c, qq: _NoSetUp()),
    )
    monkeypatch.setattr(runner, "QP_ROWS", registry)
    rows = runner._qp_rows(ctx, q, aq, 0.0, 10, "mpc", "t")
    assert [r.name if isinstance(r, bench.RowData) else r["name"] for r in rows] == [
        "daqp",
        "absent",
    ]
    assert rows[0].U.shape == (len(q), q.n) and rows[0].U_active.shape == (len(aq), q.n)
    assert rows[1] == bench.skipped_row("absent", 10, "mpc", "set-up failed: not installed here")
    monkeypatch.setattr(runner, "QP_ROWS", (solvers.QPRow("absent", registry[1].make, True),))
    with pytest.raises(RuntimeError, match="not installed here"):
        runner._qp_rows(ctx, q, aq, 0.0, 10, "mpc", "t")


def test_each_peer_gets_the_common_inputs_and_its_own(qps, tmp_path, monkeypatch):
    from se23gen.bench.peers import rows as peer_rows_mod
    from se23gen.bench.recording import active_bound_set

    cfg, rec, q, _, _ = qps
    aq, a_idx, _ = active_bound_set(q, 4)
    given = {}

    def fake_run_peer(peer, python, inputs, work, tag, timeout_s):
        given[peer.name] = inputs
        K, m = inputs["lb"].shape
        res = {"U": np.zeros((K, m)), "time_us": np.ones(K), "meta": np.array('{"v": 1}')}
        res.update(qp_iter=np.ones(K), status=np.zeros(K), wall_us=np.full(K, 3.0))
        res.update(iterations=np.ones(K), solved=np.ones(K), U_active=np.zeros((len(aq), m)))
        return res, ""

    monkeypatch.setattr(peer_rows_mod, "run_peer", fake_run_peer)
    opts = bench.BenchOptions(steps=10, horizons=(10,), skip_peers=True, work=tmp_path)
    envs = {"acados": ("py-a", {"package": "a"}), "tinympc": ("py-t", {"package": "t"})}
    rows = bench.peer_rows(cfg, "mpc", rec, q, opts, envs, "t", (aq, a_idx))
    common = {"N", "Q", "R", "xi0", "lb", "ub", "budget_s", "active_xi0", "active_lb", "active_ub"}
    acados_in = common | {"nx", "h", "mode", "P", "p", "consts", "active_p"}
    assert set(given["acados"]) == set(given["acados_qpoases"]) == acados_in
    assert set(given["acados_pcond"]) == acados_in | {"cond_n", "sweep_steps"}
    assert given["acados_pcond"]["cond_n"].tolist() == [1, 2, 5, 10]  # N = 10
    assert set(given["tinympc"]) == common | {"A", "B"}
    assert given["acados"]["active_p"].shape[0] == len(aq)
    acados, pcond, qpoases, tiny = rows
    assert [r.name for r in rows] == ["acados", "acados_pcond", "acados_qpoases", "tinympc"]
    assert list(acados.extra) == ["wall_us_median", "peer"] and list(tiny.extra) == ["peer"]
    assert list(pcond.extra) == ["wall_us_median", "qp_solver_cond_N", "peer"]
    assert acados.extra["peer"] == {"v": 1, "env": {"package": "a"}}
    assert acados.solver_ok.all() and tiny.solver_ok.all() and tiny.U_active.shape[0] == len(aq)


STUBS = Path(__file__).resolve().parent / "bench_peer_stubs"


def test_the_peer_scripts_keep_their_contract_with_the_bench(qps, tmp_path):
    """Both peer scripts, run by run_peer as the bench runs them, on stand-in solvers
    (tests/bench_peer_stubs: the real ones install from PyPI into .bench/ venvs): their
    inputs, options, model and outputs are what the bench's side reads."""
    from se23gen.bench import peers
    from se23gen.bench.peers import stage_data
    from se23gen.bench.recording import active_bound_set
    from se23gen.controllers.mpc import SE23MPC

    cfg, rec, q, _, _ = qps
    aq, a_idx, _ = active_bound_set(q, 4)
    python = tmp_path / "python"  # run_peer drops PYTHONPATH: put the stand-ins on it here
    python.write_text(f'#!/bin/sh\nPYTHONPATH={STUBS} exec {sys.executable} "$@"\n')
    os.chmod(python, 0o755)
    opts = bench.BenchOptions(steps=10, horizons=(10,), skip_peers=True, work=tmp_path)
    envs = {"acados": (str(python), {}), "tinympc": (str(python), {})}
    rows = bench.peer_rows(cfg, "mpc", rec, q, opts, envs, "t", (aq, a_idx))
    # the stand-in wheel has no libacados: the qpOASES row says the build lacks it
    qpoases = rows.pop(2)
    assert qpoases["name"] == "acados_qpoases" and qpoases["steps"] == 0
    assert "this acados build has no FULL_CONDENSING_QPOASES" in qpoases["skipped"]
    assert [r.name for r in rows] == ["acados", "acados_pcond", "tinympc"]
    N = cfg.mpc.horizon
    sweep = rows[1].extra["peer"]["cond_n_sweep"]  # one build per cond_N, the best kept
    assert [e["cond_N"] for e in sweep] == peers.cond_n_candidates(N) == [1, 2, 5, 10]
    assert rows[1].extra["qp_solver_cond_N"] in [e["cond_N"] for e in sweep]
    for c in (1, 2, 5):
        ocp_c = json.loads((tmp_path / "peers" / "acados_pcond-t" / "acados" / f"ocp_c{c}.json")
                           .read_text())  # fmt: skip
        assert ocp_c["qp_solver"] == "PARTIAL_CONDENSING_HPIPM" and ocp_c["qp_solver_cond_N"] == c
    for r in rows:
        assert r.active_times_us.shape == (len(aq),), r.name  # timed on the active sequence
        assert r.U.shape == (len(q), 4 * N) and r.times_us.shape == (len(q),), r.name
        assert r.U_active.shape == (len(aq), 4 * N) and r.solver_ok.all(), r.name
        assert bench.score(r.U, r.U, q.lb, q.ub)["bound_violation"] == 0.0, r.name
        assert r.extra["peer"]["solver"] == r.name.split("_")[0]  # acados / tinympc
    assert rows[0].extra["peer"]["qp_solver"] == "FULL_CONDENSING_HPIPM"
    assert rows[1].extra["peer"]["qp_solver"] == "PARTIAL_CONDENSING_HPIPM"
    ocp = json.loads((tmp_path / "peers" / "acados-t" / "acados" / "ocp.json").read_text())
    assert ocp["qp_solver"] == "FULL_CONDENSING_HPIPM" and ocp["nlp_solver_type"] == "SQP_RTI"
    assert ocp["integrator_type"] == "DISCRETE" and ocp["tf"] == float(N)  # unit time steps
    W = np.diag(2.0 * np.concatenate([np.asarray(cfg.mpc.Q), np.asarray(cfg.mpc.R)]))
    assert np.array_equal(ocp["W"], W)
    assert np.array_equal(ocp["W_e"], 2.0 * stage_data.terminal_cost(cfg))
    # the script's CasADi model of the stage blocks is the bench's A_0, B_0 of step 0
    As, Bs = SE23MPC(cfg.mpc, cfg.params, cfg.mpc.step).models(rec.window[0])
    assert np.max(np.abs(np.asarray(ocp["A0"]) - As[0])) <= 1e-12
    assert np.max(np.abs(np.asarray(ocp["B0"]) - Bs[0])) <= 1e-12


def _stub_python(tmp_path):
    """A python that puts the stand-in solvers on its path (run_peer drops PYTHONPATH)."""
    python = tmp_path / "python"
    python.write_text(f'#!/bin/sh\nPYTHONPATH={STUBS} exec {sys.executable} "$@"\n')
    os.chmod(python, 0o755)
    return str(python)


def test_the_acados_peer_serves_blocks_of_the_bench_sequences(qps, tmp_path):
    """acados_peer.py --serve on the stand-in solver, as the bench's pairing starts it:
    one build (the kept qp_solver_cond_N where it condenses partially), ``ready``, then
    blocks of either sequence timed by time_tot, wrapping; a request it cannot read is
    an error it names, and the server goes on; close ends the process."""
    from se23gen.bench.peers import PEER_ROWS, PeerBlocks, PeerProblem, peer_inputs, serve_peer
    from se23gen.bench.recording import active_bound_set
    from se23gen.exceptions import Se23genError

    cfg, rec, q, _, _ = qps
    aq, a_idx, _ = active_bound_set(q, 4)
    problem = PeerProblem(cfg, rec, q, aq, a_idx)
    pcond = next(p for p in PEER_ROWS if p.name == "acados_pcond")
    inputs = peer_inputs(pcond, problem, 1.0)
    with serve_peer(pcond, _stub_python(tmp_path), inputs, tmp_path, "t", 2) as server:
        t, status = server.block("run", 0, 3)
        assert t.tolist() == [10.0] * 3 and status.tolist() == [0] * 3  # time_tot 1e-5 s
        run = PeerBlocks(server, "run", len(q))
        assert run.block(len(q) + 2).shape == (len(q) + 2,) and run.next == 2  # wrapped
        active = PeerBlocks(server, "active", len(aq))
        assert active.block(3).shape == (3,) and active.failures == 0
        with pytest.raises(Se23genError, match="unknown request 'block nope 0 1'"):
            server.block("nope", 0, 1)
        with pytest.raises(Se23genError, match="START >= 0 and COUNT >= 1"):
            server.block("run", 0, 0)
        assert server.block("run", 5, 1)[0].tolist() == [10.0]  # still serving
        proc = server.proc
    assert proc.poll() == 0  # asked to quit, it did
    built = list((tmp_path / "peers" / "acados_pcond-t-serve" / "acados").glob("*.json"))
    assert len(built) == 1  # one solver, not the sweep
    doc = json.loads(built[0].read_text())
    assert doc["qp_solver"] == "PARTIAL_CONDENSING_HPIPM" and doc["qp_solver_cond_N"] == 2


def test_a_peer_server_that_hangs_or_dies_is_an_error_naming_it(tmp_path):
    """A server that never says ready is killed at its time limit; one that exits early,
    before ready or before an answer, is reported with its exit code; none is left."""
    from se23gen.bench.peers import PeerServer
    from se23gen.exceptions import Se23genError

    log = tmp_path / "serve.log"
    hang = [sys.executable, "-c", "import time; time.sleep(600)"]
    with pytest.raises(Se23genError, match=r"no answer in 0.5 s"):
        PeerServer(hang, log, tmp_path, ready_timeout_s=0.5)
    die = [sys.executable, "-c", "import sys; sys.exit(3)"]
    with pytest.raises(Se23genError, match=r"exited \(3\) early"):
        PeerServer(die, log, tmp_path)
    once = [sys.executable, "-c", "print('ready', flush=True)"]
    server = PeerServer(once, log, tmp_path)
    with pytest.raises(Se23genError, match=r"(exited \(0\) early|cannot send a request)"):
        server.block("run", 0, 1)
    server.close()
    assert server.proc.poll() == 0
    mute = [sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(600)"]
    server = PeerServer(mute, log, tmp_path, answer_timeout_s=0.5)
    with pytest.raises(Se23genError, match=r"no answer in 0.5 s"):
        server.block("run", 0, 1)
    assert server.proc.poll() is not None  # killed, not left running
    server.close()
