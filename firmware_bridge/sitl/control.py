"""The autopilot's own control: setpoints to vehicle inputs, and its flight modes' controller.

Every function here returns the vehicle input ``u = (f N, w FLU rad/s)`` the
SITL hands its vehicle (docs/CONVENTIONS.md "Tracking error and inputs"),
computed on the true state ``x`` (the autopilot's estimator is perfect):

* :func:`setpoint_command`: a SET_ATTITUDE_TARGET (type_mask: body rates in
  FRD and a normalised thrust, or an attitude target tracked with gain
  :data:`K_ATTITUDE`); the profile reads the thrust;
* :func:`level_command`: level at the current yaw (ArduCopter's GUID_TIMEOUT);
* :class:`ClimbRate`: an ArduCopter-like climb-rate loop (PI on the vertical
  speed) -> thrust;
* :class:`OwnFlight`: the autopilot's position controller for its own modes
  (hold, land, return to home then land, take off), the project's PIV
  controller on a setpoint moving at the mode's speed.
"""

from __future__ import annotations

import numpy as np

from firmware_bridge import mavlink_io as mio
from firmware_bridge.mavlink_io import mavlink
from se23gen.lie import so3_from_yaw, so3_vee, so3_yaw

__all__ = ["K_ATTITUDE", "ClimbRate", "OwnFlight", "level_command", "setpoint_command"]

#: Attitude gain (1/s) of the attitude targets and of the levelling.
K_ATTITUDE = 8.0


def attitude_error(R_des: np.ndarray, R: np.ndarray) -> np.ndarray:
    """vee of the antisymmetric part of R_des^T R: the attitude error the rate loop removes."""
    return so3_vee(0.5 * (R_des.T @ R - R.T @ R_des))


def setpoint_command(sitl, sp) -> np.ndarray:
    """(f, w) of setpoint ``sp`` = (t_rx, type_mask, q, rates_frd, thrust) on ``sitl``'s state."""
    _, mask, q, rates_frd, thrust = sp
    R = sitl.x[6:15].reshape(3, 3)
    w = np.zeros(3)
    rates_ignored = (mask & 0b111) == 0b111
    if not rates_ignored:
        w = mio.body_from_frd(np.array(rates_frd, dtype=float))
        for i in range(3):
            if mask & (1 << i):
                w[i] = 0.0
    if not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE):
        R_des = mio.world_rot_from_quat_ned_frd(q)
        if np.isfinite(R_des).all():
            w = w - K_ATTITUDE * attitude_error(R_des, R)
    if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
        f = sitl.nominal.mass * sitl.nominal.g
    else:
        f = sitl.profile.setpoint_thrust(sitl, min(max(thrust, 0.0), 1.0))
    return np.array([f, *w])


def level_command(x: np.ndarray, thrust: float) -> np.ndarray:
    """(thrust, w) levelling the vehicle at its current yaw."""
    R = x[6:15].reshape(3, 3)
    e_R = attitude_error(so3_from_yaw(so3_yaw(R)), R)
    return np.array([thrust, *(-K_ATTITUDE * e_R)])


class ClimbRate:
    """ArduCopter-like climb-rate loop: PI on the vertical speed -> thrust (N).

    The integral (clamped to +-5 m/s^2) does not run on the ground.
    """

    def __init__(self, nominal, dt: float) -> None:
        self.mass = nominal.mass
        self.g = nominal.g
        self.dt = dt
        self.integral = 0.0

    def thrust(self, x: np.ndarray, vz_cmd: float, landed: bool) -> float:
        R33 = max(0.3, x[14])
        e = vz_cmd - x[5]
        if not landed:
            self.integral = min(max(self.integral + 2.0 * e * self.dt, -5.0), 5.0)
        return self.mass * (self.g + 3.0 * e + self.integral) / R33


class OwnFlight:
    """The autopilot's position controller for its own modes (module docstring).

    :meth:`enter` starts a mode's flight from the current state (``kind``:
    "hold", "land", "rtl" or "takeoff" to ``takeoff_alt``); :meth:`command`
    moves the setpoint ``p_sp`` towards ``target`` at the mode's speed and
    returns the PIV controller's input.  ``kind`` changes on its own: "rtl"
    becomes "land" over home, "takeoff" becomes "hold" at the altitude.
    Speeds and altitudes come from the profile's parameter roles.
    """

    def __init__(self, sitl) -> None:
        from se23gen.controllers import make_controller

        self.sitl = sitl
        self.piv = make_controller("pid", None, sitl.nominal, dt=sitl.dt)
        self.piv.reset()
        self.p_sp = sitl.x[0:3].copy()
        self.target = sitl.x[0:3].copy()
        self.kind = "idle"
        self.hold_yaw = sitl.yaw0

    def enter(self, kind: str, takeoff_alt: float | None = None) -> None:
        x = self.sitl.x
        p = x[0:3].copy()
        self.p_sp = p.copy()
        self.target = p.copy()
        self.hold_yaw = so3_yaw(x[6:15])
        self.piv.reset()
        if kind == "takeoff":
            self.target = np.array([p[0], p[1], takeoff_alt])
        self.kind = kind

    def _speed(self) -> float:
        """The setpoint's speed (m/s) in the current kind; moves on to the next kind."""
        sitl = self.sitl
        params, profile = sitl.params, sitl.profile
        if self.kind == "land":
            self.target = np.array([self.p_sp[0], self.p_sp[1], -0.5])
            return profile.land_speed(params)
        if self.kind == "rtl":
            alt = max(sitl.x[2], profile.rtl_alt(params))
            tgt = np.array([sitl.home_xyz[0], sitl.home_xyz[1], alt])
            if np.linalg.norm(self.p_sp[0:2] - tgt[0:2]) < 0.05:
                self.kind = "land"
            self.target = tgt
            return 1.0
        if self.kind == "takeoff":
            vmax = profile.takeoff_speed(params)
            if abs(self.p_sp[2] - self.target[2]) < 0.02:
                self.kind = "hold"
            return vmax
        return 1.0

    def command(self) -> np.ndarray:
        sitl = self.sitl
        dt = sitl.dt
        vmax = self._speed()
        d = self.target - self.p_sp
        nd = float(np.linalg.norm(d))
        v_sp = np.zeros(3)
        if nd > vmax * dt:
            v_sp = d / nd * vmax
            self.p_sp = self.p_sp + v_sp * dt
        else:
            self.p_sp = self.target.copy()
        stage = np.zeros(19)
        stage[0:3] = self.p_sp
        stage[3:6] = v_sp
        stage[6:15] = so3_from_yaw(self.hold_yaw).reshape(9)
        stage[15] = sitl.nominal.mass * sitl.nominal.g
        self.piv.freeze_integral = sitl.landed
        u, _ = self.piv.step(sitl.t_sim, sitl.x, stage.reshape(1, 19))
        return u
