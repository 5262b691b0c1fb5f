"""MAVLink links, frames and signing: everything the bridge says on the wire goes through here.

This module is the bridge's boundary with MAVLink (pymavlink 2.4.50, MAVLink 2,
the ``common`` dialect).  It holds:

* **Links.**  :func:`open_link` connects by pymavlink URL (``udpin:``,
  ``udpout:``, ``tcp:``, ``tcpin:``, a serial device ``/dev/ttyX[,baud]``) and
  wraps the transport in a :class:`Link`; :func:`memory_link_pair` gives two
  in-process endpoints for lockstep tests.  A :class:`Link` never blocks unless
  asked to (:meth:`Link.wait` has a timeout), never raises from
  :meth:`Link.poll` or :meth:`Link.send`, and stamps every received message
  with the injectable monotonic clock on receipt.
* **Robust parsing.**  Frames are found and decoded by :class:`FrameParser`
  (pymavlink's ``MAVLink.decode`` does the CRC, signature and payload work).
  Unlike pymavlink's ``parse_char``, a frame that fails its CRC or length check
  does not swallow the bytes after its start marker: the scan resumes one byte
  after the bad marker, as the MAVLink C library does, so garbage in front of a
  valid frame cannot hide it.  On datagram transports every datagram is parsed
  on its own (a truncated frame at the end of one datagram never joins the next).
* **Ids.**  Autopilot 1/1, companion 1/191 (``MAV_COMP_ID_ONBOARD_COMPUTER``),
  ground station 255/190.
* **Frames** (docs/CONVENTIONS.md, at this boundary only): world W is ENU-like
  (x, y horizontal, z up), body B is FLU; MAVLink speaks NED / FRD.
  ``p_ned = T p``, ``v_ned = T v``, ``R_ned_frd = T R T_b``, ``w_frd = T_b w``
  with ``T = [[0,1,0],[1,0,0],[0,0,-1]]`` and ``T_b = diag(1,-1,-1)``; T and T_b
  are symmetric involutions, so the inverse maps use the same matrices.
  Quaternions are Hamilton (w, x, y, z).
* **Thrust map** (:class:`ThrustMap`): newtons <-> the normalised [0, 1] thrust
  of SET_ATTITUDE_TARGET.
* **Parameters**: PX4's bytewise INT32 encoding and ArduPilot's C cast.
* **Flight modes**: PX4 custom modes (main mode in bits 16-23, sub mode in
  bits 24-31) and ArduCopter mode numbers.
* **Signing** (MAVLink 2): :func:`load_signing_key` (owner-only key files),
  :class:`SigningTimestampStore` (timestamps persisted) and the guard against
  pymavlink 2.4.50's order of checks (:func:`install_signing`).

The signing guard.  pymavlink 2.4.50's ``MAVLink.check_signature`` (in
``pymavlink/dialects/v20/common.py``) reads the packet's timestamp, compares it
with ``signing.stream_timestamps[(link_id, sysid, compid)]`` and **stores it
there before comparing the HMAC**.  A single forged packet carrying the
legitimate sender's ids and a timestamp far in the future therefore fails its
signature check but leaves the stream's recorded timestamp in the future, and
every later genuine packet is rejected as "old timestamp": the legitimate
sender is locked out.  :func:`install_signing` replaces ``check_signature`` on
the ``MAVLink`` instance with :func:`_guarded_check_signature`, which verifies
the SHA-256 signature first and touches the timestamp table only for packets
whose signature is valid (then applies the same replay rules: a stream's
timestamps must increase; a new stream must not be more than one minute older
than our own timestamp).  :func:`signing_guard_selftest` proves the guard on
the installed pymavlink (tests run it).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import resource
import select
import stat
import struct
import time
import types
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# MAVLink 2 before pymavlink is imported: mavutil picks the wire protocol from the
# environment, and a mavfile seeing a v2 frame under v1 would re-create its
# MAVLink object (dropping our signing set-up).
os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

DIALECT = "common"
mavutil.set_dialect(DIALECT)
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = [
    "AUTOPILOT_COMPID",
    "AUTOPILOT_SYSID",
    "COMPANION_COMPID",
    "COMPANION_SYSID",
    "GCS_COMPID",
    "GCS_SYSID",
    "FrameParser",
    "Link",
    "ManualClock",
    "MonotonicClock",
    "Received",
    "SigningConfig",
    "SigningError",
    "SigningTimestampStore",
    "T_BODY",
    "T_WORLD",
    "ThrustMap",
    "LinkError",
    "check_url",
    "install_signing",
    "load_signing_key",
    "mavlink",
    "memory_link_pair",
    "open_link",
    "quat_from_rot",
    "rot_from_quat",
]

# --------------------------------------------------------------------------------------
# Ids
# --------------------------------------------------------------------------------------

AUTOPILOT_SYSID = 1
AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMPANION_SYSID = 1
COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190

# --------------------------------------------------------------------------------------
# Clocks (injectable; monotonic seconds)
# --------------------------------------------------------------------------------------

_yield = getattr(os, "sched_yield", lambda: None)

# per-thread resource usage is Linux's; elsewhere the process's (the loop is its main load)
_RUSAGE_THREAD = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)


class MonotonicClock:
    """``time.monotonic()`` with a sleep that lands on deadlines.

    :meth:`sleep_until` sleeps with ``time.sleep`` until ``spin_s`` before the
    deadline and spins the rest (Linux wakes a sleeping thread tens of us late;
    the spin keeps the send instant on the deadline).  ``spin_s = inf`` never
    sleeps (``se23gen fly --spin``): on a VM an idle vCPU is descheduled by the
    host and resumes with cold caches, which doubles the next cycle's cost.
    """

    kind = "monotonic"

    def __init__(self, spin_s: float = 2.5e-4) -> None:
        self.spin_s = float(spin_s)
        self.now = time.monotonic
        #: Interval timer for compute (the solve): the finest clock there is.
        self.perf = time.perf_counter
        #: CPU time of the calling thread (s): tells a cycle that computed past its
        #: period from one whose thread was off the CPU (preempted; not a VM pause).
        self.cpu_now = time.thread_time

    @staticmethod
    def usage() -> tuple[int, int, int, int]:
        """The calling thread's (involuntary, voluntary context switches, minor, major
        page faults)."""
        r = resource.getrusage(_RUSAGE_THREAD)
        return r.ru_nivcsw, r.ru_nvcsw, r.ru_minflt, r.ru_majflt

    def sleep_until(self, deadline: float) -> None:
        now = time.monotonic
        rest = deadline - now() - self.spin_s
        if rest > 0:
            time.sleep(rest)
        while now() < deadline:
            # sched_yield releases the GIL, so a thread waiting for it (the watchdog)
            # runs now rather than after the interpreter's 5 ms switch interval, in
            # the middle of the next cycle; it returns in about a microsecond without
            # letting the CPU idle (time.sleep(0) would sleep the timer slack, ~80 us)
            _yield()


class ManualClock:
    """A clock that moves only when told: lockstep runs and deterministic tests."""

    kind = "lockstep"

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def perf(self) -> float:
        """Compute is timed on the lockstep clock too: zero unless the clock moves."""
        return self.t

    def cpu_now(self) -> float:
        """Lockstep time charges no CPU time: compute is zero by construction."""
        return 0.0

    @staticmethod
    def usage() -> tuple[int, int, int, int]:
        return 0, 0, 0, 0

    def advance(self, dt: float) -> float:
        self.t += float(dt)
        return self.t

    def sleep_until(self, deadline: float) -> None:
        if deadline > self.t:
            self.t = float(deadline)


# --------------------------------------------------------------------------------------
# Frames and quaternions
# --------------------------------------------------------------------------------------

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
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def frd_from_body(w) -> np.ndarray:
    """w_frd = T_b w."""
    w = np.asarray(w, dtype=float)
    return np.array([w[0], -w[1], -w[2]])


def body_from_frd(w) -> np.ndarray:
    """w = T_b w_frd."""
    w = np.asarray(w, dtype=float)
    return np.array([w[0], -w[1], -w[2]])


def rot_ned_frd_from_world(R) -> np.ndarray:
    """R_ned_frd = T R T_b."""
    return T_WORLD @ np.asarray(R, dtype=float).reshape(3, 3) @ T_BODY


def rot_world_from_ned_frd(R_ned_frd) -> np.ndarray:
    """R = T R_ned_frd T_b."""
    return T_WORLD @ np.asarray(R_ned_frd, dtype=float).reshape(3, 3) @ T_BODY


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


# --------------------------------------------------------------------------------------
# Thrust map
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# Flight modes
# --------------------------------------------------------------------------------------

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

PX4_MODE_NAMES = {
    (PX4_MAIN_MANUAL, 0): "MANUAL",
    (PX4_MAIN_ALTCTL, 0): "ALTCTL",
    (PX4_MAIN_POSCTL, 0): "POSCTL",
    (PX4_MAIN_ACRO, 0): "ACRO",
    (PX4_MAIN_OFFBOARD, 0): "OFFBOARD",
    (PX4_MAIN_STABILIZED, 0): "STABILIZED",
    (PX4_MAIN_AUTO, PX4_AUTO_READY): "AUTO.READY",
    (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    (PX4_MAIN_AUTO, PX4_AUTO_LOITER): "AUTO.LOITER",
    (PX4_MAIN_AUTO, PX4_AUTO_MISSION): "AUTO.MISSION",
    (PX4_MAIN_AUTO, PX4_AUTO_RTL): "AUTO.RTL",
    (PX4_MAIN_AUTO, PX4_AUTO_LAND): "AUTO.LAND",
}

#: COM_OBL_RC_ACT (PX4 offboard-loss action) -> the (main, sub) mode it switches to.
PX4_OFFBOARD_LOSS_ACTIONS = {
    0: (PX4_MAIN_POSCTL, 0),  # Position mode
    1: (PX4_MAIN_ALTCTL, 0),  # Altitude mode
    2: (PX4_MAIN_MANUAL, 0),  # Manual
    3: (PX4_MAIN_AUTO, PX4_AUTO_RTL),  # Return
    4: (PX4_MAIN_AUTO, PX4_AUTO_LAND),  # Land
    5: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),  # Hold
    6: None,  # Terminate
    7: None,  # Disarm
}

APM_STABILIZE = 0
APM_ALT_HOLD = 2
APM_AUTO = 3
APM_GUIDED = 4
APM_LOITER = 5
APM_RTL = 6
APM_LAND = 9
APM_BRAKE = 17
APM_MODE_NAMES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode word: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def px4_mode_of(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode word."""
    c = int(custom_mode)
    return (c >> 16) & 0xFF, (c >> 24) & 0xFF


