"""Quadrotor parameters, the control model and the full simulation plant.

The control model is the paper's eqs. (pos-derivative-quad),
(vel-derivative-quad) and (R-derivative-quad)::

    p' = v,   v' = -g e3 + f R e3 / m - R D R^T v / m,   R' = R skew(w)

with inputs u = (f, w): collective thrust in N and body rates in rad/s.

The plant adds eq. (omega-derivative-quad), the rotational dynamics
``J w' = tau - w x J w - E v_b - F w``, driven by the vehicle's body-rate loop
(``rate_loop_torque``): a proportional rate controller with gyroscopic
feed-forward, ``tau = J (w_cmd - w) / tau_rate + w x J w``, so that without
rotational drag the body rates follow their command as a first-order lag of
time constant ``rate_time_constant``; E and F then perturb that loop as they
would a real one.

Both are CasADi functions built from CasADi expressions (one source of truth);
their numeric forms are those functions evaluated on numpy inputs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

import casadi as ca
import numpy as np

from se23gen import validate
from se23gen.exceptions import ConfigError
from se23gen.lie import skew

E3 = np.array([0.0, 0.0, 1.0])

#: Control-model state: [p(3), v(3), R(9, row-major)] = 15, docs/CONVENTIONS.md's state layout.
NX_CONTROL = 15
#: Plant state: the control-model state followed by the body rates w(3).
NX_PLANT = 18
#: Inputs u = (f, w).
NU = 4


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters of a quadrotor, validated at construction.

    Defaults describe a QDrone-class vehicle (about 1 kg, 0.3 m across, 4 rotors).
    Sources, and what was chosen here where no source gives the number:

    * ``mass`` 1.0 kg: the paper's vehicle class; the Quanser QDrone's published
      take-off mass is about 1.1 kg with battery; 1.0 kg is the value the
      ``paper`` scenario fixes.
    * ``inertia`` diag(0.010, 0.0082, 0.0148) kg m^2: chosen here, the order of
      magnitude of published values for 1 kg, 0.3 m quadrotors (uniform-density
      estimate of a 0.3 m X frame with 4 x 0.1 kg motors at 0.15 m); the
      controllers under test do not use J.
    * ``drag`` diag(0.26, 0.28, 0.42) N s/m: rotor-drag coefficients of the
      magnitude identified by Faessler et al. (RA-L 2018) on a 1 kg quadrotor;
      the exact values are chosen here (the paper does not print Cohen et al.'s).
    * ``rot_drag_E`` 0 and ``rot_drag_F`` diag(2e-3, 2e-3, 3e-3) N m s: chosen
      here, small rotational drag so the rate loop is perturbed but stable.
    * ``thrust_min`` 0.5 N (motors idle, never zero in flight) and
      ``thrust_max`` 24.0 N: a thrust-to-weight ratio of about 2.4, typical of
      indoor research quadrotors of this class.
    * ``rate_max`` (3.84, 3.84, 3.49) rad/s: PX4's default acro rate limits,
      MC_ACRO_R_MAX = MC_ACRO_P_MAX = 220 deg/s and MC_ACRO_Y_MAX = 200 deg/s.
    * ``rate_time_constant`` 5 ms: a fast body-rate loop, as the paper's
      simulation assumes; the ``realistic`` scenario uses 30 ms.
    * ``g`` 9.81 m/s^2, as printed in the paper.
    """

    mass: float = 1.0
    inertia: tuple = ((0.010, 0.0, 0.0), (0.0, 0.0082, 0.0), (0.0, 0.0, 0.0148))
    drag: tuple = ((0.26, 0.0, 0.0), (0.0, 0.28, 0.0), (0.0, 0.0, 0.42))
    rot_drag_E: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    rot_drag_F: tuple = ((2e-3, 0.0, 0.0), (0.0, 2e-3, 0.0), (0.0, 0.0, 3e-3))
    thrust_min: float = 0.5
    thrust_max: float = 24.0
    rate_max: tuple = (3.84, 3.84, 3.49)
    rate_time_constant: float = 0.005
    g: float = 9.81

    def __post_init__(self) -> None:
        cls = "QuadrotorParams"
        s = object.__setattr__
        s(self, "mass", validate.positive(f"{cls}.mass", self.mass, 1000.0, unit="kg"))
        J = validate.matrix3(f"{cls}.inertia", self.inertia)
        Jn = np.array(J)
        if not np.allclose(Jn, Jn.T, rtol=0, atol=1e-12) or np.min(np.linalg.eigvalsh(Jn)) <= 0:
            raise ConfigError(f"{cls}.inertia", "a symmetric positive definite matrix (kg m^2)", J)
        s(self, "inertia", J)
        D = validate.matrix3(f"{cls}.drag", self.drag, diagonal_only=True)
        if min(D[0][0], D[1][1], D[2][2]) < 0:
            raise ConfigError(f"{cls}.drag", "diagonal entries >= 0 N s/m", D)
        s(self, "drag", D)
        s(self, "rot_drag_E", validate.matrix3(f"{cls}.rot_drag_E", self.rot_drag_E))
        F = validate.matrix3(f"{cls}.rot_drag_F", self.rot_drag_F)
        Fn = np.array(F)
        if np.min(np.linalg.eigvalsh(0.5 * (Fn + Fn.T))) < 0:
            raise ConfigError(f"{cls}.rot_drag_F", "a positive semidefinite matrix (N m s)", F)
        s(self, "rot_drag_F", F)
        g = validate.positive(f"{cls}.g", self.g, 100.0, unit="m/s^2")
        s(self, "g", g)
        fmin = validate.number(f"{cls}.thrust_min", self.thrust_min, 0.0, 1e6, unit="N")
        fmax = validate.positive(f"{cls}.thrust_max", self.thrust_max, 1e6, unit="N")
        if not fmin < self.mass * g < fmax:
            raise ConfigError(
                f"{cls}.thrust_max",
                f"thrust_min < mass * g = {self.mass * g:.4g} N < thrust_max",
                (fmin, fmax),
                "the vehicle must be able to hover",
            )
        s(self, "thrust_min", fmin)
        s(self, "thrust_max", fmax)
        rm = validate.vector(
            f"{cls}.rate_max",
            self.rate_max,
            3,
            broadcast=True,
            allowed="3 per-axis limits (or one for all) in (0, 100] rad/s",
        )
        for i, r in enumerate(rm):
            validate.positive(f"{cls}.rate_max[{i}]", r, 100.0, unit="rad/s")
        s(self, "rate_max", rm)
        s(
            self,
            "rate_time_constant",
            validate.positive(f"{cls}.rate_time_constant", self.rate_time_constant, 1.0, unit="s"),
        )

    # Matrix views (numpy copies; the dataclass itself stays hashable and frozen).
    @property
    def J(self) -> np.ndarray:
        return np.array(self.inertia)

    @property
    def D(self) -> np.ndarray:
        return np.array(self.drag)

    @property
    def E(self) -> np.ndarray:
        return np.array(self.rot_drag_E)

    @property
    def F(self) -> np.ndarray:
        return np.array(self.rot_drag_F)

    @property
    def hover_thrust(self) -> float:
        return self.mass * self.g

    def replace(self, **changes: Any) -> QuadrotorParams:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): the form hashed by codegen."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))


