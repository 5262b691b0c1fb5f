"""The :class:`Reference` type: a trajectory compiled to CasADi Functions of t, its
samples (:class:`RefSample`), stages and windows, and its feasibility check.

Reference stages follow docs/CONVENTIONS.md: [p_r(3), v_r(3), R_r(9, row-major),
f_r, w_r(3)] = :data:`STAGE_SIZE` = 19 float64 values; a window is stage-major.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from se23gen import validate
from se23gen.exceptions import TrajectoryError
from se23gen.model import QuadrotorParams
from se23gen.reference._flatness import as_sx_column, flat_map

__all__ = ["CHECK_SAMPLES", "OUTPUTS", "STAGE_SIZE", "RefSample", "Reference"]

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
# Reference
# --------------------------------------------------------------------------------------


def _params(field: str, params: Any) -> QuadrotorParams:
    if params is None:
        return QuadrotorParams()
    if not isinstance(params, QuadrotorParams):
        raise TrajectoryError(field, "a QuadrotorParams or None", params)
    return params


def _function_name(name: str) -> str:
    s = re.sub(r"[^0-9A-Za-z_]", "_", name)
    if not s or not (s[0].isalpha()):
        s = "r_" + s
    return "ref_" + s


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
        p = as_sx_column(f"{name}.p_expr", p_expr, 3)
        psi = as_sx_column(f"{name}.psi_expr", psi_expr, 1)
        for fname, e in ((f"{name}.p_expr", p), (f"{name}.psi_expr", psi)):
            others = [s for s in ca.symvar(e) if not ca.is_equal(s, t_sym)]
            if others:
                raise TrajectoryError(
                    fname, "an expression of t only", [str(s) for s in others], "free symbols"
                )
        duration = validate.positive(f"{name}.duration", duration, unit="s", error=TrajectoryError)
        start = validate.number(f"{name}.start", start, unit="s", error=TrajectoryError)
        params = _params(f"{name}.params", params)
        validate.boolean(f"{name}.drag_aware", drag_aware, error=TrajectoryError)
        D = params.D if drag_aware else np.zeros((3, 3))
        exprs = flat_map(t_sym, p, psi, params.mass, params.g, D, bool(drag_aware))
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
        t = validate.number("Reference.sample.t", t, unit="s", error=TrajectoryError)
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
        t0 = validate.number("Reference.window.t0", t0, unit="s", error=TrajectoryError)
        h = validate.positive("Reference.window.h", h, unit="s", error=TrajectoryError)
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
