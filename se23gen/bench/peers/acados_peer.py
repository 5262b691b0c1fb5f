"""acados peer of ``se23gen bench``: the same MPC problem by SQP-RTI and one of acados' QP solvers.

Run by :mod:`se23gen.bench.peers` as a subprocess inside its own virtual
environment (``.bench/venv-acados``, PyPI's ``comma-deps-acados``, which ships
acados, HPIPM, BLASFEO, the tera renderer and its own CasADi for Python 3.12):
it imports only numpy, the standard library and acados -- never se23gen,
whose pinned CasADi it would clash with.

    python acados_peer.py --input IN.npz --output OUT.npz --workdir DIR
                          [--qp-solver FULL_CONDENSING_HPIPM | PARTIAL_CONDENSING_HPIPM
                                       | FULL_CONDENSING_QPOASES]
                          [--serve --cond-n C]

With a partial-condensing QP solver, ``cond_n`` in IN.npz lists the
``qp_solver_cond_N`` values to try: a solver is built for each value (its own
code export directory and model name: the wheel's ``update_qp_solver_cond_N``
recreates a solver that returns wrong inputs, 0.5 of the box range on QPs with
active bounds, so it is not used), timed on the first ``sweep_steps`` recorded
steps, and the one with the lowest median ``time_tot`` times the whole run;
``meta`` records the sweep (``cond_n_sweep``) and the value kept
(``qp_solver_cond_N``).

The problem (the same as the generated MPC's, see se23gen/controllers/mpc.py)::

    min  sum_{k=1..N-1} xi_k' Q xi_k + xi_N' P xi_N + sum_{k=0..N-1} du_k' R du_k
    s.t. xi_{k+1} = A_k xi_k + B_k du_k,  xi_0 given,  lb_k <= du_k <= ub_k

as a linear time-varying discrete model: acados' DISCRETE integrator with
``x+ = A(p_k) x + B(p_k) u``, the stage parameter p_k holding what varies
along the window.  ``IN.npz`` gives, per recorded control step, ``xi0``
(K, nx), ``lb`` / ``ub`` (K, 4N) and ``p`` (K, N, n_p), ``budget_s`` (stop after that many seconds
of solving, at least 100 steps; 0 = never), and the layout:

* ``mode = "euler"``: p_k = the three stage-dependent 3x3 blocks
  ``(h A21, I + h A22, I + h A33)`` row-major (27 values) and the constants
  ``a_pv, b_w, b_f[, a_iv, a_ip]`` of the proved Euler structure
  (se23gen.codegen._euler_structure): A = [[I,0,0,0], [hA21, I+hA22, 0, 0],
  [0, a_pv I, I+hA33, 0], [0, a_iv I, a_ip I, I]], B = [[0, b_w I], [b_f e3, 0],
  [0, 0], [0, 0]];
* ``mode = "dense"``: p_k = A_k (nx*nx) then B_k (nx*4), row-major.

With ``sbx_idx`` (the bench's state-row problem) the input also holds state
rows ``sbx_lo <= x_k[sbx_idx] <= sbx_hi`` at stages 1..N, soft where
``sbx_soft`` with the slack cost ``sbx_z s + 1/2 sbx_Z s^2`` (:func:`_state_bounds`),
and ``qp_iter_max``, the QP solver's iteration cap (else acados' default).

Cost: LINEAR_LS, W = 2 blkdiag(Q, R), W_e = 2 P (acados halves it) and unit
time steps (acados scales each stage cost by its time step; the dynamics are
discrete, so the step length is otherwise unused), so the minimiser is the
condensed QP's.  The stage-0 state term is a constant
(xi_0 is fixed).  Solver options are acados' defaults apart from the ones
the problem needs (SQP_RTI, the QP solver asked for, GAUSS_NEWTON, DISCRETE).
A QP solver the wheel was built without (``FULL_CONDENSING_QPOASES`` needs
ACADOS_WITH_QPOASES) makes the script exit with a message saying so (the
bench's row is then skipped with that reason).

``OUT.npz`` (K' <= K steps done): ``U`` (K', 4N), ``time_us`` (acados' own
``time_tot`` of each solve), ``wall_us`` (the Python call of solve()),
``status``, ``qp_iter``, and ``meta`` (JSON text).  With ``active_xi0``,
``active_lb``, ``active_ub``, ``active_p`` in the input (a sequence of QPs with
active input bounds), their answers and times follow as ``U_active`` and
``time_us_active`` (the same budget, from a reset iterate).

``--serve`` (the bench's paired ratios, se23gen/bench/peers/server.py): build one
solver (``--cond-n C``, the ``qp_solver_cond_N`` of a partial-condensing one), write
``ready`` and answer requests on stdin, one per line, until ``quit`` or the end of
the input: ``block SEQUENCE START COUNT`` solves COUNT QPs of the sequence (``run``:
``xi0``, ``p``, ``lb``, ``ub``; ``active``: the ``active_*`` arrays) from START on,
wrapping at its end, each timed as above, and answers one JSON line
``{"time_us": [...], "status": [...]}`` (``{"error": ...}`` for a request it cannot
read).  Nothing else reaches stdout: the build's output goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

#: The QP solvers the script takes (--qp-solver).
QP_SOLVERS = ("FULL_CONDENSING_HPIPM", "PARTIAL_CONDENSING_HPIPM", "FULL_CONDENSING_QPOASES")


def _qp_solver_built(qp_solver: str) -> bool:
    """Whether the wheel's libacados was built with ``qp_solver`` (qpOASES is optional,
    ACADOS_WITH_QPOASES: its dense_qp_qpoases functions are then in the library)."""
    if "QPOASES" not in qp_solver:
        return True
    import ctypes

    import acados

    try:
        lib = ctypes.CDLL(os.path.join(acados.LIB_DIR, "libacados.so"), mode=ctypes.RTLD_GLOBAL)
    except OSError:
        return False
    return hasattr(lib, "dense_qp_qpoases")


def _blocks_model(ca, nx: int, consts: dict):
    """(x, u, p, x_next) of the Euler structure, p = 27 block values."""
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 4)
    p = ca.SX.sym("p", 27)

    def block(i):
        return ca.reshape(p[9 * i : 9 * i + 9], 3, 3).T  # row-major -> matrix

    A21, A22, A33 = block(0), block(1), block(2)
    th, v, pos = x[0:3], x[3:6], x[6:9]
    f, w = u[0], u[1:4]
    e3 = ca.DM([0.0, 0.0, 1.0])
    th_n = th + consts["b_w"] * w
    v_n = ca.mtimes(A21, th) + ca.mtimes(A22, v) + consts["b_f"] * f * e3
    p_n = consts["a_pv"] * v + ca.mtimes(A33, pos)
    parts = [th_n, v_n, p_n]
    if nx == 12:
        parts.append(consts["a_iv"] * v + consts["a_ip"] * pos + x[9:12])
    return x, u, p, ca.vertcat(*parts)


def _dense_model(ca, nx: int):
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 4)
    p = ca.SX.sym("p", nx * nx + 4 * nx)
    A = ca.reshape(p[: nx * nx], nx, nx).T
    B = ca.reshape(p[nx * nx :], 4, nx).T
    return x, u, p, ca.mtimes(A, x) + ca.mtimes(B, u)


def _import_acados():
    """(casadi, AcadosModel, AcadosOcp, AcadosOcpSolver) of the wheel, its paths set."""
    import acados

    os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
    os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
    # The wheel's libraries find each other by soname only (no rpath): load them
    # by path first, globally, so that libacados.so and the generated solver resolve.
    import ctypes

    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libqpOASES_e.so"):
        path = os.path.join(acados.LIB_DIR, lib)
        if os.path.exists(path):
            ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
    import casadi as ca
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    return ca, AcadosModel, AcadosOcp, AcadosOcpSolver


def _ocp(np, ca, AcadosModel, AcadosOcp, data, workdir: str, qp_solver: str, cond_n: int):
    """The OCP of the module docstring, its first stage's data as placeholders."""
    N = int(data["N"])
    nx = int(data["nx"])
    Q = np.asarray(data["Q"], float)
    R = np.asarray(data["R"], float)
    P = np.asarray(data["P"], float)
    if str(data["mode"]) == "euler":
        x, u, p, x_next = _blocks_model(ca, nx, json.loads(str(data["consts"])))
    else:
        x, u, p, x_next = _dense_model(ca, nx)
    model = AcadosModel()
    model.name = f"se23_bench_n{N}_nx{nx}" + (f"_c{cond_n}" if cond_n != N else "")
    model.x = x
    model.u = u
    model.p = p
    model.disc_dyn_expr = x_next

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.parameter_values = np.asarray(data["p"][0, 0], float)
    ny = nx + 4
    ocp.cost.cost_type = "LINEAR_LS"
    ocp.cost.cost_type_e = "LINEAR_LS"
    W = np.zeros((ny, ny))
    W[:nx, :nx] = 2.0 * np.diag(Q)
    W[nx:, nx:] = 2.0 * np.diag(R)
    ocp.cost.W = W
    ocp.cost.W_e = 2.0 * P
    Vx = np.zeros((ny, nx))
    Vx[:nx, :nx] = np.eye(nx)
    Vu = np.zeros((ny, 4))
    Vu[nx:, :] = np.eye(4)
    ocp.cost.Vx = Vx
    ocp.cost.Vu = Vu
    ocp.cost.Vx_e = np.eye(nx)
    ocp.cost.yref = np.zeros(ny)
    ocp.cost.yref_e = np.zeros(nx)
    ocp.constraints.x0 = np.asarray(data["xi0"][0], float)
    ocp.constraints.idxbu = np.arange(4)
    ocp.constraints.lbu = np.asarray(data["lb"][0, :4], float)
    ocp.constraints.ubu = np.asarray(data["ub"][0, :4], float)
    if "sbx_idx" in data.files:
        _state_bounds(np, ocp, data)
    so = ocp.solver_options
    # acados weights every stage cost by its time step (the terminal cost
    # not); the dynamics are discrete, so unit time steps leave them alone and
    # make the weights exactly W, W_e.
    so.tf = float(N)
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP_RTI"
    so.qp_solver = qp_solver
    if qp_solver.startswith("PARTIAL_CONDENSING"):
        so.qp_solver_cond_N = int(cond_n)
    so.hessian_approx = "GAUSS_NEWTON"
    if "qp_iter_max" in data.files:
        so.qp_solver_iter_max = int(data["qp_iter_max"])
    so.print_level = 0
    ocp.code_export_directory = os.path.join(workdir, f"c_generated_code_{model.name}")
    return ocp


