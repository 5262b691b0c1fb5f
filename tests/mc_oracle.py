"""What the aggressive Monte-Carlo's starts allow: the best recovery a numerical optimiser
finds with full knowledge of each run's plant.

    .venv/bin/python tests/mc_oracle.py --seeds 28 155 [--from-json report/mc_aggressive_mpc-preview.json]
        [--workers 2] [--out FILE.jsonl]

Not a test (no ``test_`` prefix).  For each seed it draws the run exactly as
``se23gen montecarlo --scenario aggressive`` does (``se23gen.montecarlo._draw``:
start, plant mass and drag, the geofence) and solves, with IPOPT (shipped with
casadi), the plant's own dynamics over the first 1.2 s (``se23gen.sim.plant
.make_stepper`` of the drawn plant: RK4, rotor drag, the 30 ms rate loop; inputs
piecewise constant on 10 ms then 20 ms intervals, within the thrust and rate limits;
the first 10 ms the reference's input, the actuation delay):

1. the least worst-case geofence excess ``s*`` over the 1.2 s;
2. then, with the excess held at ``s* + 1 cm``, the least worst-case position error
   against the reference (a run is diverged past 2 m).

The optimiser knows what no controller does (the true plant, the exact state, no
estimator, no gust in the first 1.2 s), so ``s*`` is what the start itself forces:
where ``s*`` > 5 cm no controller meets the campaign's "no exit past 5 cm" target
on that draw.  IPOPT finds a local optimum from the reference's inputs held, so
``s*`` is an upper bound on the true least excess, not a proof of a lower one.
``--from-json`` takes the seeds of a campaign's JSON that diverged or left the fence
by more than 5 cm.  Prints one line per seed; ``--out`` appends JSON lines.

Measured 2026-12-25 on the 173 draws the packaged ``mpc-preview`` (linearised at the
reference, c1 = 3) failed: 169 solved, 114 of them force an exit past 5 cm (0.05-1.5 m);
the README's Monte-Carlo paragraph has the rest.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import sys
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from se23gen import reference  # noqa: E402
from se23gen.montecarlo import FENCE_EXIT_M, RunSpec, _draw  # noqa: E402
from se23gen.sim.plant import make_stepper  # noqa: E402
from se23gen.sim.runner import _initial_state  # noqa: E402

#: The optimised window: 40 intervals of 10 ms, then 40 of 20 ms (1.2 s).
INTERVALS = [0.01] * 40 + [0.02] * 40
TRAJECTORY = "circle-fast"
#: IPOPT's CPU time per solve (s): a draw that needs more is reported "not converged"
#: and left out of the count (one took over 7 min without converging).
MAX_CPU_S = 120.0


def solve(seed: int) -> dict:
    """Stages 1 and 2 of the module docstring for one seed."""
    spec = RunSpec("mpc-preview", seed, 15.0, TRAJECTORY, "c", "aggressive")
    sc = _draw(spec, np.random.default_rng(seed))
    ref = reference.named(TRAJECTORY, sc.controller_params, spec.duration, drag_aware=True)
    flown = reference.named(TRAJECTORY, sc.controller_params, spec.duration)
    fence = sc.constraints.derive(flown, spec.duration, sc.dt)
    times = np.concatenate([[0.0], np.cumsum(INTERVALS)])
    stages = ref.stages(times)
    p_ref = stages[:, 0:3].T
    x0 = _initial_state(stages[0], sc)
    plant = sc.plant
    steppers = {
        h: make_stepper(plant, dt=h, substeps=int(round(h / 0.0025))) for h in set(INTERVALS)
    }
    lo, hi = np.array(fence.fence_min), np.array(fence.fence_max)
    u_ref0 = np.asarray(stages[0][15:19])
    K = len(INTERVALS)
    opti = ca.Opti()
    X, U = opti.variable(18, K + 1), opti.variable(4, K)
    s, e = opti.variable(), opti.variable()
    s_cap, w_s, w_e = opti.parameter(), opti.parameter(), opti.parameter()
    opti.subject_to(X[:, 0] == x0)
    for k, h in enumerate(INTERVALS):
        opti.subject_to(X[:, k + 1] == steppers[h](X[:, k], U[:, k], ca.DM.zeros(3)))
        if k == 0:
            opti.subject_to(U[:, k] == u_ref0)  # the actuation delay's 10 ms
        else:
            opti.subject_to(opti.bounded(plant.thrust_min, U[0, k], plant.thrust_max))
            rmax = np.asarray(plant.rate_max)
            opti.subject_to(opti.bounded(-rmax, U[1:4, k], rmax))
        opti.subject_to(X[0:3, k + 1] <= hi + s)
        opti.subject_to(X[0:3, k + 1] >= lo - s)
        opti.subject_to(ca.sumsqr(X[0:3, k + 1] - p_ref[:, k + 1]) <= e)
    opti.subject_to(opti.bounded(0, s, s_cap))
    opti.subject_to(e >= 0)
    opti.minimize(w_s * s + w_e * e + 1e-5 * ca.sumsqr(U[1:4, :]))
    guess = np.zeros((18, K + 1))
    guess[:, 0] = x0
    for k, h in enumerate(INTERVALS):
        guess[:, k + 1] = np.asarray(steppers[h](guess[:, k], u_ref0, np.zeros(3))).ravel()
    opti.set_initial(X, guess)
    opti.set_initial(U, np.tile(u_ref0.reshape(4, 1), (1, K)))
    opti.set_initial(s, 1.0)
    opti.set_initial(e, 9.0)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "max_iter": 2000, "tol": 1e-7, "sb": "yes",
                 "max_cpu_time": MAX_CPU_S})  # fmt: skip
    opti.set_value(s_cap, 10.0)
    opti.set_value(w_s, 1.0)
    opti.set_value(w_e, 1e-4)
    try:
        sol, ok1 = opti.solve(), True
    except RuntimeError:
        sol, ok1 = opti.debug, False
    s1 = max(float(sol.value(s)), 0.0)
    opti.set_initial(sol.value_variables())
    opti.set_value(s_cap, s1 + 0.01)
    opti.set_value(w_s, 0.0)
    opti.set_value(w_e, 1.0)
    try:
        sol2, ok2 = opti.solve(), True
        e2 = float(np.sqrt(max(float(sol2.value(e)), 0.0)))
    except RuntimeError:
        ok2, e2 = False, float("nan")
    return {"seed": seed, "solved": ok1, "excess_min_m": s1, "solved_err": ok2,
            "err_max_at_excess_m": e2}  # fmt: skip


def failing_seeds(path: str) -> list[int]:
    """Seeds of a campaign JSON that diverged or left the fence by more than 5 cm."""
    records = json.loads(Path(path).read_text())["records"]
    return [r["seed"] for r in records
            if r["diverged"] or r["fence_violation_worst_m"] > FENCE_EXIT_M]  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[])
    ap.add_argument("--from-json", help="a montecarlo --json file: its failed seeds")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", help="append JSON lines here")
    a = ap.parse_args(argv)
    seeds = list(a.seeds) + (failing_seeds(a.from_json) if a.from_json else [])
    if not seeds:
        ap.error("no seeds: --seeds or --from-json")
    forced = unsolved = 0
    with cf.ProcessPoolExecutor(a.workers) as pool:
        for fut in cf.as_completed([pool.submit(solve, seed) for seed in seeds]):
            r = fut.result()
            forced += r["solved"] and r["excess_min_m"] > FENCE_EXIT_M
            unsolved += not r["solved"]
            print(f"seed {r['seed']}: least fence excess {r['excess_min_m']:.3f} m"
                  f"{'' if r['solved'] else ' (not converged)'}, then least max error "
                  f"{r['err_max_at_excess_m']:.2f} m", flush=True)  # fmt: skip
            if a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps(r) + "\n")
    print(f"{forced} of {len(seeds) - unsolved} solved draws force an exit past "
          f"{FENCE_EXIT_M * 100:g} cm (the optimiser's best); {unsolved} not solved "
          f"(their last iterate need not be a trajectory of the plant)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
