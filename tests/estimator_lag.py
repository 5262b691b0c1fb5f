"""The numbers behind se23gen.estimation's defaults (a measurement script, not a test).

``python tests/estimator_lag.py`` prints

1. along ``circle-fast`` flown exactly (drag-free), with 1 mm poses at 100 Hz: the
   velocity lag (the tau that best explains the error as -tau a) and the RMS
   velocity error of the fd_lowpass estimator and of the model-aided filter at a
   few noise densities;
2. the ``aggressive`` scenario's position RMS for ``mpc`` (C) and ``lqr`` on both
   fast trajectories with the filter at those densities, and without it.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import test_estimation as te  # noqa: E402 (the tests' flight of the filter)

from se23gen import runs  # noqa: E402
from se23gen.estimation import EstimatorConfig  # noqa: E402
from se23gen.sim import scenarios  # noqa: E402

DENSITIES = [(0.25, 1.0), (1.0, 1.0), (4.0, 1.0), (1.0, 4.0)]


def main() -> int:
    print("circle-fast, exact model, 1 mm poses at 100 Hz: velocity lag and RMS error")
    truth, est, fd, _ = te._fly_filter(te.NO_DRAG)
    print(
        f"  fd_lowpass (alpha 0.19)            lag {1e3 * te._lag_s(fd, truth):6.1f} ms"
        f"  rms {te._rms(fd - truth[:, 3:6]):.4f} m/s"
    )
    for qa, qb in DENSITIES:
        cfg = EstimatorConfig(pos_sigma_m=te.SIGMA, accel_psd=qa, bias_psd=qb)
        truth, est, _, _ = te._fly_filter(te.NO_DRAG, config=cfg)
        print(
            f"  model_kf accel_psd {qa:4g} bias_psd {qb:4g} lag {1e3 * te._lag_s(est, truth):6.1f} ms"
            f"  rms {te._rms(est - truth[:, 3:6]):.4f} m/s"
        )
    print("aggressive, 10 s: position RMS (m)")
    for traj in scenarios.AGGRESSIVE_TRAJECTORIES:
        variants = [("none", {"estimator": "none"})] + [
            (f"model_kf {qa:g} / {qb:g}", {"estimator": "model_kf", "estimator_psd": (qa, qb)})
            for qa, qb in DENSITIES
        ]
        for label, fields in variants:
            sc = scenarios.aggressive(**fields)
            cells = []
            for ctrl, backend in (("mpc", "c"), ("lqr", "python")):
                m = runs.run_named(ctrl, traj, sc, 10.0, 0, backend).metrics()
                cells.append(f"{ctrl} {m['pos_err_rms_m']:.4f}")
            print(f"  {traj:16s} {label:20s} " + "  ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
