"""The generated box-QP solver (templates/se23_qp.{h,c}.j2) and its numpy twin se23gen.qp.

The templates are rendered into a tmp dir (with se23_types.h from its template,
banner "test"), compiled with ``gcc -O2 -std=c99 -Wall -Wextra -Werror
-pedantic -fPIC -shared -DSE23_NO_TIMER`` and called through ctypes.  Checks:
the C code and the twin take the same steps (status and iteration count equal,
U equal to round-off); both agree with a tight reference (Clarabel at 1e-12,
polished and KKT-certified, :func:`se23gen.qp_reference.solve_box_qp`) and,
for random problems, with the solution they were built around, to
max |U - U*| / (ub - lb) <= 1e-6; the KKT conditions hold directly; warm starts
pay; bad input gets the right status and a finite U; the C surface rules
(warning-free for double and float under gcc and clang, no malloc, only se23_
symbols, shape comments).  Every random draw is seeded.
"""

from __future__ import annotations

import re
import subprocess

import jinja2
import numpy as np
import pytest
import qp_harness as hz

from se23gen import qp
from se23gen.controllers.mpc_config import default_config, paper_config
from se23gen.qp_reference import solve_box_qp

SEED = 20240611
ACC = 1e-6  # max |U - U*| / (ub - lb)
KKT_TOL = 1e-12  # Jacobi-scaled, relative KKT residuals (see qp_harness.kkt_check)


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """get(n, real="double", cc="gcc") -> a CQP of a library built for n variables."""
    base = tmp_path_factory.mktemp("se23qp")
    cache: dict = {}

    def get(n: int, real: str = "double", cc: str = "gcc") -> hz.CQP:
        key = (n, real, cc)
        if key not in cache:
            src = hz.render(base / f"n{n}", n)
            cache[key] = hz.CQP(hz.compile_so(src, real=real, cc=cc), n, real=real)
        return cache[key]

    return get


@pytest.fixture(scope="module")
def closed_loop():
    """{(config, N): [(H, g, lb, ub), ...]} from SE23MPC on a circle, perturbed start.

    The paper's MPC (Q up to 9e9, rates saturated for the first ~60 steps) from a
    2 cm / 0.05 rad offset; the default MPC from 1 m / 0.8 rad / 1 m/s (thrust
    and rates saturated early on).
    """
    runs = {
        "paper": (paper_config(), {"offset": 0.02, "rotvec": 0.05}),
        "default": (default_config(), {"offset": 1.0, "rotvec": 0.8, "velocity": 1.0}),
    }
    steps = {10: 150, 20: 30, 40: 8}
    out = {}
    for name, (cfg, kw) in runs.items():
        for N, k in steps.items():
            out[(name, N)] = hz.closed_loop_qps(cfg.replace(horizon=N), k, **kw)
    return out


def _rel_err(U, V, lb, ub):
    return float(np.max(np.abs(U - V) / (ub - lb)))


def _objective(H, g, U):
    return 0.5 * U @ H @ U + g @ U


def _assert_kkt(H, g, lb, ub, U, tol=KKT_TOL):
    k = hz.kkt_check(H, g, lb, ub, U)
    assert k["violation"] == 0.0, k
    assert k["stationarity"] <= tol, k
    assert k["wrong_sign"] <= tol, k


# --------------------------------------------------------------------------------------
# Accuracy, C = twin
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_1000_random_problems_c_equals_twin_and_matches_the_reference(build):
    """Random SPD H with cond up to ~1e10 (badly scaled and intrinsically
    ill-conditioned), 10-60 % active bounds, cold starts."""
    rng = np.random.default_rng(SEED)
    sizes = [6] * 250 + [12] * 250 + [24] * 250 + [40] * 200 + [80] * 50
    worst_ref = worst_true = 0.0
    n_ref = 0
    conds = []
    active = []
    for n in sizes:
        lc = rng.uniform(0.0, 7.0)
        ls = rng.uniform(0.0, 10.0 - lc)
        H, g, lb, ub, U_true = hz.random_qp(rng, n, lc, ls)
        c = build(n)
        c.init()
        U, status, it = c.solve(H, g, lb, ub)
        Ut, st_t, it_t, _ = qp.solve(H, g, lb, ub)
        assert (status, it) == (st_t, it_t) == (qp.OK, it)
        assert np.array_equal(U, Ut)  # bitwise, up to the sign of zeros
        ref = solve_box_qp(H, g, lb, ub, tight=True, polish=True)
        if ref.kkt_certified:  # (its polish may cycle: then U_true alone decides)
            worst_ref = max(worst_ref, _rel_err(U, ref.U, lb, ub))
            n_ref += 1
        _assert_kkt(H, g, lb, ub, U)
        worst_true = max(worst_true, _rel_err(U, U_true, lb, ub))
        conds.append(np.linalg.cond(H))
        active.append(np.mean((U_true == lb) | (U_true == ub)))
    assert 1e9 < max(conds) < 1e11  # the sample does reach cond ~ 1e10
    assert 0.05 < np.mean(active) < 0.6
    assert n_ref >= 950
    assert worst_ref <= ACC
    assert worst_true <= ACC