def mode_name(autopilot: int, custom_mode: int) -> str:
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main, sub = px4_mode_of(custom_mode)
        return PX4_MODE_NAMES.get((main, sub if main == PX4_MAIN_AUTO else 0), f"PX4({main},{sub})")
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return APM_MODE_NAMES.get(int(custom_mode), f"APM({custom_mode})")
    return f"mode({custom_mode})"


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param(value: float, param_type: int, bytewise: bool) -> float:
    """The float that carries ``value`` in PARAM_VALUE / PARAM_SET.

    PX4 (``bytewise``) puts an integer's bytes into the float's bytes (the
    MAVLink bytewise encoding); ArduPilot casts the integer to float.
    """
    if param_type in _INT_TYPES and bytewise:
        fmt = _INT_TYPES[param_type]
        raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
        return struct.unpack("<f", raw)[0]
    return float(value)


def decode_param(carried: float, param_type: int, bytewise: bool) -> float:
    """Inverse of :func:`encode_param`: the parameter's value."""
    if param_type in _INT_TYPES:
        if bytewise:
            raw = struct.pack("<f", float(carried))
            fmt = _INT_TYPES[param_type]
            return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])
        return float(int(round(carried))) if math.isfinite(carried) else math.nan
    return float(carried)


def param_id_str(param_id: Any) -> str:
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0]


