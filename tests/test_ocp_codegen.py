"""The generated OCP QP solver (templates/se23_ocp.{h,c}.j2, se23gen.ocp_codegen).

Rendered into a tmp dir, compiled with ``gcc -O2 -std=c99 -Wall -Wextra -Werror
-pedantic -fPIC -shared`` and called through ctypes (tests/ocp_c_harness.py).
Checks: the C takes the twin's steps (status, iteration count, working set)
and returns its answer to round-off (1e-10 relative) on random problems (dense
structure, several dimensions, feasible and infeasible) and on closed-loop MPC
problems of the project's model (the Euler structure, warm-started through
..._ocp_shift, with and without state rows); float and clang builds; the C
surface rules (warning-free under gcc and clang for double and float,
Cortex-M4 cross-compile, prefixed exports, no allocator outside create, shape
comments, strict rendering, reproducible output); bad input.
"""

from __future__ import annotations

import ctypes
import re
import subprocess

import jinja2
import numpy as np
import ocp_c_harness as ch
import ocp_harness as hz
import pytest
from conftest import need_compiler

from se23gen import codegen
from se23gen import ocp_codegen as ocg
from se23gen import ocp_qp as oq
from se23gen.controllers.mpc import default_config, paper_config
from se23gen.exceptions import ConfigError

SEED = 20240613
TOL = 1e-11  # C vs twin, relative to the bound range / the state size


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """get(st, N, nc, ncN, real="double", cc="gcc", **render kw) -> COCP (cached)."""
    base = tmp_path_factory.mktemp("se23ocp")
    cache: dict = {}

    def get(st, N, nc, ncN, real="double", cc="gcc", **kw):
        key = (st.digest(), N, nc, ncN, real, cc, tuple(sorted(kw.items())))
        if key not in cache:
            kw.setdefault("method", "eliminate")  # the C and its twin: the same method
            src = ch.render(base / f"b{len(cache)}", st, N, nc, ncN, **kw)
            so = ch.compile_so(src, real=real, cc=cc, prefix=kw.get("prefix", "se23"))
            cache[key] = ch.COCP(so, st, N, nc, ncN, real=real, prefix=kw.get("prefix", "se23"),
                                 tv_cost=kw.get("tv_cost", True),
                                 max_active=kw.get("max_active"),
                                 method=kw.get("method", "eliminate"))  # fmt: skip
        return cache[key]

    return get


def _euler(cfg):
    _, derived = codegen.model_functions(codegen.CodegenConfig(name="t", mpc=cfg))
    return ocg.euler_structure(cfg.nx, derived)


def _compare(c, qp, ws=None, *, warm_c=False, label=""):
    """Solve with the twin (from ws) and the C (its own workspace); assert the same
    steps and answers.  Returns the twin's result."""
    r = oq.solve(qp, ws, **c.twin)
    if not warm_c:
        c.init()
    u, x, status, it = c.solve(qp)
    assert (status, it) == (r.status, r.iterations), label
    assert np.all(np.isfinite(u)) and np.all((u >= qp.lbu) & (u <= qp.ubu)), label
    s = c.state()
    assert np.array_equal(s["ustate"], r.ws.ustate), label
    assert np.array_equal(s["cstate"], r.ws.cstate), label
    assert s["E"] == r.ws.E, label
    if status == oq.OK:
        span = np.where(qp.ubu > qp.lbu, qp.ubu - qp.lbu, 1.0)
        assert np.max(np.abs(u - r.u) / span) <= TOL, label
        assert np.max(np.abs(x - r.x)) <= TOL * (1 + np.max(np.abs(r.x))), label
        lam = max(1.0, np.max(np.abs(r.lam_c), initial=0), np.max(np.abs(r.lam_u), initial=0))
        assert np.max(np.abs(s["lam_u"] - r.lam_u), initial=0) <= 1e-8 * lam, label
        assert np.max(np.abs(s["lam_c"] - r.lam_c), initial=0) <= 1e-8 * lam, label
        assert np.max(np.abs(s["s"] - r.s), initial=0) <= TOL * (1 + np.max(np.abs(r.s), initial=0))
    else:
        assert np.allclose(x, oq.simulate(qp, u), atol=1e-9 * (1 + np.max(np.abs(x))))
    return r