@pytest.mark.slow
def test_degenerate_problems_do_not_cycle(build):
    """Bounds through the unconstrained minimiser (zero multipliers): decisions at
    round-off level, where a naive rule cycles (drop, zero step back, drop...)."""
    rng = np.random.default_rng(SEED + 8)
    worst = 0.0
    for k in range(300):
        n = (6, 12, 30)[k % 3]
        H, g, lb, ub, U_true = hz.random_qp(
            rng, n, rng.uniform(0, 4), rng.uniform(0, 4), degenerate=True
        )
        c = build(n)
        c.init()
        U, status, it = c.solve(H, g, lb, ub)
        Ut, st_t, it_t, _ = qp.solve(H, g, lb, ub)
        assert (status, it) == (st_t, it_t) and status == qp.OK
        assert np.array_equal(U, Ut)
        assert it <= 3 * n
        _assert_kkt(H, g, lb, ub, U, tol=1e-10)
        worst = max(worst, _rel_err(U, U_true, lb, ub))
    assert worst <= ACC


def test_a_round_off_multiplier_does_not_cycle(build):
    """A constructed warm start: x stationary on F to round-off, the bound of U_0
    with a multiplier just beyond tau of the wrong sign, and the free gradient
    noise (within tau) aligned so that after dropping it the Newton step moves
    U_0 *out* of the box.  The zero step puts the bound back; it is then held, so
    the solve ends in one step instead of cycling drop / zero step to max_iter."""
    n = 8
    rho = 0.999  # variable 0 coupled to the rest through a near-singular direction
    H = np.eye(n)
    H[0, 1:] = H[1:, 0] = -rho / np.sqrt(n - 1)
    Hinv = np.linalg.inv(H)
    tau = qp.TOL_FACTOR * qp.EPS  # the tolerance unit at x below (S = 1)
    lb, ub = np.full(n, -4.0), np.full(n, 4.0)
    lb[0] = 1.0
    x = np.zeros(n)
    x[0] = 1.0
    g = np.zeros(n)
    g[1:] = 1.3 * tau * np.sign(Hinv[0, 1:]) - H[1:, 0]  # free gradients 1.3 tau
    g[0] = -2.5 * tau - H[0, 0]  # lam_0 = -2.5 tau: wrong sign at lb (its tau_0 = 2 tau)
    r = H @ x + g
    assert -(Hinv @ r)[0] < 0  # the step after dropping the bound points outward
    state = np.zeros(n, dtype=np.int8)
    state[0] = -1
    c = build(n)
    c.init()
    v = c.view
    for i in range(n):
        v.state[i] = int(state[i])
        v.x[i] = float(x[i])
    v.warm = 1
    U, status, it = c.solve(H, g, lb, ub, max_iter=50)
    Ut, st_t, it_t, _ = qp.solve(H, g, lb, ub, qp.WorkspaceState(state, x, True), max_iter=50)
    assert (status, it) == (st_t, it_t) == (qp.OK, 1)
    assert np.array_equal(U, Ut) and U[0] == lb[0]
    _assert_kkt(H, g, lb, ub, U)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "default"])