# --------------------------------------------------------------------------------------
# Signing
# --------------------------------------------------------------------------------------

#: Seconds between the Unix epoch and the MAVLink signing epoch (2015-01-01 UTC).
SIGNING_EPOCH = 1420070400
#: A new stream may be at most this far (10 us units) behind our timestamp (1 minute).
NEW_STREAM_WINDOW = 6000 * 1000
#: Messages accepted unsigned on a signed link (MAVLink: RADIO_STATUS only).
DEFAULT_ALLOW_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class SigningError(Exception):
    """A signing key or state file that must not be used."""


def signing_timestamp_now() -> int:
    """Now in the signing clock: 10 us units since 2015-01-01 00:00:00 UTC."""
    return int(max(0.0, time.time() - SIGNING_EPOCH) * 100_000)


def _check_private_dir(what: str, d: Path) -> None:
    """SigningError unless ``d`` is a directory that only its owner (us or root) may write:
    a private key in a directory others can write could be swapped, and its state files
    planted (symlinks, loose copies) before we create them."""
    try:
        st = os.stat(d)
    except OSError as exc:
        raise SigningError(f"{what}: directory {d}: cannot stat ({exc.strerror})") from None
    if not stat.S_ISDIR(st.st_mode):
        raise SigningError(f"{what}: {d} is not a directory")
    if hasattr(os, "geteuid") and st.st_uid not in (os.geteuid(), 0):
        raise SigningError(f"{what}: directory {d} is owned by another user (uid {st.st_uid})")
    if st.st_mode & 0o022:
        raise SigningError(
            f"{what}: directory {d} has mode {stat.S_IMODE(st.st_mode):04o}: group or others "
            "may write it (and replace or plant files); allowed: a directory only its owner "
            "writes (chmod 700 or 755)"
        )


def _check_private_file(what: str, p: Path, st) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"{what} {p}: not a regular file (a symlink or a device is refused)")
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise SigningError(f"{what} {p}: not owned by this user (uid {os.geteuid()})")
    if st.st_mode & 0o077:
        raise SigningError(
            f"{what} {p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read or "
            "write it; allowed: owner only (chmod 600)"
        )


_HEX = frozenset(b"0123456789abcdefABCDEF")