# --------------------------------------------------------------------------------------
# C = twin
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "dims", [(4, 3, 2, 2, 1), (6, 4, 2, 1, 2), (3, 2, 1, 0, 0), (5, 5, 3, 2, 0), (1, 3, 2, 2, 2)]
)
@pytest.mark.slow
def test_random_problems_c_equals_twin(build, dims):
    """120 random problems per dimension set (dense structure), 10 % infeasible by
    construction: the same statuses, iteration counts, working sets and answers."""
    N, nx, nu, nc, ncN = dims
    c = build(ocg.dense_structure(nx, nu), N, nc, ncN)
    rng = np.random.default_rng(SEED + sum(dims))
    n_inf = n_ok = 0
    for t in range(120):
        qp = hz.random_ocp(rng, N=N, nx=nx, nu=nu, nc=nc, ncN=ncN, infeasible=(t % 10 == 0))
        r = _compare(c, qp, label=f"{dims} #{t}")
        n_ok += r.status == oq.OK
        n_inf += r.status == oq.INFEASIBLE
    assert n_ok >= 100
    if nc:
        assert n_inf >= 5


def test_schur_render_equals_the_schur_twin(build):
    """The C of render(method="schur") (the Schur complement of E, kept as the
    reference) takes the steps of the twin's method="schur" on random problems."""
    N, nx, nu, nc, ncN = 4, 3, 2, 2, 1
    c = build(ocg.dense_structure(nx, nu), N, nc, ncN, method="schur")
    assert c.twin == {"max_active": c.max_active, "method": "schur"}
    rng = np.random.default_rng(SEED + 9)
    held = 0
    for t in range(40):
        qp = hz.random_ocp(rng, N=N, nx=nx, nu=nu, nc=nc, ncN=ncN, infeasible=(t % 10 == 0))
        r = _compare(c, qp, label=f"schur #{t}")
        held += len(r.ws.E)
    assert held > 0


@pytest.mark.slow
def test_shared_cost_and_prefix(build):
    """tv_cost=False (one Q, one R) and another prefix: same answers as the twin."""
    rng = np.random.default_rng(SEED + 1)
    N, nx, nu = 5, 3, 2
    c = build(ocg.dense_structure(nx, nu), N, 1, 1, tv_cost=False, prefix="quad1")
    for t in range(60):
        qp = hz.random_ocp(rng, N=N, nx=nx, nu=nu, nc=1, ncN=1)
        f = {n: getattr(qp, n) for n in ("A", "B", "b", "q", "r", "P", "p", "x0", "lbu", "ubu",
                                          "C", "D", "lc", "uc", "soft", "z", "Z", "CN", "lcN",
                                          "ucN", "softN", "zN", "ZN")}  # fmt: skip
        shared = oq.OCPQP(**f, Q=qp.Q[0], R=qp.R[0])
        _compare(c, shared, label=f"#{t}")


@pytest.fixture(scope="module")
def closed_loop():
    runs = {
        "default": (default_config(), {"offset": 1.0, "rotvec": 0.8, "velocity": 1.0}),
        "paper": (paper_config(), {"offset": 0.02, "rotvec": 0.05}),
    }
    return {
        name: (cfg, hz.closed_loop_ocps(cfg.replace(horizon=10), 16, **kw))
        for name, (cfg, kw) in runs.items()
    }


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "paper"])
@pytest.mark.parametrize(
    ("comps", "soft"),
    [(None, False), ((0, 1, 2), False), ((6, 7, 8), True), ((3, 4, 5), False), ((3, 4, 5), True)],
)
@pytest.mark.parametrize("method", ["eliminate", "schur"])
def test_closed_loop_euler_structure_c_equals_twin_warm(
    build, closed_loop, name, comps, soft, method
):
    """The MPC's problems along a flight with the structure-specialised kernels,
    warm-started through ..._ocp_shift (C) and ocp_qp.shift (twin); rows on xi_R,
    xi_v (hard and soft: the xi_v rows are absorbed two stages back, through weak
    couplings where boxes fix the rates) and xi_p."""
    cfg, probs = closed_loop[name]
    st = _euler(cfg.replace(horizon=10))
    nc = 0 if comps is None else len(comps)
    c = build(st, 10, nc, nc, tv_cost=False, method=method)
    c.init()
    rng = np.random.default_rng(SEED + 2)
    ws = None
    iters = []
    for k, (qp, _) in enumerate(probs):
        if comps is not None:
            qp = hz.with_rows(qp, rng, comps=comps, soft=soft, z=1e6 if not soft else 1.0)
        if k:
            c.shift()
        r = _compare(c, qp, ws, warm_c=True, label=f"{name} {comps} step {k}")
        assert r.status == oq.OK
        ws = oq.shift(r.ws, qp.nc)
        iters.append(r.iterations)
    assert max(iters) > 0


