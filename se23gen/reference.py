"""Flat-output reference trajectories: step I of the paper's controller.

The paper's step I is "compute v_r, R_r, f_r, w_r following Cohen et al.": the
reference state and inputs of the control model (docs/CONVENTIONS.md)::

    p' = v,   v' = -g e3 + f R e3 / m - R D R^T v / m,   R' = R skew(w)

from the flat outputs of the quadrotor, the position p_r(t) and the yaw
psi(t).  This module builds them with the differential flatness of quadrotors
with rotor drag (M. Faessler, A. Franchi, D. Scaramuzza, "Differential
Flatness of Quadrotor Dynamics Subject to Rotor Drag for Accurate Tracking of
High-Speed Trajectories", IEEE RA-L 3(2), 2018).

Flat outputs are CasADi SX expressions of a scalar symbol t; every derivative
is CasADi algorithmic differentiation (``ca.jacobian(expr, t)``), never a
hand-written formula: v = p', a = p'', jerk, snap.  With the heading vectors
x_c = (cos psi, sin psi, 0) and y_c = (-sin psi, cos psi, 0):

* drag-free (D = 0, the default; the paper's mismatch setting, in which the
  controller's reference and its A, B ignore drag)::

      z_b = (a + g e3) / |a + g e3|
      x_b = (y_c x z_b) / |.|,   y_b = z_b x x_b,   f_r = m z_b . (a + g e3)

* drag-aware (``drag_aware=True``, D = diag(dx, dy, dz) of the params).
  Projecting m a = -m g e3 + f z_b - R D R^T v on x_b, y_b and z_b gives
  x_b . alpha = 0, y_b . beta = 0 and f_r, with alpha = a + g e3 + (dx/m) v and
  beta = a + g e3 + (dy/m) v::

      x_b = (y_c x alpha) / |.|,   y_b = (beta x x_b) / |.|,   z_b = x_b x y_b
      f_r = z_b . (m (a + g e3)) + dz (z_b . v)

  With D = 0 this is the drag-free map.

R_r = [x_b y_b z_b] (columns, body -> world), w_r = vee(R_r^T dR_r/dt) with
dR_r/dt by AD of the nine entries of R_r, and w_r_dot by AD of w_r.  Each
trajectory is compiled once into a ``casadi.Function`` of t (see
:meth:`Reference.function`); sampling evaluates it, and batches of samples use
``Function.map``.

Reference stages follow docs/CONVENTIONS.md: [p_r(3), v_r(3), R_r(9, row-major),
f_r, w_r(3)] = 19 float64 values, and a window is stage-major.

Feasibility: by default every trajectory is sampled densely over its duration
and refused (:class:`~se23gen.exceptions.TrajectoryError`) when a sample is not
finite, when the thrust needed by an upright vehicle would be negative (f_r <= 0,
or a vertical thrust component f_r (R_r)_33 <= 0: the flatness map would
otherwise turn the vehicle upside down, e.g. for a_z < -g), when the body x
axis would pitch past the vertical (x_b . x_c <= 0), when f_r > thrust_max, or
when a body-rate component exceeds rate_max.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from se23gen import validate
from se23gen.exceptions import ConfigError, TrajectoryError
from se23gen.lie import so3_vee
from se23gen.model import QuadrotorParams

__all__ = [
    "STAGE_SIZE",
    "TRAJECTORIES",
    "RefSample",
    "Reference",
    "circle",
    "helix",
    "hover",
    "lemniscate",
    "minimum_snap_coefficients",
    "snap_cost",
    "waypoints",
]

#: Length of one reference stage: [p(3), v(3), R(9, row-major), f, w(3)].
STAGE_SIZE = 19
#: Samples of the feasibility check over a trajectory's duration.
CHECK_SAMPLES = 2000
#: Outputs of :meth:`Reference.function`, in order, with their sizes.
OUTPUTS = (
    ("p", 3),
    ("v", 3),
    ("a", 3),
    ("jerk", 3),
    ("snap", 3),
    ("R", 9),
    ("f", 1),
    ("w", 3),
    ("w_dot", 3),
    ("psi", 1),
)
_OFFSETS = {}
_n = 0
for _name, _size in OUTPUTS:
    _OFFSETS[_name] = (_n, _n + _size)
    _n += _size
_NOUT = _n
del _n, _name, _size

_E3 = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RefSample:
    """The reference at one time: flat outputs, their derivatives, state and inputs.

    All arrays are read-only numpy float64: p, v, a, jerk, snap, w, w_dot (3,),
    R (3, 3) body -> world; f (N), psi (rad) and t (s) are floats.
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    R: np.ndarray
    f: float
    w: np.ndarray
    w_dot: np.ndarray
    psi: float

    def stage(self) -> np.ndarray:
        """The (19,) reference stage [p, v, R row-major, f, w] of docs/CONVENTIONS.md."""
        return np.concatenate([self.p, self.v, self.R.reshape(9), [self.f], self.w])

    def state(self) -> np.ndarray:
        """The (15,) control-model state [p, v, R row-major]."""
        return np.concatenate([self.p, self.v, self.R.reshape(9)])

    def input(self) -> np.ndarray:
        """The (4,) reference input u_r = (f_r, w_r)."""
        return np.concatenate([[self.f], self.w])


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


