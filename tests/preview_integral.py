"""The measurement behind ``mpc-preview``'s integral constant (``preview_config``, c1).

    .venv/bin/python tests/preview_integral.py [--duration 30] [--seed 0]

Not a test (no ``test_`` prefix).  For each candidate (Q_int, c1) it generates the
packaged ``mpc-preview`` config with that integral weight and constant into a temporary
folder and flies the C step on ``aggressive`` (``circle-fast``, ``lemniscate-fast``)
and ``realistic`` (``circle``), as ``tests/preview_ablation.py`` flies (drag-aware
reference, the run's constraints); prints position RMS / steady state and the steady
attitude error.  Tracking errors only: runs may share the machine.

Measured 2026-12-24: c1 = 1 / 3 / 5 flew circle-fast 8.8 / 7.6 / 6.4 mm,
lemniscate-fast 19.0 / 11.6 / 8.9 mm and realistic's circle 17.9 / 12.5 / 10.3 mm
(the 1 N gust's second is 74 % of the squared error at c1 = 1); the packaged config
has c1 = 3.  Not 5: the bridge's lockstep entry into circle-fast hit its tilt limit.
c1 = 3 first failed in real time: the flight against the SITL (``python -m
firmware_bridge.loaded_flight --busy 0 --duration 12 --controller mpc-preview
--scenario aggressive --trajectory circle-fast``, twice) missed 0.8-1.0 % of its
deadlines and 33-36 solves (solve p99 1759 us), had 16-20 failsafe events (a
geofence one among them) and tracked to 124 mm, where c1 = 1 flew it with 1 missed
deadline, no failsafe, 9.8 mm.  The cause was the OCP solver's handling of the soft
rows (the dual method takes a row that binds with a positive slack through two
iterations, one row at a time): with its penalty predictor (se23gen.ocp_qp), which
changes only that, the same flight: 12 667 cycles, 4 missed deadlines, no missed solve, no failsafe, solve
p50 / p99 / max 117 / 184 / 430 us, 6.4 mm.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

from se23gen import codegen, runtime
from se23gen.sim import scenarios

sys.path.insert(0, str(Path(__file__).parent))
from preview_ablation import fly  # noqa: E402

#: (Q_int, c1) candidates; the packaged mpc config has (100, 1).
CANDIDATES = ((100.0, 1.0), (100.0, 3.0), (100.0, 5.0), (300.0, 3.0), (1000.0, 3.0))
RUNS = (("aggressive", "circle-fast"), ("aggressive", "lemniscate-fast"), ("realistic", "circle"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc-preview.toml")
    print("Q_int   c1  " + "  ".join(f"{t:>30s}" for _, t in RUNS))
    with tempfile.TemporaryDirectory(prefix="se23-integral-") as tmp:
        for q_int, c1 in CANDIDATES:
            Q = tuple(base.mpc.Q[:9]) + (q_int,) * 3
            mpc = base.mpc.replace(Q=Q, c1=c1)
            cfg = dataclasses.replace(base, name=f"int{len(Q)}q{int(q_int)}c{int(c1)}", mpc=mpc)
            folder = Path(tmp) / cfg.name
            codegen.generate(cfg, folder)
            cells = []
            for scenario, trajectory in RUNS:
                sc = scenarios.make(scenario)
                ctrl = runtime.CMPC(directory=folder, params=sc.controller_params, dt=sc.dt)
                m = fly(ctrl, scenario, trajectory, args.duration, args.seed, True)
                cells.append(
                    f"{m['pos_err_rms_m'] * 1e3:7.2f} / {m['pos_err_ss_m'] * 1e3:6.3f} mm "
                    f"{m['att_err_ss_deg']:5.2f} deg{' DIV' if m['diverged'] else ''}"
                )
            print(f"{q_int:5g} {c1:4g}  " + "  ".join(f"{c:>30s}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