@pytest.mark.slow
def test_max_iter_and_null_outputs(build):
    rng = np.random.default_rng(SEED + 3)
    N, nx, nu, nc, ncN = 5, 4, 2, 2, 1
    c = build(ocg.dense_structure(nx, nu), N, nc, ncN)
    done = 0
    for _ in range(30):
        qp = hz.random_ocp(rng, N=N, nx=nx, nu=nu, nc=nc, ncN=ncN, active=0.9)
        full = oq.solve(qp, **c.twin)
        if full.status != oq.OK or full.iterations < 3:
            continue
        for cap in (0, 1, full.iterations - 1):
            r = oq.solve(qp, max_iter=cap, **c.twin)
            c.init()
            u, x, status, it = c.solve(qp, max_iter=cap)
            assert (status, it) == (r.status, r.iterations) == (oq.MAX_ITER, cap)
            assert np.all((u >= qp.lbu) & (u <= qp.ubu))
            assert np.max(np.abs(u - r.u)) <= 1e-9 * (1 + np.max(np.abs(r.u)))
        c.init()
        u, x, status, it = c.solve(qp, null_x=True)
        assert status == oq.OK and np.all(np.isnan(x))  # x untouched
        done += 1
    assert done >= 5


def test_schur_capacity(build):
    """A build with max_active = 1 fails cleanly (SOLVER_FAILED, clip(0)) where the
    twin with the same capacity does."""
    rng = np.random.default_rng(SEED + 4)
    N, nx, nu = 4, 3, 2
    c = build(ocg.dense_structure(nx, nu), N, 2, 1, max_active=1)
    n_fail = 0
    for t in range(60):
        qp = hz.random_ocp(rng, N=N, nx=nx, nu=nu, nc=2, ncN=1, soft_frac=0.0, active=0.9)
        r = _compare(c, qp, label=f"#{t}")
        if r.status == oq.SOLVER_FAILED:
            n_fail += 1
            assert np.array_equal(r.u, np.clip(0.0, qp.lbu, qp.ubu))
            assert not c.state()["warm"]
    assert n_fail >= 3


# --------------------------------------------------------------------------------------
# float, clang
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_float_build_on_closed_loop(build, closed_loop):
    cfg, probs = closed_loop["default"]
    st = _euler(cfg.replace(horizon=10))
    c = build(st, 10, 0, 0, real="float", tv_cost=False)
    c.init()
    for k, (qp, _) in enumerate(probs):
        if k:
            c.shift()
        u, x, status, it = c.solve(qp)
        r = oq.solve(qp, **c.twin)
        assert status == oq.OK
        lb32, ub32 = qp.lbu.astype(np.float32), qp.ubu.astype(np.float32)
        assert np.all((u >= lb32) & (u <= ub32)) and np.all(np.isfinite(x))
        assert np.max(np.abs(u - r.u) / (qp.ubu - qp.lbu)) <= 1e-4


