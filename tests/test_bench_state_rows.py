"""``se23gen bench``'s problem with active state rows (se23gen.bench.state_rows).

On a short seeded closed loop of the tube's generated step at N = 10 (aggressive
circle-fast): the condensed form of the rows is the stage-wise one, the tight
reference with rows is certified and agrees with the stage-wise twin, a perturbed
answer is wrong, the polish does not depend on its seed, the ``ocp_riccati`` row
solves the same problem as the reference, the acados peer script is given the same
rows and slack weights (stand-in solver), and the targets and verdicts of the
``NAME+tube`` rows read as the table says.  No timing assertions.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from se23gen import bench, ocp_qp
from se23gen.bench import state_rows as sr
from se23gen.bench.peers.stage_data import stage_params, terminal_cost
from se23gen.controllers.mpc import _state_rows

pytestmark = pytest.mark.integration

STUBS = Path(__file__).resolve().parent / "bench_peer_stubs"


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    """(cfg, rec, qps, rows, stage, U*, info, active, work) of 300 steps of the tube's step."""
    from se23gen.bench.library import generated_dir

    work = tmp_path_factory.mktemp("bench-tube")
    _, base, _ = bench.library_dir("mpc", 10, work)
    cfg = sr.tube_config(base)
    lib_dir, _ = generated_dir(cfg, work)
    flown = bench.record_closed_loop(lib_dir, 300 + sr.EXTRA_STEPS, 0, sr.scenario(), sr.TRAJECTORY)
    rec = sr.trimmed(flown, sr.binding_window(flown, 300))
    qps, _ = bench.extract_qps(lib_dir, rec)
    rows = _state_rows(cfg.qp.state_bounds, 10, cfg.nx)
    stage = stage_params(cfg, rec)
    Ustar, info, act = sr.reference_with_rows(qps, rows, stage, None, 0.0, workers=1)
    return cfg, rec, qps, rows, stage, Ustar, info, act, work


def _ocp(cfg, qps, i, rows, stage):
    A, B = sr.stage_models(stage[0][i], stage[1], stage[2], cfg.nx)
    mc = cfg.mpc
    return ocp_qp.OCPQP(
        A=A, B=B, x0=qps.xi0[i], Q=2.0 * np.diag(mc.Q), R=2.0 * np.diag(mc.R),
        P=2.0 * terminal_cost(cfg), lbu=qps.lb[i].reshape(10, 4), ubu=qps.ub[i].reshape(10, 4),
        **rows,
    )  # fmt: skip


def test_the_tube_binds_and_the_window_starts_before_it(tube):
    cfg, rec, qps, _, _, Ustar, info, act, _ = tube
    assert [b.state for b in cfg.qp.state_bounds] == ["p_x", "p_y", "p_z"]
    assert all(b.soft and b.l1 == sr.TUBE_L1 and b.upper == sr.TUBE_M for b in cfg.qp.state_bounds)
    assert info["unresolved_steps"] == 0 and info["tight_not_kkt_certified"] == 0
    assert info["rows_per_qp"] == 30 and 0 < info["qps_with_active_rows"] == int(act.sum())
    assert info["active_rows_max"] <= 30 and sum(info["active_stages_histogram"]) > 0
    assert not act[0]  # the window opens before the first binding QP
    # the recording's position error reaches the tube's half-width BINDING_MARGIN steps in
    err = np.linalg.norm(rec.state[:, :3] - rec.window[:, 0, :3], axis=1)
    assert err[sr.BINDING_MARGIN] >= sr.TUBE_M > np.max(err[: sr.BINDING_MARGIN])