def load_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte secret key in ``path``; the file must be readable by its owner only.

    Accepted contents: 32 raw bytes, or text holding exactly 64 hex digits, or a
    passphrase whose SHA-256 is the key (MAVProxy's ``signing setup``
    convention).  Refused (``SigningError``): a missing or non-regular file
    (a symlink included), a file not owned by this user, one that group or
    others may read or write (mode & 0o077 != 0), a file in a directory that
    group or others may write, and text that is almost a hex key (only hex
    digits but not 64 of them, or 64 characters that are not all hex): a
    truncated or mistyped key must not silently become another key.  The key
    itself never appears in messages or logs.
    """
    p = Path(path)
    try:
        st = os.lstat(p)
    except OSError as exc:
        raise SigningError(f"signing key {p}: cannot stat ({exc.strerror})") from None
    _check_private_file("signing key", p, st)
    _check_private_dir(f"signing key {p}", p.parent if str(p.parent) else Path("."))
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as fh:
            raw = fh.read(4097)
    except OSError as exc:
        raise SigningError(f"signing key {p}: cannot read ({exc.strerror})") from None
    if len(raw) == 32:
        return bytes(raw)
    text = raw.strip()
    if not text:
        raise SigningError(f"signing key {p}: empty")
    n_hex = sum(c in _HEX for c in text)
    if n_hex == len(text) == 64:
        return bytes.fromhex(text.decode("ascii"))
    if n_hex == len(text) or (len(text) == 64 and n_hex >= 48):
        raise SigningError(
            f"signing key {p}: looks like a hex key but is not 64 hex digits "
            f"({len(text)} characters, {n_hex} of them hex); allowed: 32 raw bytes, exactly "
            "64 hex digits, or a passphrase that is not hex"
        )
    return hashlib.sha256(text).digest()


class SigningTimestampStore:
    """Persists the signing timestamps (ours and each stream's) in a JSON file.

    At start our timestamp is ``max(now, stored + 1)`` so that a restart never
    reuses one (and a wrong system clock cannot make us go backwards); stream
    timestamps are restored so that packets captured before a restart cannot be
    replayed after it.  The default file is ``<key file>.timestamps`` (the SITL
    keeps one per link: ``<key file>.link<i>.timestamps``).

    Refused with :class:`SigningError` (replay protection must never be reset
    silently): a directory that group or others may write, a file that is not a
    regular file owned by us with mode 0600, and a file that exists but is empty,
    not the JSON this class writes, or holds no timestamp.  A missing file
    starts afresh.  :meth:`save` writes a new temporary file in the same
    directory (``tempfile.mkstemp``: O_CREAT | O_EXCL, mode 0600, a fresh name,
    so a leftover or planted ``.tmp`` is never reused or followed), fsyncs it
    and renames it over the file (a rename replaces a planted symlink instead
    of following it).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.timestamp = 0
        self.streams: dict[tuple[int, int, int], int] = {}
        self.error: str | None = None
        d = self.path.parent if str(self.path.parent) else Path(".")
        _check_private_dir(f"signing timestamps {self.path}", d)
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise SigningError(
                f"signing timestamps {self.path}: cannot stat ({exc.strerror})"
            ) from None
        _check_private_file("signing timestamps", self.path, st)
        try:
            fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
            with os.fdopen(fd, "r", encoding="utf-8") as fh:
                data = json.loads(fh.read())
            timestamp = data["timestamp"]
            if isinstance(timestamp, bool) or not isinstance(timestamp, int) or timestamp <= 0:
                raise ValueError(f"timestamp {timestamp!r} is not a positive integer")
            streams = {}
            for k, v in dict(data.get("streams", {})).items():
                a, b, c = (int(x) for x in k.split(","))
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ValueError(f"stream {k}: timestamp {v!r}")
                streams[(a, b, c)] = v
        except (OSError, ValueError, TypeError, AttributeError, KeyError) as exc:
            raise SigningError(
                f"signing timestamps {self.path}: unusable ({type(exc).__name__}: {exc}); "
                "refusing to start with replay protection reset (remove the file only if you "
                "know why it is damaged)"
            ) from None
        self.timestamp = timestamp
        self.streams = streams

    def initial_timestamp(self) -> int:
        return max(signing_timestamp_now(), self.timestamp + 1)

    def save(self, timestamp: int, streams: dict) -> bool:
        import tempfile

        data = {
            "timestamp": int(timestamp),
            "streams": {f"{a},{b},{c}": int(v) for (a, b, c), v in streams.items()},
        }
        d = self.path.parent if str(self.path.parent) else Path(".")
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", suffix=".tmp", dir=d)
            with os.fdopen(fd, "w") as fh:
                json.dump(data, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            tmp = None
            return True
        except OSError as exc:
            self.error = f"signing timestamps {self.path}: cannot write ({exc.strerror})"
            return False
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass


@dataclass
class SigningConfig:
    """What a link needs to sign and verify: the key, our link id, the timestamp store."""

    key: bytes
    link_id: int = 0
    store: SigningTimestampStore | None = None
    allow_unsigned: frozenset = DEFAULT_ALLOW_UNSIGNED
    sign_outgoing: bool = True

    @classmethod
    def from_file(cls, path, link_id: int = 0, state_path=None) -> SigningConfig:
        key = load_signing_key(path)
        store = SigningTimestampStore(state_path or (str(path) + ".timestamps"))
        return cls(key=key, link_id=int(link_id) & 0xFF, store=store)

    def __repr__(self) -> str:  # never print the key
        return f"SigningConfig(link_id={self.link_id}, store={self.store and self.store.path})"


def _signature(key: bytes, msgbuf) -> bytes:
    h = hashlib.sha256()
    h.update(key)
    h.update(msgbuf[:-6])
    return h.digest()[:6]


def _guarded_check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
    """``MAVLink.check_signature`` with the HMAC verified before any timestamp is stored.

    Same acceptance rules as pymavlink's (a stream's timestamps must increase;
    a new stream may be at most one minute behind our timestamp), but a packet
    whose signature is wrong changes no state.  The reason of a rejection is
    left in ``self._se23_sigfail`` for the link's counters.
    """
    signing = self.signing
    key = signing.secret_key
    if key is None or len(msgbuf) < 13:
        self._se23_sigfail = "bad_signature"
        return False
    if _signature(key, msgbuf) != bytes(msgbuf[-6:]):
        self._se23_sigfail = "bad_signature"
        return False
    tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    stream_key = (msgbuf[-13], srcSystem, srcComponent)
    last = signing.stream_timestamps.get(stream_key)
    if last is not None:
        if timestamp <= last:
            self._se23_sigfail = "replay"
            return False
    elif timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        self._se23_sigfail = "replay"
        return False
    signing.stream_timestamps[stream_key] = timestamp
    if timestamp > signing.timestamp:
        signing.timestamp = timestamp
    return True


def install_signing(mav, config: SigningConfig, counters: dict | None = None) -> None:
    """Enable MAVLink 2 signing on a pymavlink ``MAVLink`` object, with the guard.

    ``counters`` (a dict) receives ``rejected_unsigned``, ``rejected_bad_signature``
    and ``rejected_replay`` counts.
    """
    if not isinstance(config.key, (bytes, bytearray)) or len(config.key) != 32:
        raise SigningError("signing key: must be 32 bytes")
    counters = {} if counters is None else counters
    for k in ("rejected_unsigned", "rejected_bad_signature", "rejected_replay"):
        counters.setdefault(k, 0)
    s = mav.signing
    s.secret_key = bytes(config.key)
    s.sign_outgoing = bool(config.sign_outgoing)
    s.link_id = int(config.link_id) & 0xFF
    if config.store is not None:
        s.timestamp = config.store.initial_timestamp()
        s.stream_timestamps = dict(config.store.streams)
    else:
        s.timestamp = signing_timestamp_now()
    allow = frozenset(config.allow_unsigned)

    def allow_unsigned(m, msg_id) -> bool:
        reason = getattr(m, "_se23_sigfail", None) or "unsigned"
        m._se23_sigfail = None
        if reason == "unsigned" and msg_id in allow:
            return True
        counters["rejected_" + reason] = counters.get("rejected_" + reason, 0) + 1
        return False

    s.allow_unsigned_callback = allow_unsigned
    mav._se23_sigfail = None
    mav.check_signature = types.MethodType(_guarded_check_signature, mav)


def signing_guard_selftest() -> bool:
    """True when the guard stops a forged future-timestamp packet from locking out a sender.

    Builds a signed sender and a receiver with the same key, delivers one forged
    packet (sender's ids, wrong signature, timestamp a year ahead) and then a
    genuine packet; the genuine one must be accepted.
    """
    key = hashlib.sha256(b"se23gen-selftest").digest()
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tx.signing.secret_key = key
    tx.signing.sign_outgoing = True
    tx.signing.link_id = 3
    tx.signing.timestamp = signing_timestamp_now()
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    install_signing(rx, SigningConfig(key=key))
    good1 = bytearray(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx))
    forged = bytearray(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx))
    future = tx.signing.timestamp + 365 * 24 * 3600 * 100_000
    forged[-12:-6] = struct.pack("<Q", future)[:6]
    good2 = bytearray(tx.heartbeat_encode(2, 12, 0, 0, 3).pack(tx))
    ok = True
    try:
        rx.decode(good1)
    except mavlink.MAVError:
        ok = False
    try:
        rx.decode(forged)
        ok = False
    except mavlink.MAVError:
        pass
    try:
        rx.decode(good2)
    except mavlink.MAVError:
        ok = False
    return ok


