"""The attitude error any position-tracking controller must keep in a Monte-Carlo draw.

    .venv/bin/python tests/mc_attitude_floor.py [--json report/mc_aggressive_mpc-preview.json]

Not a test (no ``test_`` prefix).  The campaign's "converged" needs a steady
(last-third mean) attitude error below 2 deg (``se23gen.montecarlo.CONVERGED_ATT_DEG``)
against the reference the controller flies, which is built for the *controller's*
mass and drag.  Each draw's plant has its own (mass x U(0.9, 1.1), each drag
coefficient x U(0.5, 1.5)): to fly the reference's path, with its acceleration a_r
at its velocity v_r, the plant's thrust must point along

    z = (m_p (a_r + g e3) + R D_p R^T v_r) / |...|        (the plant's v', model.py)

where R is the plant's attitude.  The attitude nearest the reference's R_r with that
body z axis is R_r turned about z_r x z, and its distance to R_r is the angle between
z_r and z; no attitude with body axis z is nearer.  So a controller whose position
error converges (the path followed at the reference's speed, its acceleration error
small: 5 mm at this circle's 3 rad/s is 0.05 m/s^2, 0.2 deg) keeps at least that angle
of attitude error (the drag mismatch pushes along the velocity; a path offset within
the criterion's 5 cm, a smaller or larger circle, turns the thrust about the other
axis);
its last-third mean over the draw is the draw's *attitude floor* (R found by fixed
point from R_r, the drag term depending on R; the gust ends before the last third).

For every draw of the campaign JSON it prints the floor beside the run's own
``att_err_ss_deg``, and counts the non-converged, non-diverged runs whose floor is
past 2 deg: no controller that tracks the path converges there by the criterion.

Measured 2026-12-25 on the packaged campaign (``report/mc_aggressive_mpc-preview.json``,
458 / 500 converged, 14 diverged): of the 28 runs that neither converged nor diverged,
27 missed the attitude criterion only: 19 have floors past 2 deg (2.01-2.19), the other
8 1.89-1.99, and their attitude errors are 0.02-0.12 deg above their floors; the 28th
(seed 64) settled 0.26 m off (floor 1.41 deg); the converged draws' floors are
0.02-1.89 deg.  (The campaign at l1 = 1e5, 455 converged: the same 19 / 8.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from se23gen import reference  # noqa: E402
from se23gen.montecarlo import CONVERGED_ATT_DEG, RunSpec, _draw  # noqa: E402

E3 = np.array([0.0, 0.0, 1.0])
#: every STRIDE-th control period of the last third (20 ms apart: the floor is smooth)
STRIDE = 10


def _turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The least rotation taking unit vector a to unit vector b."""
    v, c = np.cross(a, b), float(a @ b)
    s = np.linalg.norm(v)
    if s < 1e-15:
        return np.eye(3)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def floor_deg(seed: int, trajectory: str, duration: float, dt: float) -> float:
    """The draw's attitude floor (deg): the last-third mean of angle(z_r, z_plant),
    sampled every STRIDE periods."""
    spec = RunSpec("mpc-preview", seed, duration, trajectory, "c", "aggressive")
    sc = _draw(spec, np.random.default_rng(seed))
    ref = reference.named(trajectory, sc.controller_params, duration, drag_aware=True)
    m, D, g = sc.plant.mass, np.asarray(sc.plant.D, float), sc.plant.g
    n = int(round(duration / dt))
    angles = []
    for k in range(n - max(1, n // 3), n, STRIDE):
        s = ref.sample(k * dt)
        z_r = s.R @ E3
        R = s.R
        for _ in range(20):  # the drag term depends on R: fixed point from R_r
            f = m * (s.a + g * E3) + R @ D @ R.T @ s.v
            z = f / np.linalg.norm(f)
            R_next = _turn(z_r, z) @ s.R
            done = np.max(np.abs(R_next - R)) < 1e-13
            R = R_next
            if done:
                break
        angles.append(np.degrees(np.arccos(np.clip(z_r @ z, -1.0, 1.0))))
    return float(np.mean(angles))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default="report/mc_aggressive_mpc-preview.json")
    args = ap.parse_args()
    doc = json.loads(Path(args.json).read_text())
    rows = []
    for r in doc["records"]:
        fl = floor_deg(int(r["seed"]), r["trajectory"], float(r["duration"]), float(r["dt"]))
        rows.append((r, fl))
    missed = [(r, fl) for r, fl in rows if not r["converged"] and not r["diverged"]]
    print(f"{'seed':>5} {'att_err_ss':>10} {'floor':>7} {'pos_err_ss mm':>13}")
    for r, fl in sorted(missed, key=lambda x: x[1]):
        ss_mm = 1e3 * r["pos_err_ss_m"]
        print(f"{r['seed']:>5} {r['att_err_ss_deg']:10.2f} {fl:7.2f} {ss_mm:13.1f}")
    forced = sum(fl >= CONVERGED_ATT_DEG for _, fl in missed)
    conv = [fl for r, fl in rows if r["converged"]]
    print(
        f"{len(rows)} draws: {len(missed)} neither converged nor diverged, {forced} of them "
        f"with a floor >= {CONVERGED_ATT_DEG:g} deg; floors over all draws "
        f"{min(fl for _, fl in rows):.2f} .. {max(fl for _, fl in rows):.2f} deg, over "
        f"the converged {min(conv):.2f} .. {max(conv):.2f}; "
        f"att_err_ss - floor over the missed: "
        f"{min(r['att_err_ss_deg'] - fl for r, fl in missed):.2f} .. "
        f"{max(r['att_err_ss_deg'] - fl for r, fl in missed):.2f} deg"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
