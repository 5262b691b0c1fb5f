"""Cascaded PIV position controller with an attitude stage, modelled on the QDrone default.

The paper's industry-standard comparison (Section V, "Default QDrone
Controller") is Quanser's cascaded PIV flight controller; its gains are not
published, so this is a reconstruction of its structure with gains from a rule
fixed before any comparison (below).  It outputs the same u = (f, w) as the
SE_2(3) controllers (eq:inputs-quad's inputs: thrust and body rates), so it
sits behind the same interface.

Position / velocity stage (PIV: proportional and integral on the position
error, feedback on the velocity error), in the world frame::

    e_p = p_r - p,   e_v = v_r - v,   I' = e_p  (conditional, clamped; see below)
    a_cmd = a_r + Kp e_p + Kv e_v + Ki I
    F = m (a_cmd + g e3) [+ R D R^T v with model_drag]
    f = F . (R e3)

``a_r`` is the reference acceleration implied by the stage through the
control model (eq:vel-derivative-quad): a_r = -g e3 + f_r R_r e3 / m
(- R_r D R_r^T v_r / m with model_drag).  Tilt is limited to ``tilt_max``
(35 deg) tilt-prioritised: when F leans further, its horizontal part is
shortened to F_z tan(tilt_max), keeping the vertical component.  Desired
attitude: z_des = F / |F|, heading psi_r = atan2((R_r)_21, (R_r)_11) of the
reference, y_c = (-sin psi_r, cos psi_r, 0), x_des = (y_c x z_des) / |.|,
y_des = z_des x x_des (the flatness construction of the reference, so that
R_des = R_r at zero error).

Attitude stage (SO(3) proportional law, Lee et al.'s attitude error)::

    e_R = 1/2 vee(R_des^T R - R^T R_des)
    w = R^T R_des w_r - K_att e_R

with the reference body rate w_r as feed-forward.  Thrust and rates are
clamped to the vehicle limits (the attribute ``saturated`` tells whether the
last step clamped, tilt included).

Anti-windup: the position integrator integrates only while neither the tilt
limit nor the thrust limits are active (conditional integration), its
contribution |Ki I_i| is clamped to ``integral_limit`` (m/s^2) per axis, and it
is held while ``freeze_integral`` is set (e.g. on the ground).

Gain rule (standard bandwidth separation of cascaded loops, fixed before any
comparison), from the vehicle's body-rate loop time constant tau (default
0.03 s, the ``realistic`` scenario's):

* rate loop bandwidth w_rate = 1 / tau (the vehicle's own loop);
* attitude bandwidth w_att = w_rate / 4, K_att = w_att (rad/s per rad);
* translational natural frequency w_n = w_att / 4, damping zeta = 1:
  Kp = w_n^2, Kv = 2 zeta w_n;
* integral corner a decade below w_n: Ki = Kp w_n / 10.

For tau = 0.03 s: K_att = 8.33 /s, w_n = 2.08 rad/s, Kp = 4.34 /s^2,
Kv = 4.17 /s, Ki = 0.904 /s^3.  The controller is also the hover controller
the realistic scenario starts under.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from se23gen import validate
from se23gen.controllers.base import InputLimits, Status, StepInfo
from se23gen.controllers.common import (
    check_step,
    fallback_input,
    input_limits,
    model_drag_matrix,
    saturate,
)
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_vee
from se23gen.model import E3, QuadrotorParams

__all__ = ["PIVController", "PIVGains"]


@dataclass(frozen=True)
class PIVGains:
    """Gains of :class:`PIVController` (SI units; rates per rad for K_att)."""

    kp: float
    kv: float
    ki: float
    k_att: float

    def __post_init__(self) -> None:
        for name in ("kp", "kv", "ki", "k_att"):
            x = validate.number(f"PIVGains.{name}", getattr(self, name), 0.0)
            object.__setattr__(self, name, x)

    @classmethod
    def from_rate_time_constant(cls, tau: float = 0.03, zeta: float = 1.0) -> PIVGains:
        """The module's bandwidth-separation rule for rate-loop time constant tau."""
        tau = validate.positive("PIVGains.tau", tau, 1.0, unit="s")
        zeta = validate.positive("PIVGains.zeta", zeta, 10.0)
        w_att = (1.0 / tau) / 4.0
        w_n = w_att / 4.0
        kp = w_n**2
        return cls(kp=kp, kv=2.0 * zeta * w_n, ki=kp * w_n / 10.0, k_att=w_att)