@pytest.mark.parametrize("N", [10, 20, 40])
def test_closed_loop_qps_warm_and_cold(build, closed_loop, name, N):
    """SE23MPC's QPs along a closed-loop run: warm (se23_qp_shift between steps)
    and cold, C = twin step for step, both = the tight reference, KKT direct."""
    qps = closed_loop[(name, N)]
    n = 4 * N
    c = build(n)
    cold = hz.CQP(c.path, n)  # the same library, a second workspace
    c.init()
    ws = qp.init_state(n)
    it_warm = it_cold = 0
    n_active = 0
    for k, (H, g, lb, ub) in enumerate(qps):
        if k:
            c.shift(4)
            ws = qp.shift(ws, 4)
        U, status, it = c.solve(H, g, lb, ub)
        Ut, st_t, it_t, ws = qp.solve(H, g, lb, ub, ws)
        assert (status, it) == (st_t, it_t) and status == qp.OK
        assert np.array_equal(U, Ut)  # bitwise, up to the sign of zeros
        cold.init()
        Uc, st_c, itc = cold.solve(H, g, lb, ub)
        assert st_c == qp.OK
        ref = solve_box_qp(H, g, lb, ub, tight=True, polish=True)
        assert ref.kkt_certified
        assert _rel_err(U, ref.U, lb, ub) <= ACC
        assert _rel_err(Uc, ref.U, lb, ub) <= ACC
        _assert_kkt(H, g, lb, ub, U)
        _assert_kkt(H, g, lb, ub, Uc)
        it_warm += it
        it_cold += itc
        n_active += int(np.sum((U == lb) | (U == ub)))
    assert n_active > 0  # bounds are active along these runs
    assert it_warm < it_cold


@pytest.mark.slow
def test_paper_mpc_saturates_and_warm_start_needs_few_steps(build, closed_loop):
    qps = closed_loop[("paper", 10)]
    c = build(40)
    c.init()
    its, frac = [], []
    for k, (H, g, lb, ub) in enumerate(qps):
        if k:
            c.shift(4)
        U, status, it = c.solve(H, g, lb, ub)
        assert status == qp.OK
        its.append(it)
        frac.append(np.mean((U == lb) | (U == ub)))
    assert max(frac) >= 0.3  # the body rates saturate
    assert np.median(its[1:]) <= 2


def test_float_variant_on_closed_loop_qps(build, closed_loop):
    for name in ("paper", "default"):
        c = build(40, real="float")
        c.init()
        for k, (H, g, lb, ub) in enumerate(closed_loop[(name, 10)]):
            if k:
                c.shift(4)
            U, status, _ = c.solve(H, g, lb, ub)
            assert status == qp.OK
            assert np.all(np.isfinite(U))
            lb32, ub32 = lb.astype(np.float32), ub.astype(np.float32)
            assert np.all((U >= lb32) & (U <= ub32))
            ref = solve_box_qp(H, g, lb, ub, tight=True)
            assert _rel_err(U, ref.U, lb, ub) <= 1e-4


# --------------------------------------------------------------------------------------
# Algorithm properties
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_max_iter_returns_the_best_feasible_iterate(build):
    """Each step lowers the objective: capped solves return the iterates in order."""
    rng = np.random.default_rng(SEED + 1)
    n = 40
    H, g, lb, ub, _ = hz.random_qp(rng, n, 3.0, 3.0)
    c = build(n)
    c.init()
    _, status, it_full = c.solve(H, g, lb, ub)
    assert status == qp.OK and it_full > 5
    prev = _objective(H, g, np.clip(np.zeros(n), lb, ub))
    for cap in range(it_full):
        c.init()
        U, status, it = c.solve(H, g, lb, ub, max_iter=cap)
        Ut, st_t, it_t, _ = qp.solve(H, g, lb, ub, max_iter=cap)
        assert (status, it) == (st_t, it_t) == (qp.MAX_ITER, cap)
        assert np.all((U >= lb) & (U <= ub)) and np.all(np.isfinite(U))
        assert np.array_equal(U, Ut)
        f = _objective(H, g, U)
        assert f <= prev + 1e-12 * abs(prev)
        prev = f
    c.init()
    U, status, it = c.solve(H, g, lb, ub, max_iter=it_full)
    assert (status, it) == (qp.OK, it_full)