def _state_bounds(np, ocp, data) -> None:
    """The state rows (``sbx_*`` of the input): bounds on x at stages 1..N-1 (idxbx) and
    at the terminal stage (idxbx_e), the soft ones with slacks (idxsbx, idxsbx_e) of
    cost zl' sl + zu' su + 1/2 (sl' Zl sl + su' Zu su) -- the OCP's z s + 1/2 Z s^2
    (one slack per row there: a row cannot be past both sides at once)."""
    idx = np.asarray(data["sbx_idx"], np.int64).reshape(-1)
    lo = np.asarray(data["sbx_lo"], float).reshape(-1)
    hi = np.asarray(data["sbx_hi"], float).reshape(-1)
    soft = np.flatnonzero(np.asarray(data["sbx_soft"]).reshape(-1))
    z = np.asarray(data["sbx_z"], float).reshape(-1)[soft]
    Z = np.asarray(data["sbx_Z"], float).reshape(-1)[soft]
    c, cost = ocp.constraints, ocp.cost
    c.idxbx, c.lbx, c.ubx = idx, lo, hi
    c.idxbx_e, c.lbx_e, c.ubx_e = idx, lo.copy(), hi.copy()
    if soft.size:
        c.idxsbx, c.idxsbx_e = soft, soft.copy()
        cost.zl, cost.zu, cost.Zl, cost.Zu = z, z.copy(), Z, Z.copy()
        cost.zl_e, cost.zu_e, cost.Zl_e, cost.Zu_e = z.copy(), z.copy(), Z.copy(), Z.copy()


