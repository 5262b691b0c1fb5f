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

The package, one room per job behind this face (every name is imported from
``se23gen.reference``):

* ``_trajectory`` -- :class:`Reference` (compiled Functions of t, samples,
  stages, windows, the feasibility check) and :class:`RefSample`;
* ``_flatness`` -- the flatness map above, symbolically;
* ``_named`` -- :func:`hover`, :func:`circle`, :func:`lemniscate`,
  :func:`helix`, the aggressive :func:`circle_fast` and :func:`lemniscate_fast`,
  the registry :data:`TRAJECTORIES` and :func:`named`;
* ``_minimum_snap`` and ``_waypoints`` -- :func:`minimum_snap_coefficients`,
  :func:`snap_cost` and :func:`waypoints`;
* ``_ramp`` -- :func:`ramped`: a trajectory that starts at speed, entered from
  rest on a smoothly warped clock.
"""

from se23gen.reference._minimum_snap import minimum_snap_coefficients, snap_cost
from se23gen.reference._named import (
    TRAJECTORIES,
    circle,
    circle_fast,
    helix,
    hover,
    lemniscate,
    lemniscate_fast,
    named,
)
from se23gen.reference._ramp import ramped
from se23gen.reference._trajectory import CHECK_SAMPLES, OUTPUTS, STAGE_SIZE, Reference, RefSample
from se23gen.reference._waypoints import waypoints

__all__ = [
    "CHECK_SAMPLES",
    "OUTPUTS",
    "STAGE_SIZE",
    "TRAJECTORIES",
    "RefSample",
    "Reference",
    "circle",
    "circle_fast",
    "helix",
    "hover",
    "lemniscate",
    "lemniscate_fast",
    "minimum_snap_coefficients",
    "named",
    "ramped",
    "snap_cost",
    "waypoints",
]