def _sample_from_row(t: float, row: np.ndarray) -> RefSample:
    def part(name):
        lo, hi = _OFFSETS[name]
        return row[lo:hi]

    return RefSample(
        t=float(t),
        p=_readonly(part("p")),
        v=_readonly(part("v")),
        a=_readonly(part("a")),
        jerk=_readonly(part("jerk")),
        snap=_readonly(part("snap")),
        R=_readonly(part("R").reshape(3, 3)),
        f=float(part("f")[0]),
        w=_readonly(part("w")),
        w_dot=_readonly(part("w_dot")),
        psi=float(part("psi")[0]),
    )


# --------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------


def _finite(field: str, value: Any, unit: str) -> float:
    return validate.number(field, value, unit=unit, error=TrajectoryError)


def _positive(field: str, value: Any, unit: str) -> float:
    return validate.number(field, value, 0.0, lo_open=True, unit=unit, error=TrajectoryError)


def _finite_vector(field: str, value: Any, n: int, unit: str) -> np.ndarray:
    return np.array(validate.vector(field, value, n, unit=unit, error=TrajectoryError))


def _params(field: str, params: Any) -> QuadrotorParams:
    if params is None:
        return QuadrotorParams()
    if not isinstance(params, QuadrotorParams):
        raise TrajectoryError(field, "a QuadrotorParams or None", params)
    return params


def _yaw_mode(field: str, yaw: Any, modes: tuple[str, ...]):
    """'constant' -> 0.0, a mode string -> itself, a number -> float."""
    allowed = " | ".join(f'"{m}"' for m in ("constant", *modes)) + " | a finite angle (rad)"
    if isinstance(yaw, str):
        if yaw == "constant":
            return 0.0
        if yaw in modes:
            return yaw
        raise TrajectoryError(field, allowed, yaw)
    return validate.number(field, yaw, allowed=allowed, error=TrajectoryError)


# --------------------------------------------------------------------------------------
# Flatness map (symbolic)
# --------------------------------------------------------------------------------------


def _dt(expr, t):
    return ca.densify(ca.jacobian(expr, t))


def _unit(x):
    return x / ca.norm_2(x)


def _flat_map(t, p, psi, mass: float, g: float, D: np.ndarray, drag_aware: bool) -> dict:
    """Attitude, inputs and derivatives of the flat outputs (p, psi), all SX of t."""
    v = _dt(p, t)
    a = _dt(v, t)
    jerk = _dt(a, t)
    snap = _dt(jerk, t)
    e3 = ca.DM(_E3)
    acc = a + g * e3
    yc = ca.vertcat(-ca.sin(psi), ca.cos(psi), 0.0)
    if drag_aware:
        dx, dy, dz = float(D[0, 0]), float(D[1, 1]), float(D[2, 2])
        alpha = acc + (dx / mass) * v
        beta = acc + (dy / mass) * v
        xb = _unit(ca.cross(yc, alpha))
        yb = _unit(ca.cross(beta, xb))
        zb = ca.cross(xb, yb)
        f = mass * ca.dot(zb, acc) + dz * ca.dot(zb, v)
    else:
        zb = _unit(acc)
        xb = _unit(ca.cross(yc, zb))
        yb = ca.cross(zb, xb)
        f = mass * ca.dot(zb, acc)
    R = ca.horzcat(xb, yb, zb)
    R_vec = ca.reshape(R.T, 9, 1)  # row-major (CasADi reshapes column-major)
    R_dot = ca.reshape(_dt(R_vec, t), 3, 3).T
    w = so3_vee(R.T @ R_dot)
    w_dot = _dt(w, t)
    return {
        "p": ca.densify(p),
        "v": v,
        "a": a,
        "jerk": jerk,
        "snap": snap,
        "R": R,
        "R_vec": R_vec,
        "f": f,
        "w": w,
        "w_dot": w_dot,
        "psi": ca.densify(psi),
    }