def _set_problem(solver, N: int, x0, p, lb, ub) -> None:
    """One QP's data: xi_0 (as equal state bounds at stage 0), the stage parameters
    p (N, n_p) and the input boxes lb, ub (4N)."""
    solver.set(0, "lbx", x0)
    solver.set(0, "ubx", x0)
    for k in range(N):
        solver.set(k, "p", p[k])
        solver.set(k, "lbu", lb[4 * k : 4 * k + 4])
        solver.set(k, "ubu", ub[4 * k : 4 * k + 4])


def _get_U(np, solver, N: int):
    return np.concatenate([solver.get(k, "u") for k in range(N)])


def _solve_steps(np, solver, N: int, xi0, pp, lb, ub, budget: float, min_steps=100) -> dict:
    """Every recorded step's QP, timed; stops after ``budget`` s (at least ``min_steps``)."""
    K = xi0.shape[0]
    U = np.empty((K, 4 * N))
    time_us = np.empty(K)
    wall_us = np.empty(K)
    status = np.empty(K, dtype=np.int64)
    qp_iter = np.empty(K, dtype=np.int64)
    perf = time.perf_counter_ns
    start = time.perf_counter()
    done = 0
    for i in range(K):
        _set_problem(solver, N, xi0[i], pp[i], lb[i], ub[i])
        a = perf()
        st = solver.solve()
        wall_us[i] = (perf() - a) * 1e-3
        time_us[i] = float(np.asarray(solver.get_stats("time_tot")).reshape(-1)[0]) * 1e6
        status[i] = int(st)
        try:
            qp_iter[i] = int(np.sum(solver.get_stats("qp_iter")))
        except Exception:  # noqa: BLE001 - the field differs between acados versions
            qp_iter[i] = -1
        U[i] = _get_U(np, solver, N)
        done = i + 1
        if budget > 0 and time.perf_counter() - start > budget and done >= min_steps:
            break
    out = {"U": U, "time_us": time_us, "wall_us": wall_us, "status": status, "qp_iter": qp_iter}
    return {k: v[:done] for k, v in out.items()}


