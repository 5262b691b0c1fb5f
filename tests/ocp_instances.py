"""Fresh instances of the bench's ``ocp_riccati`` solver, timed round-robin in one process.

Not collected by pytest (a measurement).  ``python tests/ocp_instances.py --instances 8
[--lag]`` records the bench's closed loop (``mpc`` at N = 10, or with ``--lag`` its
rate-lag problem, se23gen.bench.rate_lag), builds ``--instances`` solvers as the
bench's ``ocp_riccati`` row does, each after a heap allocation of another size (so
their workspaces land at other offsets), and times them in turn, ``--rounds`` blocks of
50 warm solves each (se23gen.bench.paired.Replay): a slow stretch of the machine falls
on every instance alike, so a difference between their medians belongs to the
instance (where its memory landed) and one between the 10th percentiles to its code.
Prints each instance's median and 10th percentile of its block medians and where its
workspace, QP struct and output lie modulo 64 and 4096 bytes.

``--opt O2 O3`` builds the same rendered solver at each optimisation level (a copy of
the row's sources per level, ``--instances`` instances each) and times them all in the
same round-robin, so a ratio between levels is one of the same moments: the measurement
behind se23gen.build.OPT_LEVEL.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import shutil
from pathlib import Path

import numpy as np

from se23gen import build, ocp_runtime
from se23gen.bench import paired, solvers
from se23gen.bench import rate_lag as rl
from se23gen.bench.library import generated_dir, library_dir
from se23gen.bench.options import DEFAULT_WORK
from se23gen.bench.recording import extract_qps, record_closed_loop
from se23gen.bench.solvers import OcpRiccatiQP, SolverContext
from se23gen.bench.timing import no_gc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, default=10)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--instances", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--lag", action="store_true", help="the rate-lag problem (mpc+lag)")
    ap.add_argument("--opt", nargs="+", default=None,
                    help="optimisation levels to compare, without the dash (O2 O3)")  # fmt: skip
    a = ap.parse_args()
    if a.opt:
        a.opt = [f"-{lv.lstrip('-')}" for lv in a.opt]
    work = Path(DEFAULT_WORK)
    lib_dir, cfg, _ = library_dir("mpc", a.N, work)
    if a.lag:
        cfg = rl.lag_config(cfg)
        lib_dir = generated_dir(cfg, work)[0]
    build.ensure_built(lib_dir)
    rec = record_closed_loop(lib_dir, a.steps)
    qps, _ = extract_qps(lib_dir, rec, cfg)
    ctx = SolverContext(cfg=cfg, lib_dir=lib_dir, sizes={}, rec=rec, work=work)
    light = paired.light_qps(qps)
    rng = np.random.default_rng(0)
    spacers, replays, levels = [], [], []
    for level in a.opt or [None]:
        for _ in range(a.instances):
            spacers.append(bytearray(int(rng.integers(1, 5000))))  # move the heap's next block
            with _built_at(level):
                replays.append(paired.Replay(a.N, OcpRiccatiQP(ctx, light), light))
            levels.append(level or build.OPT_LEVEL)
    meds = np.zeros((len(replays), a.rounds))
    with no_gc():
        for r in range(a.rounds):
            for m, rp in enumerate(replays):
                meds[m, r] = np.median(rp.block(paired.BLOCK))
    c0 = replays[0].solver.c
    print(f"{'mpc+lag' if a.lag else 'mpc'} N={a.N}: workspace {ctypes.sizeof(c0.ws_buf)} B, "
          f"QP struct {ctypes.sizeof(c0.qp_buf)} B; {a.rounds} rounds of {paired.BLOCK} solves")  # fmt: skip
    for m, rp in enumerate(replays):
        c = rp.solver.c
        ws, qp = ctypes.addressof(c.ws_buf), ctypes.addressof(c.qp_buf)
        u = rp.solver.u.ctypes.data
        print(
            f"instance {m} ({levels[m]}): median {np.median(meds[m]):6.2f} us, 10th percentile "
            f"{np.percentile(meds[m], 10):6.2f} us; workspace % 64 = {ws % 64:2d}, % 4096 = "
            f"{ws % 4096:4d}; QP % 4096 = {qp % 4096:4d}; u % 4096 = {u % 4096:4d}"
        )

    if a.opt:
        per_level = {lv: np.median(meds[[m for m, x in enumerate(levels) if x == lv]], axis=0)
                     for lv in a.opt}  # fmt: skip
        for level in a.opt[1:]:
            ratio = per_level[level] / per_level[a.opt[0]]
            print(f"{level} / {a.opt[0]}: {np.median(ratio):.3f} (median over the rounds of the "
                  f"ratio of the levels' instance medians)")  # fmt: skip


@contextlib.contextmanager
def _built_at(level):
    """While open, the bench's OCP row builds a copy of its sources at ``level`` (None:
    as it does)."""
    orig = solvers._ocp_library

    def at_level(cfg, st, work, nc=0, method="eliminate"):
        src = orig(cfg, st, work, nc, method).parent
        d = src.parent / f"opt{level}"
        if d.exists():
            shutil.rmtree(d)
        shutil.copytree(src, d, ignore=shutil.ignore_patterns("*.so"))
        return ocp_runtime.compile_so(d, cc=build.compiler(), extra=(level,))

    if level is not None:
        solvers._ocp_library = at_level
    try:
        yield
    finally:
        solvers._ocp_library = orig


if __name__ == "__main__":
    main()
