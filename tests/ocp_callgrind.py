"""Instruction counts (callgrind) of the OCP QP solver against the condensed path.

    .venv/bin/python tests/ocp_callgrind.py [--N 10 20 50 100] [--steps 60] [--json FILE]
                                            [--method eliminate|schur] [--runs NAME ...]
                                            [--no-condensed] [--profile]
    .venv/bin/python tests/ocp_callgrind.py --bench-qps [--lag] [--N 10] [--steps 300] [--profile]

Not a test (no ``test_`` prefix): the measurement behind the numbers quoted for
se23gen.ocp_qp.  For each horizon N it

1. generates the project's ``mpc`` config at that horizon (se23gen.codegen, into a
   tmp dir: the condensed path's C, se23_mpc_condense + se23_qp_solve) and
   renders the OCP solver for the config's proved Euler structure (nx = 12);
2. flies three closed loops on the `paper` circle (the control model, RK4 at
   2 ms, integral state frozen), the inputs from the OCP solver itself (C,
   through ctypes, warm-started with ..._ocp_shift), recording every step's QP:
   ``quiet`` (1 cm / 0.01 rad off: no bound binds), ``box`` (1 m / 0.8 rad /
   1 m/s off: thrust and rates saturate) and ``rows`` (as ``box``, plus hard
   state rows |xi_v| <= 0.9 m/s on the velocity error at stages 1..N, which
   bind along the recovery);
3. replays the recorded QPs in a C driver under ``valgrind --tool=callgrind``:
   the OCP solve (warm, shift between steps) and, for the box-only runs, the
   condensed path on the same QPs (se23_mpc_condense from the same model
   blocks and xi0, then se23_qp_shift + se23_qp_solve, warm);
4. prints instructions per solve (the first, cold, step apart) and the flops
   per stage of se23gen.ocp_codegen.flops_per_stage.

``--runs`` picks runs, ``--no-condensed`` skips the condensed path, ``--profile``
prints callgrind_annotate's exclusive counts per function over the warm steps
(``--toggle-collect=ocp_rest``).

``--bench-qps [--lag]`` counts instead the bench's own QPs: ``se23gen bench``'s recorded
closed loop of ``mpc`` at each N (``--lag``: its rate-lag problem, 15 states,
se23gen.bench.rate_lag), in the stage-wise form its ``ocp_riccati`` row solves
(:class:`se23gen.bench.solvers.OcpRiccatiQP`), through that row's rendered sources
(``.bench/gen/ocp-NAME/render``): the instruction count behind the row's time.

Callgrind counts are deterministic; wall-clock on this shared VM is not.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import ocp_c_harness as ch  # (the script's directory is on sys.path)

from se23gen import codegen, lie, reference
from se23gen import ocp_codegen as ocg
from se23gen import ocp_qp as oq
from se23gen.build import OPT_LEVEL
from se23gen.controllers.lqr import error_and_rotation
from se23gen.controllers.mpc import SE23MPC, default_config, qp_bounds
from se23gen.model import QuadrotorParams, control_model_function

SCENARIOS = {
    "quiet": dict(offset=0.01, rotvec=0.01, velocity=0.0, rows=False),
    "box": dict(offset=1.0, rotvec=0.8, velocity=1.0, rows=False),
    "rows": dict(offset=1.0, rotvec=0.8, velocity=1.0, rows="relative"),
    "rows-fixed": dict(offset=1.0, rotvec=0.8, velocity=1.0, rows="fixed"),
}
DV = np.array([0.1, 0.05, 0.15])  # m/s: the rows' room above the current velocity error

DRIVER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "se23_ocp.h"
#if WITH_CONDENSED
#include "se23_mpc.h"
#endif

static int n_steps;
static se23_ocp_qp* qps;
static se23_ocp_workspace* ows;
static se23_real u[SE23_OCP_N * SE23_OCP_NU];
static long iters_total;

static void __attribute__((noinline)) ocp_first(int k) {
    int it = 0;
    se23_ocp_solve(ows, &qps[k], u, 0, SE23_OCP_DEFAULT_MAX_ITER, &it);
    iters_total += it;
}
static void __attribute__((noinline)) ocp_rest(int k) {
    int it = 0;
    se23_ocp_shift(ows);
    se23_ocp_solve(ows, &qps[k], u, 0, SE23_OCP_DEFAULT_MAX_ITER, &it);
    iters_total += it;
}

#if WITH_CONDENSED
static se23_mpc_workspace* mws;
static se23_real H[SE23_MPC_NV * SE23_MPC_NV], g[SE23_MPC_NV], U[SE23_MPC_NV];
static void cond(int k, int warm) {
    int it = 0;
    se23_mpc_condense(mws, qps[k].Av, qps[k].x0, H, g);
    if (warm) se23_qp_shift(&mws->qp, SE23_MPC_NU);
    se23_qp_solve(&mws->qp, H, g, qps[k].lbu, qps[k].ubu, U, SE23_QP_DEFAULT_MAX_ITER, &it);
    iters_total += it;
}
static void __attribute__((noinline)) cond_first(int k) { cond(k, 0); }
static void __attribute__((noinline)) cond_rest(int k) { cond(k, 1); }
#endif

int main(int argc, char** argv) {
    FILE* f;
    int k, condensed;
    if (argc < 3) return 2;
    condensed = strcmp(argv[2], "condensed") == 0;
    f = fopen(argv[1], "rb");
    if (!f || fread(&n_steps, sizeof(int), 1, f) != 1) return 3;
    qps = (se23_ocp_qp*)malloc(sizeof(se23_ocp_qp) * (size_t)n_steps);
    if (fread(qps, sizeof(se23_ocp_qp), (size_t)n_steps, f) != (size_t)n_steps) return 4;
    fclose(f);
    ows = se23_ocp_create();
#if WITH_CONDENSED
    mws = se23_mpc_create();
    se23_qp_init(&mws->qp);
#endif
    for (k = 0; k < n_steps; ++k) {
#if WITH_CONDENSED
        if (condensed) {
            if (k == 0) cond_first(k); else cond_rest(k);
            continue;
        }
#else
        (void)condensed;
#endif
        if (k == 0) ocp_first(k); else ocp_rest(k);
    }
    printf("%ld\n", iters_total);
    return 0;
}
"""