@pytest.mark.slow
def test_clang_build_equals_gcc(build):
    if not ch.have("clang"):
        pytest.skip("clang not installed")
    rng = np.random.default_rng(SEED + 5)
    dims = (4, 3, 2, 2, 1)
    cg = build(ocg.dense_structure(3, 2), *dims[:1], *dims[3:])
    cl = build(ocg.dense_structure(3, 2), *dims[:1], *dims[3:], cc="clang")
    for _ in range(40):
        qp = hz.random_ocp(rng, N=4, nx=3, nu=2, nc=2, ncN=1)
        cg.init()
        cl.init()
        ug, _, sg, ig = cg.solve(qp)
        ul, _, sl, il = cl.solve(qp)
        assert (sg, ig) == (sl, il)
        if sg == oq.OK:
            assert np.max(np.abs(ug - ul)) <= 1e-10 * (1 + np.max(np.abs(ug)))


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


def test_bad_input_statuses_and_safe_outputs(build):
    rng = np.random.default_rng(SEED + 6)
    N, nx, nu, nc, ncN = 3, 2, 2, 1, 1
    c = build(ocg.dense_structure(nx, nu), N, nc, ncN)
    qp = hz.random_ocp(rng, N=N, nx=nx, nu=nu, nc=nc, ncN=ncN, active=0.9)
    f = {n: getattr(qp, n) for n in ("A", "B", "b", "Q", "q", "R", "r", "P", "p", "x0", "lbu",
                                      "ubu", "C", "D", "lc", "uc", "soft", "z", "Z", "CN", "lcN",
                                      "ucN", "softN", "zN", "ZN")}  # fmt: skip
    bad = [
        {"A": np.where(np.arange(N * nx * nx).reshape(N, nx, nx) == 3, np.nan, qp.A)},
        {"x0": np.array([np.inf, 0.0])},
        {"lbu": qp.ubu + 1.0},
        {"lc": np.full((N, nc), np.inf)},
        {"uc": np.full((N, nc), np.nan)},
        {"soft": True, "z": 1.0, "Z": 0.0},
        {"q": np.full((N, nx), np.nan)},
    ]
    c.init()
    _compare(c, qp)  # a warm workspace first: invalid input must leave it alone
    before = c.state()
    for change in bad:
        q = oq.OCPQP.unvalidated(**{**f, **change})
        r = oq.solve(q, **c.twin)
        u, x, status, it = c.solve(q, check_structure=False)
        assert status == r.status == oq.INVALID_INPUT and it == 0
        assert np.all(np.isfinite(u)) and not np.any(x)
        assert np.array_equal(u, r.u)
        after = c.state()
        assert np.array_equal(after["ustate"], before["ustate"])
        assert np.array_equal(after["cstate"], before["cstate"])
    c.load(qp)
    un = np.full(N * nu, np.nan)
    it = ctypes.c_int(-1)
    assert c._solve(c.ws_buf, c.qp_buf, un.ctypes.data, None, -1, ctypes.byref(it)) == 2
    assert np.all(np.isfinite(un))
    assert c._solve(None, c.qp_buf, un.ctypes.data, None, 10, None) == 2
    assert c._solve(c.ws_buf, None, un.ctypes.data, None, 10, None) == 2
    assert c._solve(c.ws_buf, c.qp_buf, None, None, 10, None) == 2
    c._init(None)
    c._shift(None)


def test_indefinite_weight_fails_cold(build):
    rng = np.random.default_rng(SEED + 7)
    c = build(ocg.dense_structure(2, 2), 3, 0, 0)
    qp = hz.random_ocp(rng, N=3, nx=2, nu=2, nc=0, ncN=0)
    R = np.array(qp.R)
    R[1] = [[1.0, 0.0], [0.0, -50.0]]
    q = oq.OCPQP(A=qp.A, B=qp.B, x0=qp.x0, lbu=qp.lbu, ubu=qp.ubu, R=R)
    r = _compare(c, q)
    assert r.status == oq.SOLVER_FAILED and not c.state()["warm"]


# --------------------------------------------------------------------------------------
# The C surface
# --------------------------------------------------------------------------------------

CONS = {"a_pv": 0.002, "b_w": 0.002, "b_f": -0.002, "a_iv": 0.002, "a_ip": 0.002}
SURFACE = [
    ("euler12", lambda: ocg.euler_structure(12, CONS), 20, 3, 3, {"tv_cost": False}),
    ("euler9", lambda: ocg.euler_structure(9, CONS), 10, 0, 0, {}),
    ("dense", lambda: ocg.dense_structure(3, 2), 4, 2, 1, {"prefix": "quad1"}),
    ("tiny", lambda: ocg.dense_structure(1, 1), 1, 0, 1, {}),
]