def _as_sx_column(field: str, expr: Any, n: int) -> ca.SX:
    if isinstance(expr, (list, tuple)) and any(isinstance(e, ca.SX) for e in expr):
        expr = ca.vertcat(*expr)
    if isinstance(expr, (int, float, np.ndarray, list, tuple, ca.DM)):
        try:
            expr = ca.SX(ca.DM(np.asarray(expr, dtype=float).reshape(-1, 1)))
        except (TypeError, ValueError) as exc:
            raise TrajectoryError(field, f"a {n}x1 CasADi SX expression of t", expr) from exc
    if not isinstance(expr, ca.SX):
        raise TrajectoryError(field, f"a {n}x1 CasADi SX expression of t", type(expr).__name__)
    if expr.shape == (1, n):
        expr = expr.T
    if expr.shape != (n, 1):
        raise TrajectoryError(
            field, f"a {n}x1 CasADi SX expression of t", expr, f"shape {expr.shape}"
        )
    return expr


def _function_name(name: str) -> str:
    s = re.sub(r"[^0-9A-Za-z_]", "_", name)
    if not s or not (s[0].isalpha()):
        s = "r_" + s
    return "ref_" + s


# --------------------------------------------------------------------------------------
# Reference
# --------------------------------------------------------------------------------------


class Reference:
    """A reference trajectory from flat outputs, compiled to CasADi Functions of t.

    Attributes:
        name: short name, e.g. ``"circle"``; also names its CasADi Function.
        duration: natural length in s (one period, or the waypoint span).
        start: time of its beginning in s (0, or the first waypoint time); the
            feasibility check covers [start, start + duration].  The expressions
            are defined for every t (periodic ones continue, waypoints hold).
        params: the vehicle parameters used for m, g and the limits.
        drag_aware: whether the reference includes rotor drag (then D = params.D,
            otherwise D = 0 regardless of params).
    """

    def __init__(
        self,
        name: str,
        t_sym: ca.SX,
        exprs: dict,
        *,
        duration: float,
        start: float,
        params: QuadrotorParams,
        drag_aware: bool,
    ) -> None:
        self.name = name
        self.duration = float(duration)
        self.start = float(start)
        self.params = params
        self.drag_aware = bool(drag_aware)
        self._t = t_sym
        self._exprs = exprs
        outs = [exprs[k] if k != "R" else exprs["R_vec"] for k, _ in OUTPUTS]
        self._fn = ca.Function(_function_name(name), [t_sym], outs, ["t"], [k for k, _ in OUTPUTS])
        self._all = ca.Function(_function_name(name) + "_all", [t_sym], [ca.vertcat(*outs)])
        stage = ca.vertcat(exprs["p"], exprs["v"], exprs["R_vec"], exprs["f"], exprs["w"])
        self._stage = ca.Function(_function_name(name) + "_stage", [t_sym], [stage])
        self._maps: dict = {}

    # ---- construction ------------------------------------------------------------

    @classmethod
    def from_flat_outputs(
        cls,
        name: str,
        t_sym: ca.SX,
        p_expr: Any,
        psi_expr: Any,
        *,
        duration: float,
        params: QuadrotorParams | None = None,
        drag_aware: bool = False,
        check: bool = True,
        start: float = 0.0,
        field: str | None = None,
        field_value: Any = None,
    ) -> Reference:
        """Build a reference from p_r(t) (3x1 SX, or 3 SX/numbers) and psi(t) (scalar).

        ``field`` and ``field_value`` name the input blamed when the feasibility
        check fails (default: ``name`` and "flat outputs"); ``start`` is where the
        checked interval begins.
        """
        if not isinstance(name, str) or not name:
            raise TrajectoryError("Reference.name", "a non-empty string", name)
        if not (isinstance(t_sym, ca.SX) and t_sym.shape == (1, 1) and t_sym.is_symbolic()):
            raise TrajectoryError(f"{name}.t_sym", "a scalar CasADi SX symbol", t_sym)
        p = _as_sx_column(f"{name}.p_expr", p_expr, 3)
        psi = _as_sx_column(f"{name}.psi_expr", psi_expr, 1)
        for fname, e in ((f"{name}.p_expr", p), (f"{name}.psi_expr", psi)):
            others = [s for s in ca.symvar(e) if not ca.is_equal(s, t_sym)]
            if others:
                raise TrajectoryError(
                    fname, "an expression of t only", [str(s) for s in others], "free symbols"
                )
        duration = _positive(f"{name}.duration", duration, "s")
        start = _finite(f"{name}.start", start, "s")
        params = _params(f"{name}.params", params)
        if not isinstance(drag_aware, (bool, np.bool_)):
            raise TrajectoryError(f"{name}.drag_aware", "True or False", drag_aware)
        D = params.D if drag_aware else np.zeros((3, 3))
        exprs = _flat_map(t_sym, p, psi, params.mass, params.g, D, bool(drag_aware))
        ref = cls(
            name,
            t_sym,
            exprs,
            duration=duration,
            start=start,
            params=params,
            drag_aware=bool(drag_aware),
        )
        if check:
            ref.check(field=field, value=field_value)
        return ref

    # ---- evaluation --------------------------------------------------------------

    @property
    def drag(self) -> np.ndarray:
        """The D the reference is an exact trajectory for: params.D if drag-aware, else 0."""
        return self.params.D if self.drag_aware else np.zeros((3, 3))

    @property
    def end(self) -> float:
        return self.start + self.duration

    def function(self) -> ca.Function:
        """CasADi Function of t with outputs p, v, a, jerk, snap, R (9, row-major), f,
        w, w_dot, psi (in that order and with those names)."""
        return self._fn

    def stage_function(self) -> ca.Function:
        """CasADi Function of t returning the (19, 1) stage [p, v, R row-major, f, w]."""
        return self._stage

    def expressions(self) -> tuple[ca.SX, dict]:
        """(t, {name: SX}) with p, v, a, jerk, snap, R (3x3), f, w, w_dot, psi."""
        keys = ("p", "v", "a", "jerk", "snap", "R", "f", "w", "w_dot", "psi")
        return self._t, {k: self._exprs[k] for k in keys}

    def _mapped(self, fn: ca.Function, n: int) -> ca.Function:
        key = (fn.name(), n)
        m = self._maps.get(key)
        if m is None:
            if len(self._maps) > 16:
                self._maps.clear()
            m = fn.map(n)
            self._maps[key] = m
        return m

    @staticmethod
    def _times(times: Any) -> np.ndarray:
        ts = np.asarray(times, dtype=float).reshape(-1)
        if not np.all(np.isfinite(ts)):
            raise TrajectoryError("Reference.times", "finite times (s)", times)
        return ts

    def sample(self, t: float) -> RefSample:
        """The reference at time t (s)."""
        t = _finite("Reference.sample.t", t, "s")
        row = np.asarray(self._all(t), dtype=float).reshape(_NOUT)
        return _sample_from_row(t, row)

    def samples(self, times: Any) -> list[RefSample]:
        """Samples at many times (one vectorised evaluation)."""
        ts = self._times(times)
        if ts.size == 0:
            return []
        rows = self._evaluate_all(ts)
        return [_sample_from_row(t, r) for t, r in zip(ts, rows, strict=True)]

    def _evaluate_all(self, ts: np.ndarray) -> np.ndarray:
        out = self._mapped(self._all, ts.size)(ts.reshape(1, -1))
        return np.asarray(out, dtype=float).reshape(_NOUT, ts.size).T

    def stages(self, times: Any) -> np.ndarray:
        """(len(times), 19) stages [p, v, R row-major, f, w], float64, stage-major."""
        ts = self._times(times)
        if ts.size == 0:
            return np.zeros((0, STAGE_SIZE))
        out = self._mapped(self._stage, ts.size)(ts.reshape(1, -1))
        return np.asarray(out, dtype=float).reshape(STAGE_SIZE, ts.size).T.copy()

    def window(self, t0: float, n_stages: int, h: float) -> np.ndarray:
        """(n_stages, 19) stages at t0 + k h, k = 0 .. n_stages - 1."""
        t0 = _finite("Reference.window.t0", t0, "s")
        h = _positive("Reference.window.h", h, "s")
        if isinstance(n_stages, bool) or int(n_stages) != n_stages or n_stages < 1:
            raise TrajectoryError("Reference.window.n_stages", "an integer >= 1", n_stages)
        return self.stages(t0 + h * np.arange(int(n_stages)))

    # ---- feasibility -------------------------------------------------------------

    def check(self, n: int = CHECK_SAMPLES, *, field: str | None = None, value: Any = None) -> None:
        """Sample [start, end] at n points; raise TrajectoryError if infeasible.

        The error names ``field`` (default: the trajectory's name) with ``value``
        (default: "flat outputs"), the violated limit, the time and the value there.
        """
        if field is None:
            field, value = self.name, "flat outputs" if value is None else value

        def fail(allowed: str, detail: str):
            raise TrajectoryError(field, allowed, value, f"{self.name}: {detail}")

        pr = self.params
        ts = np.linspace(self.start, self.end, int(n))
        rows = self._evaluate_all(ts)

        def col(name):
            lo, hi = _OFFSETS[name]
            return rows[:, lo:hi]

        bad = ~np.all(np.isfinite(rows), axis=1)
        if np.any(bad):
            k = int(np.argmax(bad))
            fail(
                "a trajectory with finite references everywhere",
                f"non-finite reference at t = {ts[k]:.6g} s (singular attitude: "
                "a + g e3 = 0 (free fall) or the thrust axis along the yaw's y_c)",
            )
        f = col("f")[:, 0]
        R = col("R").reshape(-1, 3, 3)
        psi = col("psi")[:, 0]
        f_vertical = f * R[:, 2, 2]
        k = int(np.argmin(np.minimum(f, f_vertical)))
        if f[k] <= 0.0 or f_vertical[k] <= 0.0:
            fail(
                "a trajectory with f_r > 0 and upright attitude (a_z > -g)",
                f"thrust would be negative at t = {ts[k]:.6g} s "
                f"(f_r = {f[k]:.6g} N, vertical thrust f_r R33 = {f_vertical[k]:.6g} N, "
                f"a_z = {col('a')[k, 2]:.6g} m/s^2)",
            )
        heading = R[:, 0, 0] * np.cos(psi) + R[:, 1, 0] * np.sin(psi)
        k = int(np.argmin(heading))
        if heading[k] <= 0.0:
            fail(
                "a trajectory whose body x axis stays on the yaw side (pitch < 90 deg)",
                f"the body x axis would pitch past the vertical at "
                f"t = {ts[k]:.6g} s (x_b . x_c = {heading[k]:.6g})",
            )
        k = int(np.argmax(f))
        if f[k] > pr.thrust_max:
            fail(
                f"f_r <= thrust_max = {pr.thrust_max:g} N",
                f"thrust above thrust_max at t = {ts[k]:.6g} s (f_r = {f[k]:.6g} N)",
            )
        w = col("w")
        ratio = np.abs(w) / np.asarray(pr.rate_max)
        k, i = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        if ratio[k, i] > 1.0:
            axis = "xyz"[i]
            fail(
                f"|w_r[{i}]| <= rate_max[{i}] = {pr.rate_max[i]:g} rad/s",
                f"body rate w_{axis} above rate_max at t = {ts[k]:.6g} s "
                f"(w_r = {w[k, i]:.6g} rad/s)",
            )

    def __repr__(self) -> str:
        return (
            f"Reference(name={self.name!r}, start={self.start:g}, duration={self.duration:g}, "
            f"drag_aware={self.drag_aware})"
        )