def fly(N: int, scen: dict, steps: int, c: ch.COCP, nc: int):
    """The QPs of a closed loop flown with the compiled OCP solver (list of OCPQP)."""
    params = QuadrotorParams()
    cfg = default_config().replace(horizon=N)
    mpc = SE23MPC(cfg, params)
    P = mpc.terminal_cost()
    ref = reference.circle(radius=1.0, period=30.0, params=params)
    f = control_model_function()
    D0 = np.zeros((3, 3))
    s0 = ref.stages(np.array([0.0]))[0]
    R0 = lie.so3_exp(scen["rotvec"] * np.array([0.5, -0.3, 1.0])) @ s0[6:15].reshape(3, 3)
    x = np.concatenate([s0[:3] + scen["offset"] * np.array([0.6, 0.64, 0.48]),
                        s0[3:6] + scen["velocity"] * np.array([1.0, -1.0, 0.5]), R0.reshape(9)])  # fmt: skip
    dt = 0.002
    out = []
    c.init()
    fixed: dict = {}

    def rows(x0):
        """Soft rows on the velocity error: xi_v <= xi_v(0) + DV at stages 1..N (they
        bind in the recovery; soft with an exact-penalty weight, so they are met
        exactly, as equalities of the Schur set, where they can be)."""
        if not scen["rows"]:
            return {}
        C = np.zeros((N, nc, 12))
        CN = np.zeros((nc, 12))
        for j in range(3):
            C[:, j, 3 + j] = 1.0
            CN[j, 3 + j] = 1.0
        if scen["rows"] == "fixed":  # the first step's bound, kept
            fixed.setdefault("ucv", x0[3:6] + DV)
            ucv = fixed["ucv"]
        else:
            ucv = x0[3:6] + DV
        uc = np.tile(ucv, (N, 1))
        uc[0] = np.inf  # stage 0: x_0 is given
        return dict(C=C, uc=uc, soft=True, z=1e3, Z=10.0, CN=CN, ucN=ucv, softN=True,
                    zN=1e3, ZN=10.0)  # fmt: skip

    for k in range(steps):
        t = k * dt
        W = ref.window(t, mpc.n_stages, mpc.window_step)
        xi, dR = error_and_rotation(x, W[0])
        As, Bs = mpc.models(W)
        lb, ub = qp_bounds(W, dR, params, horizon=N)
        x0 = np.concatenate([xi, np.zeros(3)])
        qp = oq.OCPQP(A=As[:N], B=Bs[:N], x0=x0, Q=2 * mpc.Q, R=2 * mpc.R, P=2 * P,
                      lbu=lb.reshape(N, 4), ubu=ub.reshape(N, 4), **rows(x0))  # fmt: skip
        if k:
            c.shift()
        u, _, status, it = c.solve(qp)
        out.append((qp, status, it))
        du = u[0]
        uu = np.concatenate([[W[0, 15] - du[0]], dR @ W[0, 16:19] - du[1:]])
        uu[0] = np.clip(uu[0], params.thrust_min, params.thrust_max)
        uu[1:] = np.clip(uu[1:], -np.asarray(params.rate_max), np.asarray(params.rate_max))

        def rhs(x, u):
            return np.asarray(f(x, u, params.mass, D0, params.g)).reshape(15)

        k1 = rhs(x, uu)
        k2 = rhs(x + 0.5 * dt * k1, uu)
        k3 = rhs(x + 0.5 * dt * k2, uu)
        k4 = rhs(x + dt * k3, uu)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


