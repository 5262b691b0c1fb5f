"""Symbolic verification of the error dynamics, as a rerunnable command.

``se23gen verify`` checks, for a vehicle's parameters, that the closed-form
A(ref), B(ref) of eq. error-se23 (docs/CONVENTIONS.md's form, with drag) equal the
CasADi Jacobian of the exact error dynamics at xi = 0, du = 0 and agree with
central finite differences, on seeded random model-consistent reference stages
and on stages of the named trajectories (drag-aware, so they are trajectories
of the model).  The same checks run in the test suite; this command lets a user
rerun them for their own vehicle and prints every residual.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from se23gen import error, lie
from se23gen.model import E3, QuadrotorParams


@dataclass(frozen=True)
class Residuals:
    source: str
    stages: int
    max_abs_A_vs_jacobian: float
    max_abs_B_vs_jacobian: float
    max_abs_A_vs_fd: float
    max_abs_B_vs_fd: float
    max_abs_F_at_zero: float

    def ok(self, tol_exact: float = 1e-9, tol_fd: float = 1e-6) -> bool:
        return (
            self.max_abs_A_vs_jacobian <= tol_exact
            and self.max_abs_B_vs_jacobian <= tol_exact
            and self.max_abs_F_at_zero <= tol_exact
            and self.max_abs_A_vs_fd <= tol_fd
            and self.max_abs_B_vs_fd <= tol_fd
        )


def exact_dynamics_jacobians() -> ca.Function:
    """casadi.jacobian of the exact error dynamics F w.r.t. xi and du, and F itself:
    ``(xi, du, R_r, v_r, a_r, f_r, w_r, m, D, g) -> (dF/dxi, dF/ddu, F)``."""
    xi = ca.SX.sym("xi", 9)
    du = ca.SX.sym("du", 4)
    R_r = ca.SX.sym("R_r", 3, 3)
    v_r, a_r, w_r = ca.SX.sym("v_r", 3), ca.SX.sym("a_r", 3), ca.SX.sym("w_r", 3)
    f_r, m, g = ca.SX.sym("f_r"), ca.SX.sym("m"), ca.SX.sym("g")
    D = ca.SX.sym("D", 3, 3)
    F = error.error_dynamics_expr(xi, du, R_r, v_r, a_r, f_r, w_r, m, D, g)
    return ca.Function(
        "exact_dynamics_jacobians",
        [xi, du, R_r, v_r, a_r, f_r, w_r, m, D, g],
        [ca.jacobian(F, xi), ca.jacobian(F, du), F],
    )


def check_stages(stages, params: QuadrotorParams, source: str, fd_eps: float = 1e-6) -> Residuals:
    """Residuals over stages given as dicts with R_r, v_r, a_r, f_r, w_r."""
    jac = exact_dynamics_jacobians()
    D, m, g = params.D, params.mass, params.g
    worst = np.zeros(5)
    for s in stages:
        args = (s["R_r"], s["v_r"], s["a_r"], s["f_r"], s["w_r"], m, D, g)
        A_ad, B_ad, F0 = (np.asarray(x) for x in jac(np.zeros(9), np.zeros(4), *args))
        A, B = error.linearize(s["R_r"], s["v_r"], np.zeros(3), s["f_r"], s["w_r"], m, D)

        def F(xi, du, args=args):
            return error.error_dynamics(xi, du, *args)

        z9, z4 = np.zeros(9), np.zeros(4)
        A_fd = np.column_stack(
            [(F(fd_eps * e, z4) - F(-fd_eps * e, z4)) / (2 * fd_eps) for e in np.eye(9)]
        )
        B_fd = np.column_stack(
            [(F(z9, fd_eps * e) - F(z9, -fd_eps * e)) / (2 * fd_eps) for e in np.eye(4)]
        )
        worst = np.maximum(
            worst,
            [
                np.abs(A - A_ad).max(),
                np.abs(B - B_ad).max(),
                np.abs(A - A_fd).max(),
                np.abs(B - B_fd).max(),
                np.abs(F0).max(),
            ],
        )
    return Residuals(source, len(stages), *(float(x) for x in worst))


def random_stages(params: QuadrotorParams, n: int, seed: int):
    """Seeded random reference stages that are trajectories of the model (a_r from it)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R_r = lie.so3_exp(rng.normal(size=3) * 1.5)
        v_r = rng.normal(size=3) * 2.0
        f_r = params.thrust_min + (params.thrust_max - params.thrust_min) * rng.random()
        w_r = rng.uniform(-1, 1, size=3) * np.asarray(params.rate_max)
        a_r = (
            -params.g * E3
            + f_r * R_r @ E3 / params.mass
            - R_r @ params.D @ R_r.T @ v_r / params.mass
        )
        out.append(dict(R_r=R_r, v_r=v_r, a_r=a_r, f_r=f_r, w_r=w_r))
    return out


def trajectory_stages(name: str, params: QuadrotorParams, n: int):
    """n stages of a named drag-aware trajectory over its duration."""
    from se23gen import reference

    ref = reference.TRAJECTORIES[name](params=params, drag_aware=True)
    out = []
    for t in np.linspace(0.0, ref.duration, n, endpoint=False):
        s = ref.sample(float(t))
        out.append(dict(R_r=s.R, v_r=s.v, a_r=s.a, f_r=s.f, w_r=s.w))
    return out


def run(params: QuadrotorParams, n_random: int = 200, n_per_trajectory: int = 50, seed: int = 0):
    """All residuals: random stages, then each named trajectory."""
    from se23gen import reference

    results = [check_stages(random_stages(params, n_random, seed), params, f"random(seed={seed})")]
    for name in reference.TRAJECTORIES:
        results.append(
            check_stages(trajectory_stages(name, params, n_per_trajectory), params, name)
        )
    return results


def as_dicts(results) -> list[dict]:
    return [asdict(r) | {"ok": r.ok()} for r in results]
