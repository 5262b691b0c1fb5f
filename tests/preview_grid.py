"""The measurement behind the ``mpc-preview`` grid (README, "Preview MPC").

    .venv/bin/python tests/preview_grid.py [--duration 10] [--trajectory circle-fast]
                                           [--scenario realistic] [--seeds 0 1]

Not a test (no ``test_`` prefix).  For each candidate prediction grid (``mpc.steps``:
h_0 = 2 ms, the control period, then coarser stages up to about 1 s of preview) it
generates the ``mpc`` config with that grid into a temporary folder, flies the C step
(se23gen.runtime.CMPC) under the scenario on the trajectory, and prints the tracking
error (RMS, steady state, max), the step's solve time (median, p99) and that time as a
ratio to the packaged ``mpc`` (N = 10 x 2 ms) flown in the same run -- wall-clock
figures on this VM drift with load, the ratio is what to compare.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from se23gen import codegen, reference, runtime
from se23gen.controllers import make_controller
from se23gen.sim import runner, scenarios

#: name -> steps (h_0 = 2 ms first)
CANDIDATES = {
    "fine-20ms (mpc)": None,
    "N15: 5x2ms + 10x100ms": (0.002,) * 5 + (0.1,) * 10,
    "N25: 5x2ms + 20x50ms": (0.002,) * 5 + (0.05,) * 20,
    "N30: 10x2ms + 20x50ms": (0.002,) * 10 + (0.05,) * 20,
    "N20: geometric x1.25": tuple(0.002 * 1.25**k for k in range(20)),
    "N22: geometric x1.25": tuple(0.002 * 1.25**k for k in range(22)),
    "N16: geometric x1.4": tuple(0.002 * 1.4**k for k in range(16)),
}


def fly(ctrl, trajectory: str, scenario: str, duration: float, seed: int) -> dict:
    sc = scenarios.make(scenario)
    ref = reference.named(trajectory, sc.controller_params, duration)
    hover = None
    if sc.hover_start_s > 0:
        s0 = ref.sample(0.0)
        href = reference.hover(position=tuple(s0.p), yaw=float(s0.psi), params=sc.controller_params)
        hover = make_controller("pid", href, sc.controller_params, dt=0.002)
    res = runner.simulate(ctrl, ref, sc, duration, seed, hover, backend="c", trajectory=trajectory)
    return res.metrics()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--trajectory", default="circle-fast")
    ap.add_argument("--scenario", default="realistic")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    args = ap.parse_args()
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    params = scenarios.make(args.scenario).controller_params
    rows = []
    with tempfile.TemporaryDirectory(prefix="se23-grid-") as tmp:
        for name, steps in CANDIDATES.items():
            if steps is None:
                ctrl = runtime.CMPC("mpc", params=params, dt=0.002)
            else:
                mc = base.mpc.replace(horizon=len(steps), steps=tuple(float(h) for h in steps))
                cfg = dataclasses.replace(base, name=f"grid{len(rows)}", mpc=mc)
                d = Path(tmp) / cfg.name
                codegen.generate(cfg, d)
                ctrl = runtime.CMPC(directory=d, params=params, dt=0.002)
            for seed in args.seeds:
                m = fly(ctrl, args.trajectory, args.scenario, args.duration, seed)
                T = 0.002 * 10 if steps is None else sum(steps)
                rows.append((name, seed, T, m))
    ref_t = {seed: m["solve_time_us_median"] for name, seed, _, m in rows if "(mpc)" in name}
    print(f"{args.trajectory}, {args.scenario}, {args.duration:g} s, C backend")
    print(f"{'grid':26s} {'seed':>4s} {'T s':>5s} {'rms mm':>7s} {'ss mm':>6s} {'max mm':>7s} "
          f"{'p50 us':>7s} {'p99 us':>7s} {'x mpc':>6s} {'div':>4s}")  # fmt: skip
    for name, seed, T, m in rows:
        print(f"{name:26s} {seed:4d} {T:5.2f} {1e3 * m['pos_err_rms_m']:7.1f} "
              f"{1e3 * m['pos_err_ss_m']:6.1f} {1e3 * m['pos_err_max_m']:7.1f} "
              f"{m['solve_time_us_median']:7.1f} {m['solve_time_us_p99']:7.1f} "
              f"{m['solve_time_us_median'] / ref_t[seed]:6.2f} {str(m['diverged']):>4s}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