# --------------------------------------------------------------------------------------
# Dynamics as CasADi expressions
# --------------------------------------------------------------------------------------


def unpack_state(x):
    """(p, v, R) of a 15- (or 18-) element state column, R read row-major."""
    p = x[0:3]
    v = x[3:6]
    R = ca.reshape(x[6:15], 3, 3).T  # CasADi reshapes column-major
    return p, v, R


def pack_state(p, v, R):
    """Inverse of :func:`unpack_state` for CasADi expressions."""
    return ca.vertcat(p, v, ca.reshape(R.T, 9, 1))


def translational_accel(R, v, f, mass, D, g):
    """v' of the control model: -g e3 + f R e3 / m - R D R^T v / m."""
    e3 = ca.DM(E3)
    return -g * e3 + f * (R @ e3) / mass - (R @ (D @ (R.T @ v))) / mass


def control_model_expr(x, u, mass, D, g):
    """x' of the control model (15 states) for u = (f, w)."""
    p, v, R = unpack_state(x)
    f = u[0]
    w = u[1:4]
    dp = v
    dv = translational_accel(R, v, f, mass, D, g)
    dR = R @ skew(w)
    return pack_state(dp, dv, dR)


def rate_loop_torque(w, w_cmd, J, tau_rate):
    """The vehicle's body-rate loop: tau = J (w_cmd - w) / tau_rate + w x J w."""
    return (J @ (w_cmd - w)) / tau_rate + ca.cross(w, J @ w)