def test_shift_moves_state_and_solution_one_stage(build):
    rng = np.random.default_rng(SEED + 2)
    n = 20
    c = build(n)
    assert c.struct_size_ok
    H, g, lb, ub, _ = hz.random_qp(rng, n, 2.0, 2.0)
    c.init()
    c.shift(4)  # cold: nothing to shift
    assert not c.state()[2]
    c.solve(H, g, lb, ub)
    state, x, warm = c.state()
    assert warm and np.any(state != 0)
    c.shift(4)
    s2, x2, _ = c.state()
    assert np.array_equal(s2[:-4], state[4:]) and np.array_equal(s2[-4:], state[-4:])
    assert np.array_equal(x2[:-4], x[4:]) and np.array_equal(x2[-4:], x[-4:])
    ts = qp.shift(qp.WorkspaceState(state, x, True), 4)
    assert np.array_equal(ts.state, s2) and np.array_equal(ts.U, x2)
    for block in (0, -1, n, n + 3):
        c.shift(block)
        s3, x3, _ = c.state()
        assert np.array_equal(s3, s2) and np.array_equal(x3, x2)
    c.init()
    assert not c.state()[2] and not np.any(c.state()[0])


def test_warm_start_on_the_same_problem_takes_no_step(build):
    rng = np.random.default_rng(SEED + 3)
    n = 40
    H, g, lb, ub, _ = hz.random_qp(rng, n, 4.0, 4.0)
    c = build(n)
    c.init()
    U1, s1, it1 = c.solve(H, g, lb, ub)
    U2, s2, it2 = c.solve(H, g, lb, ub)
    assert s1 == s2 == qp.OK and it1 > 0 and it2 == 0
    assert np.array_equal(U1, U2)


def test_deterministic_and_iterations_may_be_null(build):
    rng = np.random.default_rng(SEED + 4)
    n = 20
    H, g, lb, ub, _ = hz.random_qp(rng, n, 3.0, 3.0)
    c = build(n)
    c.init()
    U1, s1, it1 = c.solve(H, g, lb, ub)
    c.init()
    U2, s2, it2 = c.solve(H, g, lb, ub)
    c.init()
    U3, s3, it3 = c.solve(H, g, lb, ub, null_iterations=True)
    assert U1.tobytes() == U2.tobytes() == U3.tobytes()
    assert s1 == s2 == s3 == qp.OK and it1 == it2 and it3 == -1


def test_fixed_variables_and_degenerate_solutions(build):
    n = 8
    c = build(n)
    rng = np.random.default_rng(SEED + 5)
    H, g, lb, ub, _ = hz.random_qp(rng, n, 2.0, 1.0)
    lb[[1, 5]] = ub[[1, 5]] = 0.3 * ub[[1, 5]]  # lb == ub fixes U_i
    c.init()
    U, status, it = c.solve(H, g, lb, ub)
    Ut, st_t, it_t, _ = qp.solve(H, g, lb, ub)
    assert (status, it) == (st_t, it_t) and status == qp.OK
    assert U[1] == lb[1] and U[5] == lb[5]
    ref = solve_box_qp(H, g, lb, ub, tight=True)
    assert _rel_err(U, ref.U, lb, ub + (ub == lb)) <= ACC
    # H = I with the unconstrained minimiser exactly on a bound (zero multiplier)
    Hi = np.eye(n)
    lb2, ub2 = -np.ones(n), np.ones(n)
    g2 = -np.array([1.0, -1.0, 0.5, 2.0, -3.0, 0.0, 1.0, -1.0])
    c.init()
    U, status, _ = c.solve(Hi, g2, lb2, ub2)
    assert status == qp.OK
    assert np.array_equal(U, np.clip(-g2, lb2, ub2))


def test_zero_gradient_problem_is_solved_without_a_step(build):
    n = 8
    c = build(n)
    c.init()
    U, status, it = c.solve(np.eye(n) * 3.0, np.zeros(n), -np.ones(n), np.ones(n))
    assert (status, it) == (qp.OK, 0) and not np.any(U)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


