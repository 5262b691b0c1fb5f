"""The QP-level rows: adapters of the condensed box QP solvers, and their registry.

Every adapter solves the same condensed QPs (H and f change every step) that
the generated step built (:mod:`se23gen.bench.recording`), timed by
:func:`se23gen.bench.timing.run_qp_solver` (see there for the adapter
interface):

* ``generated_qp_only`` -- ``se23_qp_shift`` + ``se23_qp_solve`` of the same
  library, called through ctypes, warm-started as in the step;
* ``clarabel`` (default settings but ``max_threads = 1``, cold: it has no warm
  start);
* ``osqp`` (default settings, warm: ``update(Px, q, l, u)``);
* ``daqp`` (``daqp.Model``: ``update(H, f, bounds)`` + ``solve``, warm from its
  last working set);
* ``qpoases`` and ``qrqp`` through CasADi's ``conic`` interface (arguments
  converted to DM outside the timed call);
* ``qrqp_codegen`` -- the same qrqp conic generated to C by CasADi, compiled
  ``-O3`` (se23gen.build.OPT_LEVEL) and called through ctypes;
* ``ocp_riccati`` -- the generated stage-wise OCP QP solver
  (:mod:`se23gen.ocp_codegen`, Riccati based, rendered for the configuration's
  proved Euler structure into ``.bench/gen/ocp-NAME/``, loaded by
  :class:`se23gen.ocp_runtime.COCP`) on the same QPs in the stage-wise form:
  A_k from the step's model blocks, Q = 2 diag(Q), R = 2 diag(R), P = 2 P_N,
  the same box; warm-started through ``*_ocp_shift`` as the condensed solver
  is through ``se23_qp_shift``.

:data:`QP_ROWS` lists them in table order, with ``python_reference``
(:class:`se23gen.bench.steps.PythonReference`, the same interface on the
recorded inputs).  A row's factory gets a :class:`SolverContext` and the
:class:`~se23gen.bench.recording.QPSet` it is to solve (the run's, or the
active-bound set, for which a fresh instance is made).
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from se23gen.bench.recording import QPSet, Recording
from se23gen.bench.steps import PythonReference
from se23gen.bench.timing import quiet_stdout
from se23gen.exceptions import Se23genError


class GeneratedQP:
    """se23_qp_shift + se23_qp_solve of the generated library, through ctypes."""

    name = "generated_qp_only"
    warm = True
    note = "warm as in the step: se23_qp_shift by one stage, then solve"
    timing = "ctypes se23_qp_shift + se23_qp_solve (pointers prepared outside the timed call)"

    def __init__(self, lib_dir: Path, qp_workspace_bytes: int, n: int, max_iter: int) -> None:
        from se23gen import build

        self.lib = ctypes.CDLL(str(build.library_path(lib_dir)))
        pfx = build.prefix_of(build.read_manifest(lib_dir))  # {prefix}_qp_solve
        vp = ctypes.c_void_p
        self._init = getattr(self.lib, f"{pfx}_qp_init")
        self._init.argtypes, self._init.restype = [vp], None
        self._shift = getattr(self.lib, f"{pfx}_qp_shift")
        self._shift.argtypes, self._shift.restype = [vp, ctypes.c_int], None
        self._solve = getattr(self.lib, f"{pfx}_qp_solve")
        self._solve.argtypes = [vp, vp, vp, vp, vp, vp, ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
        self._solve.restype = ctypes.c_int
        self._ws_buf = ctypes.create_string_buffer(int(qp_workspace_bytes) + 64)
        addr = ctypes.addressof(self._ws_buf)
        self.ws = vp(addr + (-addr % 16))
        self._init(self.ws)
        self.U = np.zeros(n)
        self.pU = vp(self.U.ctypes.data)
        self.it = ctypes.c_int(0)
        self.p_it = ctypes.pointer(self.it)
        self.max_iter = int(max_iter)
        self.first = True
        self.status = -1

    def prepare(self, qps: QPSet, i: int):
        vp = ctypes.c_void_p
        return (
            vp(qps.H[i].ctypes.data),
            vp(qps.g[i].ctypes.data),
            vp(qps.lb[i].ctypes.data),
            vp(qps.ub[i].ctypes.data),
        )

    def solve(self, a) -> None:
        if not self.first:
            self._shift(self.ws, 4)
        self.first = False
        self.status = self._solve(
            self.ws, a[0], a[1], a[2], a[3], self.pU, self.max_iter, self.p_it
        )

    def result(self):
        return self.U, self.status == 0, self.it.value


def _daqp_model(H, f, A, bupper, blower):
    """A daqp.Model set up on its first QP (Se23genError when DAQP refuses it)."""
    import daqp

    m = daqp.Model()
    flag = m.setup(H, f, A, bupper, blower)
    if isinstance(flag, tuple):
        flag = flag[0]
    if flag is not None and flag < 0:
        raise Se23genError(f"daqp setup failed (exitflag {flag})")
    return m


class DaqpQP:
    """daqp.Model: update(H, f, bounds) + solve, warm from its previous working set."""

    name = "daqp"
    warm = True
    timing = "daqp.Model.update(H, f, bupper, blower) + solve()"

    def __init__(self, qps: QPSet) -> None:
        self.A = np.zeros((0, qps.n))
        self.m = _daqp_model(qps.H[0], qps.g[0], self.A, qps.ub[0], qps.lb[0])
        self.out = None

    def prepare(self, qps: QPSet, i: int):
        return qps.H[i], qps.g[i], qps.ub[i], qps.lb[i]

    def solve(self, a) -> None:
        self.m.update(H=a[0], f=a[1], bupper=a[2], blower=a[3])
        self.out = self.m.solve()

    def result(self):
        x, _fval, flag, info = self.out
        return np.asarray(x, float), flag > 0, int(info.get("iterations", 0))


class DaqpRowsQP:
    """DAQP on the state-row problem: the condensed QP with the rows and one slack per soft
    row as variables (:mod:`se23gen.bench.state_rows`): min 1/2 y' blkdiag(H, diag Z) y
    + (g, z)'y, the box and s >= 0 as simple bounds, each row twice (C x - s <= uc,
    C x + s >= lc) as a general row; warm from its last working set."""

    name = "daqp"
    warm = True
    note = "state rows: the condensed QP with the rows and their slacks as variables"
    timing = "daqp.Model.update(H, f, A, bupper, blower) + solve() (rows condensed outside)"
    INF = 1e30

    def __init__(self, ctx: SolverContext, qps: QPSet) -> None:
        from se23gen.bench import state_rows as sr
        from se23gen.controllers.mpc import _state_rows

        cfg = ctx.cfg
        p, consts = ctx.stage_blocks()
        self.sr, self.stage = sr, (p, "euler", consts)
        self.rows = _state_rows(cfg.qp.state_bounds, cfg.mpc.horizon, cfg.nx)
        self.n = qps.n
        self.m = _daqp_model(*self.prepare(qps, 0))
        self.out = None

    def prepare(self, qps: QPSet, i: int):
        rs = self.sr.qp_rows(qps, i, self.rows, self.stage)
        n, si = self.n, np.flatnonzero(rs.soft)
        ns, m = si.size, rs.c.size
        H = np.zeros((n + ns, n + ns))
        H[:n, :n] = qps.H[i]
        H[n + np.arange(ns), n + np.arange(ns)] = rs.Z[si]
        f = np.concatenate([qps.g[i], rs.z[si]])
        S = np.zeros((m, ns))
        S[si, np.arange(ns)] = 1.0
        A = np.vstack([np.hstack([rs.G, -S]), np.hstack([rs.G, S])])
        inf = self.INF
        up = np.concatenate([np.minimum(rs.uc - rs.c, inf), np.full(m, inf)])
        lo = np.concatenate([np.full(m, -inf), np.maximum(rs.lc - rs.c, -inf)])
        bu = np.concatenate([qps.ub[i], np.full(ns, inf), up])
        bl = np.concatenate([qps.lb[i], np.zeros(ns), lo])
        return H, f, A, bu, bl

    def solve(self, a) -> None:
        self.m.update(H=a[0], f=a[1], A=a[2], bupper=a[3], blower=a[4])
        self.out = self.m.solve()

    def result(self):
        x, _fval, flag, info = self.out
        return np.asarray(x, float)[: self.n], flag > 0, int(info.get("iterations", 0))


def _upper_triangle_csc(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, indptr) of the dense upper triangle of an n x n matrix in CSC order:
    ``H[rows, cols]`` are then the values of the sparse P that OSQP and Clarabel take."""
    cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
    rows = np.concatenate([np.arange(j + 1) for j in range(n)])
    indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
    return rows, cols, indptr


