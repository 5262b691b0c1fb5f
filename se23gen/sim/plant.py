"""The simulated plant: the full plant integrated over one control period by a fused RK4 step.

The plant is :func:`se23gen.model.plant_expr` (docs/CONVENTIONS.md "Models"): the
control model with rotor drag D, the rotational dynamics
``J w' = tau - w x J w - E v_b - F w`` and the vehicle's body-rate loop of time
constant ``params.rate_time_constant``, plus an external world-frame force
``f_ext`` (a gust).  There is no ground here; contact belongs to the vehicle
(:mod:`se23gen.sim.vehicle`, the SITL's).

:func:`make_stepper` unrolls ``substeps`` classical RK4 steps of that plant
over one control period ``dt`` (inputs held constant, zero-order hold) into a
single SX ``casadi.Function``::

    step(x[18], u[4], f_ext[3]) -> x_next[18]

and finishes the period with one Newton-Schulz step of the polar
decomposition, ``R <- 1.5 R - 0.5 R R^T R``.  If ``R^T R = I + e`` the step
leaves an error of order ``e^2`` (plus round-off), so the orthonormality drift
does not accumulate: RK4 perturbs R^T R by far less than 1e-12 per period, and
the correction brings it back to round-off every period (tested over 15000
periods with |w| of several rad/s: max |R^T R - I| stays at ~1e-15).  The
correction moves the state by the same tiny amount, so it does not change the
solution at any accuracy that matters (it is part of the reference-integration
test).

Step size.  The rate loop's eigenvalues are about ``-(1/tau_rate + J^-1 F)``;
RK4 is stable on the negative real axis for ``h |lambda| < 2.785`` (2.7 is
used as the limit).  The default number of substeps,
``max(1, ceil(dt / min(1e-3, tau_rate / 2)))``, keeps ``h <= 1 ms`` and
``h / tau_rate <= 0.5``: 2 substeps for dt = 2 ms with tau_rate = 5 ms (h / tau
= 0.2) or 30 ms.  Accuracy: on a rate transient RK4's amplification
``1 + z + z^2/2 + z^3/6 + z^4/24`` differs from ``exp(z)`` by 2.5e-6 at
z = -0.2, so right after a step change of the rate command the body rate is off
by at most ~6e-6 of the step (5 ms loop, default substeps) and by ~4e-9 of it
for a 30 ms loop; smooth motion is integrated to ~1e-10.

Cost.  Calling a CasADi Function with numpy arguments costs ~30-40 us in
casadi 3.8 (almost all of it converting numpy to DM); :class:`PlantStepper`
evaluates the same Function through ``Function.buffer()`` on pre-bound numpy
arrays: ~2.5 us per control period for the default 2 substeps (measured
with casadi 3.8.2; the same Function called with numpy arguments costs ~37 us,
with DM arguments ~11 us, a ``casadi.integrator`` ~20 us (rk) to ~65 us (cvodes)).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from se23gen.exceptions import ConfigError
from se23gen.model import NU, NX_PLANT, QuadrotorParams, pack_state, plant_expr, unpack_state

__all__ = [
    "RK4_STABILITY_LIMIT",
    "PlantStepper",
    "default_substeps",
    "make_stepper",
    "orthonormality_error",
    "stiffness",
]

#: h |lambda| limit used for the RK4 step (the real-axis stability interval is 2.785).
RK4_STABILITY_LIMIT = 2.7
#: Longest RK4 step of the default substep rule (s).
MAX_STEP = 1e-3


def _check_params(field: str, params) -> QuadrotorParams:
    if not isinstance(params, QuadrotorParams):
        raise ConfigError(field, "a se23gen.model.QuadrotorParams", params)
    return params


def _check_dt(field: str, dt) -> float:
    try:
        x = float(dt)
    except (TypeError, ValueError) as exc:
        raise ConfigError(field, "a control period in (0, 1] s", dt) from exc
    if not (math.isfinite(x) and 0.0 < x <= 1.0):
        raise ConfigError(field, "a control period in (0, 1] s", dt)
    return x


def default_substeps(params: QuadrotorParams, dt: float = 0.002) -> int:
    """max(1, ceil(dt / min(1 ms, tau_rate / 2))): RK4 steps per control period."""
    params = _check_params("default_substeps.params", params)
    dt = _check_dt("default_substeps.dt", dt)
    h_max = min(MAX_STEP, 0.5 * params.rate_time_constant)
    # The 1e-9 keeps dt = k * h_max from rounding up to k + 1.
    return max(1, math.ceil(dt / h_max - 1e-9))


@lru_cache(maxsize=64)
def stiffness(params: QuadrotorParams) -> float:
    """Spectral radius (1/s) of the plant's Jacobian at hover: max |lambda| for RK4.

    Dominated by the rate loop, about 1 / tau_rate + |J^-1 F|.
    """
    params = _check_params("stiffness.params", params)
    x = ca.SX.sym("x", NX_PLANT)
    u = ca.SX.sym("u", NU)
    jac = ca.Function("plant_jac", [x, u], [ca.jacobian(plant_expr(x, u, params), x)])
    x0 = np.zeros(NX_PLANT)
    x0[6:15] = np.eye(3).reshape(9)
    u0 = np.array([params.hover_thrust, 0.0, 0.0, 0.0])
    A = np.asarray(jac(x0, u0))
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _rk4(x, u, fe, params: QuadrotorParams, h: float, n: int):
    def f(y):
        return plant_expr(y, u, params, fe)

    for _ in range(n):
        k1 = f(x)
        k2 = f(x + (0.5 * h) * k1)
        k3 = f(x + (0.5 * h) * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def _orthonormalize(x):
    """One Newton-Schulz step of the polar decomposition on R: 1.5 R - 0.5 R R^T R."""
    p, v, R = unpack_state(x)
    R = 1.5 * R - 0.5 * (R @ (R.T @ R))
    return ca.vertcat(pack_state(p, v, R), x[15:18])


@lru_cache(maxsize=64)
def make_stepper(params: QuadrotorParams, dt: float = 0.002, substeps: int | None = None):
    """``casadi.Function`` ``(x[18], u[4], f_ext[3]) -> x_next[18]`` over one period dt.

    ``substeps`` RK4 steps of :func:`se23gen.model.plant_expr` with u and f_ext
    held, then R re-orthonormalised (module docstring).  ``substeps=None`` uses
    :func:`default_substeps`; an explicit value whose step ``dt / substeps``
    exceeds the RK4 stability limit for this plant (``h * stiffness(params) <
    2.7``) is refused.  The Function is SX (no MX, no jit) and cached per
    (params, dt, substeps).
    """
    params = _check_params("make_stepper.params", params)
    dt = _check_dt("make_stepper.dt", dt)
    if substeps is None:
        n = default_substeps(params, dt)
    else:
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)):
            raise ConfigError("make_stepper.substeps", "an integer >= 1 or None", substeps)
        n = int(substeps)
        if n < 1:
            raise ConfigError("make_stepper.substeps", "an integer >= 1 or None", substeps)
    h = dt / n
    lam = stiffness(params)
    if h * lam >= RK4_STABILITY_LIMIT:
        n_min = math.ceil(dt * lam / RK4_STABILITY_LIMIT + 1e-9)
        raise ConfigError(
            "make_stepper.substeps",
            f">= {n_min} (RK4 needs step * |lambda| < {RK4_STABILITY_LIMIT}; "
            f"|lambda| = {lam:.4g} 1/s)",
            substeps,
            f"step {h:.4g} s",
        )
    x = ca.SX.sym("x", NX_PLANT)
    u = ca.SX.sym("u", NU)
    fe = ca.SX.sym("f_ext", 3)
    x_next = _orthonormalize(_rk4(x, u, fe, params, h, n))
    fn = ca.Function(
        "se23_plant_step", [x, u, fe], [x_next], ["x", "u", "f_ext"], ["x_next"], {"cse": True}
    )
    return fn


class PlantStepper:
    """Fast numpy evaluation of a :func:`make_stepper` Function (~2.5 us per period).

    Evaluates through ``Function.buffer()`` on numpy arrays bound once, so no
    numpy <-> DM conversion happens per call.  ``stepper(x, u, f_ext)`` returns a
    new (18,) array; :meth:`advance` updates :attr:`x` in place (the runner's
    path).  Attributes ``x`` (18,), ``u`` (4,), ``f_ext`` (3,) are the bound
    inputs; ``substeps`` and ``step_size`` describe the RK4 grid.
    """

    def __init__(self, params: QuadrotorParams, dt: float = 0.002, substeps: int | None = None):
        self.params = _check_params("PlantStepper.params", params)
        self.dt = _check_dt("PlantStepper.dt", dt)
        self.substeps = default_substeps(params, self.dt) if substeps is None else int(substeps)
        self.step_size = self.dt / self.substeps
        self.function = make_stepper(params, self.dt, substeps)
        self.x = np.zeros(NX_PLANT)
        self.u = np.zeros(NU)
        self.f_ext = np.zeros(3)
        self._out = np.zeros(NX_PLANT)
        buf, ev = self.function.buffer()
        buf.set_arg(0, memoryview(self.x))
        buf.set_arg(1, memoryview(self.u))
        buf.set_arg(2, memoryview(self.f_ext))
        buf.set_res(0, memoryview(self._out))
        self._buf = buf  # keeps the bound memory alive
        self._eval = ev

    def advance(self) -> np.ndarray:
        """x <- step(x, u, f_ext) in place; returns :attr:`x`."""
        self._eval()
        self.x[:] = self._out
        return self.x

    def __call__(self, x, u, f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
        """x_next (18,) for x (18,), u (4,), f_ext (3,)."""
        self.x[:] = x
        self.u[:] = u
        self.f_ext[:] = f_ext
        self._eval()
        return self._out.copy()


def orthonormality_error(R) -> float:
    """max |R^T R - I| of a (3, 3) matrix or a row-major 9-vector (or a stack of them)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    M = np.einsum("nji,njk->nik", R, R) - np.eye(3)
    return float(np.max(np.abs(M)))