def _bad_cases(n, rng):
    H, g, lb, ub, _ = hz.random_qp(rng, n, 2.0, 2.0)
    cases = []
    g1 = g.copy()
    g1[3] = np.nan
    cases.append(("nan g", H, g1, lb, ub, qp.INVALID_INPUT))
    H1 = H.copy()
    H1[2, 5] = np.inf
    cases.append(("inf H", H1, g, lb, ub, qp.INVALID_INPUT))
    l1 = lb.copy()
    l1[0] = np.nan
    cases.append(("nan lb", H, g, l1, ub, qp.INVALID_INPUT))
    u1 = ub.copy()
    u1[1] = -np.inf
    cases.append(("-inf ub", H, g, lb, u1, qp.INVALID_INPUT))
    l2 = lb.copy()
    l2[4] = ub[4] + 1.0
    cases.append(("lb > ub", H, g, l2, ub, qp.INVALID_INPUT))
    A = rng.standard_normal((n, n))
    Hind = A + A.T + 0.5 * n * np.eye(n)
    Hind[0, 1] = Hind[1, 0] = 2.0 * np.sqrt(Hind[0, 0] * Hind[1, 1])  # indefinite 2x2
    big = 1e3 * np.ones(n)
    cases.append(("indefinite H", Hind, g, -big, big, qp.SOLVER_FAILED))
    Hs = H.copy()
    Hs[6, 6] = -1.0
    cases.append(("negative diagonal", Hs, g, lb, ub, qp.SOLVER_FAILED))
    v = rng.standard_normal(n)
    cases.append(("singular H", np.outer(v, v), g, -big, big, qp.SOLVER_FAILED))
    return cases


def test_bad_input_statuses_and_finite_output(build):
    n = 12
    c = build(n)
    rng = np.random.default_rng(SEED + 6)
    for what, H, g, lb, ub, expected in _bad_cases(n, rng):
        # from a warm start a non-convex H may still give a KKT point with H_FF > 0
        warms = (False, True) if expected == qp.INVALID_INPUT or "diagonal" in what else (False,)
        for warm in warms:
            c.init()
            if warm:  # a warm workspace first: invalid input must leave it alone
                Hw, gw, lbw, ubw, _ = hz.random_qp(rng, n, 1.0, 1.0)
                c.solve(Hw, gw, lbw, ubw)
            before = c.state()
            U, status, it = c.solve(H, g, lb, ub)
            Ut, st_t, _, ws_t = qp.solve(H, g, lb, ub, qp.WorkspaceState(*before))
            assert status == st_t == expected, what
            assert np.all(np.isfinite(U)) and np.all(np.isfinite(Ut)), what
            ok_box = np.isfinite(lb) & np.isfinite(ub) & (lb <= ub)
            assert np.all((U[ok_box] >= lb[ok_box]) & (U[ok_box] <= ub[ok_box])), what
            assert np.array_equal(U, Ut), what
            after = c.state()
            if expected == qp.INVALID_INPUT:
                assert it == 0
                for a, b in zip(before, after):
                    assert np.array_equal(a, b), what
            else:  # a failure turns the workspace cold
                assert not after[2] and not ws_t.warm, what
    # negative max_iter
    H, g, lb, ub, _ = hz.random_qp(rng, n, 1.0, 1.0)
    c.init()
    U, status, _ = c.solve(H, g, lb, ub, max_iter=-1)
    assert status == qp.INVALID_INPUT and np.all((U >= lb) & (U <= ub))
    assert qp.solve(H, g, lb, ub, max_iter=-1)[1] == qp.INVALID_INPUT


def test_null_pointers_do_not_crash(build):
    import ctypes

    n = 8
    c = build(n)
    lib = c.lib
    z = np.zeros(n)
    lb, ub = -np.ones(n), np.ones(n)
    p = c.preal
    U = np.full(n, np.nan)
    it = ctypes.c_int(-1)

    def ptr(a):
        return None if a is None else a.ctypes.data_as(p)

    H = np.eye(n).reshape(-1)
    assert lib.se23_qp_solve(None, ptr(H), ptr(z), ptr(lb), ptr(ub), ptr(U), 10, None) == 2
    assert np.all(U == 0)
    U[:] = np.nan
    assert lib.se23_qp_solve(c.ws, None, ptr(z), None, ptr(ub), ptr(U), 10, ctypes.byref(it)) == 2
    assert np.all(np.isfinite(U)) and it.value == 0
    assert lib.se23_qp_solve(c.ws, ptr(H), ptr(z), ptr(lb), ptr(ub), None, 10, None) == 2
    lib.se23_qp_init(None)
    lib.se23_qp_shift(None, 4)


def test_twin_rejects_wrong_shapes():
    U, status, it, _ = qp.solve(np.eye(3), np.zeros(4), -np.ones(4), np.ones(4))
    assert status == qp.INVALID_INPUT and it == 0 and np.all(np.isfinite(U))


# --------------------------------------------------------------------------------------
# The C surface
# --------------------------------------------------------------------------------------