# --------------------------------------------------------------------------------------
# Minimum-snap polynomials
# --------------------------------------------------------------------------------------

_DEG = 7
_NC = _DEG + 1


def _falling(k: int, r: int) -> float:
    """k! / (k - r)! (0 for r > k)."""
    if r > k:
        return 0.0
    out = 1.0
    for i in range(r):
        out *= k - i
    return out


def _deriv_row(tau: float, r: int) -> np.ndarray:
    """Row c -> d^r/dtau^r sum_k c_k tau^k at tau."""
    return np.array([_falling(k, r) * tau ** (k - r) if k >= r else 0.0 for k in range(_NC)])


def _snap_hessian() -> np.ndarray:
    """Q with int_0^1 (d^4/dtau^4 sum c_k tau^k)^2 dtau = c^T Q c."""
    Q = np.zeros((_NC, _NC))
    for k in range(4, _NC):
        for m in range(4, _NC):
            Q[k, m] = _falling(k, 4) * _falling(m, 4) / (k + m - 7)
    return Q


def snap_cost(times: Any, coeffs: Any) -> float:
    """int (d^4 x/dt^4)^2 dt of a piecewise polynomial in normalised segment time.

    Segment i spans [times[i], times[i+1]] with T_i = times[i+1] - times[i] and
    x(t) = sum_k coeffs[i, k] tau^k, tau = (t - times[i]) / T_i; its cost is
    T_i^-7 c_i^T Q c_i.
    """
    ts = np.asarray(times, dtype=float)
    c = np.asarray(coeffs, dtype=float)
    Q = _snap_hessian()
    T = np.diff(ts)
    return float(sum(T[i] ** -7 * c[i] @ Q @ c[i] for i in range(len(T))))


