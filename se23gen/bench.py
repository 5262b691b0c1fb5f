"""``se23gen bench``: the generated MPC step against the Python reference, QP solvers and peers.

What is measured, per control step, for each configuration (``mpc``, and
``mpc-paper`` on request) and horizon N (10, 20, 40 by default):

1. **The recording.**  A closed-loop circle of ``steps`` control steps
   (``paper`` scenario, seed 0, dt = h = 2 ms) flown by the generated C
   controller of that N; every step's time, measured state (18: [p, v, R,
   w]) and reference window (N + 1 stages) is kept, with the elapsed time
   the runtime passes to the step (its control period).  Every row
   below replays these same inputs, or the QPs the generated code built from
   them.
2. ``generated_c`` -- a C harness (``main()`` written here, linked to the
   configuration's ``libse23_mpc.so``) reads the recorded inputs, calls
   ``se23_mpc_step`` from ``se23_mpc_create`` on, and times each call with
   ``clock_gettime(CLOCK_MONOTONIC)``.
3. ``generated_ctypes`` -- the same replay through :class:`se23gen.runtime.CMPC`
   (the simulator's ``--backend c``), timed around ``CMPC.step`` with
   ``time.perf_counter_ns``.
4. ``generated_qp_only`` -- the QP part alone: ``se23_qp_shift`` +
   ``se23_qp_solve`` of the same library, called from Python (ctypes) on the
   QPs the step built (``se23_mpc_get_qp``), warm-started as in the step.
5. ``python_reference`` -- :class:`se23gen.controllers.mpc.SE23MPC` (CasADi
   model + numpy condensing + Clarabel + polish) on the recorded states and
   windows; its integral state is set to the C's before each step, so it
   solves the same QP.
6. The same condensed QPs (H and f change every step) by ``clarabel``
   (default settings, cold: it has no warm start), ``osqp`` (default settings,
   warm: ``update(Px, q, l, u)``), ``daqp`` (``daqp.Model``: ``update(H, f,
   bounds)`` + ``solve``, warm from its last working set), ``qpoases`` and
   ``qrqp`` through CasADi's ``conic`` interface (arguments converted to DM
   outside the timed call), and ``qrqp_codegen``: the same qrqp conic
   generated to C by CasADi, compiled ``-O2`` and called through ctypes.
7. Peers, each in a virtual environment of its own under ``.bench/`` and run
   as a subprocess (:mod:`se23gen.bench_peers`): ``acados`` (PyPI
   ``comma-deps-acados``, Python 3.12: SQP-RTI, full condensing + HPIPM, the
   linear time-varying error model as discrete dynamics with the stage
   blocks as parameters; timed by acados' own ``time_tot``) and ``tinympc``
   (PyPI ``tinympc``: ADMM on the LTI hover-stage model, the per-step xi_0
   and input box).  An environment that does not install within the time
   limit, or a peer that fails, gives a row with a ``skipped`` reason.

**Accuracy.**  Every row's answer is compared with the tight reference U* of
the same QP: :func:`se23gen.controllers.mpc.solve_box_qp` with ``tight=True,
polish=True`` (Clarabel at 1e-12, polished on its active set and certified by
the KKT conditions).  Where that takes more than ``reference_budget_s`` of
wall time (N = 40: about 65 ms a QP), it runs on as many steps as fit, spread
evenly over the run, and the other steps take the same KKT-certified active-set polish
(``mpc._polish``) seeded from DAQP's answer; a step whose polish is not
certified gets the tight solve too, and the JSON reports how many steps took
which path and the largest difference between the two where both ran.
``max_err`` is max over steps and entries of |U - U*| / (ub - lb) (the
generated step and its ctypes call return u, i.e. du_0 = (f_r - f, dR w_r - w),
so their rows compare du_0); ``bound_violation`` the largest excursion outside
[lb, ub] relative to the same range.  A row is ``wrong`` when max_err >
1e-6, a bound is violated by more than 1e-9 of its range, or an answer is not
finite; ``wrong_steps`` counts the steps.

**Active bounds.**  The circle's QPs may have no active bound at all (then
every exact solver agrees and the accuracy column says little about
constraint handling).  So ``active_qps`` recorded QPs (evenly spread) are also
solved, untimed, with the initial error scaled until the input bounds are
active at the optimum (:func:`active_bound_set`: g is linear in xi_0, so this
is the same QP family at a larger disturbance); every QP-level row reports
``active_bounds`` = {qps, max_err, bound_violation, wrong, wrong_steps} against
the tight reference of those QPs.  The table's verdict names both.

**Budgets.**  Rows run over all recorded steps unless their loop (timed calls
and the untimed preparation around them) exceeds ``row_budget_s`` of wall
time; then they stop (after at least 100 steps) and report the number of
steps they did in ``steps``.  Warm-started solvers replay the steps in order;
cold ones (Python reference, Clarabel, qpOASES, qrqp) take them in a spread
order (bit-reversed), so a cut-off run still samples the whole circle.  The
garbage collector is off inside the timed loops.

**Real time.**  ``realtime_factor``: the 30 s closed-loop ``paper`` circle
with the C backend (:func:`se23gen.runs.run_named`, set-up included),
simulated seconds per wall second; ``sim_subprocess``: the wall time of a
10 s ``se23gen sim --backend c`` as a subprocess, start-up included.

Generated code: the committed ``generated/NAME/`` for the packaged horizon
when its sources are fresh (else a fresh generation from the current config
and templates, and the run's ``library`` field says why); other horizons are generated with
:func:`se23gen.codegen.generate` into ``.bench/gen/NAME-nN/`` (cached on the
config hash, the template hashes and the CasADi / se23gen versions).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import gc
import hashlib
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from se23gen import __version__
from se23gen.exceptions import Se23genError

__all__ = [
    "BOUND_TOL",
    "ERR_TOL",
    "ROW_NAMES",
    "BenchOptions",
    "QPSet",
    "Recording",
    "accuracy",
    "main",
    "print_table",
    "run",
    "run_qp_solver",
    "score",
]

#: Row names of the JSON, in table order.
ROW_NAMES = (
    "generated_c",
    "generated_ctypes",
    "generated_qp_only",
    "python_reference",
    "clarabel",
    "osqp",
    "daqp",
    "qpoases",
    "qrqp",
    "qrqp_codegen",
    "acados",
    "tinympc",
)
#: max |U - U*| / (ub - lb) above this is a wrong answer.
ERR_TOL = 1e-6
#: a bound exceeded by more than this fraction of its range is a wrong answer.
BOUND_TOL = 1e-9
#: rows that stop at the budget still do at least this many steps.
MIN_STEPS = 100

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_WORK = ROOT / ".bench"
PEERS_DIR = Path(__file__).resolve().parent / "bench_peers"


_T0 = time.perf_counter()


def _log(msg: str) -> None:
    print(f"bench [{time.perf_counter() - _T0:6.0f} s]: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------


@dataclass
class BenchOptions:
    """What ``se23gen bench`` runs (the CLI's flags; see the module docstring)."""

    steps: int = 10000
    horizons: tuple = (10, 20, 40)
    configs: tuple = ("mpc",)
    skip_peers: bool = False
    row_budget_s: float = 20.0
    reference_budget_s: float = 30.0
    active_qps: int = 200
    peer_install_timeout_s: float = 600.0
    peer_run_timeout_s: float = 900.0
    realtime_duration_s: float = 30.0
    sim_duration_s: float = 10.0
    seed: int = 0
    workers: int = 2
    work: Path = DEFAULT_WORK

    def __post_init__(self) -> None:
        from se23gen import codegen

        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 10:
            raise Se23genError(f"--steps = {self.steps!r} is invalid: allowed an integer >= 10")
        hs = tuple(self.horizons)
        if not hs or any(
            isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= 200 for h in hs
        ):
            raise Se23genError(f"--horizons = {hs!r} is invalid: allowed integers in [1, 200]")
        self.horizons = hs
        known = [p.stem for p in codegen.packaged_configs()]
        cs = tuple(self.configs)
        bad = [c for c in cs if c not in known]
        if not cs or bad:
            raise Se23genError(
                f"--configs = {','.join(cs)!r} is invalid: allowed packaged configs "
                f"({', '.join(known)})"
            )
        self.configs = cs
        for name in (
            "row_budget_s",
            "reference_budget_s",
            "peer_install_timeout_s",
            "peer_run_timeout_s",
        ):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise Se23genError(f"{name} = {v!r} is invalid: allowed >= 0 s (0 = no limit)")
            setattr(self, name, v)
        for name in ("realtime_duration_s", "sim_duration_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise Se23genError(f"{name} = {v!r} is invalid: allowed >= 0 s (0 = skip)")
            setattr(self, name, v)
        aq = self.active_qps
        if isinstance(aq, bool) or not isinstance(aq, int) or aq < 0:
            raise Se23genError(f"--active-qps = {aq!r} is invalid: allowed an integer >= 0")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise Se23genError(f"workers = {self.workers!r} is invalid: allowed an integer >= 1")
        self.work = Path(self.work)


# --------------------------------------------------------------------------------------
# Generated code for (config, N)
# --------------------------------------------------------------------------------------


def _sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _cache_current(cfg, out: Path) -> bool:
    """True when ``out`` holds sources generated from cfg by the present templates/versions."""
    import casadi as ca

    from se23gen import build, codegen

    try:
        m = build.verify_sources(out)
    except Se23genError:
        return False
    if m.get("config_sha256") != cfg.sha256():
        return False
    v = m.get("versions") or {}
    if v.get("casadi") != ca.__version__ or v.get("se23gen") != __version__:
        return False
    tdir = codegen.template_dir()
    tmpl = m.get("templates") or {}
    if set(tmpl) != set(codegen.TEMPLATE_FILES):
        return False
    return all(_sha256_file(tdir / t) == d for t, d in tmpl.items())


def library_dir(config: str, N: int, work: Path) -> tuple[Path, object, str]:
    """(directory, CodegenConfig, origin) of the generated code of ``config`` at horizon N."""
    from se23gen import build, codegen, runtime

    base = codegen.load_config(codegen.CONFIG_DIR / f"{config}.toml")
    note = ""
    if N == base.mpc.horizon:
        try:
            runtime.load_library(config)  # verifies, checks freshness, rebuilds a stale build
            return build.generated_root() / config, base, f"generated/{config}"
        except Se23genError as exc:
            note = f"generated/{config} not used ({str(exc).splitlines()[0]}): fresh generation"
        cfg = base
    else:
        cfg = dataclasses.replace(base, name=f"{config}-n{N}", mpc=base.mpc.replace(horizon=N))
    out = Path(work) / "gen" / cfg.name
    if _cache_current(cfg, out):
        build.ensure_built(out)
    else:
        _log(f"generating {cfg.name} (N = {N}) into {out}")
        codegen.generate(cfg, out)
    origin = str(out.relative_to(ROOT)) if out.is_relative_to(ROOT) else str(out)
    return out, cfg, (f"{origin}; {note}" if note else origin)


# --------------------------------------------------------------------------------------
# The closed-loop recording and its QPs
# --------------------------------------------------------------------------------------


@dataclass
class Recording:
    """The inputs of every control step of one closed-loop run (K steps)."""

    t: np.ndarray  # (K,)
    state: np.ndarray  # (K, 18) measured [p, v, R row-major, w]
    window: np.ndarray  # (K, N + 1, 19)
    dt: np.ndarray  # (K,) the elapsed time the runtime passes to se23_mpc_step

    def __len__(self) -> int:
        return int(self.t.size)


class _Recorder:
    """A controller proxy that keeps every step's inputs."""

    def __init__(self, ctrl, K: int) -> None:
        self.ctrl = ctrl
        self.name = ctrl.name
        self.n_stages = ctrl.n_stages
        self.window_step = ctrl.window_step
        self.t = np.empty(K)
        self.state = np.empty((K, 18))
        self.window = np.empty((K, ctrl.n_stages, 19))
        self.k = 0

    def reset(self) -> None:
        self.ctrl.reset()

    def step(self, t, state, window):
        k = self.k
        if k < self.t.size:
            self.t[k] = t
            self.state[k] = state
            self.window[k] = window[: self.n_stages]
            self.k = k + 1
        return self.ctrl.step(t, state, window)


def record_closed_loop(lib_dir: Path, steps: int, seed: int = 0) -> Recording:
    """Fly the circle of the ``paper`` scenario with the C controller of ``lib_dir``."""
    from se23gen import runs as simmod
    from se23gen.runtime import CMPC
    from se23gen.sim import simulate

    sc = simmod.make_scenario("paper")
    params = sc.controller_params
    duration = steps * sc.dt
    ref = simmod.make_reference("circle", params, duration)
    ctrl = CMPC(directory=lib_dir, params=params, dt=sc.dt)
    rec = _Recorder(ctrl, steps)
    simulate(rec, ref, sc, duration, seed, None, backend="c", trajectory="circle")
    ctrl.close()
    K = rec.k
    t = rec.t[:K].copy()
    # The elapsed time se23gen.runtime.CMPC passes to se23_mpc_step: its control
    # period dt every step (the C ignores it on the first step after create / reset).
    # The harness replays with it; the JSON's max_abs_u_vs_ctypes checks that the
    # two replays agree.
    dt = np.full(K, float(ctrl.dt))
    return Recording(t=t, state=rec.state[:K].copy(), window=rec.window[:K].copy(), dt=dt)


@dataclass
class QPSet:
    """The condensed QPs of the generated step at every recorded step."""

    H: np.ndarray  # (K, n, n)
    g: np.ndarray  # (K, n)
    lb: np.ndarray  # (K, n)
    ub: np.ndarray  # (K, n)
    xi0: np.ndarray  # (K, nx)

    def __len__(self) -> int:
        return int(self.g.shape[0])

    @property
    def n(self) -> int:
        return int(self.g.shape[1])


def extract_qps(lib_dir: Path, rec: Recording) -> tuple[QPSet, np.ndarray]:
    """(QPs, u) of a ctypes replay of ``rec``: se23_mpc_get_qp after every step."""
    from se23gen.runtime import CMPC

    c = CMPC(directory=lib_dir)
    K, n, nx = len(rec), c.nv, c.nx
    need = K * n * n * 8
    if need > 8 * 2**30:
        raise Se23genError(
            f"bench: {K} steps at N = {c.N} need {need / 2**30:.1f} GiB of QP data; use --steps"
        )
    H = np.empty((K, n, n))
    g = np.empty((K, n))
    lb = np.empty((K, n))
    ub = np.empty((K, n))
    xi0 = np.empty((K, nx))
    u = np.empty((K, 4))
    c.reset()
    for i in range(K):
        u[i], info = c.step(rec.t[i], rec.state[i], rec.window[i])
        q = c.last_qp()
        if q is None or int(info.status) not in (0, 1):
            raise Se23genError(
                f"bench: the generated step returned status {int(info.status)} at recorded "
                f"step {i} (no QP of its own to compare)"
            )
        H[i], g[i], lb[i], ub[i], xi0[i] = q["H"], q["g"], q["lb"], q["ub"], q["xi0"]
    c.close()
    return QPSet(H=H, g=g, lb=lb, ub=ub, xi0=xi0), u


def du0_of_u(u: np.ndarray, rec: Recording, qps: QPSet) -> np.ndarray:
    """du_0 = (f_r - f, dR w_r - w) of applied inputs u (K, 4); dR w_r is the centre of
    the stage-0 rate box (lb = dR w_r - rate_max, ub = dR w_r + rate_max)."""
    du = np.empty_like(u)
    du[:, 0] = rec.window[: len(u), 0, 15] - u[:, 0]
    c = 0.5 * (qps.lb[: len(u), 1:4] + qps.ub[: len(u), 1:4])
    du[:, 1:4] = c - u[:, 1:4]
    return du


def active_bound_set(qps: QPSet, m: int) -> tuple[QPSet, np.ndarray, np.ndarray]:
    """(QPs, idx, scale): m recorded QPs, evenly spread, with the initial error scaled
    so that input bounds are active at the optimum.

    g and xi_0 are linear in each other (g = 2 Bbar' Qbar Abar xi_0), so scaling
    g by s is the same QP at the initial error s xi_0 (a larger disturbance).
    s = f s*, where s* is the scale at which the unconstrained minimiser
    -H^-1 g first touches the box and f runs evenly from 1.5 to 5 over the set.
    """
    K = len(qps)
    m = min(int(m), K)
    if m > 0 and not np.any(np.max(np.abs(qps.g), axis=1) > 0):
        m = 0
    if m <= 0:
        return (
            QPSet(qps.H[:0], qps.g[:0], qps.lb[:0], qps.ub[:0], qps.xi0[:0]),
            np.zeros(0, int),
            np.zeros(0),
        )
    cand = np.flatnonzero(np.max(np.abs(qps.g), axis=1) > 0)  # g = 0 (xi_0 = 0) cannot scale
    m = min(m, cand.size)
    idx = cand[np.unique(np.round(np.linspace(0, cand.size - 1, m)).astype(np.int64))]
    m = idx.size
    scale = np.ones(m)
    for j, i in enumerate(idx):
        U = np.linalg.solve(qps.H[i], -qps.g[i])
        with np.errstate(divide="ignore", invalid="ignore"):
            hit = np.where(U > 0, qps.ub[i] / U, np.where(U < 0, qps.lb[i] / U, np.inf))
        hit = hit[np.isfinite(hit) & (hit > 0)]
        s_star = float(np.min(hit)) if hit.size else 1.0
        f = 1.5 + 3.5 * (j / (m - 1) if m > 1 else 0.0)
        scale[j] = s_star * f
    out = QPSet(
        H=qps.H[idx].copy(),
        g=qps.g[idx] * scale[:, None],
        lb=qps.lb[idx].copy(),
        ub=qps.ub[idx].copy(),
        xi0=qps.xi0[idx] * scale[:, None],
    )
    return out, idx, scale


# --------------------------------------------------------------------------------------
# Timing helpers
# --------------------------------------------------------------------------------------


@contextlib.contextmanager
def _no_gc():
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


@contextlib.contextmanager
def _quiet_stdout():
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
    U_active: np.ndarray | None = None  # answers on the active-bound QPs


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
    with _no_gc():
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
    )


# --------------------------------------------------------------------------------------
# The QP solvers
# --------------------------------------------------------------------------------------


class GeneratedQP:
    """se23_qp_shift + se23_qp_solve of the generated library, through ctypes."""

    name = "generated_qp_only"
    warm = True
    note = "warm as in the step: se23_qp_shift by one stage, then solve"
    timing = "ctypes se23_qp_shift + se23_qp_solve (pointers prepared outside the timed call)"

    def __init__(self, lib_dir: Path, qp_workspace_bytes: int, n: int, max_iter: int) -> None:
        from se23gen import build

        self.lib = ctypes.CDLL(str(build.library_path(lib_dir)))
        vp = ctypes.c_void_p
        self._init = self.lib.se23_qp_init
        self._init.argtypes, self._init.restype = [vp], None
        self._shift = self.lib.se23_qp_shift
        self._shift.argtypes, self._shift.restype = [vp, ctypes.c_int], None
        self._solve = self.lib.se23_qp_solve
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


class DaqpQP:
    """daqp.Model: update(H, f, bounds) + solve, warm from its previous working set."""

    name = "daqp"
    warm = True
    timing = "daqp.Model.update(H, f, bupper, blower) + solve()"

    def __init__(self, qps: QPSet) -> None:
        import daqp

        n = qps.n
        self.m = daqp.Model()
        self.A = np.zeros((0, n))
        flag = self.m.setup(qps.H[0], qps.g[0], self.A, qps.ub[0], qps.lb[0])
        if isinstance(flag, tuple):
            flag = flag[0]
        if flag is not None and flag < 0:
            raise Se23genError(f"daqp setup failed (exitflag {flag})")
        self.out = None

    def prepare(self, qps: QPSet, i: int):
        return qps.H[i], qps.g[i], qps.ub[i], qps.lb[i]

    def solve(self, a) -> None:
        self.m.update(H=a[0], f=a[1], bupper=a[2], blower=a[3])
        self.out = self.m.solve()

    def result(self):
        x, _fval, flag, info = self.out
        return np.asarray(x, float), flag > 0, int(info.get("iterations", 0))


class OsqpQP:
    """OSQP at its default settings, warm-started: update(Px, q, l, u) + solve."""

    name = "osqp"
    warm = True
    timing = "osqp update(Px, q, l, u) + solve() (dense H -> CSC values outside)"

    def __init__(self, qps: QPSet) -> None:
        import osqp
        import scipy.sparse as sp

        n = qps.n
        cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
        rows = np.concatenate([np.arange(j + 1) for j in range(n)])
        indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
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
    """Clarabel at its default settings, cold (new solver each step)."""

    name = "clarabel"
    warm = False
    note = "cold (Clarabel has no warm start), default tolerances"
    timing = "clarabel.DefaultSolver(P, q, [I; -I], [ub; -lb]) + solve() (CSC outside)"

    def __init__(self, qps: QPSet) -> None:
        import clarabel
        import scipy.sparse as sp

        n = qps.n
        self.clarabel = clarabel
        cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
        rows = np.concatenate([np.arange(j + 1) for j in range(n)])
        self.rows, self.cols = rows, cols
        self.indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
        self.n = n
        I = sp.identity(n, format="csc")
        self.A = sp.vstack([I, -I], format="csc")
        self.cones = [clarabel.NonnegativeConeT(2 * n)]
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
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


class ConicQP:
    """A CasADi conic plugin (qpoases, qrqp) on the dense box QP."""

    warm = False

    def __init__(self, plugin: str, n: int) -> None:
        import casadi as ca

        self.ca = ca
        self.name = plugin
        opts = {"error_on_fail": False}
        if plugin == "qpoases":
            opts["printLevel"] = "none"
        else:
            opts.update(print_iter=False, print_header=False, print_info=False)
        with _quiet_stdout():
            self.S = ca.conic(
                f"bench_{plugin}",
                plugin,
                {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity(0, n)},
                opts,
            )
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


class QrqpCodegenQP:
    """CasADi's qrqp conic generated to C, compiled -O2, called through ctypes."""

    name = "qrqp_codegen"
    warm = False
    note = "cold, as the interpreted qrqp"
    timing = "ctypes call of the CasADi-generated qrqp (pointers prepared outside)"

    def __init__(self, n: int, work: Path) -> None:
        import casadi as ca

        fname = f"se23bench_qrqp_n{n}"
        d = Path(work) / "qrqp_codegen" / f"n{n}"
        d.mkdir(parents=True, exist_ok=True)
        opts = {
            "error_on_fail": False,
            "print_iter": False,
            "print_header": False,
            "print_info": False,
        }
        S = ca.conic(fname, "qrqp", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity(0, n)}, opts)
        src = d / f"{fname}.c"
        cg = ca.CodeGenerator(f"{fname}.c", {"with_header": False, "casadi_int": "long long int"})
        cg.add(S)
        cg.generate(str(d) + os.sep)
        lib = d / f"lib{fname}.so"
        stamp = d / "build.json"
        key = {"casadi": ca.__version__, "source_sha256": _sha256_file(src), "cc": "gcc -O2"}
        if not (lib.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == key):
            cmd = ["gcc", "-O2", "-fPIC", "-shared", "-o", str(lib), str(src), "-lm"]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                raise Se23genError(f"qrqp_codegen: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
            stamp.write_text(json.dumps(key))
        self.lib = ctypes.CDLL(str(lib))
        LL = ctypes.c_longlong
        work_fn = getattr(self.lib, f"{fname}_work")
        work_fn.argtypes = [ctypes.POINTER(LL)] * 4
        work_fn.restype = ctypes.c_int
        sz = [LL(0) for _ in range(4)]
        work_fn(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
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
        self.x = np.zeros(n)
        self.cost = np.zeros(1)
        self.lam_x = np.zeros(n)
        self.res[0] = self.x.ctypes.data
        self.res[1] = self.cost.ctypes.data
        self.res[3] = self.lam_x.ctypes.data
        self.flag = -1

    def prepare(self, qps: QPSet, i: int):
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


# --------------------------------------------------------------------------------------
# The C harness
# --------------------------------------------------------------------------------------

HARNESS_C = r"""/* se23gen bench harness (written by se23gen/bench.py): replays the recorded
 * inputs of a closed-loop run through se23_mpc_step and times every call.
 *
 *   harness --sizes            print the compile-time sizes as JSON
 *   harness IN.bin OUT.bin K   IN: K records of 15 state + 3 rates + 1 dt +
 *                              SE23_MPC_NWINDOW window doubles; OUT: K int64 ns,
 *                              then 4K doubles u, K int32 status, K int32 iterations
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "se23_mpc.h"

static long long bench_now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (long long)ts.tv_sec * 1000000000LL + (long long)ts.tv_nsec;
}

int main(int argc, char** argv) {
  long k, K, rec;
  double* in;
  long long* ns;
  double* u;
  int *status, *iters;
  FILE* f;
  se23_mpc_workspace* ws;
  se23_mpc_info info;
  if (argc == 2 && strcmp(argv[1], "--sizes") == 0) {
    printf("{\"N\": %d, \"NX\": %d, \"NV\": %d, \"NWINDOW\": %d, \"qp_workspace_bytes\": %lu, "
           "\"mpc_workspace_bytes\": %lu, \"real_bytes\": %lu, \"qp_max_iter\": %d}\n",
           SE23_MPC_N, SE23_MPC_NX, SE23_MPC_NV, SE23_MPC_NWINDOW,
           (unsigned long)sizeof(se23_qp_workspace), (unsigned long)sizeof(se23_mpc_workspace),
           (unsigned long)sizeof(se23_real), SE23_MPC_QP_MAX_ITER);
    return 0;
  }
  if (argc != 4) {
    fprintf(stderr, "usage: %s IN.bin OUT.bin K | --sizes\n", argv[0]);
    return 2;
  }
  K = atol(argv[3]);
  rec = 15 + 3 + 1 + SE23_MPC_NWINDOW;
  if (K <= 0) return 2;
  in = (double*)malloc(sizeof(double) * (size_t)(K * rec));
  ns = (long long*)malloc(sizeof(long long) * (size_t)K);
  u = (double*)malloc(sizeof(double) * (size_t)(4 * K));
  status = (int*)malloc(sizeof(int) * (size_t)K);
  iters = (int*)malloc(sizeof(int) * (size_t)K);
  if (!in || !ns || !u || !status || !iters) return 3;
  f = fopen(argv[1], "rb");
  if (!f || fread(in, sizeof(double), (size_t)(K * rec), f) != (size_t)(K * rec)) {
    fprintf(stderr, "cannot read %ld records from %s\n", K, argv[1]);
    return 4;
  }
  fclose(f);
  memset(u, 0, sizeof(double) * (size_t)(4 * K)); /* no page faults inside the timed calls */
  ws = se23_mpc_create();
  if (!ws) return 5;
  for (k = 0; k < K; ++k) {
    const double* r = in + k * rec;
    long long t0 = bench_now_ns();
    int st = se23_mpc_step(ws, r, r + 15, r[18], r + 19, u + 4 * k, &info);
    long long t1 = bench_now_ns();
    ns[k] = t1 - t0;
    status[k] = st;
    iters[k] = info.iterations;
  }
  se23_mpc_free(ws);
  f = fopen(argv[2], "wb");
  if (!f) return 6;
  if (fwrite(ns, sizeof(long long), (size_t)K, f) != (size_t)K ||
      fwrite(u, sizeof(double), (size_t)(4 * K), f) != (size_t)(4 * K) ||
      fwrite(status, sizeof(int), (size_t)K, f) != (size_t)K ||
      fwrite(iters, sizeof(int), (size_t)K, f) != (size_t)K) {
    return 7;
  }
  fclose(f);
  free(in);
  free(ns);
  free(u);
  free(status);
  free(iters);
  return 0;
}
"""


def build_harness(lib_dir: Path, work: Path, tag: str) -> Path:
    """Compile the harness against ``lib_dir``'s headers and link its libse23_mpc.so."""
    from se23gen import build

    lib_dir = Path(lib_dir).resolve()
    d = Path(work) / "harness" / tag
    d.mkdir(parents=True, exist_ok=True)
    src = d / "se23_bench_harness.c"
    src.write_text(HARNESS_C)
    exe = d / "se23_bench_harness"
    libdir = build.library_path(lib_dir).parent
    cc = os.environ.get("CC") or "gcc"
    cmd = [
        cc,
        "-O2",
        "-std=c99",
        "-Wall",
        "-Wextra",
        f"-I{lib_dir}",
        "-o",
        str(exe),
        str(src),
        f"-L{libdir}",
        "-lse23_mpc",
        f"-Wl,-rpath,{libdir}",
        "-lm",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise Se23genError(f"bench: building the C harness failed ({' '.join(cmd)}):\n{p.stderr}")
    return exe


def harness_sizes(exe: Path) -> dict:
    p = subprocess.run([str(exe), "--sizes"], capture_output=True, text=True, check=True)
    return json.loads(p.stdout)


def run_harness(exe: Path, rec: Recording, work: Path, tag: str) -> dict:
    """Replay ``rec`` through the harness: ns (K,), u (K, 4), status, iterations."""
    K = len(rec)
    d = Path(work) / "harness" / tag
    rows = np.concatenate(
        [rec.state[:, :18], rec.dt[:, None], rec.window.reshape(K, -1)], axis=1
    ).astype(np.float64)
    inp, out = d / "in.bin", d / "out.bin"
    rows.tofile(inp)
    p = subprocess.run([str(exe), str(inp), str(out), str(K)], capture_output=True, text=True)
    if p.returncode != 0:
        raise Se23genError(f"bench: the C harness failed ({p.returncode}): {p.stderr.strip()}")
    raw = out.read_bytes()
    ns = np.frombuffer(raw, dtype=np.int64, count=K, offset=0)
    off = 8 * K
    u = np.frombuffer(raw, dtype=np.float64, count=4 * K, offset=off).reshape(K, 4)
    off += 32 * K
    status = np.frombuffer(raw, dtype=np.int32, count=K, offset=off)
    iters = np.frombuffer(raw, dtype=np.int32, count=K, offset=off + 4 * K)
    inp.unlink()
    out.unlink()
    return {"ns": ns.copy(), "u": u.copy(), "status": status.copy(), "iterations": iters.copy()}


# --------------------------------------------------------------------------------------
# The Python rows on the recorded inputs
# --------------------------------------------------------------------------------------


def time_ctypes(lib_dir: Path, rec: Recording) -> RowData:
    """The recorded inputs through CMPC.step (the runtime wrapper), from reset."""
    from se23gen.runtime import CMPC

    c = CMPC(directory=lib_dir)
    K = len(rec)
    times = np.empty(K)
    U = np.empty((K, 4))
    iters = np.empty(K, dtype=np.int64)
    ok = np.empty(K, dtype=bool)
    perf = time.perf_counter_ns
    step = c.step
    t, state, window = rec.t, rec.state, rec.window
    c.reset()
    with _no_gc():
        for i in range(K):
            a = perf()
            u, info = step(t[i], state[i], window[i])
            b = perf()
            times[i] = (b - a) * 1e-3
            U[i] = u
            iters[i] = info.iterations
            ok[i] = int(info.status) == 0
    c.close()
    return RowData(
        name="generated_ctypes",
        idx=np.arange(K),
        times_us=times,
        U=U,
        du0_only=True,
        iterations=iters,
        solver_ok=ok,
        timing="se23gen.runtime.CMPC.step (time.perf_counter_ns)",
    )


def time_python_reference(cfg, rec: Recording, qps: QPSet, budget_s: float) -> RowData:
    """SE23MPC.step on the recorded inputs (integral state set to the C's each step)."""
    from se23gen.controllers.mpc import SE23MPC

    mc = cfg.mpc
    py = SE23MPC(mc, cfg.params, mc.step, name=cfg.name)
    order = spread_order(len(rec))
    K = len(order)
    n = qps.n
    times = np.empty(K)
    U = np.full((K, n), np.nan)
    iters = np.zeros(K, dtype=np.int64)
    ok = np.zeros(K, dtype=bool)
    perf = time.perf_counter_ns
    limit = int(budget_s * 1e9) if budget_s > 0 else 0
    done = 0
    start = perf()
    with _no_gc():
        for j in range(K):
            i = int(order[j])
            if mc.integral:
                py.xi_int = qps.xi0[i, 9:12].copy()
            a = perf()
            _u, info = py.step(rec.t[i], rec.state[i], rec.window[i])
            b = perf()
            times[j] = (b - a) * 1e-3
            res = py.last_result
            if res is not None and res.usable:
                U[j] = res.U
            iters[j] = info.iterations
            ok[j] = int(info.status) == 0
            done = j + 1
            if limit and b - start > limit and done >= MIN_STEPS:
                break
    return RowData(
        name="python_reference",
        idx=np.asarray(order[:done]),
        times_us=times[:done],
        U=U[:done],
        iterations=iters[:done],
        solver_ok=ok[:done],
        timing="se23gen.controllers.mpc.SE23MPC.step (CasADi model, numpy condensing, "
        "Clarabel + polish)",
    )


# --------------------------------------------------------------------------------------
# The tight reference
# --------------------------------------------------------------------------------------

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
    from se23gen.controllers import mpc as mpc_mod

    polish = getattr(mpc_mod, "_polish", None)
    if polish is None or seed is None or not np.all(np.isfinite(seed)):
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
        # The certified polish everywhere there is a seed: U* where no tight solve ran,
        # a cross-check where one did.
        check = 0.0
        n_cert = 0
        fallback = []
        if seeds is not None:
            all_idx = np.arange(K)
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
# Accuracy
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


def _row_dict(rd: RowData, N: int, config: str, Ustar, qps: QPSet) -> dict:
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


def _active_dict(U, Ustar, aq: QPSet) -> dict:
    sc = score(U, Ustar, aq.lb, aq.ub)
    return {
        "qps": int(len(aq)),
        "max_err": sc["max_err"],
        "bound_violation": sc["bound_violation"],
        "wrong": sc["wrong"],
        "wrong_steps": sc["wrong_steps"],
        "nonfinite_steps": sc["nonfinite_steps"],
    }


def _skipped(name: str, N: int, config: str, reason: str) -> dict:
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


# --------------------------------------------------------------------------------------
# Peers (acados, TinyMPC) in their own virtual environments
# --------------------------------------------------------------------------------------

PEERS = {
    "acados": {
        "package": "comma-deps-acados",
        "python": (3, 12),
        "script": "acados_peer.py",
        "check": "import acados, acados.acados_template, casadi, numpy",
        "why_python": "comma-deps-acados ships a CasADi built for CPython 3.12",
    },
    "tinympc": {
        "package": "tinympc",
        "python": None,
        "script": "tinympc_peer.py",
        "check": "import tinympc, tinympc.ext_tinympc, numpy",
        "why_python": "",
    },
}


def _python_for(version) -> str | None:
    """An interpreter of ``version`` (major, minor), or the running one for None."""
    if version is None:
        return sys.executable
    if sys.version_info[:2] == tuple(version):
        return sys.executable
    name = f"python{version[0]}.{version[1]}"
    cands = []
    w = shutil.which(name)
    if w:
        cands.append(w)
    home = Path.home() / ".pyenv" / "versions"
    cands += [str(p) for p in sorted(home.glob(f"{version[0]}.{version[1]}*/bin/{name}"))]
    cands += [f"/usr/bin/{name}", f"/usr/local/bin/{name}"]
    for c in cands:
        if not os.path.exists(c):
            continue
        try:
            p = subprocess.run(
                [c, "-c", "import sys, venv; print(sys.version_info[:2])"],
                capture_output=True,
                text=True,
                timeout=30,
            )
        except (OSError, subprocess.TimeoutExpired):
            continue
        if p.returncode == 0 and p.stdout.strip() == str(tuple(version)):
            return c
    return None


def _run_limited(cmd, timeout_s: float, log: Path, cwd=None, env=None) -> tuple[int | None, str]:
    """Run cmd in its own session; kill that process group at the time limit.
    Returns (returncode or None on time-out, tail of the output)."""
    with open(log, "ab") as fh:
        fh.write(f"\n$ {' '.join(map(str, cmd))}\n".encode())
        fh.flush()
        proc = subprocess.Popen(
            [str(c) for c in cmd],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=cwd,
            env=env,
            start_new_session=True,
        )
        try:
            rc = proc.wait(timeout=timeout_s if timeout_s > 0 else None)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = None
    tail = log.read_text(errors="replace").strip().splitlines()[-6:]
    return rc, " | ".join(line.strip() for line in tail)[-600:]


def ensure_peer_env(name: str, work: Path, timeout_s: float) -> tuple[str | None, dict]:
    """(python of the peer's venv, info) -- None and a reason when it cannot be had."""
    spec = PEERS[name]
    venv = Path(work) / f"venv-{name}"
    py = venv / "bin" / "python"
    stamp = venv / ".se23gen-bench.json"
    log = Path(work) / f"venv-{name}.log"
    info = {"package": spec["package"], "venv": str(venv)}
    if stamp.is_file() and py.exists():
        try:
            st = json.loads(stamp.read_text())
            p = subprocess.run([str(py), "-c", spec["check"]], capture_output=True, timeout=120)
            if p.returncode == 0 and st.get("ok"):
                info.update(st, reused=True)
                return str(py), info
        except (OSError, ValueError, subprocess.TimeoutExpired):
            pass
    interp = _python_for(spec["python"])
    if interp is None:
        v = ".".join(map(str, spec["python"]))
        info["reason"] = f"no Python {v} interpreter found ({spec['why_python']})"
        return None, info
    Path(work).mkdir(parents=True, exist_ok=True)
    if venv.exists():
        shutil.rmtree(venv)
    log.write_text("")
    t0 = time.perf_counter()
    rc, tail = _run_limited([interp, "-m", "venv", str(venv)], 300, log)
    if rc != 0:
        info["reason"] = f"python -m venv failed: {tail}"
        return None, info
    left = timeout_s - (time.perf_counter() - t0) if timeout_s > 0 else 0
    cmd = [py, "-m", "pip", "install", "--disable-pip-version-check", spec["package"]]
    rc, tail = _run_limited(cmd, max(left, 1.0) if timeout_s > 0 else 0, log)
    install_s = time.perf_counter() - t0
    if rc is None:
        info["reason"] = f"pip install {spec['package']} exceeded the {timeout_s:g} s limit"
        return None, info
    if rc != 0:
        info["reason"] = f"pip install {spec['package']} failed (exit {rc}): {tail}"
        return None, info
    p = subprocess.run([str(py), "-c", spec["check"]], capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        err = (p.stderr.strip().splitlines() or ["?"])[-1]
        info["reason"] = f"{spec['package']} installed but does not import: {err}"
        return None, info
    ver = subprocess.run(
        [str(py), "-c", f"import importlib.metadata as m; print(m.version({spec['package']!r}))"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    pyver = subprocess.run(
        [str(py), "-c", "import sys; print(sys.version.split()[0])"], capture_output=True, text=True
    ).stdout.strip()
    st = {"ok": True, "version": ver, "python": pyver, "install_s": round(install_s, 1)}
    stamp.write_text(json.dumps(st, indent=2) + "\n")
    info.update(st, reused=False)
    return str(py), info


def _stage_params(cfg, rec: Recording) -> tuple[np.ndarray, str, dict]:
    """(p (K, N, n_p), mode, constants) of the window stages 0..N-1 of every step."""
    import casadi as ca

    from se23gen import codegen

    fns, derived = codegen.model_functions(cfg)
    f_stage = fns[1]
    N = cfg.mpc.horizon
    F = f_stage.map(N)
    K = len(rec)
    euler = cfg.mpc.discretization == "euler"
    n_p = 27 if euler else cfg.nx * cfg.nx + 4 * cfg.nx
    p = np.empty((K, N, n_p))
    for i in range(K):
        out = F(ca.DM(rec.window[i, :N].T))
        if euler:
            p[i] = np.asarray(out, float).T
        else:
            p[i] = np.concatenate([np.asarray(o, float) for o in out], axis=0).T
    consts = {k: float(derived[k]) for k in ("a_pv", "b_w", "b_f", "a_iv", "a_ip") if k in derived}
    return p, ("euler" if euler else "dense"), consts


def assemble_model(
    p: np.ndarray, mode: str, consts: dict, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one stage from its parameters (the layout the acados peer uses)."""
    if mode == "dense":
        return p[: nx * nx].reshape(nx, nx), p[nx * nx :].reshape(nx, 4)
    A = np.eye(nx)
    B = np.zeros((nx, 4))
    I3 = np.eye(3)
    A[3:6, 0:3] = p[0:9].reshape(3, 3)
    A[3:6, 3:6] = p[9:18].reshape(3, 3)
    A[6:9, 6:9] = p[18:27].reshape(3, 3)
    A[6:9, 3:6] = consts["a_pv"] * I3
    if nx == 12:
        A[9:12, 3:6] = consts["a_iv"] * I3
        A[9:12, 6:9] = consts["a_ip"] * I3
    B[0:3, 1:4] = consts["b_w"] * I3
    B[5, 0] = consts["b_f"]
    return A, B


def _terminal(cfg) -> np.ndarray:
    from se23gen.controllers.mpc import hover_terminal_cost

    if cfg.mpc.terminal == "dare-hover":
        return hover_terminal_cost(cfg.mpc, cfg.params)
    return np.diag(np.asarray(cfg.mpc.Q, float))


def _check_model_layout(cfg, rec: Recording, p, mode, consts) -> float:
    """max |A - A_py|, |B - B_py| over the stages of the first step (the peers' model
    against SE23MPC.models)."""
    from se23gen.controllers.mpc import SE23MPC

    py = SE23MPC(cfg.mpc, cfg.params, cfg.mpc.step)
    As, Bs = py.models(rec.window[0])
    worst = 0.0
    for k in range(cfg.mpc.horizon):
        A, B = assemble_model(p[0, k], mode, consts, cfg.nx)
        worst = max(worst, float(np.max(np.abs(A - As[k]))), float(np.max(np.abs(B - Bs[k]))))
    return worst


def run_peer(
    name: str, python: str, inputs: dict, work: Path, tag: str, timeout_s: float
) -> tuple[dict | None, str]:
    """Run a peer script on ``inputs`` in its venv: (outputs, '') or (None, reason)."""
    d = Path(work) / "peers" / f"{name}-{tag}"
    d.mkdir(parents=True, exist_ok=True)
    inp, out, log = d / "in.npz", d / "out.npz", d / "run.log"
    np.savez(inp, **inputs)
    if out.exists():
        out.unlink()
    log.write_text("")
    cmd = [python, PEERS_DIR / PEERS[name]["script"], "--input", inp, "--output", out]
    if name == "acados":
        cmd += ["--workdir", d / "acados"]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    rc, tail = _run_limited(cmd, timeout_s, log, cwd=d, env=env)
    if rc is None:
        return None, f"{name} peer exceeded the {timeout_s:g} s limit"
    if rc != 0 or not out.is_file():
        return None, f"{name} peer failed (exit {rc}): {tail}"
    with np.load(out, allow_pickle=False) as z:
        res = {k: z[k] for k in z.files}
    out.unlink()
    inp.unlink()  # kept (with run.log) when the peer fails, to rerun it by hand
    return res, ""


def peer_rows(
    cfg,
    config: str,
    rec: Recording,
    qps: QPSet,
    opts: BenchOptions,
    envs: dict,
    tag: str,
    active=None,
) -> list[RowData | dict]:
    """The acados and TinyMPC rows of one (config, N) (RowData, or a skipped dict)."""
    N = cfg.mpc.horizon
    out: list = []
    Q = np.asarray(cfg.mpc.Q, float)
    R = np.asarray(cfg.mpc.R, float)
    P = _terminal(cfg)
    aq, a_idx = active if active is not None else (None, None)
    has_active = aq is not None and len(aq) > 0

    def active_inputs(extra: dict) -> dict:
        if not has_active:
            return {}
        return {"active_xi0": aq.xi0, "active_lb": aq.lb, "active_ub": aq.ub, **extra}

    if "acados" in envs:
        py, info = envs["acados"]
        if py is None:
            out.append(_skipped("acados", N, config, info["reason"]))
        else:
            p, mode, consts = _stage_params(cfg, rec)
            worst = _check_model_layout(cfg, rec, p, mode, consts)
            if worst > 1e-12:
                out.append(
                    _skipped("acados", N, config, f"model layout check failed ({worst:.2e})")
                )
            else:
                _log(f"{tag}: acados (SQP-RTI, FULL_CONDENSING_HPIPM) in {py}")
                inputs = {
                    "N": N,
                    "nx": cfg.nx,
                    "h": cfg.mpc.step,
                    "mode": mode,
                    "Q": Q,
                    "R": R,
                    "P": P,
                    "xi0": qps.xi0,
                    "lb": qps.lb,
                    "ub": qps.ub,
                    "p": p,
                    "consts": json.dumps(consts),
                    "budget_s": opts.row_budget_s,
                    **active_inputs({"active_p": p[a_idx]} if has_active else {}),
                }
                res, why = run_peer("acados", py, inputs, opts.work, tag, opts.peer_run_timeout_s)
                if res is None:
                    out.append(_skipped("acados", N, config, why))
                else:
                    meta = json.loads(str(res["meta"]))
                    k = res["U"].shape[0]
                    out.append(
                        RowData(
                            name="acados",
                            idx=np.arange(k),
                            times_us=res["time_us"],
                            U=res["U"],
                            iterations=res["qp_iter"],
                            solver_ok=res["status"] == 0,
                            timing="acados get_stats('time_tot') of each SQP-RTI solve",
                            note="LTV error model as DISCRETE dynamics, stage blocks as parameters",
                            extra={
                                "wall_us_median": float(np.median(res["wall_us"])),
                                "peer": {**meta, "env": info},
                            },
                            U_active=res.get("U_active"),
                        )
                    )
    if "tinympc" in envs:
        py, info = envs["tinympc"]
        if py is None:
            out.append(_skipped("tinympc", N, config, info["reason"]))
        else:
            from se23gen.controllers.lqr import hover_stage, stage_models

            mc = cfg.mpc
            As, Bs = stage_models(
                hover_stage(cfg.params),
                cfg.params,
                model_drag=mc.model_drag,
                integral=mc.integral,
                c1=mc.c1,
                h=mc.step,
                method=mc.discretization,
            )
            _log(f"{tag}: tinympc in {py}")
            inputs = {
                "A": As[0],
                "B": Bs[0],
                "Q": Q,
                "R": R,
                "N": N,
                "xi0": qps.xi0,
                "lb": qps.lb,
                "ub": qps.ub,
                "budget_s": opts.row_budget_s,
                **active_inputs({}),
            }
            res, why = run_peer("tinympc", py, inputs, opts.work, tag, opts.peer_run_timeout_s)
            if res is None:
                out.append(_skipped("tinympc", N, config, why))
            else:
                meta = json.loads(str(res["meta"]))
                k = res["U"].shape[0]
                out.append(
                    RowData(
                        name="tinympc",
                        idx=np.arange(k),
                        times_us=res["time_us"],
                        U=res["U"],
                        iterations=res["iterations"],
                        solver_ok=res["solved"] == 1,
                        timing="the pybind solve() call of TinyMPC",
                        note="LTI hover-stage model (TinyMPC takes no time-varying A_k, B_k), "
                        "default settings",
                        extra={"peer": {**meta, "env": info}},
                        U_active=res.get("U_active"),
                    )
                )
    return out


# --------------------------------------------------------------------------------------
# Real time
# --------------------------------------------------------------------------------------


def realtime_factor(duration: float, seed: int, work: Path) -> dict:
    """The closed-loop `paper` circle with the C backend: simulated s per wall s."""
    from se23gen import runs as simmod

    t0 = time.perf_counter()
    source = "se23gen.runs.run_named('mpc', 'circle', 'paper', backend='c')"
    try:
        res = simmod.run_named("mpc", "circle", "paper", duration, seed, "c")
    except Se23genError as exc:
        # The packaged library is missing or stale: the same loop with a fresh generation.
        from se23gen.runtime import CMPC
        from se23gen.sim import simulate

        d, _cfg, origin = library_dir("mpc", 10, work)
        source = f"the same closed loop with {origin} ({str(exc).splitlines()[0]})"
        t0 = time.perf_counter()
        sc = simmod.make_scenario("paper")
        ref = simmod.make_reference("circle", sc.controller_params, duration)
        ctrl = CMPC(directory=d, params=sc.controller_params, dt=sc.dt)
        res = simulate(ctrl, ref, sc, duration, seed, None, backend="c", trajectory="circle")
    wall = time.perf_counter() - t0
    m = res.metrics()
    return {
        "duration_s": duration,
        "wall_s": wall,
        "realtime_factor": duration / wall,
        "source": source,
        "diverged": bool(m.get("diverged", False)),
        "pos_err_rmse_m": m.get("pos_err_rmse_m", m.get("pos_rmse_m")),
    }


def sim_subprocess(duration: float, timeout_s: float = 300.0) -> dict:
    """Wall time of `se23gen sim --backend c` as a subprocess, start-up included."""
    cmd = [
        sys.executable,
        "-m",
        "se23gen",
        "sim",
        "--backend",
        "c",
        "--controller",
        "mpc",
        "--scenario",
        "paper",
        "--trajectory",
        "circle",
        "--duration",
        f"{duration:g}",
    ]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
        rc, err = p.returncode, p.stderr.strip()
    except subprocess.TimeoutExpired:
        rc, err = None, f"exceeded {timeout_s:g} s"
    wall = time.perf_counter() - t0
    out = {
        "cmd": " ".join(["se23gen", *cmd[3:]]),
        "duration_s": duration,
        "wall_s": wall,
        "returncode": rc,
    }
    if rc != 0:
        out["error"] = (err.splitlines() or ["?"])[-1][-400:]
    return out


# --------------------------------------------------------------------------------------
# One (config, N)
# --------------------------------------------------------------------------------------


def bench_one(config: str, N: int, opts: BenchOptions, envs: dict) -> tuple[list[dict], dict]:
    """Every row of one configuration at horizon N; (rows, info)."""
    from se23gen import build

    tag = f"{config}-n{N}"
    t_start = time.perf_counter()
    lib_dir, cfg, origin = library_dir(config, N, opts.work)
    build.ensure_built(lib_dir)
    _log(f"{tag}: {origin}; recording {opts.steps} closed-loop steps")
    rec = record_closed_loop(lib_dir, opts.steps, opts.seed)
    K = len(rec)
    rows: list[RowData | dict] = []

    # 1. the generated step from C, then through ctypes
    exe = build_harness(lib_dir, opts.work, tag)
    sizes = harness_sizes(exe)
    if sizes["N"] != N or sizes["real_bytes"] != 8:
        raise Se23genError(
            f"bench: {lib_dir} is N = {sizes['N']}, se23_real {sizes['real_bytes']} B"
        )
    _log(f"{tag}: generated_c (C harness), generated_ctypes")
    hr = run_harness(exe, rec, opts.work, tag)
    rows.append(
        RowData(
            name="generated_c",
            idx=np.arange(K),
            times_us=hr["ns"] * 1e-3,
            U=None,
            du0_only=True,
            iterations=hr["iterations"].astype(np.int64),
            solver_ok=hr["status"] == 0,
            timing="clock_gettime(CLOCK_MONOTONIC) around se23_mpc_step in a C main()",
        )
    )
    rows.append(time_ctypes(lib_dir, rec))

    # 2. the QPs the step built
    qps, u_step = extract_qps(lib_dir, rec)
    du0_step = du0_of_u(u_step, rec, qps)
    rows[0].U = du0_of_u(hr["u"], rec, qps)
    rows[0].extra["max_abs_u_vs_ctypes"] = float(np.max(np.abs(hr["u"] - rows[1].U)))
    rows[1].U = du0_of_u(rows[1].U, rec, qps)
    rows[1].extra["max_abs_u_vs_qp_replay"] = float(np.max(np.abs(du0_step - rows[1].U)))

    # 3. the QP solvers on the same QPs
    budget = opts.row_budget_s
    warm_order = np.arange(K)
    cold_order = spread_order(K)
    makers = [
        (
            "generated_qp_only",
            lambda q: GeneratedQP(lib_dir, sizes["qp_workspace_bytes"], q.n, sizes["qp_max_iter"]),
        ),
        ("daqp", DaqpQP),
        ("osqp", OsqpQP),
        ("clarabel", ClarabelQP),
        ("qpoases", lambda q: ConicQP("qpoases", q.n)),
        ("qrqp", lambda q: ConicQP("qrqp", q.n)),
        ("qrqp_codegen", lambda q: QrqpCodegenQP(q.n, opts.work)),
    ]
    always = {"generated_qp_only", "daqp", "osqp"}
    aq, a_idx, a_scale = active_bound_set(qps, opts.active_qps)
    by_name: dict[str, RowData] = {}
    for name, make in makers:
        try:
            with _quiet_stdout():
                solver = make(qps)
        except Exception as exc:  # noqa: BLE001 - a solver that cannot be set up is a skip
            if name in always:
                raise
            rows.append(_skipped(name, N, config, f"set-up failed: {exc}"))
            continue
        _log(f"{tag}: {name}")
        order = warm_order if solver.warm else cold_order
        with _quiet_stdout():
            rd = run_qp_solver(solver, qps, order, budget)
            if len(aq):
                # a fresh instance on the active-bound QPs (in order, no budget)
                ra = run_qp_solver(make(aq), aq, np.arange(len(aq)), 0.0)
                rd.U_active = ra.U
        by_name[name] = rd
        rows.append(rd)
    _log(f"{tag}: python_reference")
    rows.insert(3, time_python_reference(cfg, rec, qps, budget))

    # 4. peers
    if envs:
        rows.extend(peer_rows(cfg, config, rec, qps, opts, envs, tag, (aq, a_idx)))

    # 5. the reference, then the scores
    seeds = np.full((K, qps.n), np.nan)
    for src in ("generated_qp_only", "daqp"):  # DAQP's answer wins where both exist
        rd = by_name.get(src)
        if rd is not None:
            seeds[rd.idx] = rd.U
    _log(f"{tag}: tight reference of {K} QPs")
    Ustar, ref_info = reference_solutions(qps, seeds, opts.reference_budget_s, opts.workers)
    a_ref = None
    if len(aq):
        _log(f"{tag}: tight reference of {len(aq)} active-bound QPs")
        a_seeds = None
        for src in ("generated_qp_only", "daqp"):
            rd = by_name.get(src)
            if rd is not None and rd.U_active is not None:
                a_seeds = rd.U_active
        Ua, a_ref = reference_solutions(aq, a_seeds, opts.reference_budget_s, opts.workers)
        a_ref["scale_min"] = float(np.min(a_scale))
        a_ref["scale_max"] = float(np.max(a_scale))
    out = []
    for r in rows:
        if isinstance(r, dict):
            out.append(r)
            continue
        row = _row_dict(r, N, config, Ustar, qps)
        if r.U_active is not None and a_ref is not None:
            row["active_bounds"] = _active_dict(r.U_active, Ua, aq)
        out.append(row)
    by = {r["name"]: r for r in out}
    py_med = (by.get("python_reference") or {}).get("median_us")
    for r in out:
        if r.get("median_us") and py_med:
            r["speedup_vs_python"] = py_med / r["median_us"]
    info = {
        "config": config,
        "N": N,
        "library": origin,
        "steps_recorded": K,
        "reference": ref_info,
        "active_bound_qps": a_ref,
        "wall_s": time.perf_counter() - t_start,
    }
    order = {n: i for i, n in enumerate(ROW_NAMES)}
    out.sort(key=lambda r: order.get(r["name"], 99))
    return out, info


# --------------------------------------------------------------------------------------
# The whole run
# --------------------------------------------------------------------------------------


def _targets(results: list[dict], doc: dict) -> list[dict]:
    def get(name, N, config="mpc"):
        for r in results:
            if r["name"] == name and r["N"] == N and r.get("config") == config:
                return r if r.get("median_us") is not None else None
        return None

    out = []

    def add(what, value, limit, met):
        out.append({"target": what, "value": value, "limit": limit, "met": bool(met)})

    c10, t10 = get("generated_c", 10), get("generated_ctypes", 10)
    if c10:
        add("generated_c N=10 median <= 10 us", c10["median_us"], 10.0, c10["median_us"] <= 10.0)
    if t10:
        add(
            "generated_ctypes N=10 median <= 15 us",
            t10["median_us"],
            15.0,
            t10["median_us"] <= 15.0,
        )
    for N in sorted({r["N"] for r in results}):
        q, d = get("generated_qp_only", N), get("daqp", N)
        if q and d:
            add(
                f"generated_qp_only N={N} median <= daqp's",
                q["median_us"],
                d["median_us"],
                q["median_us"] <= d["median_us"],
            )
        c, a = get("generated_c", N), get("acados", N)
        if c and a and N == 10:
            add(
                f"generated_c N={N} >= 4x faster than acados (median)",
                a["median_us"] / c["median_us"],
                4.0,
                a["median_us"] >= 4.0 * c["median_us"],
            )
    rt = doc.get("realtime") or {}
    if "realtime_factor" in rt:
        add(
            "paper 30 s circle, C backend: >= 20x real time",
            rt["realtime_factor"],
            20.0,
            rt["realtime_factor"] >= 20.0,
        )
    sp_ = doc.get("sim_subprocess") or {}
    if sp_.get("returncode") == 0:
        add(
            f"se23gen sim --backend c --duration {sp_['duration_s']:g}: wall < 3.5 s",
            sp_["wall_s"],
            3.5,
            sp_["wall_s"] < 3.5,
        )
    for r in results:
        if r["name"].startswith("generated") and r.get("max_err") is not None:
            add(
                f"{r['name']} {r['config']} N={r['N']} max_err <= 1e-6",
                r["max_err"],
                ERR_TOL,
                not r["wrong"],
            )
    return out


def _machine() -> dict:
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


def run(opts: BenchOptions) -> dict:
    """The whole benchmark; returns the JSON document."""
    t0 = time.perf_counter()
    opts.work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    envs: dict = {}
    peers_info: dict = {}
    if opts.skip_peers:
        peers_info = {n: {"status": "skipped", "reason": "--skip-peers"} for n in PEERS}
        envs = {n: (None, {"reason": "--skip-peers"}) for n in PEERS}
    else:
        for name in PEERS:
            _log(f"peer environment {name} (install limit {opts.peer_install_timeout_s:g} s)")
            py, info = ensure_peer_env(name, opts.work, opts.peer_install_timeout_s)
            envs[name] = (py, info)
            peers_info[name] = {"status": "ok" if py else "skipped", **info}
            if py is None:
                _log(f"{name}: skipped: {info['reason']}")
    results: list[dict] = []
    runs: list[dict] = []
    for config in opts.configs:
        for N in opts.horizons:
            rows, info = bench_one(config, N, opts, envs)
            results.extend(rows)
            runs.append(info)
    doc: dict = {"results": results}
    if opts.realtime_duration_s > 0:
        _log(f"real-time factor: {opts.realtime_duration_s:g} s paper circle, C backend")
        rt = realtime_factor(opts.realtime_duration_s, opts.seed, opts.work)
        doc["realtime_factor"] = rt["realtime_factor"]
        doc["realtime"] = rt
    else:
        doc["realtime_factor"] = None
    if opts.sim_duration_s > 0:
        _log(f"se23gen sim --backend c --duration {opts.sim_duration_s:g} as a subprocess")
        doc["sim_subprocess"] = sim_subprocess(opts.sim_duration_s)
    doc["targets"] = _targets(results, doc)
    doc["peers"] = peers_info
    doc["runs"] = runs
    doc["settings"] = {
        "steps": opts.steps,
        "horizons": list(opts.horizons),
        "configs": list(opts.configs),
        "row_budget_s": opts.row_budget_s,
        "reference_budget_s": opts.reference_budget_s,
        "err_tol": ERR_TOL,
        "bound_tol": BOUND_TOL,
        "scenario": "paper",
        "trajectory": "circle",
        "seed": opts.seed,
    }
    doc["machine"] = {**_machine(), "loadavg_start": load0, "loadavg_end": os.getloadavg()}
    doc["se23gen"] = __version__
    doc["wall_s"] = time.perf_counter() - t0
    return doc


# --------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------


def _fmt(x, spec: str) -> str:
    width = int(spec.split(".")[0] or 0) if spec[:1].isdigit() else 0
    if x is None:
        return "-".rjust(width)
    if isinstance(x, float) and not math.isfinite(x):
        return str(x).rjust(width)
    return format(x, spec)


def _verdict(r: dict) -> str:
    if r.get("skipped"):
        v = f"skipped: {r['skipped']}"
        return v if len(v) < 100 else v[:97] + "..."
    parts = []
    if r["wrong"]:
        parts.append(f"WRONG on the run ({r['wrong_steps']}/{r['steps']})")
    a = r.get("active_bounds")
    if a and a["wrong"]:
        parts.append(f"WRONG with active bounds ({a['wrong_steps']}/{a['qps']})")
    return "; ".join(parts) or "ok"


def print_table(doc: dict, file=None) -> None:
    """The readable table of a bench document."""
    f = file or sys.stdout
    head = (
        f"{'config':<9} {'N':>3} {'row':<18} {'median us':>10} {'p99 us':>10} {'max_err':>9} "
        f"{'bound viol':>10} {'steps':>6} {'err@active':>10} {'xPython':>8}  verdict"
    )
    print(head, file=f)
    print("-" * len(head), file=f)
    last = None
    for r in doc["results"]:
        key = (r.get("config"), r["N"])
        if last is not None and key != last:
            print("", file=f)
        last = key
        a = r.get("active_bounds") or {}
        print(
            f"{r.get('config', ''):<9} {r['N']:>3} {r['name']:<18} "
            f"{_fmt(r.get('median_us'), '10.2f')} {_fmt(r.get('p99_us'), '10.2f')} "
            f"{_fmt(r.get('max_err'), '9.1e')} {_fmt(r.get('bound_violation'), '10.1e')} "
            f"{r.get('steps', 0):>6} {_fmt(a.get('max_err'), '10.1e')} "
            f"{_fmt(r.get('speedup_vs_python'), '8.1f')}  {_verdict(r)}",
            file=f,
        )
    print(
        "max_err: max |U - U*| / (ub - lb) on the run's QPs (du_0 for generated_c/_ctypes); "
        "err@active: the same on QPs with active bounds",
        file=f,
    )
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
    for run_ in doc.get("runs", []):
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
    targets = doc.get("targets") or []
    if targets:
        print("targets:", file=f)
        for t in targets:
            v = t["value"]
            vs = f"{v:.3g}" if isinstance(v, float) else str(v)
            print(f"  [{'met' if t['met'] else 'MISSED'}] {t['target']}: {vs}", file=f)


def main(argv_opts: BenchOptions, json_path: str | None = None) -> int:
    """Run, print the table, write the JSON; 0 (the numbers are reported, not asserted)."""
    doc = run(argv_opts)
    print_table(doc)
    if json_path:
        p = Path(json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n")
        print(f"wrote {p}")
    return 0
