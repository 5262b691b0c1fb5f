"""TinyMPC peer of ``se23gen bench``: the MPC problem by TinyMPC's ADMM (PyPI ``tinympc``).

Run by :mod:`se23gen.bench.peers` as a subprocess inside its own virtual
environment (``.bench/venv-tinympc``: tinympc pins scipy < 1.12 and so an old
numpy); imports only numpy, the standard library and tinympc.

    python tinympc_peer.py --input IN.npz --output OUT.npz

TinyMPC solves linear *time-invariant* problems (its Riccati cache is computed
once at setup), so it gets the error model of the hover stage, ``A_h, B_h``
(the model the generated code's terminal cost comes from), for the whole
horizon, with the per-step initial error xi_0 and the per-stage input box
lb_k <= du_k <= ub_k of the real problem.  Its cost is sum_k x_k' Q x_k +
u_k' R u_k over N + 1 knot points (N inputs) with its own terminal matrix.  The
answer is compared by the bench with the exact solution of the time-varying
problem, so the model simplification is part of what its accuracy column
shows.  Settings: TinyMPC's defaults (rho = 1, abs_pri_tol = abs_dua_tol =
1e-3, max_iter = 1000), state bounds off; warm-started by TinyMPC itself from
its previous iterates.

``IN.npz``: ``A`` (nx, nx), ``B`` (nx, 4), ``Q`` (nx), ``R`` (4), ``N``,
``xi0`` (K, nx), ``lb`` / ``ub`` (K, 4N), ``budget_s`` (stop timing after that
many seconds, 0 = never).  ``OUT.npz``: ``U`` (K', 4N), ``time_us`` (K', the
solve call), ``iterations``, ``solved`` (K'), ``meta`` (JSON text).  With
``active_xi0``, ``active_lb``, ``active_ub`` in the input (a sequence of QPs
with active input bounds), their answers and times follow as ``U_active`` and
``time_us_active`` (the same budget).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


class _Problem:
    """TinyMPC set up on the hover-stage model, with the bound arrays it is given."""

    def __init__(self, np, tinympc, A, B, Q, R, N: int) -> None:
        nx = A.shape[0]
        knots = N + 1  # TinyMPC's horizon counts states: N + 1 states, N inputs
        self.np, self.N = np, N
        self.mpc = tinympc.TinyMPC()
        t0 = time.perf_counter()
        self.mpc.setup(A, B, np.diag(Q), np.diag(R), knots, verbose=False)
        self.setup_s = time.perf_counter() - t0
        big = 1e17
        self.x_min = np.asfortranarray(np.full((nx, knots), -big))
        self.x_max = np.asfortranarray(np.full((nx, knots), big))
        self.u_min = np.asfortranarray(np.empty((4, N)))
        self.u_max = np.asfortranarray(np.empty((4, N)))
        self.solver = self.mpc._solver  # the pybind object: the calls are TinyMPC's C++ API
        self.settings = self.mpc.settings
        self.settings.en_state_bound = 0
        self.settings.en_input_bound = 1
        self.solver.update_settings(self.settings)

    def set_qp(self, x0, lb, ub) -> None:
        """One QP's initial error and input boxes (4N)."""
        N, np = self.N, self.np
        self.u_min[:] = lb.reshape(N, 4).T
        self.u_max[:] = ub.reshape(N, 4).T
        self.solver.set_bound_constraints(self.x_min, self.x_max, self.u_min, self.u_max)
        self.solver.set_x0(np.ascontiguousarray(x0))

    def U(self):
        """The inputs of the last solve, stage-major (4N)."""
        return self.np.asarray(self.solver.solution.u, float)[:, : self.N].T.reshape(-1)


def _solve_steps(np, tp: _Problem, xi0, lb, ub, budget: float) -> dict:
    """Every recorded step's QP, timed; stops after ``budget`` s (at least 100 steps)."""
    K, N = xi0.shape[0], tp.N
    U = np.empty((K, 4 * N))
    time_us = np.empty(K)
    iters = np.empty(K, dtype=np.int64)
    solved = np.empty(K, dtype=np.int64)
    solver = tp.solver
    perf = time.perf_counter_ns
    start = time.perf_counter()
    done = 0
    for i in range(K):
        tp.set_qp(xi0[i], lb[i], ub[i])
        a = perf()
        solver.solve()
        time_us[i] = (perf() - a) * 1e-3
        sol = solver.solution
        U[i] = tp.U()
        iters[i] = int(sol.iter)
        solved[i] = int(sol.solved)
        done = i + 1
        if budget > 0 and time.perf_counter() - start > budget and done >= 100:
            break
    out = {"U": U, "time_us": time_us, "iterations": iters, "solved": solved}
    return {k: v[:done] for k, v in out.items()}


def _solve_active(np, tp: _Problem, data) -> dict:
    """The active-bound sequence (a scaled initial error), timed as the run:
    {U_active, time_us_active} ({} without one)."""
    if "active_xi0" not in data.files:
        return {}
    axi0, alb, aub = (np.asarray(data[k], float) for k in ("active_xi0", "active_lb", "active_ub"))
    r = _solve_steps(np, tp, axi0, alb, aub, float(data["budget_s"]))
    return {"U_active": r["U"], "time_us_active": r["time_us"]}


def _meta(np, tp: _Problem) -> dict:
    settings = tp.settings
    meta = {
        "solver": "tinympc",
        "model": "LTI hover-stage error model (TinyMPC takes no time-varying A_k, B_k)",
        "rho": float(tp.mpc.rho),
        "abs_pri_tol": float(settings.abs_pri_tol),
        "abs_dua_tol": float(settings.abs_dua_tol),
        "max_iter": int(settings.max_iter),
        "setup_s": tp.setup_s,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
    }
    try:
        from importlib.metadata import version

        meta["tinympc"] = version("tinympc")
    except Exception:  # noqa: BLE001
        pass
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", required=True)
    ap.add_argument("--output", required=True)
    args = ap.parse_args(argv)

    import numpy as np
    import tinympc

    data = np.load(args.input, allow_pickle=False)
    A, B, Q, R = (np.asarray(data[k], float) for k in ("A", "B", "Q", "R"))
    tp = _Problem(np, tinympc, A, B, Q, R, int(data["N"]))
    steps = _solve_steps(
        np,
        tp,
        np.asarray(data["xi0"], float),
        np.asarray(data["lb"], float),
        np.asarray(data["ub"], float),
        float(data["budget_s"]),
    )
    active = _solve_active(np, tp, data)
    np.savez(
        args.output,
        **steps,
        meta=json.dumps(_meta(np, tp)),
        **active,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