def build_driver(exe: Path, driver: Path, srcs, incs, defines) -> None:
    """``exe`` from the solver sources ``srcs`` at the project's level (se23gen.build.OPT_LEVEL)
    and the driver at -O2 (its noinline markers keep each counted function apart)."""
    flags = ["-std=c99", "-DSE23_NO_TIMER", *defines, *[f"-I{d}" for d in incs]]
    objs = []
    for i, (src, level) in enumerate([(driver, "-O2")] + [(s, OPT_LEVEL) for s in srcs]):
        obj = exe.parent / f"{exe.name}.{i}.o"
        subprocess.run(["gcc", level, *flags, "-c", str(src), "-o", str(obj)], check=True,
                       capture_output=True, text=True)  # fmt: skip
        objs.append(str(obj))
    subprocess.run(["gcc", *objs, "-o", str(exe), "-lm"], check=True, capture_output=True,
                   text=True)  # fmt: skip


def dump(path: Path, c: ch.COCP, probs) -> None:
    with open(path, "wb") as fh:
        fh.write(np.int32(len(probs)).tobytes())
        for qp, _, _ in probs:
            c.load(qp)
            fh.write(bytes(c.qp_buf))


def callgrind(exe: Path, data: Path, mode: str, funcs) -> dict:
    out = exe.parent / f"cg.{data.stem}.{mode}.out"
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", str(exe),
                    str(data), mode], check=True, capture_output=True)  # fmt: skip
    ann = subprocess.run(["callgrind_annotate", "--inclusive=yes", "--threshold=100", str(out)], check=True,
                         capture_output=True, text=True).stdout  # fmt: skip
    res = {}
    for fn in funcs:
        m = re.search(r"^\s*([\d,]+) \([^)]*\)\s+\S*:" + fn + r"\b", ann, re.M)
        if m is None:
            m = re.search(r"^\s*([\d,]+)\s+\S*:" + fn + r"\b", ann, re.M)
        res[fn] = int(m.group(1).replace(",", "")) if m else 0
    return res


def profile(exe: Path, data: Path, top: int = 25) -> str:
    """callgrind_annotate's exclusive counts per function of the warm steps (ocp_rest)
    of a run (the top ``top``)."""
    out = exe.parent / f"cg.{data.stem}.profile.out"
    subprocess.run(["valgrind", "--tool=callgrind", "--toggle-collect=ocp_rest",
                    f"--callgrind-out-file={out}", str(exe), str(data), "ocp"], check=True,
                   capture_output=True)  # fmt: skip
    ann = subprocess.run(["callgrind_annotate", str(out)], check=True, capture_output=True,
                         text=True).stdout  # fmt: skip
    lines = [ln for ln in ann.splitlines() if re.match(r"^\s*[\d,]+ \(", ln)]
    return "\n".join(lines[: top + 1])