def plant_expr(x, u, params: QuadrotorParams, f_ext=None):
    """x' of the full plant (18 states: control state and w) for u = (f, w_cmd).

    ``f_ext`` is an external force in the world frame (N), e.g. a wind gust.
    """
    p, v, R = unpack_state(x)
    w = x[15:18]
    f = u[0]
    w_cmd = u[1:4]
    D = ca.DM(params.D)
    J = ca.DM(params.J)
    dv = translational_accel(R, v, f, params.mass, D, params.g)
    if f_ext is not None:
        dv = dv + f_ext / params.mass
    v_body = R.T @ v
    tau = rate_loop_torque(w, w_cmd, J, params.rate_time_constant)
    dw = ca.solve(J, tau - ca.cross(w, J @ w) - ca.DM(params.E) @ v_body - ca.DM(params.F) @ w)
    return ca.vertcat(pack_state(v, dv, R @ skew(w)), dw)


@cache
def control_model_function() -> ca.Function:
    """CasADi Function ``control_model(x[15], u[4], mass, D[3x3], g) -> xdot[15]``."""
    x = ca.SX.sym("x", NX_CONTROL)
    u = ca.SX.sym("u", NU)
    m = ca.SX.sym("mass")
    D = ca.SX.sym("D", 3, 3)
    g = ca.SX.sym("g")
    return ca.Function(
        "control_model",
        [x, u, m, D, g],
        [control_model_expr(x, u, m, D, g)],
        ["x", "u", "mass", "D", "g"],
        ["xdot"],
    )


@lru_cache(maxsize=64)
def plant_function(params: QuadrotorParams) -> ca.Function:
    """CasADi Function ``plant(x[18], u[4], f_ext[3]) -> xdot[18]`` for fixed params."""
    x = ca.SX.sym("x", NX_PLANT)
    u = ca.SX.sym("u", NU)
    fe = ca.SX.sym("f_ext", 3)
    return ca.Function(
        "plant", [x, u, fe], [plant_expr(x, u, params, fe)], ["x", "u", "f_ext"], ["xdot"]
    )


def state_vector(p, v, R) -> np.ndarray:
    """Numeric 15-state [p, v, R row-major] from numpy parts."""
    return np.concatenate(
        [
            np.asarray(p, float).reshape(3),
            np.asarray(v, float).reshape(3),
            np.asarray(R, float).reshape(9),
        ]
    )


def state_parts(x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p, v, R) numpy views of a numeric 15- or 18-state."""
    x = np.asarray(x, float)
    return x[0:3], x[3:6], x[6:15].reshape(3, 3)


def control_model(x, u, params: QuadrotorParams, drag=None) -> np.ndarray:
    """Numeric control-model derivative (15,) from the CasADi function."""
    D = params.D if drag is None else np.asarray(drag, float)
    out = control_model_function()(x, u, params.mass, D, params.g)
    return np.asarray(out).reshape(NX_CONTROL)


def plant(x, u, params: QuadrotorParams, f_ext=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Numeric plant derivative (18,) from the CasADi function."""
    return np.asarray(plant_function(params)(x, u, f_ext)).reshape(NX_PLANT)
