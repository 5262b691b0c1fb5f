"""Per-step profile of the bench's state-row problem (``mpc+tube``) for the OCP solver.

Not collected by pytest (a measurement).  ``python tests/tube_profile.py --N 50``
records the bench's tube closed loop (se23gen.bench.state_rows), builds the
stage-wise QPs and solves them in sequence with the standalone generated OCP
solver (warm through ``*_ocp_shift``, as the bench's ``ocp_riccati`` row), and
prints, for the steps with rows in the working set, the iterations and time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from se23gen import build
from se23gen.bench import state_rows as sr
from se23gen.bench.library import generated_dir, library_dir
from se23gen.bench.options import DEFAULT_WORK
from se23gen.bench.recording import extract_qps, record_closed_loop
from se23gen.bench.solvers import OcpRiccatiQP, SolverContext


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, default=50)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--method", default=None)
    a = ap.parse_args()
    _, base, _ = library_dir("mpc", a.N, DEFAULT_WORK)
    cfg = sr.tube_config(base)
    lib_dir, _ = generated_dir(cfg, DEFAULT_WORK)
    build.ensure_built(lib_dir)
    flown = record_closed_loop(lib_dir, a.steps + sr.EXTRA_STEPS, 0, sr.scenario(), sr.TRAJECTORY)
    rec = sr.trimmed(flown, sr.binding_window(flown, a.steps))
    qps, _ = extract_qps(lib_dir, rec)
    ctx = SolverContext(cfg=cfg, lib_dir=lib_dir, sizes={}, rec=rec, work=DEFAULT_WORK)
    row = OcpRiccatiQP(ctx, qps)
    its, ts, nE, n1, n2 = [], [], [], [], []
    for i in range(len(qps)):
        row.prepare(qps, i)
        t0 = time.perf_counter()
        row.solve(None)
        ts.append(time.perf_counter() - t0)
        _, ok, it = row.result()
        st = row.c.state()
        its.append(it)
        nE.append(int(np.sum(np.abs(st["cstate"]) >= 1)))
        n1.append(int(np.sum(np.abs(st["cstate"]) == 1)))
        n2.append(int(np.sum(np.abs(st["cstate"]) == 2)))
    its, ts, nE = np.array(its), np.array(ts) * 1e6, np.array(nE)
    act = nE > 0
    print(f"N = {a.N}: {len(qps)} steps, {act.sum()} with rows in the working set")
    for name, m in (("all", np.ones_like(act)), ("rows", act)):
        print(
            f"  {name}: it median {np.median(its[m]):.0f} max {its[m].max()}  "
            f"t median {np.median(ts[m]):.0f} us p90 {np.percentile(ts[m], 90):.0f}"
        )
    idx = np.flatnonzero(act)
    for i in idx[:: max(1, len(idx) // 40)]:
        print(
            f"  step {i}: rows {nE[i]} (at bound {n1[i]}, penalised {n2[i]}) it {its[i]} t {ts[i]:.0f} us"
        )


if __name__ == "__main__":
    main()