# --------------------------------------------------------------------------------------
# Frame parsing
# --------------------------------------------------------------------------------------

_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_MAX_BUFFER = 4096


class FrameParser:
    """Finds MAVLink frames in bytes and decodes them with pymavlink's ``MAVLink.decode``.

    ``feed(data, datagram)`` returns the decoded messages; bad frames are
    counted (``bad_frames``), skipped bytes counted (``garbage_bytes``) and the
    scan resumes one byte after a bad frame's start marker.  Frames of message
    ids outside the dialect are dropped the same way (``unknown_frames``):
    pymavlink decodes those before any CRC check, so they cannot be trusted to
    delimit anything.  With
    ``datagram=True`` the data is one datagram: an incomplete frame at its end
    is discarded; otherwise it is kept (bounded) for the next call.
    Never raises.
    """

    def __init__(self, mav) -> None:
        self.mav = mav
        self.buf = bytearray()
        self.bad_frames = 0
        self.garbage_bytes = 0
        self.unknown_frames = 0
        self.decode_errors: dict[str, int] = {}

    def _bad(self, reason: str) -> None:
        self.bad_frames += 1
        key = reason.split(" ", 3)[:3]
        k = " ".join(key)
        if len(self.decode_errors) < 64 or k in self.decode_errors:
            self.decode_errors[k] = self.decode_errors.get(k, 0) + 1

    def feed(self, data, datagram: bool = True) -> list:
        out: list = []
        if datagram:
            buf = bytearray(data)
        else:
            self.buf += data
            buf = self.buf
        n = len(buf)
        i = 0
        decode = self.mav.decode
        while i < n:
            b = buf[i]
            if b != _V2 and b != _V1:
                j = i + 1
                while j < n and buf[j] != _V2 and buf[j] != _V1:
                    j += 1
                self.garbage_bytes += j - i
                i = j
                continue
            if b == _V2:
                if n - i < 3:
                    if datagram:
                        self.garbage_bytes += n - i
                        i = n
                    break
                length = buf[i + 1] + 12
                flags = buf[i + 2]
                if flags & _SIGNED:
                    length += 13
                if flags & ~_SIGNED:
                    self._bad("invalid incompat_flags")
                    self.garbage_bytes += 1
                    i += 1
                    continue
            else:
                if n - i < 2:
                    if datagram:
                        self.garbage_bytes += n - i
                        i = n
                    break
                length = buf[i + 1] + 8
            if n - i < length:
                if not datagram:
                    break  # wait for the rest of the frame
                # a datagram holds whole frames: this marker is not a frame start
                self.garbage_bytes += 1
                i += 1
                continue
            frame = buf[i : i + length]
            try:
                msg = decode(frame)
            except mavlink.MAVError as exc:
                self._bad(str(getattr(exc, "message", exc)))
                self.garbage_bytes += 1
                i += 1
                continue
            except Exception as exc:  # noqa: BLE001 - the receive path must survive anything
                self._bad(f"exception {type(exc).__name__}")
                self.garbage_bytes += 1
                i += 1
                continue
            if msg.get_type().startswith("UNKNOWN"):
                # pymavlink returns ids it does not know before checking any CRC: such a
                # "frame" proves nothing about where frames are, so resync past its marker
                self.unknown_frames += 1
                self.garbage_bytes += 1
                i += 1
                continue
            out.append(msg)
            i += length
        if datagram:
            if i < n:
                self.garbage_bytes += n - i
        else:
            del buf[:i]
            if len(buf) > _MAX_BUFFER:
                self.garbage_bytes += len(buf)
                buf.clear()
        return out


