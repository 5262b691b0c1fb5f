"""The generated step with active state rows against the same step without them.

    .venv/bin/python tests/rows_step_time.py [--N 50] [--duration 10] [--tube 0.1]

Not a test (no ``test_`` prefix).  Generates the ``mpc`` config at horizon N twice into a
temporary folder -- without state rows, and with a soft tube |xi_p,i| <= TUBE m on the
position error (``[[qp.state_bounds]]``, the exact-penalty default weights) -- and flies
both in C on ``circle-fast`` under ``aggressive``, whose ~0.24 m tracking error (the
velocity estimate's lag) keeps the tube's rows active along the horizon.  Prints the
step time (median, p99, max) of both and their ratio (one run, same machine state:
compare the ratio; the absolute figures drift with load on this VM), the tracking error,
and how many steps returned which status.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from preview_grid import fly  # the script's directory is on sys.path

from se23gen import codegen, runtime
from se23gen.codegen_config import QPSettings
from se23gen.sim import scenarios


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--N", type=int, default=50)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--tube", type=float, default=0.1)
    args = ap.parse_args()
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    params = scenarios.make("aggressive").controller_params
    tube = tuple({"state": f"p_{a}", "lower": -args.tube, "upper": args.tube} for a in "xyz")
    rows = []
    with tempfile.TemporaryDirectory(prefix="se23-rows-") as tmp:
        for label, bounds in (("no rows", ()), (f"tube {args.tube:g} m", tube)):
            cfg = dataclasses.replace(
                base, name=f"rows{len(rows)}", mpc=base.mpc.replace(horizon=args.N),
                qp=QPSettings(max_iter=base.qp.max_iter, state_bounds=bounds),
            )  # fmt: skip
            d = Path(tmp) / cfg.name
            codegen.generate(cfg, d)
            ctrl = runtime.CMPC(directory=d, params=params, dt=0.002)
            m = fly(ctrl, "circle-fast", "aggressive", args.duration, 0)
            rows.append((label, m))
    t0 = rows[0][1]["solve_time_us_median"]
    print(f"mpc at N = {args.N}, circle-fast, aggressive, {args.duration:g} s, C backend")
    print(
        f"{'step':14s} {'rms mm':>7s} {'p50 us':>8s} {'p99 us':>8s} {'x no rows':>9s} {'div':>5s}"
    )
    for label, m in rows:
        print(f"{label:14s} {1e3 * m['pos_err_rms_m']:7.1f} {m['solve_time_us_median']:8.1f} "
              f"{m['solve_time_us_p99']:8.1f} {m['solve_time_us_median'] / t0:9.2f} "
              f"{str(m['diverged']):>5s}")  # fmt: skip
    return 0 if np.isfinite(t0) else 1


if __name__ == "__main__":
    raise SystemExit(main())