def measure(N: int, steps: int, work: Path, method: str = "eliminate", runs=None,
            condensed: bool = True, prof: bool = False) -> dict:  # fmt: skip
    cfg = default_config().replace(horizon=N)
    qp = codegen.QPSettings(max_iter=10000, solver="condensed")  # the condensed path's C
    # prefix se23: the driver spells the MPC's names se23_* like the standalone OCP's
    cgc = codegen.CodegenConfig(name="se23", mpc=cfg, qp=qp)
    gen = work / f"mpc-n{N}"
    codegen.generate(cgc, gen, compile=False)
    _, derived = codegen.model_functions(cgc)
    st = ocg.euler_structure(12, derived)
    res = {"N": N, "flops": ocg.flops_per_stage(st), "dense_flops": ocg.flops_per_stage(
        ocg.dense_structure(12, 4))["factor"], "runs": {}}  # fmt: skip
    for name, scen in SCENARIOS.items():
        if runs and name not in runs:
            continue
        nc = 3 if scen["rows"] else 0
        src = ch.render(work / f"ocp-n{N}-nc{nc}-{method}", st, N, nc, nc, tv_cost=False,
                        method=method)  # fmt: skip
        so = ch.compile_so(src)
        c = ch.COCP(so, st, N, nc, nc, tv_cost=False, method=method)
        probs = fly(N, scen, steps, c, nc)
        data = src / f"{name}.bin"
        dump(data, c, probs)
        exe = src / f"driver_{name}"
        cond = condensed and not scen["rows"]
        (src / "driver.c").write_text(DRIVER)
        srcs = [src / "se23_ocp.c"]
        incs = [src]
        if cond:
            incs.append(gen)
            srcs += [gen / f for f in ("se23_mpc.c", "se23_qp.c", "se23_model.c")]
        # the OCP's se23_types.h and the MPC's are the same template: use the MPC's when both
        build_driver(exe, src / "driver.c", srcs, incs, [f"-DWITH_CONDENSED={int(cond)}"])
        st_ = [s for _, s, _ in probs]
        its = [i for _, _, i in probs]
        run = {
            "statuses": {int(s): st_.count(s) for s in set(st_)},
            "iterations": {
                "first": its[0],
                "mean_rest": float(np.mean(its[1:])),
                "max_rest": int(np.max(its[1:])),
            },  # fmt: skip
        }
        ir = callgrind(exe, data, "ocp", ["ocp_first", "ocp_rest"])
        run["ocp_Ir_first"] = ir["ocp_first"]
        run["ocp_Ir_per_step"] = ir["ocp_rest"] / (steps - 1)
        if cond:
            ir = callgrind(exe, data, "condensed", ["cond_first", "cond_rest"])
            run["condensed_Ir_first"] = ir["cond_first"]
            run["condensed_Ir_per_step"] = ir["cond_rest"] / (steps - 1)
        res["runs"][name] = run
        if prof:
            print(profile(exe, data), flush=True)
        print(N, name, json.dumps(run), flush=True)
    return res