# --------------------------------------------------------------------------------------
# Transports
# --------------------------------------------------------------------------------------


class _UdpTransport:
    """A pymavlink UDP socket read and written directly (datagrams, peer addresses)."""

    datagram = True

    def __init__(self, conn) -> None:
        self.conn = conn
        self.sock = conn.port
        self.server = bool(conn.udp_server)
        self.dest = None if self.server else conn.destination_addr
        self.peers: list = []  # udpin: who to answer (pymavlink answers every client)
        self.locked_peer = None

    def fileno(self):
        return self.sock.fileno()

    def recv(self):
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            return None
        if self.server and self.locked_peer is None and addr not in self.peers:
            if len(self.peers) < 16:
                self.peers.append(addr)
        return data, addr

    def send(self, buf) -> bool:
        try:
            if self.server:
                targets = [self.locked_peer] if self.locked_peer else self.peers
                for a in targets:
                    self.sock.sendto(buf, a)
                return bool(targets)
            self.sock.sendto(buf, self.dest)
            return True
        except OSError:
            return False

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


#: Bytes a stream link may hold back when the peer does not keep up (about 0.3 s
#: of the companion's stream); a frame that would overflow it is dropped whole.
STREAM_TX_QUEUE_MAX = 16384


class _StreamTransport:
    """TCP or serial through the pymavlink mavfile's own recv; writes of our own.

    A real-time loop must never block on a write: the descriptor is made
    non-blocking and what the kernel does not take at once waits in a bounded
    queue (whole frames; a partly written frame is finished first), flushed
    at every send.  A frame that would overflow the queue is dropped whole and
    counted (``dropped``; the link's ``tx_dropped``), so the peer's parser
    never sees a torn frame and the loop never waits for a slow peer.
    """

    datagram = False

    def __init__(self, conn) -> None:
        self.conn = conn
        self.locked_peer = None
        self._txq = bytearray()
        self.dropped = 0
        self.last_dropped = False
        self._fd: int | None = None  # the descriptor made non-blocking (tcpin: per client)

    def _write_fd(self) -> int | None:
        """The descriptor to write to, non-blocking; None: use the mavfile's write;
        -1: a listening TCP link with no client yet (nothing to write to)."""
        if getattr(self.conn, "listen", None) is not None and self.conn.port is None:
            return -1
        fd = self.fileno()
        if fd != self._fd:
            self._txq.clear()  # a new peer (tcpin) never starts mid-frame
            self._fd = fd
            if fd is not None:
                try:
                    os.set_blocking(fd, False)
                except OSError:
                    self._fd = None
        return self._fd

    def fileno(self):
        try:
            return self.conn.fd if self.conn.fd is not None else self.conn.port.fileno()
        except Exception:  # noqa: BLE001
            return None

    def recv(self):
        try:
            data = self.conn.recv(4096)
        except Exception:  # noqa: BLE001 - a dead port reads as no data
            return None
        if not data:
            return None
        if isinstance(data, str):
            data = data.encode("latin-1")
        return bytes(data), None

    def send(self, buf) -> bool:
        self.last_dropped = False
        fd = self._write_fd()
        if fd == -1:
            return True  # as a datagram to a port nobody listens on
        if fd is None:
            try:
                self.conn.write(buf)
                return True
            except Exception:  # noqa: BLE001
                return False
        if len(self._txq) + len(buf) > STREAM_TX_QUEUE_MAX:
            self.flush()
            if len(self._txq) + len(buf) > STREAM_TX_QUEUE_MAX:
                self.dropped += 1
                self.last_dropped = True
                return False
        self._txq += buf
        return self.flush()

    def flush(self) -> bool:
        """Write what the kernel takes now; False on a hard error (a dead port)."""
        while self._txq:
            try:
                n = os.write(self._fd, self._txq)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            if n <= 0:
                return True
            del self._txq[:n]
        return True

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001
            pass


class _MemoryTransport:
    """One end of an in-process datagram pipe (lockstep tests, fault injection)."""

    datagram = True

    def __init__(self, name: str) -> None:
        self.name = name
        self.inbox: deque = deque()
        self.peer: _MemoryTransport | None = None
        self.locked_peer = None
        self.closed = False
        #: Optional filter on what this end sends: f(bytes) -> bytes | list[bytes] | None.
        self.tx_filter: Callable | None = None

    def fileno(self):
        return None

    def recv(self):
        if self.inbox:
            return self.inbox.popleft()
        return None

    def inject(self, data: bytes, addr=("inject", 0)) -> None:
        """Deliver bytes to this end as if they came from ``addr``."""
        self.inbox.append((bytes(data), addr))

    def send(self, buf) -> bool:
        if self.closed or self.peer is None or self.peer.closed:
            return False
        out = self.tx_filter(bytes(buf)) if self.tx_filter is not None else bytes(buf)
        if out is None:
            return True
        for d in out if isinstance(out, list) else [out]:
            self.peer.inbox.append((d, (self.name, 0)))
        return True

    def close(self) -> None:
        self.closed = True