def _sweep_cond_n(np, build, N: int, data, run) -> tuple:
    """(the solver of the qp_solver_cond_N with the lowest median time_tot, its build
    seconds, the sweep): ``build(c)`` -> (solver, build_s) for every value of
    ``cond_n``, each timed on the first ``sweep_steps`` steps."""
    cands = [int(c) for c in np.asarray(data["cond_n"]).reshape(-1)]
    m = int(data["sweep_steps"]) if "sweep_steps" in data.files else 200
    sweep, best = [], None
    for c in cands:
        solver, build_s = build(c)
        r = _solve_steps(np, solver, N, *(a[:m] for a in run), 0.0)
        entry = {
            "cond_N": c,
            "steps": int(r["time_us"].size),
            "median_us": float(np.median(r["time_us"])),
            "p99_us": float(np.percentile(r["time_us"], 99)),
            "status_nonzero": int(np.count_nonzero(r["status"])),
            "build_s": build_s,
        }
        sweep.append(entry)
        key = (entry["status_nonzero"] > 0, entry["median_us"])
        if best is None or key < best[0]:
            best = (key, solver, build_s)
        del solver
    solver, build_s = best[1], best[2]
    solver.reset()
    return solver, build_s, sweep


def _solve_active(np, solver, N: int, data) -> dict:
    """The active-bound sequence (the first steps' stage data, a scaled initial error),
    timed as the run: {U_active, time_us_active} ({} without one)."""
    if "active_xi0" not in data.files:
        return {}
    axi0, alb, aub, ap = (
        np.asarray(data[k], float) for k in ("active_xi0", "active_lb", "active_ub", "active_p")
    )
    solver.reset()
    r = _solve_steps(np, solver, N, axi0, ap, alb, aub, float(data["budget_s"]))
    return {"U_active": r["U"], "time_us_active": r["time_us"]}


def _serve(np, solver, N: int, data, requests, answer) -> int:
    """The ``--serve`` loop: each request line of ``requests`` answered on ``answer``."""
    sequences = {"run": tuple(np.asarray(data[k], float) for k in ("xi0", "p", "lb", "ub"))}
    if "active_xi0" in data.files:
        keys = ("active_xi0", "active_p", "active_lb", "active_ub")
        sequences["active"] = tuple(np.asarray(data[k], float) for k in keys)
    answer.write("ready\n")
    answer.flush()
    for line in requests:
        words = line.split()
        if not words or words[0] == "quit":
            break
        try:
            if words[0] != "block" or len(words) != 4 or words[1] not in sequences:
                raise ValueError(f"unknown request {line.strip()!r}")
            xi0, pp, lb, ub = sequences[words[1]]
            start, count = int(words[2]), int(words[3])
            if start < 0 or count < 1:
                raise ValueError(f"START >= 0 and COUNT >= 1, got {start}, {count}")
        except ValueError as exc:
            answer.write(json.dumps({"error": str(exc)}) + "\n")
            answer.flush()
            continue
        K = xi0.shape[0]
        times, status = [], []
        for j in range(count):
            i = (start + j) % K
            _set_problem(solver, N, xi0[i], pp[i], lb[i], ub[i])
            st = solver.solve()  # timed by acados' own time_tot, as the row is
            times.append(float(np.asarray(solver.get_stats("time_tot")).reshape(-1)[0]) * 1e6)
            status.append(int(st))
        answer.write(json.dumps({"time_us": times, "status": status}) + "\n")
        answer.flush()
    return 0