def measure_bench(N: int, steps: int, work: Path, lag: bool, prof: bool = False) -> dict:
    """Instructions a solve of the bench's ``ocp_riccati`` row on the bench's own QPs
    (see the module's docstring, ``--bench-qps``)."""
    from se23gen import build
    from se23gen.bench import paired
    from se23gen.bench import rate_lag as rl
    from se23gen.bench.library import generated_dir, library_dir
    from se23gen.bench.options import DEFAULT_WORK
    from se23gen.bench.recording import extract_qps, record_closed_loop
    from se23gen.bench.solvers import OcpRiccatiQP, SolverContext

    bench_work = Path(DEFAULT_WORK)
    lib_dir, cfg, _ = library_dir("mpc", N, bench_work)
    if lag:
        cfg = rl.lag_config(cfg)
        lib_dir = generated_dir(cfg, bench_work)[0]
    build.ensure_built(lib_dir)
    rec = record_closed_loop(lib_dir, steps)
    qps, _ = extract_qps(lib_dir, rec, cfg)
    light = paired.light_qps(qps)
    ctx = SolverContext(cfg=cfg, lib_dir=lib_dir, sizes={}, rec=rec, work=bench_work)
    row = OcpRiccatiQP(ctx, light)
    src = Path(row.c.lib._name).parent
    name = f"bench-{cfg.name}"
    data = work / f"{name}.bin"
    with open(data, "wb") as fh:
        fh.write(np.int32(len(light)).tobytes())
        for i in range(len(light)):
            row.prepare(light, i)
            fh.write(bytes(row.c.qp_buf))
    (work / "driver.c").write_text(DRIVER)
    exe = work / f"driver_{name}"
    build_driver(exe, work / "driver.c", [src / "se23_ocp.c"], [src], ["-DWITH_CONDENSED=0"])
    ir = callgrind(exe, data, "ocp", ["ocp_first", "ocp_rest"])
    run = {"config": cfg.name, "nx": cfg.nx, "N": N, "qps": len(light), "sources": str(src),
           "flops": row.flops, "ocp_Ir_first": ir["ocp_first"],
           "ocp_Ir_per_step": ir["ocp_rest"] / max(len(light) - 1, 1)}  # fmt: skip
    if prof:
        print(profile(exe, data), flush=True)
    print(f"bench QPs of {cfg.name} (nx = {cfg.nx}) N={N}: {len(light)} solves, "
          f"{run['ocp_Ir_per_step']:,.0f} instructions a warm solve (first, cold: "
          f"{run['ocp_Ir_first']:,}); flops a stage: factorisation {row.flops['factor']}, "
          f"pass {row.flops['pass']}", flush=True)  # fmt: skip
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--N", type=int, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--steps", type=int, default=None,
                    help="closed-loop steps (default 60; --bench-qps: the bench's 300, 2000 with --lag)")  # fmt: skip
    ap.add_argument("--json", default=None)
    ap.add_argument("--keep", default=None, help="work directory (default: a tmp dir)")
    ap.add_argument("--method", default="eliminate", choices=["eliminate", "schur"],
                    help="the C's method for the rows held as equalities (render option)")  # fmt: skip
    ap.add_argument("--runs", nargs="+", default=None, choices=list(SCENARIOS),
                    help="only these runs (default: all)")  # fmt: skip
    ap.add_argument("--no-condensed", action="store_true", help="skip the condensed path")
    ap.add_argument("--profile", action="store_true",
                    help="print callgrind_annotate's exclusive counts per function of each run")  # fmt: skip
    ap.add_argument("--bench-qps", action="store_true",
                    help="the bench's own QPs through its ocp_riccati row's sources")  # fmt: skip
    ap.add_argument("--lag", action="store_true",
                    help="with --bench-qps: the rate-lag problem (mpc+lag)")  # fmt: skip
    args = ap.parse_args(argv)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ocp-cg-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.bench_qps:
        steps = args.steps or (2000 if args.lag else 300)
        out = [measure_bench(N, steps, work, args.lag, args.profile) for N in args.N]
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
        return 0
    results = [
        measure(
            N, args.steps or 60, work, args.method, args.runs, not args.no_condensed, args.profile
        )
        for N in args.N
    ]
    print()
    print(
        "| N | run | OCP Ir first (cold) | OCP Ir / step | condensed Ir first | condensed Ir / step | iters first / mean / max |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in results:
        for name, run in r["runs"].items():
            c1 = run.get("condensed_Ir_first")
            c2 = run.get("condensed_Ir_per_step")
            it = run["iterations"]
            print(f"| {r['N']} | {name} | {run['ocp_Ir_first']:,} | {run['ocp_Ir_per_step']:,.0f} | "
                  f"{'-' if c1 is None else f'{c1:,}'} | {'-' if c2 is None else f'{c2:,.0f}'} | "
                  f"{it['first']} / {it['mean_rest']:.2f} / {it['max_rest']} |")  # fmt: skip
    f = results[0]["flops"]
    print(f"\nflops per stage (Euler, nx = 12, nu = 4): factor {f['factor']}, pass {f['pass']}, "
          f"sweep {f['sweep']}; dense structure factor {results[0]['dense_flops']}")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