# --------------------------------------------------------------------------------------
# Link
# --------------------------------------------------------------------------------------


@dataclass
class Received:
    """A decoded message with its monotonic receipt time and (datagram) source address."""

    msg: Any
    t_rx: float
    addr: Any = None


class _NullFile:
    def write(self, buf) -> None:  # MAVLink.send is never used; packing only
        pass


@dataclass
class Link:
    """One MAVLink endpoint: pack and send, receive and decode, counted and stamped.

    Use :func:`open_link` or :func:`memory_link_pair` to make one.  Counters
    (``counters``): ``rx_datagrams``, ``rx_bytes``, ``rx_messages``,
    ``rx_bad_frames``, ``rx_garbage_bytes``, ``rejected_address`` (datagrams
    from a peer other than the locked one), the signing rejections
    (``rejected_unsigned``, ``rejected_bad_signature``, ``rejected_replay``),
    ``tx_messages``, ``tx_errors``, ``tx_blocked``, ``tx_dropped`` (a stream
    link's frames dropped whole because the peer did not keep up).
    """

    url: str
    transport: Any
    mav: Any
    clock: Any
    signing: SigningConfig | None = None
    counters: dict = field(default_factory=dict)
    sends_blocked: bool = False

    def __post_init__(self) -> None:
        for k in (
            "rx_datagrams",
            "rx_bytes",
            "rx_messages",
            "rx_bad_frames",
            "rx_garbage_bytes",
            "rejected_address",
            "tx_messages",
            "tx_errors",
            "tx_blocked",
            "tx_dropped",
        ):
            self.counters.setdefault(k, 0)
        self.parser = FrameParser(self.mav)
        if self.signing is not None:
            install_signing(self.mav, self.signing, self.counters)

    # -- receive ---------------------------------------------------------------------

    def poll(self, max_reads: int = 256) -> list[Received]:
        """Everything that has arrived (non-blocking), decoded and stamped on receipt."""
        out: list[Received] = []
        tr = self.transport
        c = self.counters
        now = self.clock.now
        for _ in range(max_reads):
            got = tr.recv()
            if got is None:
                break
            data, addr = got
            t_rx = now()
            c["rx_datagrams"] += 1
            c["rx_bytes"] += len(data)
            if tr.locked_peer is not None and addr is not None and addr != tr.locked_peer:
                c["rejected_address"] += 1
                continue
            bad0, gb0 = self.parser.bad_frames, self.parser.garbage_bytes
            msgs = self.parser.feed(data, tr.datagram)
            c["rx_bad_frames"] += self.parser.bad_frames - bad0
            c["rx_garbage_bytes"] += self.parser.garbage_bytes - gb0
            for m in msgs:
                out.append(Received(m, t_rx, addr))
            c["rx_messages"] += len(msgs)
        return out

    def feed(self, data: bytes, addr=None) -> list[Received]:
        """Decode bytes as if received now (tests; the fuzz harness)."""
        t_rx = self.clock.now()
        msgs = self.parser.feed(data, True)
        return [Received(m, t_rx, addr) for m in msgs]

    def wait(self, timeout: float) -> bool:
        """Block until data may be readable or ``timeout`` s pass (always bounded)."""
        fd = self.transport.fileno()
        timeout = max(0.0, min(float(timeout), 1.0))
        if fd is None:
            if isinstance(self.transport, _MemoryTransport) and self.transport.inbox:
                return True
            time.sleep(timeout)
            return False
        try:
            r, _, _ = select.select([fd], [], [], timeout)
            return bool(r)
        except (OSError, ValueError):
            time.sleep(timeout)
            return False

    def lock_peer(self, addr) -> None:
        """Accept datagrams only from ``addr`` and send only to it (udpin links)."""
        if addr is not None and getattr(self.transport, "datagram", False):
            self.transport.locked_peer = addr

    # -- send ------------------------------------------------------------------------

    def pack(self, msg) -> bytes:
        """Bytes of a message (sequence number advanced; signed when signing is on)."""
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def send(self, msg) -> bool:
        """Pack and send; False (counted) when blocked or the transport failed."""
        if self.sends_blocked:
            self.counters["tx_blocked"] += 1
            return False
        try:
            buf = self.pack(msg)
        except Exception:  # noqa: BLE001 - a bad field value must not kill the loop
            self.counters["tx_errors"] += 1
            return False
        return self.send_bytes(buf)

    def send_bytes(self, buf: bytes) -> bool:
        if self.sends_blocked:
            self.counters["tx_blocked"] += 1
            return False
        ok = self.transport.send(buf)
        if ok:
            self.counters["tx_messages"] += 1
        elif getattr(self.transport, "last_dropped", False):
            self.counters["tx_dropped"] += 1
        else:
            self.counters["tx_errors"] += 1
        return ok

    def block_sends(self) -> None:
        """Stop every further send (the watchdog's stop): irreversible for this link."""
        self.sends_blocked = True

    def refresh_signing_time(self) -> None:
        """Keep our signing timestamp at least the wall clock (call about once a second)."""
        if self.signing is not None:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, signing_timestamp_now())

    def save_signing_state(self) -> None:
        if self.signing is not None and self.signing.store is not None:
            s = self.mav.signing
            self.signing.store.save(s.timestamp, s.stream_timestamps)

    def close(self) -> None:
        self.save_signing_state()
        self.transport.close()