@pytest.mark.slow
@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("real", ["double", "float"])
@pytest.mark.parametrize("method", ["schur", "eliminate"])
def test_compiles_without_warnings(tmp_path, cc, real, method):
    need_compiler(cc)  # skips locally, fails in CI
    for j, (name, st, N, nc, ncN, kw) in enumerate(SURFACE):
        src = ch.render(tmp_path / name, st(), N, nc, ncN, method=method, **kw)
        for opt in ("-O2", "-O0") if j % 2 == 0 else ("-O2",):
            res, _ = ch.compile_check(src, real, cc, opt=opt, prefix=kw.get("prefix", "se23"))
            assert res.returncode == 0 and not res.stderr.strip(), (name, opt, res.stderr)


@pytest.mark.slow
@pytest.mark.parametrize("real", ["float", "double"])
@pytest.mark.parametrize("method", ["schur", "eliminate"])
def test_cross_compiles_for_cortex_m4(tmp_path, real, method):
    cc = "arm-none-eabi-gcc"
    need_compiler(cc)  # skips locally, fails in CI
    for j, (name, st, N, nc, ncN, kw) in enumerate(SURFACE):
        src = ch.render(tmp_path / name, st(), N, nc, ncN, method=method, **kw)
        for opt in ("-O2", "-Os") if j == 0 else ("-Os",):
            res, _ = ch.compile_check(src, real, cc, extra=ch.ARM_FLAGS, opt=opt,
                                      prefix=kw.get("prefix", "se23"))  # fmt: skip
            assert res.returncode == 0 and not res.stderr.strip(), (name, opt, res.stderr)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["schur", "eliminate"])
def test_exports_only_prefixed_symbols_and_allocates_only_in_create(tmp_path, method):
    st = ocg.dense_structure(3, 2)
    src = ch.render(tmp_path, st, 4, 2, 1, prefix="quad1", method=method)
    for extra, alloc in (((), {"malloc", "calloc", "free"}), (("-DSE23_STATIC_WORKSPACE",), set())):
        res, obj = ch.compile_check(src, "double", "gcc", extra=extra, prefix="quad1")
        assert res.returncode == 0, res.stderr
        out = subprocess.run(["nm", "-g", "--defined-only", str(obj)], capture_output=True,
                             text=True, check=True).stdout.split()  # fmt: skip
        names = {w for w in out if not re.fullmatch(r"[0-9a-fA-F]+|[A-Za-z]", w)}
        assert names == {f"quad1_ocp_{f}" for f in ("create", "free", "init", "shift", "solve")}
        und = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True,
                             check=True).stdout.split()  # fmt: skip
        und = {w for w in und if not re.fullmatch(r"[A-Za-z]", w)}
        assert und <= {"sqrt", "sqrtf", "memcpy", "memset", "memmove"} | alloc, und
        # (gcc may merge the malloc + memset of create into calloc)
    code = re.sub(r"/\*.*?\*/", " ", (tmp_path / "quad1_ocp.c").read_text(), flags=re.S)
    # the allocator appears once, in create (and free in free)
    assert len(re.findall(r"\bmalloc\s*\(", code)) == 1
    create = code[code.index("quad1_ocp_create(void)") : code.index("void quad1_ocp_free")]
    assert "malloc(" in create