def test_templates_render_strictly_and_document_their_fields(tmp_path):
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(hz.TEMPLATES)), undefined=jinja2.StrictUndefined
    )
    for name in ("se23_qp.h.j2", "se23_qp.c.j2"):
        with pytest.raises(jinja2.UndefinedError):
            env.get_template(name).render(banner="x")  # n missing
        with pytest.raises(jinja2.UndefinedError):
            env.get_template(name).render(n=4)  # banner missing
    hz.render(tmp_path, 40, banner="generated by test, inputs abc123")
    h = (tmp_path / "se23_qp.h").read_text()
    csrc = (tmp_path / "se23_qp.c").read_text()
    for text in (h, csrc):
        assert text.splitlines()[0] == "/* generated by test, inputs abc123 */"
        code = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
        assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", code)
    assert '#include "se23_types.h"' in h
    assert "#define SE23_QP_N 40" in h
    body = h[h.index("typedef struct se23_qp_workspace {") : h.index("} se23_qp_workspace;")]
    fields = [ln for ln in body.splitlines()[1:] if ";" in ln]
    assert len(fields) >= 8
    for ln in fields:
        assert re.search(r";\s*/\* (\(n(, n)?\)|scalar)", ln), ln


def test_object_exports_only_se23_symbols_and_needs_no_allocator(tmp_path):
    hz.render(tmp_path, 16)
    res = hz.compile_check(tmp_path, "double", "gcc")
    assert res.returncode == 0, res.stderr
    obj = tmp_path / "se23_qp_gcc_double.o"
    defined = subprocess.run(
        ["nm", "-g", "--defined-only", str(obj)], capture_output=True, text=True, check=True
    ).stdout.split()
    names = {w for w in defined if not re.fullmatch(r"[0-9a-fA-F]+|[A-Za-z]", w)}
    assert names == {"se23_qp_init", "se23_qp_shift", "se23_qp_solve"}
    undefined = subprocess.run(
        ["nm", "-u", str(obj)], capture_output=True, text=True, check=True
    ).stdout.split()
    names = {w for w in undefined if not re.fullmatch(r"[A-Za-z]", w)}
    assert names <= {"sqrt", "sqrtf", "memcpy", "memset", "memmove"}, names


def test_header_and_source_of_different_n_do_not_compile(tmp_path):
    hz.render(tmp_path, 8)
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(hz.TEMPLATES)), undefined=jinja2.StrictUndefined
    )
    (tmp_path / "se23_qp.c").write_text(env.get_template("se23_qp.c.j2").render(banner="t", n=9))
    assert hz.compile_check(tmp_path, "double", "gcc").returncode != 0


@pytest.mark.slow
def test_float_and_clang_builds_solve(build):
    """The float library (and the clang one when available) on a random problem."""
    rng = np.random.default_rng(SEED + 7)
    n = 20
    H, g, lb, ub, U_true = hz.random_qp(rng, n, 1.0, 2.0)
    cf = build(n, real="float")
    cf.init()
    U, status, _ = cf.solve(H, g, lb, ub)
    assert status == qp.OK and _rel_err(U, U_true, lb, ub) <= 1e-4
    if hz.have("clang"):
        cc = build(n, cc="clang")
        cc.init()
        U, status, it = cc.solve(H, g, lb, ub)
        assert status == qp.OK and _rel_err(U, U_true, lb, ub) <= ACC
        assert it == qp.solve(H, g, lb, ub)[2]


def test_cold_start_on_bounds_is_certified_by_the_kkt_conditions():
    """A cold start on a vertex of the box: three zero steps hold every bound, and the
    held bounds' multipliers are tested before OK (found by the OCP solver's comparison:
    OK used to come back with a wrong-signed multiplier)."""
    H = np.array(
        [
            [4.9282834, 4.23765658, -0.9618873],
            [4.23765658, 4.98113736, -0.84955289],
            [-0.9618873, -0.84955289, 0.48583651],
        ]
    )
    g = np.array([0.33768565, 0.41346189, 0.2440454])
    lb = np.array([-1.12976224, 0.3021595, -1.46772791])
    ub = np.array([-0.42846287, 2.48632188, -1.18370262])
    U, status, _, _ = qp.solve(H, g, lb, ub)
    assert status == qp.OK
    kkt = hz.kkt_check(H, g, lb, ub, U)
    assert kkt["wrong_sign"] <= 1e-9 and kkt["stationarity"] <= 1e-9, kkt