#: URL schemes :func:`check_url` accepts (pymavlink's network forms).
URL_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
_HOSTNAME = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}))*")


class LinkError(ValueError):
    """A link URL that is malformed or cannot be opened (one line, no traceback)."""


def check_url(url) -> str:
    """``url`` if it is a link this module can open, else :class:`LinkError` saying why.

    Network: ``udpin:HOST:PORT``, ``udpout:``, ``udp:``, ``tcp:``, ``tcpin:`` with
    HOST an IPv4 address (each octet <= 255), ``localhost`` or a host name, and
    PORT an integer in [1, 65535] (a listener, udpin / udp / tcpin, may take 0:
    any free port).  Serial: a device path ``/dev/...`` with an
    optional ``,BAUD`` (integer in [1, 10000000]).
    """
    import ipaddress

    allowed = (
        "udpin:|udpout:|udp:|tcp:|tcpin:HOST:PORT (PORT in [1, 65535]) or a serial "
        "device /dev/NAME[,BAUD]"
    )
    if not isinstance(url, str) or not url or url != url.strip():
        raise LinkError(f"link URL {url!r}: expected {allowed}")
    if url.startswith("/"):
        dev, sep, baud = url.partition(",")
        if sep and not (baud.isdigit() and 1 <= int(baud) <= 10_000_000):
            raise LinkError(f"link URL {url!r}: baud {baud!r} is not an integer in [1, 1e7]")
        if not Path(dev).exists():
            raise LinkError(f"link URL {url!r}: no such device {dev}")
        return url
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in URL_SCHEMES or not host or not port:
        raise LinkError(f"link URL {url!r}: expected {allowed}")
    lo = 0 if scheme in ("udpin", "udp", "tcpin") else 1  # a listener may take port 0
    if not (port.isdigit() and lo <= int(port) <= 65535):
        raise LinkError(f"link URL {url!r}: port {port!r} is not an integer in [{lo}, 65535]")
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise LinkError(f"link URL {url!r}: {host!r} is not an IPv4 address") from None
    elif not _HOSTNAME.fullmatch(host):
        raise LinkError(f"link URL {url!r}: {host!r} is not a host name or IPv4 address")
    return url


def open_link(
    url: str,
    source_system: int,
    source_component: int,
    *,
    clock=None,
    signing: SigningConfig | None = None,
    baud: int = 921600,
) -> Link:
    """A :class:`Link` for a pymavlink URL (``udpin:``/``udpout:``/``tcp:``/serial).

    The URL is checked first (:func:`check_url`); a URL that is malformed or
    cannot be opened (a refused TCP connection, a missing device) raises
    :class:`LinkError` with one line saying why.

    pymavlink opens the transport (``robust_parsing=True``); the link parses
    with :class:`FrameParser`.  Serial URLs: ``/dev/ttyACM0`` or
    ``/dev/ttyACM0,57600``.
    """
    check_url(url)
    clock = MonotonicClock() if clock is None else clock
    dev = url
    if "," in url and not url.startswith(("udp", "tcp")):
        dev, b = url.rsplit(",", 1)
        baud = int(b)
    import contextlib
    import io

    try:
        # pymavlink prints its own connection errors; the LinkError below says it once
        with contextlib.redirect_stdout(io.StringIO()):
            conn = mavutil.mavlink_connection(
                dev,
                baud=baud,
                source_system=source_system,
                source_component=source_component,
                robust_parsing=True,
                dialect=DIALECT,
                autoreconnect=False,
            )
    except Exception as exc:  # noqa: BLE001 - socket / serial errors of every kind
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise LinkError(f"link {url}: cannot open ({reason})") from None
    conn.robust_parsing = True
    conn.mav.robust_parsing = True
    if isinstance(conn, mavutil.mavudp):
        transport = _UdpTransport(conn)
    else:
        transport = _StreamTransport(conn)
    return Link(url=url, transport=transport, mav=conn.mav, clock=clock, signing=signing)


def memory_link_pair(
    a_ids: tuple[int, int],
    b_ids: tuple[int, int],
    *,
    clock=None,
    a_signing: SigningConfig | None = None,
    b_signing: SigningConfig | None = None,
) -> tuple[Link, Link]:
    """Two connected in-process links (ids (sysid, compid) of each end)."""
    clock = ManualClock() if clock is None else clock
    ta, tb = _MemoryTransport("a"), _MemoryTransport("b")
    ta.peer, tb.peer = tb, ta
    la = Link(
        url="memory:a",
        transport=ta,
        mav=mavlink.MAVLink(_NullFile(), srcSystem=a_ids[0], srcComponent=a_ids[1]),
        clock=clock,
        signing=a_signing,
    )
    lb = Link(
        url="memory:b",
        transport=tb,
        mav=mavlink.MAVLink(_NullFile(), srcSystem=b_ids[0], srcComponent=b_ids[1]),
        clock=clock,
        signing=b_signing,
    )
    return la, lb


def packer(sysid: int, compid: int, signing: SigningConfig | None = None):
    """A bare pymavlink ``MAVLink`` object for building frames (tests, injectors)."""
    mav = mavlink.MAVLink(_NullFile(), srcSystem=sysid, srcComponent=compid)
    if signing is not None:
        install_signing(mav, signing)
    return mav


def frame(mav, msg) -> bytes:
    """Pack ``msg`` with ``mav`` (sequence advanced)."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return bytes(buf)