class OsqpQP:
    """OSQP at its default settings, warm-started: update(Px, q, l, u) + solve."""

    name = "osqp"
    warm = True
    timing = "osqp update(Px, q, l, u) + solve() (dense H -> CSC values outside)"

    def __init__(self, qps: QPSet) -> None:
        import osqp
        import scipy.sparse as sp

        n = qps.n
        rows, cols, indptr = _upper_triangle_csc(n)
        self.rows, self.cols = rows, cols
        P = sp.csc_matrix((qps.H[0][rows, cols], rows, indptr), shape=(n, n))
        self.o = osqp.OSQP()
        self.o.setup(P, qps.g[0], sp.identity(n, format="csc"), qps.lb[0], qps.ub[0], verbose=False)
        self.r = None

    def prepare(self, qps: QPSet, i: int):
        return qps.H[i][self.rows, self.cols], qps.g[i], qps.lb[i], qps.ub[i]

    def solve(self, a) -> None:
        self.o.update(Px=a[0], q=a[1], l=a[2], u=a[3])
        self.r = self.o.solve(raise_error=False)

    def result(self):
        r = self.r
        return np.asarray(r.x, float), int(r.info.status_val) == 1, int(r.info.iter)


class ClarabelQP:
    """Clarabel at its default settings but one thread, cold (new solver each step)."""

    name = "clarabel"
    warm = False
    note = "cold (Clarabel has no warm start), default tolerances, max_threads = 1"
    timing = "clarabel.DefaultSolver(P, q, [I; -I], [ub; -lb]) + solve() (CSC outside)"

    def __init__(self, qps: QPSet) -> None:
        import clarabel
        import scipy.sparse as sp

        n = qps.n
        self.clarabel = clarabel
        self.rows, self.cols, self.indptr = _upper_triangle_csc(n)
        self.n = n
        I = sp.identity(n, format="csc")
        self.A = sp.vstack([I, -I], format="csc")
        self.cones = [clarabel.NonnegativeConeT(2 * n)]
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        # one thread, as the reference's: a rayon pool started here would hang the
        # reference's forked workers (se23gen.qp_reference._clarabel_settings)
        self.settings.max_threads = 1
        self.sol = None

    def prepare(self, qps: QPSet, i: int):
        import scipy.sparse as sp

        P = sp.csc_matrix(
            (qps.H[i][self.rows, self.cols], self.rows, self.indptr), shape=(self.n, self.n)
        )
        return P, qps.g[i], np.concatenate([qps.ub[i], -qps.lb[i]])

    def solve(self, a) -> None:
        s = self.clarabel.DefaultSolver(a[0], a[1], self.A, a[2], self.cones, self.settings)
        self.sol = s.solve()

    def result(self):
        st = str(self.sol.status).split(".")[-1]
        return (
            np.asarray(self.sol.x, float),
            st in ("Solved", "AlmostSolved"),
            int(self.sol.iterations),
        )


