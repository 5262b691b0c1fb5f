"""A trajectory entered from rest: the same path on a clock that starts at rate zero.

The aggressive references start at speed (4.7 m/s on ``circle-fast``, 8.1 m/s on
``lemniscate-fast``); a flight that takes off and hovers at the start would meet
them as a step of that size.  :func:`ramped` flies the reference's flat outputs on
a warped clock ``s(t)`` instead, ``p_new(t) = p_r(start + s(t))``,
``psi_new(t) = psi_r(start + s(t))``, whose rate rises from 0 to 1 over the ramp
``T``::

    s'(t) = sigma(t / T),  sigma(x) = 35 x^4 - 84 x^5 + 70 x^6 - 20 x^7   (0 <= t <= T)
    s(t)  = T (7 x^5 - 14 x^6 + 10 x^7 - 5 x^8 / 2),  x = t / T,  s(T) = T / 2
    s(t)  = t - T / 2                                                     (t >= T)
    s(t)  = 0                                                             (t <= 0)

sigma is the septic smoothstep: its first three derivatives vanish at both ends,
so s is C^4 and the new reference's velocity, acceleration, jerk and snap (hence
its thrust, attitude and body rates, recomputed by the flatness map) are
continuous, at rest at t = 0 and equal to the original's from t = T on, where
the original's clock reads ``start + T / 2``.  The tangential acceleration the
ramp adds peaks at ``|p_r'| max sigma' / T = 2.1875 |p_r'| / T``.
"""

from __future__ import annotations

import casadi as ca

from se23gen import validate
from se23gen.exceptions import TrajectoryError
from se23gen.reference._trajectory import Reference

__all__ = ["RAMP_PEAK_RATE", "ramped"]

#: max over [0, 1] of sigma' (at x = 1/2): the ramp's peak clock acceleration is this / T.
RAMP_PEAK_RATE = 2.1875


def warp(t: ca.SX, T: float) -> ca.SX:
    """The warped clock s(t) of the module docstring (SX of t)."""
    x = t / T
    inside = T * (7 * x**5 - 14 * x**6 + 10 * x**7 - 2.5 * x**8)
    return ca.if_else(t <= 0, 0, ca.if_else(t >= T, t - T / 2, inside))


def ramped(ref: Reference, ramp_s: float, *, check: bool = True) -> Reference:
    """``ref`` entered from rest over ``ramp_s`` s (module docstring); the new reference
    starts at t = 0 and lasts ``ramp_s / 2 + ref.duration``, so it holds one whole
    ``ref`` after the ramp; same vehicle, same drag model."""
    if not isinstance(ref, Reference):
        raise TrajectoryError("ramped.ref", "a se23gen.reference.Reference", type(ref).__name__)
    T = validate.positive("ramped.ramp_s", ramp_s, 600.0, unit="s", error=TrajectoryError)
    t = ca.SX.sym("t")
    tau = ref.start + warp(t, T)
    p = ca.substitute(ref._exprs["p"], ref._t, tau)
    psi = ca.substitute(ref._exprs["psi"], ref._t, tau)
    return Reference.from_flat_outputs(
        f"{ref.name}-ramped",
        t,
        p,
        psi,
        duration=T / 2 + ref.duration,
        params=ref.params,
        drag_aware=ref.drag_aware,
        check=check,
        field="ramped.ramp_s",
        field_value=T,
    )
