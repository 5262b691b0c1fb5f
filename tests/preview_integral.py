"""The measurement behind ``mpc-preview``'s integral constant (``preview_config``, c1).

    .venv/bin/python tests/preview_integral.py [--duration 30] [--seed 0]

Not a test (no ``test_`` prefix).  For each candidate (Q_int, c1) it generates the
packaged ``mpc-preview`` config with that integral weight and constant into a temporary
folder and flies the C step on ``aggressive`` (``circle-fast``, ``lemniscate-fast``)
and ``realistic`` (``circle``), as ``tests/preview_ablation.py`` flies (drag-aware
reference, the run's constraints); prints position RMS / steady state and the steady
attitude error.  Tracking errors only: runs may share the machine.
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
