"""Real time: how fast the closed loop with the generated C controller runs.

* ``realtime_factor`` -- the 30 s closed-loop ``paper`` circle with the C
  backend (:func:`se23gen.runs.run_named`, set-up included), simulated seconds
  per wall second (:func:`realtime_factor`);
* ``sim_subprocess`` -- the wall time of a 10 s ``se23gen sim --backend c`` as
  a subprocess, start-up included (:func:`sim_subprocess`).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from se23gen.bench.library import library_dir
from se23gen.bench.options import ROOT
from se23gen.exceptions import Se23genError


def realtime_factor(duration: float, seed: int, work: Path) -> dict:
    """The closed-loop `paper` circle with the C backend: simulated s per wall s."""
    from se23gen import reference, runs
    from se23gen.sim import scenarios

    t0 = time.perf_counter()
    source = "se23gen.runs.run_named('mpc', 'circle', 'paper', backend='c')"
    try:
        res = runs.run_named("mpc", "circle", "paper", duration, seed, "c")
    except Se23genError as exc:
        # The packaged library is missing or stale: the same loop with a fresh generation.
        from se23gen.runtime import CMPC
        from se23gen.sim import simulate

        d, _cfg, origin = library_dir("mpc", 10, work)
        source = f"the same closed loop with {origin} ({str(exc).splitlines()[0]})"
        t0 = time.perf_counter()
        sc = scenarios.make("paper")
        ref = reference.named("circle", sc.controller_params, duration)
        ctrl = CMPC(directory=d, params=sc.controller_params, dt=sc.dt)
        res = simulate(ctrl, ref, sc, duration, seed, None, backend="c", trajectory="circle")
    wall = time.perf_counter() - t0
    m = res.metrics()
    return {
        "duration_s": duration,
        "wall_s": wall,
        "realtime_factor": duration / wall,
        "source": source,
        "diverged": bool(m.get("diverged", False)),
        "pos_err_rmse_m": m.get("pos_err_rmse_m", m.get("pos_rmse_m")),
    }


def sim_subprocess(duration: float, timeout_s: float = 300.0) -> dict:
    """Wall time of `se23gen sim --backend c` as a subprocess, start-up included."""
    cmd = [
        sys.executable,
        "-m",
        "se23gen",
        "sim",
        "--backend",
        "c",
        "--controller",
        "mpc",
        "--scenario",
        "paper",
        "--trajectory",
        "circle",
        "--duration",
        f"{duration:g}",
    ]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
        rc, err = p.returncode, p.stderr.strip()
    except subprocess.TimeoutExpired:
        rc, err = None, f"exceeded {timeout_s:g} s"
    wall = time.perf_counter() - t0
    out = {
        "cmd": " ".join(["se23gen", *cmd[3:]]),
        "duration_s": duration,
        "wall_s": wall,
        "returncode": rc,
    }
    if rc != 0:
        out["error"] = (err.splitlines() or ["?"])[-1][-400:]
    return out
