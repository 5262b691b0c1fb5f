"""MAVLink's frames (NED world, FRD body) and the project's (world W z up, body FLU).

docs/CONVENTIONS.md ("MAVLink's frames (only at the bridge boundary)"): the
world W is ENU-like (x, y horizontal, z up) and the body B is FLU; MAVLink
speaks NED / FRD.  ``p_ned = T p``, ``v_ned = T v``, ``R_ned_frd = T R T_b``,
``w_frd = T_b w`` with ``T = [[0,1,0],[1,0,0],[0,0,-1]]`` and
``T_b = diag(1,-1,-1)``.  T and T_b are symmetric involutions, so each inverse
map is its forward map (written once, named twice for the reader).
Quaternions are Hamilton (w, x, y, z).  This module is the only place in the
project that converts.
"""

from __future__ import annotations

import math

import numpy as np

#: World ENU-like <-> NED (docs/CONVENTIONS.md): p_ned = T p.
T_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Body FLU <-> FRD: w_frd = T_b w.
T_BODY = np.diag([1.0, -1.0, -1.0])


def ned_from_world(v) -> np.ndarray:
    """p_ned = T p (also for velocities)."""
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def world_from_ned(v) -> np.ndarray:
    """p = T p_ned (T is its own inverse)."""
    return ned_from_world(v)


def frd_from_body(w) -> np.ndarray:
    """w_frd = T_b w."""
    w = np.asarray(w, dtype=float)
    return np.array([w[0], -w[1], -w[2]])


def body_from_frd(w) -> np.ndarray:
    """w = T_b w_frd (T_b is its own inverse)."""
    return frd_from_body(w)


def rot_ned_frd_from_world(R) -> np.ndarray:
    """R_ned_frd = T R T_b."""
    return T_WORLD @ np.asarray(R, dtype=float).reshape(3, 3) @ T_BODY


def rot_world_from_ned_frd(R_ned_frd) -> np.ndarray:
    """R = T R_ned_frd T_b (T and T_b are their own inverses)."""
    return rot_ned_frd_from_world(R_ned_frd)


def rot_from_quat(q) -> np.ndarray:
    """Rotation matrix of a Hamilton quaternion (w, x, y, z), normalised first.

    Returns NaNs for a zero or non-finite quaternion (callers validate).
    """
    w, x, y, z = (float(c) for c in q)
    n2 = w * w + x * x + y * y + z * z
    if not (math.isfinite(n2) and n2 > 1e-12):
        return np.full((3, 3), math.nan)
    s = 2.0 / n2
    return np.array(
        [
            [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
        ]
    )


def quat_from_rot(R) -> np.ndarray:
    """Hamilton quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float).reshape(3, 3)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array(
            [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + R[0, 0] - R[1, 1] - R[2, 2]))
        q = np.array(
            [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
        )
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + R[1, 1] - R[0, 0] - R[2, 2]))
        q = np.array(
            [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
        )
    else:
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + R[2, 2] - R[0, 0] - R[1, 1]))
        q = np.array(
            [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
        )
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def quat_ned_frd_from_world(R) -> np.ndarray:
    """MAVLink attitude quaternion (FRD -> NED) of a world rotation R (FLU -> W)."""
    return quat_from_rot(rot_ned_frd_from_world(R))


def world_rot_from_quat_ned_frd(q) -> np.ndarray:
    """World rotation R (FLU -> W) of a MAVLink FRD -> NED quaternion."""
    return rot_world_from_ned_frd(rot_from_quat(q))
