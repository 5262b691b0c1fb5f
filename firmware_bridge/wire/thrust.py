"""The thrust map: newtons (the controllers' ``f``, docs/CONVENTIONS.md) <-> the
normalised [0, 1] thrust of SET_ATTITUDE_TARGET."""

from __future__ import annotations

import math

import numpy as np


class ThrustMap:
    """Newtons <-> the normalised thrust in [0, 1] of SET_ATTITUDE_TARGET.

    Two documented models (both monotone increasing, clamped to [0, 1]):

    * ``"hover"`` (default): thrust proportional to the normalised setpoint
      through the hover point, ``u = u_hover * f / (m g)``.  ``u_hover`` is the
      autopilot's hover thrust parameter (PX4 ``MPC_THR_HOVER``, ArduPilot
      ``MOT_THST_HOVER``) and ``m g`` the companion's believed weight.  This is
      right when the autopilot linearises its motors' thrust curve (PX4
      ``THR_MDL_FAC`` calibrated; ArduPilot ``MOT_THST_EXPO``): the normalised
      thrust is then proportional to force, with full scale ``m g / u_hover``.
    * ``"poly"``: a bench calibration ``u = c0 + c1 f + c2 f^2 + ...`` (f in N),
      given as coefficients in increasing order; it must be increasing on
      [0, f_max].  The inverse (for logs and the SITL) is found by bisection.
    """

    def __init__(
        self,
        kind: str = "hover",
        *,
        hover_thrust_norm: float = 0.5,
        weight_n: float = 9.81,
        coeffs: tuple = (),
        f_max: float = 100.0,
    ) -> None:
        if kind not in ("hover", "poly"):
            raise ValueError(f"ThrustMap.kind = {kind!r}: allowed 'hover' | 'poly'")
        self.kind = kind
        self.f_max = float(f_max)
        if kind == "hover":
            h = float(hover_thrust_norm)
            w = float(weight_n)
            if not (math.isfinite(h) and 0.02 <= h <= 0.98):
                raise ValueError(f"ThrustMap.hover_thrust_norm = {h!r}: allowed [0.02, 0.98]")
            if not (math.isfinite(w) and w > 0):
                raise ValueError(f"ThrustMap.weight_n = {w!r}: allowed > 0 N")
            self.hover_thrust_norm = h
            self.weight_n = w
            self._gain = h / w
            self.coeffs = (0.0, self._gain)
        else:
            c = tuple(float(x) for x in coeffs)
            if len(c) < 2 or not all(math.isfinite(x) for x in c):
                raise ValueError(f"ThrustMap.coeffs = {coeffs!r}: allowed >= 2 finite coefficients")
            fs = np.linspace(0.0, self.f_max, 257)
            us = np.polyval(c[::-1], fs)
            if not np.all(np.diff(us) > 0):
                raise ValueError(
                    f"ThrustMap.coeffs = {coeffs!r}: the polynomial must increase on "
                    f"[0, {self.f_max:g}] N"
                )
            self.coeffs = c
            self.hover_thrust_norm = float(np.polyval(c[::-1], weight_n))
            self.weight_n = float(weight_n)

    def to_normalised(self, f: float) -> float:
        """Normalised thrust in [0, 1] for f newtons (non-finite f gives 0)."""
        if self.kind == "hover":
            u = self._gain * f
        else:
            u = 0.0
            for c in reversed(self.coeffs):
                u = u * f + c
        if not (u > 0.0):  # also catches NaN
            return 0.0
        return 1.0 if u > 1.0 else float(u)

    def to_newtons(self, u: float) -> float:
        """Force (N) for a normalised thrust u (clamped to [0, 1])."""
        u = min(max(float(u), 0.0), 1.0) if math.isfinite(u) else 0.0
        if self.kind == "hover":
            return u / self._gain
        lo, hi = 0.0, self.f_max
        if self.to_normalised(hi) <= u:
            return hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self.to_normalised(mid) < u:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def describe(self) -> str:
        if self.kind == "hover":
            return (
                f"hover map u = {self.hover_thrust_norm:.4f} * f / {self.weight_n:.4f} N "
                f"(full scale {self.weight_n / self.hover_thrust_norm:.3f} N)"
            )
        return f"polynomial map u = poly{self.coeffs}(f)"