def _box_conic(name: str, plugin: str, n: int):
    """A CasADi conic of ``plugin`` on the dense n-variable box QP (no linear constraints),
    silent and returning (not raising) on failure."""
    import casadi as ca

    opts = {"error_on_fail": False}
    if plugin == "qpoases":
        opts["printLevel"] = "none"
    else:
        opts.update(print_iter=False, print_header=False, print_info=False)
    return ca.conic(name, plugin, {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity(0, n)}, opts)


class ConicQP:
    """A CasADi conic plugin (qpoases, qrqp) on the dense box QP."""

    warm = False

    def __init__(self, plugin: str, n: int) -> None:
        import casadi as ca

        self.ca = ca
        self.name = plugin
        with quiet_stdout():
            self.S = _box_conic(f"bench_{plugin}", plugin, n)
        self.timing = f"casadi.conic('{plugin}') call (DM arguments built outside)"
        self.note = f"cold: CasADi's {plugin} interface starts every call afresh"
        self.out = None

    def prepare(self, qps: QPSet, i: int):
        DM = self.ca.DM
        return {"h": DM(qps.H[i]), "g": DM(qps.g[i]), "lbx": DM(qps.lb[i]), "ubx": DM(qps.ub[i])}

    def solve(self, a) -> None:
        self.out = self.S.call(a)

    def result(self):
        st = self.S.stats()
        x = np.asarray(self.out["x"], float).reshape(-1)
        return x, bool(st.get("success", False)), int(st.get("iter_count", 0) or 0)