class PIVController:
    """Cascaded PIV (position) + SO(3) P (attitude) controller; n_stages = 1.

    Args:
        params: the controller's vehicle parameters (mass, g, limits).
        dt: control period (s), the integrator's step.
        tau: rate-loop time constant the gains are designed for (s), default 0.03.
        gains: explicit :class:`PIVGains` (overrides ``tau``).
        tilt_max_deg: tilt limit, default 35 deg.
        integral_limit: per-axis clamp of Ki I in m/s^2, default 2.
        model_drag: feed forward the params' rotor drag (default False, as the
            SE_2(3) controllers).
    """

    name = "pid"
    n_stages = 1

    def __init__(
        self,
        params: QuadrotorParams | None = None,
        dt: float = 0.002,
        *,
        tau: float = 0.03,
        gains: PIVGains | None = None,
        tilt_max_deg: float = 35.0,
        integral_limit: float = 2.0,
        model_drag: bool = False,
        limits: InputLimits | None = None,
    ) -> None:
        self.params = QuadrotorParams() if params is None else params
        if not isinstance(self.params, QuadrotorParams):
            raise ConfigError("PIVController.params", "a QuadrotorParams", params)
        self.dt = dt = validate.positive("PIVController.dt", dt, unit="s")
        self.window_step = dt
        self.gains = PIVGains.from_rate_time_constant(tau) if gains is None else gains
        if not isinstance(self.gains, PIVGains):
            raise ConfigError("PIVController.gains", "a PIVGains", gains)
        tilt = validate.number(
            "PIVController.tilt_max_deg",
            tilt_max_deg,
            0.0,
            90.0,
            lo_open=True,
            hi_open=True,
            unit="deg",
        )
        self.tilt_max = math.radians(tilt)
        self.integral_limit = validate.number(
            "PIVController.integral_limit", integral_limit, 0.0, unit="m/s^2"
        )
        self.limits = input_limits("PIVController.limits", limits)
        self.D = model_drag_matrix(
            self.params, validate.boolean("PIVController.model_drag", model_drag)
        )
        self.freeze_integral = False
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(3)
        self.saturated = False

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        t_start = time.perf_counter()
        checked = check_step(t, state, window, 1, self.params, self.limits)
        if checked is None:  # a non-finite t too, as every controller
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        _, x, W = checked
        s = W[0]
        pr = self.params
        m, g = pr.mass, pr.g
        p, v, R = x[0:3], x[3:6], x[6:15].reshape(3, 3)
        p_r, v_r, R_r, f_r, w_r = s[0:3], s[3:6], s[6:15].reshape(3, 3), s[15], s[16:19]
        k = self.gains

        a_r = -g * E3 + f_r * R_r[:, 2] / m - R_r @ (self.D @ (R_r.T @ v_r)) / m
        e_p = p_r - p
        e_v = v_r - v
        a_cmd = a_r + k.kp * e_p + k.kv * e_v + k.ki * self.integral
        F = m * (a_cmd + g * E3) + R @ (self.D @ (R.T @ v))

        # tilt-prioritised limit: keep F_z, shorten the horizontal part
        Fz = max(F[2], 0.05 * m * g)
        Fh = F[0:2]
        nh = float(np.hypot(Fh[0], Fh[1]))
        h_max = Fz * math.tan(self.tilt_max)
        tilt_limited = F[2] < Fz or nh > h_max
        if nh > h_max:
            Fh = Fh * (h_max / nh)
        F = np.array([Fh[0], Fh[1], Fz])

        f = float(F @ R[:, 2])
        thrust_limited = not (pr.thrust_min <= f <= pr.thrust_max)

        z_des = F / np.linalg.norm(F)
        psi = math.atan2(R_r[1, 0], R_r[0, 0])
        # x_des = y_c x z_des with y_c = (-sin psi, cos psi, 0), y_des = z_des x x_des,
        # written out: np.cross on 3-vectors costs more than the rest of the step
        zx, zy, zz = (float(c) for c in z_des)
        sy, cy = math.sin(psi), math.cos(psi)
        xx, xy, xz = cy * zz, sy * zz, -sy * zy - cy * zx
        nx = math.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx / nx, xy / nx, xz / nx
        R_des = np.array(
            [
                [xx, zy * xz - zz * xy, zx],
                [xy, zz * xx - zx * xz, zy],
                [xz, zx * xy - zy * xx, zz],
            ]
        )

        e_R = so3_vee(0.5 * (R_des.T @ R - R.T @ R_des))
        w = R.T @ R_des @ w_r - k.k_att * e_R
        u_raw = np.concatenate([[f], w])
        u = saturate(u_raw, pr)
        self.saturated = bool(tilt_limited or np.any(u != u_raw))

        if not (self.freeze_integral or tilt_limited or thrust_limited):
            I_new = self.integral + self.dt * e_p
            if k.ki > 0:
                lim = self.integral_limit / k.ki
                I_new = np.clip(I_new, -lim, lim)
            self.integral = I_new
        return u, StepInfo(Status.OK, time.perf_counter() - t_start, 0)