def test_the_condensed_rows_are_the_stage_wise_rows(tube):
    cfg, _, qps, rows, stage, _, _, _, _ = tube
    rng = np.random.default_rng(7)
    for i in (0, len(qps) // 2, len(qps) - 1):
        q = _ocp(cfg, qps, i, rows, stage)
        U = rng.uniform(qps.lb[i], qps.ub[i])
        x = ocp_qp.simulate(q, U)
        rs = sr.qp_rows(qps, i, rows, stage)
        assert rs.c.size == 30 and rs.stage.tolist() == np.repeat(np.arange(1, 11), 3).tolist()
        assert np.allclose(rs.G @ U + rs.c, x[1:, 6:9].reshape(-1), rtol=0, atol=1e-12)
        # the step's condensed H, g are the stage-wise cost: the same objective
        f_cond = 0.5 * U @ qps.H[i] @ U + qps.g[i] @ U
        f0 = ocp_qp.objective(q, np.zeros(40))
        assert abs(ocp_qp.objective(q, U) - f0 - f_cond) <= 1e-9 * max(1.0, abs(f_cond))


def test_the_reference_is_the_stage_wise_twin_and_a_perturbed_answer_is_wrong(tube):
    cfg, _, qps, rows, stage, Ustar, _, act, _ = tube
    ws = None
    U_twin = np.empty_like(Ustar)
    for i in range(len(qps)):
        r = ocp_qp.solve(_ocp(cfg, qps, i, rows, stage), ws)
        assert r.status == ocp_qp.OK
        ws = ocp_qp.shift(r.ws, 0)
        U_twin[i] = r.u.reshape(-1)
    sc = bench.score(U_twin, Ustar, qps.lb, qps.ub)
    assert not sc["wrong"] and sc["max_err"] <= 1e-9
    bad = U_twin.copy()
    i = int(np.flatnonzero(act)[0])
    bad[i, 0] += 1e-4 * (qps.ub[i, 0] - qps.lb[i, 0])
    assert bench.score(bad, Ustar, qps.lb, qps.ub)["wrong_steps"] == 1


def test_the_polish_finds_the_same_optimum_from_any_seed_and_certifies_only_it(tube):
    _, _, qps, rows, stage, Ustar, _, act, _ = tube
    span = qps.ub - qps.lb
    for i in np.flatnonzero(act)[:5]:
        rs = sr.qp_rows(qps, int(i), rows, stage)
        for seed in (np.zeros(40), qps.lb[i], qps.ub[i]):
            U, ok = sr.kkt_polish(qps.H[i], qps.g[i], qps.lb[i], qps.ub[i], rs, seed)
            assert ok and np.max(np.abs(U - Ustar[i]) / span[i]) <= 1e-9
        # a cap of one pass from a wrong seed is not certified
        _, ok = sr.kkt_polish(qps.H[i], qps.g[i], qps.lb[i], qps.ub[i], rs, qps.ub[i], 1)
        assert not ok


def test_the_seeded_reference_agrees_with_the_tight_one(tube):
    _, _, qps, rows, stage, Ustar, _, _, _ = tube
    # budget 0 with seeds: every QP takes a tight solve and the seeded polish, compared
    U2, info, _ = sr.reference_with_rows(qps, rows, stage, Ustar, 1e-9, workers=1)
    assert info["certified_polish_steps"] + info["tight_steps"] == len(qps)
    assert info["max_polish_vs_tight"] <= 1e-9 and info["tight_steps"] >= 20
    assert np.max(np.abs(U2 - Ustar) / (qps.ub - qps.lb)) <= 1e-9


def test_the_ocp_riccati_row_has_the_rows_and_matches_the_reference(tube):
    from se23gen.bench.solvers import OcpRiccatiQP, SolverContext
    from se23gen.bench.timing import run_qp_solver

    cfg, rec, qps, _, _, Ustar, _, act, work = tube
    ctx = SolverContext(cfg=cfg, lib_dir=work, sizes={}, rec=rec, work=work)
    s = OcpRiccatiQP(ctx, qps)
    assert (s.c.nc, s.c.ncN, s.c.method) == (3, 3, "schur") and "33 state rows" in s.note
    rd = run_qp_solver(s, qps, np.arange(len(qps)), 0.0)
    sc = bench.score(rd.U, Ustar[rd.idx], qps.lb[rd.idx], qps.ub[rd.idx])
    assert not sc["wrong"] and sc["max_err"] <= 1e-9
    entry = sr.active_rows_entry(Ustar, qps, act)(rd)
    assert entry["qps"] == entry["steps"] == int(act.sum()) and not entry["wrong"]
    assert entry["subset"] == "steps with an active state row"


def test_daqp_with_the_rows_and_their_slacks_solves_the_same_problem(tube):
    from se23gen.bench.solvers import QP_ROWS, DaqpRowsQP, SolverContext
    from se23gen.bench.timing import run_qp_solver

    cfg, rec, qps, _, _, Ustar, _, act, work = tube
    assert {r.name for r in QP_ROWS if r.make_rows} == {"daqp", "ocp_riccati"}
    ctx = SolverContext(cfg=cfg, lib_dir=work, sizes={}, rec=rec, work=work)
    rd = run_qp_solver(DaqpRowsQP(ctx, qps), qps, np.arange(len(qps)), 0.0)
    sc = bench.score(rd.U, Ustar[rd.idx], qps.lb[rd.idx], qps.ub[rd.idx])
    assert not sc["wrong"] and rd.solver_ok.all(), sc
    assert not sr.active_rows_entry(Ustar, qps, act)(rd)["wrong"]


def test_acados_is_given_the_same_rows_and_slack_weights(tube, tmp_path):
    from se23gen.bench.peers import rows as pr

    cfg, rec, qps, _, _, _, _, _, _ = tube
    inp = pr.state_bound_inputs(cfg)
    assert inp["sbx_idx"].tolist() == [6, 7, 8] and inp["sbx_soft"].tolist() == [1, 1, 1]
    assert inp["sbx_lo"].tolist() == [-sr.TUBE_M] * 3 and inp["sbx_hi"].tolist() == [sr.TUBE_M] * 3
    assert inp["sbx_z"].tolist() == [sr.TUBE_L1] * 3 and inp["sbx_Z"].tolist() == [sr.TUBE_L2] * 3
    assert inp["qp_iter_max"] == pr.STATE_ROWS_QP_ITER_MAX
    assert pr.state_bound_inputs(bench.library_dir("mpc", 10, tmp_path)[1]) == {}
    python = tmp_path / "python"  # the stand-in acados (tests/bench_peer_stubs)
    python.write_text(f'#!/bin/sh\nPYTHONPATH={STUBS} exec {sys.executable} "$@"\n')
    os.chmod(python, 0o755)
    opts = bench.BenchOptions(steps=10, horizons=(10,), skip_peers=True, work=tmp_path)
    envs = {"acados": (str(python), {}), "tinympc": (str(python), {})}
    rows = bench.peer_rows(cfg, "mpc+tube", rec, qps, opts, envs, "t")
    assert [r.name if not isinstance(r, dict) else r["name"] for r in rows] == [
        "acados", "acados_pcond", "acados_qpoases", "tinympc",
    ]  # fmt: skip
    assert "TinyMPC's state bounds are hard boxes" in rows[3]["skipped"]
    ocp = json.loads((tmp_path / "peers" / "acados-t" / "acados" / "ocp.json").read_text())
    assert ocp["idxbx"] == ocp["idxbx_e"] == [6, 7, 8]
    assert ocp["lbx"] == ocp["lbx_e"] == [-sr.TUBE_M] * 3
    assert ocp["ubx"] == ocp["ubx_e"] == [sr.TUBE_M] * 3
    assert ocp["idxsbx"] == ocp["idxsbx_e"] == [0, 1, 2]
    for k in ("zl", "zu", "zl_e", "zu_e"):
        assert ocp[k] == [sr.TUBE_L1] * 3, k
    for k in ("Zl", "Zu", "Zl_e", "Zu_e"):
        assert ocp[k] == [sr.TUBE_L2] * 3, k
    assert rows[0].extra["peer"]["qp_solver_iter_max"] == pr.STATE_ROWS_QP_ITER_MAX


def _row(name, N, med, config="mpc+tube", active=None, best_of=None):
    r = {"name": name, "N": N, "config": config, "median_us": med, "p99_us": 2.0 * med}
    r.update(wrong=False, max_err=0.0, active_bounds=active)
    if best_of:
        r["best_of"] = best_of
    return r


def test_the_state_row_targets_and_verdicts():
    from se23gen.bench.table import targets, verdict

    act = {"median_us": 100.0, "wrong": False, "best_of": "acados_pcond"}
    res = [
        _row("generated_c", 50, 50.0, config="mpc"),
        _row("generated_c", 50, 80.0, active={"median_us": 250.0, "wrong": False}),
        _row("ocp_riccati", 50, 90.0, active={"median_us": 20.0, "wrong": False}),
        _row("acados_best", 50, 300.0, active={**act, "median_us": 600.0}, best_of="acados"),
    ]
    t = {x["target"]: x for x in targets(res, {})}
    assert t["generated_c N=50 median <= 60 us (no active constraint)"]["met"]
    hit = t["generated_c mpc+tube N=50 median <= 200 us with active state rows"]
    assert hit["value"] == 250.0 and not hit["met"]
    hit = t["generated_c mpc+tube N=50 >= 3x faster than acados_best (acados, median)"]
    assert hit["value"] == 300.0 / 80.0 and hit["met"]
    what = "ocp_riccati mpc+tube N=50 with active state rows >= 3x faster than acados_best"
    hit = t[f"{what} (acados_pcond, median)"]
    assert hit["value"] == 30.0 and hit["met"]
    a = {"wrong": True, "wrong_steps": 2, "qps": 9, "subset": "steps with an active state row"}
    row = {**_row("acados", 50, 1.0), "wrong_steps": 0, "steps": 9, "active_bounds": a}
    assert verdict(row) == "WRONG with active state rows (2/9)"


def test_state_steps_is_validated_and_zero_skips_the_problem():
    from se23gen.exceptions import Se23genError

    for bad in (-1, 5, 1.5, True):
        with pytest.raises(Se23genError, match="--state-steps"):
            bench.BenchOptions(state_steps=bad)
    assert bench.BenchOptions(state_steps=0).state_steps == 0
