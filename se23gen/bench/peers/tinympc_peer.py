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
``active_xi0``, ``active_lb``, ``active_ub`` in the input (QPs whose optimum
has active input bounds), their answers follow, untimed, as ``U_active``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", required=True)
    ap.add_argument("--output", required=True)
    args = ap.parse_args(argv)

    import numpy as np
    import tinympc

    data = np.load(args.input, allow_pickle=False)
    A = np.asarray(data["A"], float)
    B = np.asarray(data["B"], float)
    Q = np.asarray(data["Q"], float)
    R = np.asarray(data["R"], float)
    N = int(data["N"])
    xi0 = np.asarray(data["xi0"], float)
    lb = np.asarray(data["lb"], float)
    ub = np.asarray(data["ub"], float)
    budget = float(data["budget_s"])
    nx = A.shape[0]
    K = xi0.shape[0]

    knots = N + 1  # TinyMPC's horizon counts states: N + 1 states, N inputs
    mpc = tinympc.TinyMPC()
    t0 = time.perf_counter()
    mpc.setup(A, B, np.diag(Q), np.diag(R), knots, verbose=False)
    setup_s = time.perf_counter() - t0
    big = 1e17
    x_min = np.asfortranarray(np.full((nx, knots), -big))
    x_max = np.asfortranarray(np.full((nx, knots), big))
    u_min = np.asfortranarray(np.empty((4, N)))
    u_max = np.asfortranarray(np.empty((4, N)))
    solver = mpc._solver  # the pybind object: the calls below are TinyMPC's C++ API
    settings = mpc.settings
    settings.en_state_bound = 0
    settings.en_input_bound = 1
    solver.update_settings(settings)

    U = np.empty((K, 4 * N))
    time_us = np.empty(K)
    iters = np.empty(K, dtype=np.int64)
    solved = np.empty(K, dtype=np.int64)
    perf = time.perf_counter_ns
    start = time.perf_counter()
    done = 0
    for i in range(K):
        u_min[:] = lb[i].reshape(N, 4).T
        u_max[:] = ub[i].reshape(N, 4).T
        solver.set_bound_constraints(x_min, x_max, u_min, u_max)
        solver.set_x0(np.ascontiguousarray(xi0[i]))
        a = perf()
        solver.solve()
        time_us[i] = (perf() - a) * 1e-3
        sol = solver.solution
        U[i] = np.asarray(sol.u, float)[:, :N].T.reshape(-1)
        iters[i] = int(sol.iter)
        solved[i] = int(sol.solved)
        done = i + 1
        if budget > 0 and time.perf_counter() - start > budget and done >= 100:
            break

    U_active = None
    if "active_xi0" in data.files:
        # the active-bound QPs (a scaled initial error): accuracy only, untimed
        axi0, alb, aub = (
            np.asarray(data[k], float) for k in ("active_xi0", "active_lb", "active_ub")
        )
        U_active = np.empty((axi0.shape[0], 4 * N))
        for i in range(axi0.shape[0]):
            u_min[:] = alb[i].reshape(N, 4).T
            u_max[:] = aub[i].reshape(N, 4).T
            solver.set_bound_constraints(x_min, x_max, u_min, u_max)
            solver.set_x0(np.ascontiguousarray(axi0[i]))
            solver.solve()
            U_active[i] = np.asarray(solver.solution.u, float)[:, :N].T.reshape(-1)

    meta = {
        "solver": "tinympc",
        "model": "LTI hover-stage error model (TinyMPC takes no time-varying A_k, B_k)",
        "rho": float(mpc.rho),
        "abs_pri_tol": float(settings.abs_pri_tol),
        "abs_dua_tol": float(settings.abs_dua_tol),
        "max_iter": int(settings.max_iter),
        "setup_s": setup_s,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
    }
    try:
        from importlib.metadata import version

        meta["tinympc"] = version("tinympc")
    except Exception:  # noqa: BLE001
        pass
    np.savez(
        args.output,
        U=U[:done],
        time_us=time_us[:done],
        iterations=iters[:done],
        solved=solved[:done],
        meta=json.dumps(meta),
        **({"U_active": U_active} if U_active is not None else {}),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