def test_templates_render_strictly_document_fields_and_reproduce(tmp_path):
    st = ocg.euler_structure(12, CONS)
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(codegen.template_dir())),
        undefined=jinja2.StrictUndefined,
    )
    ctx = ocg.render_context(st, 10, 3, 3, banner="b")
    for name in ("se23_ocp.h.j2", "se23_ocp.c.j2"):
        for missing in ("N", "st", "banner", "max_active"):
            with pytest.raises(jinja2.UndefinedError):
                env.get_template(name).render(**{k: v for k, v in ctx.items() if k != missing})
        env.get_template(name).render(**{k: v for k, v in ctx.items() if k != "prefix"})
    a = ocg.render(st, 10, 3, 3)
    b = ocg.render(st, 10, 3, 3)
    assert a == b  # byte-identical
    first = a["se23_ocp.h"].splitlines()[0]
    assert (
        first.startswith("/* Generated by se23gen ")
        and "sha256:" in first
        and "DO NOT EDIT" in first
    )
    assert ocg.render(st, 11, 3, 3)["se23_ocp.h"].splitlines()[0] != first  # inputs in the hash
    assert re.search(r"\b20\d\d-\d\d-\d\d\b", "".join(a.values())) is None  # no timestamp
    h = a["se23_ocp.h"]
    assert 'extern "C"' in h and "#define SE23_OCP_N 10" in h
    for struct in ("se23_ocp_qp", "se23_ocp_workspace"):
        body = h[h.index(f"typedef struct {struct} {{") : h.index(f"}} {struct};")]
        fields = [
            ln for ln in body.splitlines()[1:] if ";" in ln and not ln.strip().startswith("/*")
        ]
        assert len(fields) >= 15
        for ln in fields:
            assert re.search(r";\s*/\* \(|;\s*/\* scalar", ln), ln
    q1 = ocg.render(st, 10, 3, 3, prefix="quad1")
    assert set(q1) == {"quad1_ocp.h", "quad1_ocp.c", "se23_types.h"}
    assert "se23_ocp_" not in q1["quad1_ocp.c"] and "SE23_OCP_" not in q1["quad1_ocp.h"]


def test_header_and_source_of_other_dimensions_do_not_compile(tmp_path):
    st = ocg.dense_structure(3, 2)
    ch.render(tmp_path, st, 4, 2, 1)
    other = ocg.render(st, 5, 2, 1)
    (tmp_path / "se23_ocp.c").write_text(other["se23_ocp.c"])
    res, _ = ch.compile_check(tmp_path, "double", "gcc")
    assert res.returncode != 0 and "different dimensions" in res.stderr


# --------------------------------------------------------------------------------------
# Structure, flops
# --------------------------------------------------------------------------------------


def test_structure_pack_and_its_errors():
    cfg = default_config()
    st = _euler(cfg)
    probs = hz.closed_loop_ocps(cfg, 2)
    qp = probs[0][0]
    Av, Bv = st.pack(qp.A, qp.B)
    assert Av.shape == (cfg.horizon, 27) and Bv.shape == (cfg.horizon, 0)
    for k in range(cfg.horizon):
        A, B = st.matrices(Av[k], Bv[k])
        assert np.array_equal(A, qp.A[k]) and np.array_equal(B, qp.B[k])
    A = np.array(qp.A)
    A[3, 0, 5] = 1e-3  # a structural zero
    with pytest.raises(ConfigError) as exc:
        st.pack(A, qp.B)
    assert exc.value.field == "Structure.pack: A[3][0, 5]"
    B = np.array(qp.B)
    B[0, 5, 0] *= 2  # a constant
    with pytest.raises(ConfigError) as exc:
        st.pack(qp.A, B)
    assert exc.value.field == "Structure.pack: B[0][5, 0]"
    with pytest.raises(ConfigError):
        ocg.euler_structure(10, CONS)
    with pytest.raises(ConfigError):
        ocg.euler_structure(12, {"a_pv": 1.0})


def test_flops_per_stage():
    e12 = ocg.flops_per_stage(ocg.euler_structure(12, CONS))
    d12 = ocg.flops_per_stage(ocg.dense_structure(12, 4))
    assert e12["nnz_A"] == 42 and e12["nnz_B"] == 4 and d12["nnz_A"] == 144
    # dense counts are the textbook ones: A'P is nx^2 (2 nx - 1), P B is nx nu (2 nx - 1)
    assert d12["parts"]["T = A'P"] == 144 * 23
    assert d12["parts"]["PB = P B"] == 48 * 23
    assert e12["factor"] * 3 < d12["factor"]  # the structure removes most of the work
    assert e12["pass"] < d12["pass"] and e12["sweep"] < d12["sweep"]
    assert ocg.flops_per_stage(ocg.euler_structure(12, CONS), nf=2)["factor"] < e12["factor"]