def minimum_snap_coefficients(times: Any, values: Any) -> np.ndarray:
    """Minimum-snap piecewise degree-7 polynomial through (times[i], values[i]).

    Returns coeffs (M, 8), M = len(times) - 1, in normalised segment time
    tau = (t - times[i]) / T_i in [0, 1] (for conditioning): segment i is
    sum_k coeffs[i, k] tau^k, and d^r/dt^r = T_i^-r d^r/dtau^r.

    The QP, in the stacked coefficients c (8 M unknowns)::

        minimise   sum_i T_i^-7 c_i^T Q c_i        (= int snap^2 dt)
        subject to c_i(0) = x_i,  c_i(1) = x_{i+1}                  (2 M rows)
                   x', x'', x''' = 0 at both ends                   (6 rows)
                   x^(r) continuous at interior knots, r = 1..6     (6 (M - 1) rows)

    solved through its KKT system [[2 H, A^T], [A, 0]] [c; lambda] = [0; b]
    (H scaled to unit size, which leaves the minimiser unchanged, and every
    row of A scaled to unit max-norm; the solution is accepted when its
    backward error |A c - b| / (|A| |c| + |b|) is below 1e-10).  These 8 M constraints make A square
    and invertible, so the feasible set is a single point: the C^6 septic spline
    is the minimiser of int snap^2 over all C^3 interpolants with these end
    conditions (its Euler-Lagrange optimality conditions are exactly the
    continuity of derivatives 4..6), which is why imposing 1..6 is consistent.
    """
    ts = np.asarray(times, dtype=float).reshape(-1)
    xs = np.asarray(values, dtype=float).reshape(-1)
    if ts.size < 2 or ts.size != xs.size:
        raise ValueError("need at least 2 times and one value per time")
    T = np.diff(ts)
    if np.any(T <= 0):
        raise ValueError("times must be strictly increasing")
    M = T.size
    n = _NC * M
    rows: list[np.ndarray] = []
    rhs: list[float] = []

    def add(entries, value):
        row = np.zeros(n)
        for seg, vec in entries:
            row[seg * _NC : (seg + 1) * _NC] += vec
        rows.append(row)
        rhs.append(value)

    for i in range(M):
        add([(i, _deriv_row(0.0, 0))], xs[i])
        add([(i, _deriv_row(1.0, 0))], xs[i + 1])
    for r in (1, 2, 3):
        add([(0, _deriv_row(0.0, r))], 0.0)
        add([(M - 1, _deriv_row(1.0, r))], 0.0)
    for i in range(1, M):
        Tl, Tr = T[i - 1], T[i]
        for r in range(1, 7):
            # Tl^-r D_r c_{i-1}(1) - Tr^-r D_r c_i(0) = 0  (t-derivatives agree)
            add([(i - 1, Tl**-r * _deriv_row(1.0, r)), (i, -(Tr**-r) * _deriv_row(0.0, r))], 0.0)
    A = np.array(rows)
    b = np.array(rhs)
    row_scale = np.max(np.abs(A), axis=1)
    A /= row_scale[:, None]
    b /= row_scale
    Q = _snap_hessian()
    H = np.zeros((n, n))
    for i in range(M):
        H[i * _NC : (i + 1) * _NC, i * _NC : (i + 1) * _NC] = T[i] ** -7 * Q
    H /= np.max(np.abs(H))
    m = A.shape[0]
    K = np.block([[2.0 * H, A.T], [A, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([np.zeros(n), b]))
    c = sol[:n]
    if not np.all(np.isfinite(c)):
        raise ValueError("minimum-snap KKT system is singular")
    backward = np.linalg.norm(A @ c - b) / (
        np.linalg.norm(A, 2) * np.linalg.norm(c) + np.linalg.norm(b) + 1e-300
    )
    if backward > 1e-10:
        raise ValueError(
            f"minimum-snap KKT system is ill-conditioned (backward error {backward:.1e})"
        )
    return c.reshape(M, _NC)


def _piecewise_expr(t: ca.SX, times: np.ndarray, coeffs: np.ndarray) -> ca.SX:
    """Nested if_else over segments; before/after the span it holds the end values."""
    M = coeffs.shape[0]
    T = np.diff(times)
    first = float(coeffs[0, 0])
    last = float(np.sum(coeffs[-1]))
    out = ca.SX(last)
    for i in reversed(range(M)):
        tau = (t - float(times[i])) / float(T[i])
        poly = ca.SX(float(coeffs[i, -1]))
        for c in reversed(coeffs[i, :-1]):
            poly = poly * tau + float(c)
        cond = t <= float(times[i + 1]) if i == M - 1 else t < float(times[i + 1])
        out = ca.if_else(cond, poly, out)
    return ca.if_else(t < float(times[0]), ca.SX(first), out)


# --------------------------------------------------------------------------------------
# Trajectory generators
# --------------------------------------------------------------------------------------


def hover(
    position=(0.0, 0.0, 1.0),
    yaw: float = 0.0,
    *,
    duration: float = 30.0,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Hold a position and yaw: f_r = m g, R_r = Rz(yaw), w_r = 0."""
    pos = _finite_vector("hover.position", position, 3, "m")
    yaw = _finite("hover.yaw", yaw, "rad")
    duration = _positive("hover.duration", duration, "s")
    t = ca.SX.sym("t")
    p = ca.SX(ca.DM(pos)) + 0.0 * t
    return Reference.from_flat_outputs(
        "hover",
        t,
        p,
        ca.SX(yaw),
        duration=duration,
        params=params,
        drag_aware=drag_aware,
        field="hover.position",
        field_value=tuple(float(x) for x in pos),
    )


def _circle_common(kind: str, radius, period, height, center, phase):
    r = _positive(f"{kind}.radius", radius, "m")
    T = _positive(f"{kind}.period", period, "s")
    h = _finite(f"{kind}.height", height, "m")
    c = _finite_vector(f"{kind}.center", center, 2, "m")
    ph = _finite(f"{kind}.phase", phase, "rad")
    return r, T, h, c, ph


def circle(
    radius: float = 1.0,
    period: float = 30.0,
    height: float = 1.0,
    *,
    center=(0.0, 0.0),
    yaw="constant",
    phase: float = 0.0,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Horizontal circle, counter-clockwise: p = c + r (cos th, sin th), z = height,
    th = 2 pi t / T + phase.

    ``yaw``: "constant" (0), a constant angle in rad, or "tangent" (heading along
    the velocity, psi = th + pi/2, continuous, not wrapped).  Duration: one period.
    """
    r, T, h, c, ph = _circle_common("circle", radius, period, height, center, phase)
    mode = _yaw_mode("circle.yaw", yaw, ("tangent",))
    t = ca.SX.sym("t")
    th = 2.0 * math.pi * t / T + ph
    p = ca.vertcat(c[0] + r * ca.cos(th), c[1] + r * ca.sin(th), h + 0.0 * t)
    psi = th + 0.5 * math.pi if mode == "tangent" else ca.SX(mode)
    return Reference.from_flat_outputs(
        "circle",
        t,
        p,
        psi,
        duration=T,
        params=params,
        drag_aware=drag_aware,
        field="circle.period",
        field_value=T,
    )


def lemniscate(
    half_width: float = 1.0,
    period: float = 30.0,
    height: float = 1.0,
    *,
    center=(0.0, 0.0),
    yaw="constant",
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Figure-8 (lemniscate of Gerono): x = c_x + a sin(2 pi t / T),
    y = c_y + (a / 2) sin(4 pi t / T), z = height; half-width a.

    ``yaw``: "constant" (0) or a constant angle in rad.  Duration: one period.
    """
    a = _positive("lemniscate.half_width", half_width, "m")
    T = _positive("lemniscate.period", period, "s")
    h = _finite("lemniscate.height", height, "m")
    c = _finite_vector("lemniscate.center", center, 2, "m")
    psi0 = _yaw_mode("lemniscate.yaw", yaw, ())
    t = ca.SX.sym("t")
    th = 2.0 * math.pi * t / T
    p = ca.vertcat(c[0] + a * ca.sin(th), c[1] + 0.5 * a * ca.sin(2.0 * th), h + 0.0 * t)
    return Reference.from_flat_outputs(
        "lemniscate",
        t,
        p,
        ca.SX(psi0),
        duration=T,
        params=params,
        drag_aware=drag_aware,
        field="lemniscate.period",
        field_value=T,
    )


def helix(
    radius: float = 1.0,
    period: float = 30.0,
    height: float = 1.0,
    climb_rate: float = 0.05,
    *,
    center=(0.0, 0.0),
    yaw="constant",
    phase: float = 0.0,
    duration: float | None = None,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """The circle of :func:`circle` climbing at ``climb_rate`` m/s from ``height``.

    ``yaw`` as for :func:`circle`; ``duration`` defaults to one period.
    """
    r, T, h, c, ph = _circle_common("helix", radius, period, height, center, phase)
    vz = _finite("helix.climb_rate", climb_rate, "m/s")
    dur = T if duration is None else _positive("helix.duration", duration, "s")
    mode = _yaw_mode("helix.yaw", yaw, ("tangent",))
    t = ca.SX.sym("t")
    th = 2.0 * math.pi * t / T + ph
    p = ca.vertcat(c[0] + r * ca.cos(th), c[1] + r * ca.sin(th), h + vz * t)
    psi = th + 0.5 * math.pi if mode == "tangent" else ca.SX(mode)
    return Reference.from_flat_outputs(
        "helix",
        t,
        p,
        psi,
        duration=dur,
        params=params,
        drag_aware=drag_aware,
        field="helix.period",
        field_value=T,
    )


def waypoints(
    points: Any,
    times: Any,
    *,
    yaw: Any = 0.0,
    params: QuadrotorParams | None = None,
    drag_aware: bool = False,
) -> Reference:
    """Minimum-snap trajectory through ``points`` (K, 3) at ``times`` (K,), at rest at
    both ends (see :func:`minimum_snap_coefficients`, applied per axis).

    ``yaw``: a constant angle, or K yaw angles (rad, taken as given: not wrapped)
    fitted by the same minimum-snap spline.  Before times[0] and after times[-1]
    the reference holds the end point.  ``start`` is times[0] and ``duration``
    the span times[-1] - times[0].
    """
    try:
        P = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(
            "waypoints.points", "a (K, 3) array of numbers, K >= 2", points
        ) from exc
    if P.ndim != 2 or P.shape[1] != 3:
        raise TrajectoryError(
            "waypoints.points", "a (K, 3) array, K >= 2", points, f"shape {P.shape}"
        )
    K = P.shape[0]
    if K < 2:
        raise TrajectoryError("waypoints.points", "at least 2 points (K >= 2)", points, f"K = {K}")
    if not np.all(np.isfinite(P)):
        raise TrajectoryError("waypoints.points", "finite coordinates (m)", points)
    try:
        ts = np.asarray(times, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError("waypoints.times", f"{K} finite times (s)", times) from exc
    if ts.shape != (K,):
        raise TrajectoryError(
            "waypoints.times", f"{K} times, one per point (s)", times, f"shape {ts.shape}"
        )
    for i, x in enumerate(ts):
        if not math.isfinite(x):
            raise TrajectoryError(f"waypoints.times[{i}]", "a finite time (s)", float(x))
        if i > 0 and not x > ts[i - 1]:
            raise TrajectoryError(
                f"waypoints.times[{i}]",
                f"> times[{i - 1}] = {ts[i - 1]:g} s (strictly increasing)",
                float(x),
            )
    if np.ndim(yaw) == 0:
        yaws = None
        psi0 = _finite("waypoints.yaw", yaw, "rad")
    else:
        yaws = _finite_vector("waypoints.yaw", yaw, K, "rad")
    t = ca.SX.sym("t")
    try:
        coeffs = [minimum_snap_coefficients(ts, P[:, k]) for k in range(3)]
        yaw_coeffs = None
        if yaws is not None and not np.all(yaws == yaws[0]):
            yaw_coeffs = minimum_snap_coefficients(ts, yaws)
    except ValueError as exc:
        raise TrajectoryError(
            "waypoints.times", "segment durations of comparable length", times, str(exc)
        ) from exc
    p = ca.vertcat(*[_piecewise_expr(t, ts, c) for c in coeffs])
    if yaw_coeffs is not None:
        psi = _piecewise_expr(t, ts, yaw_coeffs)
    else:
        psi = ca.SX(psi0 if yaws is None else float(yaws[0]))
    return Reference.from_flat_outputs(
        "waypoints",
        t,
        p,
        psi,
        duration=float(ts[-1] - ts[0]),
        start=float(ts[0]),
        params=params,
        drag_aware=drag_aware,
        field="waypoints.times",
        field_value=ts.tolist(),
    )


#: Named periodic / stationary trajectories with keyword-only configuration; the one registry.
TRAJECTORIES = {"hover": hover, "circle": circle, "lemniscate": lemniscate, "helix": helix}
#: The named trajectories whose length is set by the run (the others are periodic).
_TAKES_DURATION = ("hover", "helix")


def named(trajectory: str, params=None, duration: float | None = None, **options) -> Reference:
    """The named trajectory for ``params``; ``duration`` sizes hover and helix.

    ConfigError for an unknown name; ``options`` go to the constructor.
    """
    if trajectory not in TRAJECTORIES:
        raise ConfigError("trajectory", f"one of {', '.join(TRAJECTORIES)}", trajectory)
    if trajectory in _TAKES_DURATION and duration is not None:
        options["duration"] = duration
    return TRAJECTORIES[trajectory](params=params, **options)