def _meta(ca, solver, build_s: float, h: float) -> dict:
    so = solver.solver_options
    meta = {
        "solver": "acados",
        "nlp_solver_type": so["nlp_solver_type"],
        "qp_solver": so["qp_solver"],
        "qp_solver_cond_N": so["qp_solver_cond_N"] if "PARTIAL" in so["qp_solver"] else None,
        "hessian_approx": so["hessian_approx"],
        "integrator_type": so["integrator_type"],
        "qp_solver_iter_max": so["qp_solver_iter_max"],
        "casadi": ca.__version__,
        "python": sys.version.split()[0],
        "build_s": build_s,
        "h": h,
        "timing": "time_us: acados time_tot (linearisation + condensing + the QP solver), "
        "wall_us: the Python call of solve()",
    }
    try:
        from importlib.metadata import version

        meta["comma-deps-acados"] = version("comma-deps-acados")
    except Exception:  # noqa: BLE001
        pass
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", required=True)
    ap.add_argument("--output", required=True)
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--qp-solver", default="FULL_CONDENSING_HPIPM", choices=QP_SOLVERS)
    ap.add_argument("--serve", action="store_true", help="answer timing requests on stdin")
    ap.add_argument("--cond-n", type=int, default=None, help="qp_solver_cond_N (--serve)")
    args = ap.parse_args(argv)
    answer = None
    if args.serve:
        # the protocol owns the real stdout; whatever the build prints goes to stderr
        answer = os.fdopen(os.dup(1), "w")
        os.dup2(2, 1)
    args.input, args.output, args.workdir = (
        os.path.abspath(p) for p in (args.input, args.output, args.workdir)
    )

    ca, AcadosModel, AcadosOcp, AcadosOcpSolver = _import_acados()
    import numpy as np

    data = np.load(args.input, allow_pickle=False)
    N = int(data["N"])
    os.makedirs(args.workdir, exist_ok=True)
    os.chdir(args.workdir)
    partial = args.qp_solver.startswith("PARTIAL_CONDENSING")
    if partial and "cond_n" not in data.files:
        print("acados_peer: a partial-condensing QP solver needs cond_n in the input")
        return 2
    if not _qp_solver_built(args.qp_solver):
        print(f"acados_peer: this acados build has no {args.qp_solver} (built without it)")
        return 3

    def build(cond_n: int):
        ocp = _ocp(np, ca, AcadosModel, AcadosOcp, data, args.workdir, args.qp_solver, cond_n)
        name = "ocp.json" if cond_n == N else f"ocp_c{cond_n}.json"
        t0 = time.perf_counter()
        solver = AcadosOcpSolver(ocp, json_file=os.path.join(args.workdir, name), verbose=False)
        return solver, time.perf_counter() - t0

    if args.serve:
        cond_n = N if args.cond_n is None else args.cond_n
        if partial and not 1 <= cond_n <= N:
            print(f"acados_peer: --cond-n {cond_n} is out of range: allowed [1, {N}]")
            return 2
        solver, _ = build(cond_n if partial else N)
        return _serve(np, solver, N, data, sys.stdin, answer)
    run = tuple(np.asarray(data[k], float) for k in ("xi0", "p", "lb", "ub"))
    sweep = None
    if partial:
        solver, build_s, sweep = _sweep_cond_n(np, build, N, data, run)
    else:
        solver, build_s = build(N)
    steps = _solve_steps(np, solver, N, *run, float(data["budget_s"]))
    active = _solve_active(np, solver, N, data)
    meta = _meta(ca, solver, build_s, float(data["h"]))
    if sweep is not None:
        meta["cond_n_sweep"] = sweep
    np.savez(
        args.output,
        **steps,
        meta=json.dumps(meta),
        **active,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