def _qrqp_library(fname: str, n: int, d: Path) -> Path:
    """lib{fname}.so in ``d``: CasADi's qrqp conic on the n-variable box QP, generated to C
    and compiled at the project's level, ``gcc`` se23gen.build.OPT_LEVEL (again only when
    the source, CasADi or the flags changed)."""
    import casadi as ca

    from se23gen import build

    d.mkdir(parents=True, exist_ok=True)
    src = d / f"{fname}.c"
    cg = ca.CodeGenerator(f"{fname}.c", {"with_header": False, "casadi_int": "long long int"})
    cg.add(_box_conic(fname, "qrqp", n))
    cg.generate(str(d) + os.sep)
    lib = d / f"lib{fname}.so"
    stamp = d / "build.json"
    key = {
        "casadi": ca.__version__,
        "source_sha256": build.sha256_file(src),
        "cc": f"gcc {build.OPT_LEVEL}",
    }
    if not (lib.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == key):
        cmd = ["gcc", build.OPT_LEVEL, "-fPIC", "-shared", "-o", str(lib), str(src), "-lm"]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            raise Se23genError(f"qrqp_codegen: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
        stamp.write_text(json.dumps(key))
    return lib


class QrqpCodegenQP:
    """CasADi's qrqp conic generated to C, compiled as ours (-O3), called through ctypes."""

    name = "qrqp_codegen"
    warm = False
    note = "cold, as the interpreted qrqp"
    timing = "ctypes call of the CasADi-generated qrqp (pointers prepared outside)"

    def __init__(self, n: int, work: Path) -> None:
        fname = f"se23bench_qrqp_n{n}"
        self.lib = ctypes.CDLL(str(_qrqp_library(fname, n, Path(work) / "qrqp_codegen" / f"n{n}")))
        n_arg, n_res, n_iw, n_w = self._work_sizes(fname)
        LL = ctypes.c_longlong
        self.fn = getattr(self.lib, fname)
        self.fn.argtypes = [
            ctypes.POINTER(ctypes.c_void_p),
            ctypes.POINTER(ctypes.c_void_p),
            ctypes.POINTER(LL),
            ctypes.POINTER(ctypes.c_double),
            ctypes.c_int,
        ]
        self.fn.restype = ctypes.c_int
        self.arg = (ctypes.c_void_p * n_arg)()
        self.res = (ctypes.c_void_p * n_res)()
        self.iw = (LL * max(1, n_iw))()
        self.w = (ctypes.c_double * max(1, n_w))()
        # the conic's outputs: x, cost, lam_a (none: no linear constraints), lam_x
        self.x = np.zeros(n)
        self.cost = np.zeros(1)
        self.lam_x = np.zeros(n)
        self.res[0] = self.x.ctypes.data
        self.res[1] = self.cost.ctypes.data
        self.res[3] = self.lam_x.ctypes.data
        self.flag = -1

    def _work_sizes(self, fname: str) -> tuple[int, int, int, int]:
        """(n_arg, n_res, n_iw, n_w) of the generated function's ``{fname}_work``."""
        LL = ctypes.c_longlong
        work_fn = getattr(self.lib, f"{fname}_work")
        work_fn.argtypes = [ctypes.POINTER(LL)] * 4
        work_fn.restype = ctypes.c_int
        sz = [LL(0) for _ in range(4)]
        work_fn(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        return n_arg, n_res, n_iw, n_w

    def prepare(self, qps: QPSet, i: int):
        # the conic's inputs: h, g, a, lba, uba, lbx, ubx (a, lba, uba empty)
        a = self.arg
        a[0] = qps.H[i].ctypes.data
        a[1] = qps.g[i].ctypes.data
        a[5] = qps.lb[i].ctypes.data
        a[6] = qps.ub[i].ctypes.data
        return None

    def solve(self, _a) -> None:
        self.flag = self.fn(self.arg, self.res, self.iw, self.w, 0)

    def result(self):
        return self.x, self.flag == 0, 0


def _ocp_library(cfg, st, work: Path, nc: int = 0, method: str = "eliminate") -> Path:
    """The compiled OCP solver of ``cfg``'s horizon and Euler structure ``st`` (``nc`` rows
    a stage and at the terminal stage, E held by ``method``) in ``work/gen/ocp-NAME/``
    (rendered and compiled again only when its sources change)."""
    from se23gen import build, ocp_runtime

    N = cfg.mpc.horizon
    d = Path(work) / "gen" / f"ocp-{cfg.name}"
    probe = d / "render"
    ocp_runtime.render(probe, st, N, nc, nc, tv_cost=False, method=method)
    key = {n: build.sha256_file(probe / n) for n in sorted(os.listdir(probe))}
    key["cc"] = build.compiler()
    key["opt"] = build.OPT_LEVEL
    stamp = d / "build.json"
    so = probe / f"libse23ocp_{build.compiler()}_double.so"
    if not (so.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == key):
        ocp_runtime.compile_so(probe, cc=build.compiler())
        stamp.write_text(json.dumps(key))
    return so


class OcpRiccatiQP:
    """The generated stage-wise OCP QP solver (Riccati recursion, dual active set),
    warm through ``se23_ocp_shift``, on the recorded QPs in the stage-wise form.

    With ``[[qp.state_bounds]]`` in the configuration (the state-row problem,
    :mod:`se23gen.bench.state_rows`) the solver is rendered with those rows
    (:func:`se23gen.controllers.mpc._state_rows`, constant along the run) and the
    Schur method the generated step embeds; without, the elimination."""

    name = "ocp_riccati"
    warm = True
    note = "stage-wise form of the same QP; warm: se23_ocp_shift by one stage, then solve"
    timing = "ctypes se23_ocp_shift + se23_ocp_solve (problem struct written outside the call)"

    def __init__(self, ctx: SolverContext, qps: QPSet) -> None:
        from se23gen import ocp_codegen, ocp_qp, ocp_runtime
        from se23gen.bench.peers.stage_data import terminal_cost
        from se23gen.controllers.mpc import _state_rows

        cfg = ctx.cfg
        mc = cfg.mpc
        if mc.discretization != "euler" or not mc.uniform or mc.linearize != "reference":
            raise Se23genError(
                "ocp_riccati: the standalone row renders Euler stages on a uniform grid, "
                "linearised at the reference"
            )
        # the rate lag's model is not the 9 / 12-state Euler pattern: its structure is
        # the one the generated step's solver is rendered on (read off the symbolic
        # model, se23gen.codegen.model_functions), its stages dense (A_k, B_k packed
        # into their varying entries before each solve, untimed)
        self.generic = bool(mc.rate_lag)
        if self.generic:
            from se23gen import codegen

            st = codegen.model_functions(cfg)[1]["structure"]
            p = ctx.stage_dense()
        else:
            p, consts = ctx.stage_blocks()
            st = ocp_codegen.euler_structure(cfg.nx, consts)
        self.st = st
        self.flops = ocp_codegen.flops_per_stage(st)
        self.N = N = mc.horizon
        nc = len(cfg.qp.state_bounds)
        method = "schur" if nc else "eliminate"
        so = _ocp_library(cfg, st, ctx.work, nc, method)
        self.c = ocp_runtime.COCP(so, st, N, nc, nc, tv_cost=False, method=method)
        if nc:
            self.note += f"; {N * nc + nc} state rows (Schur method, as in the generated step)"
        if self.generic:
            self.note += f"; the generic structure of the {cfg.nx}-state rate-lag model"
        self.p = p
        A, B = self._stages(0)
        first = ocp_qp.OCPQP(
            A=A,
            B=B,
            x0=qps.xi0[0],
            Q=2.0 * np.diag(np.asarray(mc.Q, float)),
            R=2.0 * np.diag(np.asarray(mc.R, float)),
            P=2.0 * terminal_cost(cfg),
            lbu=qps.lb[0].reshape(N, 4),
            ubu=qps.ub[0].reshape(N, 4),
            **_state_rows(cfg.qp.state_bounds, N, cfg.nx),
        )
        self.c.load(first)  # Q, R, P, the rows, the zero terms once; per step: Av, x0, box
        self.Av = self.c.qp_field("Av", N * max(st.nav, 1))
        self.Bv = self.c.qp_field("Bv", N * max(st.nbv, 1))
        self.x0 = self.c.qp_field("x0", cfg.nx)
        self.lbu = self.c.qp_field("lbu", N * 4)
        self.ubu = self.c.qp_field("ubu", N * 4)
        self.u = np.zeros(N * 4)
        self.it = ctypes.c_int(0)
        self.p_it = ctypes.pointer(self.it)
        self.max_iter = ocp_qp.default_max_iter(N, 4, nc, nc)
        vp = ctypes.c_void_p
        self.args = (
            vp(ctypes.addressof(self.c.ws_buf)),
            vp(ctypes.addressof(self.c.qp_buf)),
            vp(self.u.ctypes.data),
        )
        self.first = True
        self.status = -1
        self.extra = {"flops_per_stage": {k: self.flops[k] for k in ("factor", "pass")}}

    def _stages(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(A (N, nx, nx), B (N, nx, 4)) of a recorded step's stages."""
        from se23gen.bench.state_rows import stage_models

        p = self.p[step]
        if self.generic:
            return stage_models(p, "dense", {}, self.st.nx)
        AB = [self.st.matrices(p[k], np.zeros(0)) for k in range(self.N)]
        return np.array([a for a, _ in AB]), np.array([b for _, b in AB])

    def prepare(self, qps: QPSet, i: int):
        step = int(qps.step[i]) if qps.step is not None else i
        if self.generic:
            Av, Bv = self.st.pack(*self._stages(step))
            self.Av[: Av.size] = Av.reshape(-1)
            self.Bv[: Bv.size] = Bv.reshape(-1)
        else:
            self.Av[:] = self.p[step].reshape(-1)
        self.x0[:] = qps.xi0[i]
        self.lbu[:] = qps.lb[i]
        self.ubu[:] = qps.ub[i]
        return None

    def solve(self, _a) -> None:
        c = self.c
        if not self.first:
            c._shift(self.args[0])
        self.first = False
        ws, qp, u = self.args
        self.status = c._solve(ws, qp, u, None, self.max_iter, self.p_it)

    def result(self):
        return self.u, self.status == 0, self.it.value


# --------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SolverContext:
    """What a row's factory may use besides the QPs it is to solve."""

    cfg: object  # the CodegenConfig of this (config, N)
    lib_dir: Path  # its generated code (built)
    sizes: dict  # the library's compile-time sizes (se23gen.bench.steps.harness_sizes)
    rec: Recording  # the recorded inputs the QPs were built from
    work: Path  # the bench's cache and scratch directory
    cache: dict = field(default_factory=dict, compare=False)

    def stage_dense(self) -> np.ndarray:
        """p (K, N, nx nx + 4 nx): every recorded step's A_k, B_k row-major
        (se23gen.bench.peers.stage_data.stage_params, "dense"; checked against the Python
        model and computed once per context)."""
        if "dense" not in self.cache:
            from se23gen.bench.peers.stage_data import check_model_layout, stage_params

            p, mode, consts = stage_params(self.cfg, self.rec)
            worst = check_model_layout(self.cfg, self.rec, p, mode, consts)
            if mode != "dense" or worst > 1e-12:
                raise Se23genError(f"stage models: mode {mode}, layout check {worst:.2e}")
            self.cache["dense"] = p
        return self.cache["dense"]

    def stage_blocks(self) -> tuple[np.ndarray, dict]:
        """(p (K, N, 27), constants) of the Euler structure of every recorded step
        (se23gen.bench.peers.stage_data.stage_params, checked against the Python model
        and computed once per context)."""
        if "stage" not in self.cache:
            from se23gen.bench.peers.stage_data import check_model_layout, stage_params

            p, mode, consts = stage_params(self.cfg, self.rec)
            worst = check_model_layout(self.cfg, self.rec, p, mode, consts)
            if mode != "euler" or worst > 1e-12:
                raise Se23genError(f"stage blocks: mode {mode}, layout check {worst:.2e}")
            self.cache["stage"] = (p, consts)
        return self.cache["stage"]


@dataclass(frozen=True)
class QPRow:
    """One QP-level row: its name and how to make its adapter."""

    name: str
    make: Callable[[SolverContext, QPSet], object]
    #: a set-up failure is an error of the bench (else the row is skipped, saying why)
    required: bool = False
    #: also solve and time the active-bound sequence (a fresh instance)
    active_bounds: bool = True
    #: the largest horizon the row runs at (a skipped row beyond: the cold dense solvers
    #: take 0.1-2 s a QP at N = 100, which the bench's time budget has no room for)
    max_N: int | None = None
    #: the factory on the state-row problem (the adapter takes the configuration's
    #: ``[[qp.state_bounds]]``); None: a skipped row there (STATE_ROWS_SKIP)
    make_rows: Callable[[SolverContext, QPSet], object] | None = None


#: Why a condensed box-QP row is skipped on the state-row problem.
STATE_ROWS_SKIP = "state-row problem: the adapter takes the condensed box QP only (no rows)"


def _generated(ctx: SolverContext, q: QPSet) -> GeneratedQP:
    """The generated condensed box-QP solver on the condensed QPs: the step's own library,
    or, when the step uses the Riccati solver, the same config generated condensed (with
    the rate lag, which the condensed step does not take, the config without it: its
    box-QP solver takes any QP of 4N variables)."""
    lib_dir, sizes = ctx.lib_dir, ctx.sizes
    if sizes.get("qp_solver") == "riccati":
        from se23gen.bench.library import generated_dir, with_solver
        from se23gen.bench.rate_lag import without_lag
        from se23gen.bench.steps import checked_harness

        cond = with_solver(without_lag(ctx.cfg), "condensed")
        lib_dir, _ = generated_dir(cond, ctx.work)
        _, sizes = checked_harness(lib_dir, sizes["N"], ctx.work, cond.name)
    return GeneratedQP(lib_dir, sizes["qp_workspace_bytes"], q.n, sizes["qp_max_iter"])


#: The largest horizon of the slow rows (Python reference, Clarabel, the CasADi conics).
SLOW_MAX_N = 50

#: The QP-level rows, in table order (they run in this order too).
QP_ROWS: tuple[QPRow, ...] = (
    QPRow("generated_qp_only", _generated, required=True),
    QPRow(
        "python_reference",
        lambda ctx, q: PythonReference(ctx.cfg, ctx.rec, q.n),
        required=True,
        active_bounds=False,
        max_N=SLOW_MAX_N,
    ),
    QPRow("clarabel", lambda ctx, q: ClarabelQP(q), max_N=SLOW_MAX_N),
    QPRow("osqp", lambda ctx, q: OsqpQP(q), required=True),
    QPRow("daqp", lambda ctx, q: DaqpQP(q), required=True, make_rows=DaqpRowsQP),
    QPRow("qpoases", lambda ctx, q: ConicQP("qpoases", q.n), max_N=SLOW_MAX_N),
    QPRow("qrqp", lambda ctx, q: ConicQP("qrqp", q.n), max_N=SLOW_MAX_N),
    QPRow("qrqp_codegen", lambda ctx, q: QrqpCodegenQP(q.n, ctx.work), max_N=SLOW_MAX_N),
    QPRow("ocp_riccati", OcpRiccatiQP, make_rows=OcpRiccatiQP),
)
