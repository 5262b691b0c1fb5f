"""The simulated vehicle, free of MAVLink: what the simulator flies and the SITL wraps.

The split ArduPilot makes between ``libraries/SITL`` (physics) and its MAVLink
layer: :class:`Vehicle` is the physics and the sensors of a
:mod:`se23gen.sim.scenarios` scenario; :func:`se23gen.sim.runner.simulate`
puts a controller in front of it, ``firmware_bridge/sitl`` an autopilot.  One
control period, in order::

    command -> DelayLine -> saturation -> plant (rate loop, f_ext = gust) -> ground

* **actuation delay** (:class:`DelayLine`): the plant receives the command of
  ``scenario.delay_steps`` periods earlier; the line starts full of
  ``delay_fill`` (the simulator: the reference's first input; the SITL: zeros);
* **saturation**: thrust in [thrust_min, thrust_max], |w_i| <= rate_max (the
  vehicle's own limits); with the motors off (a disarmed SITL) the plant gets 0;
* **plant**: one fused RK4 Function call per period
  (:class:`se23gen.sim.plant.PlantStepper`, docs/CONVENTIONS.md "Models": the
  control model with rotor drag behind the body-rate loop), with the gust as
  the world-frame force ``f_ext``;
* **gust** (:class:`Gust`): a constant force on the periods [k0, k1) of the
  vehicle's step count;
* **ground** (``ground=True``, the SITL's; the simulator flies without one): at
  z <= 0 and with thrust along z at most the weight (``f R33 <= m g``) the
  vehicle rests (z, v and w zero, the plant not stepped); a step that ends
  below z = 0 puts it back on the ground at rest, level with its yaw, and
  reports a :class:`Touch`;
* **sensors** (:mod:`se23gen.sim.sensors`): the pose sample and velocity
  estimator (:class:`~se23gen.sim.sensors.PoseEstimate`), gyro and
  accelerometer.  A run of known length (``n_steps`` given, the simulator) draws
  its noise up front (:class:`~se23gen.sim.sensors.DrawnNoise`) and measures
  every step (:meth:`measure`); an open-ended one (the SITL) draws on demand
  (:class:`~se23gen.sim.sensors.StreamNoise`) and samples its pose on its own
  clock (:meth:`sample_pose`, with ``pose_period_s`` between samples).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from se23gen.lie import so3_from_yaw, so3_yaw
from se23gen.sim.plant import PlantStepper
from se23gen.sim.scenarios import Scenario
from se23gen.sim.sensors import PoseEstimate, Sensor, StreamNoise, accelerometer

__all__ = ["DelayLine", "Gust", "Touch", "Vehicle"]

#: Height (m) at or below which a vehicle with too little thrust to lift off rests.
REST_HEIGHT = 1e-9
_NO_FORCE = np.zeros(3)
_NO_FORCE.flags.writeable = False


class DelayLine:
    """A transport delay of ``n`` control periods on 4-vectors, starting full of ``fill``.

    :meth:`push` writes the command of ``n`` pushes earlier into ``out`` (the
    command itself when ``n`` is 0) and stores the new one.
    """

    def __init__(self, n: int, fill=None) -> None:
        self.n = int(n)
        self._buf = np.zeros((max(1, self.n), 4))
        if fill is not None:
            self._buf[:] = fill
        self._head = 0

    def push(self, u: np.ndarray, out: np.ndarray) -> np.ndarray:
        if self.n:
            out[:] = self._buf[self._head]
            self._buf[self._head] = u
            self._head += 1
            if self._head == self.n:
                self._head = 0
        else:
            out[:] = u
        return out


class Gust:
    """A world-frame force (N) on the control periods [k0, k1) of a vehicle's step count."""

    def __init__(self, force=(0.0, 0.0, 0.0), k0: int = 0, k1: int = 0) -> None:
        self.force = np.array(force, dtype=float)
        self.k0 = int(k0)
        self.k1 = int(k1)

    @classmethod
    def of_run(cls, scenario: Scenario, duration: float, n_before: int, n_track: int) -> Gust:
        """The scenario's gust in a simulated run: ``scenario.gust_steps(duration)`` of the
        ``n_track`` tracking steps, after ``n_before`` steps (the hover phase)."""
        k0, k1 = scenario.gust_steps(duration)
        return cls(scenario.gust_force_n, n_before + k0, n_before + min(k1, n_track))

    @classmethod
    def between(cls, force, t0: float, t1: float, dt: float) -> Gust:
        """The gust on the periods k whose start k dt is in [t0, t1), exactly as compared."""
        return cls(force, _first_step_at(t0, dt), _first_step_at(t1, dt))

    def force_at(self, k: int) -> np.ndarray:
        """The force over period k (a read-only zero vector outside [k0, k1))."""
        return self.force if self.k0 <= k < self.k1 else _NO_FORCE

    def over(self, n: int) -> np.ndarray:
        """(n, 3): the force over each of the periods 0 .. n - 1."""
        f = np.zeros((n, 3))
        f[max(0, self.k0) : self.k1] = self.force
        return f


def _first_step_at(t: float, dt: float) -> int:
    """The least k >= 0 with k * dt >= t (the float comparison, not the rounded quotient)."""
    k = max(0, math.ceil(t / dt)) if math.isfinite(t) else 0
    while k > 0 and (k - 1) * dt >= t:
        k -= 1
    while k * dt < t:
        k += 1
    return k


class Touch(NamedTuple):
    """A step that ended at or below the ground: its vertical speed (m/s) and tilt (deg)."""

    vz: float
    tilt_deg: float


class Vehicle:
    """One simulated quadrotor of ``scenario`` (module docstring).

    Attributes: ``x`` (18,) the true state [p, v, R row-major, w]; ``u`` (4,)
    the input the plant receives this period (after delay and saturation);
    ``f_ext`` (3,) the force on it; ``k`` the periods stepped; ``pose`` the
    latest :class:`~se23gen.sim.sensors.PoseEstimate`; ``stepper`` the
    :class:`~se23gen.sim.plant.PlantStepper` (``x``, ``u``, ``f_ext`` are its
    bound arrays).
    """

    def __init__(
        self,
        scenario: Scenario,
        seed,
        *,
        n_steps: int | None = None,
        pose_period_s: float | None = None,
        substeps: int | None = None,
        delay_fill=None,
        ground: bool = False,
    ) -> None:
        self.scenario = scenario
        self.params = scenario.plant
        self.dt = scenario.dt
        self.stepper = PlantStepper(self.params, self.dt, substeps)
        self.x = self.stepper.x
        self.u = self.stepper.u
        self.f_ext = self.stepper.f_ext
        self.k = 0
        self.delay = DelayLine(scenario.delay_steps, delay_fill)
        self.gust = Gust()
        self.ground = bool(ground)
        p = self.params
        self._lo = np.array([p.thrust_min, *(-r for r in p.rate_max)])
        self._hi = np.array([p.thrust_max, *p.rate_max])
        self._weight = p.mass * p.g
        if n_steps is not None:
            self.sensor = Sensor(scenario, n_steps, seed)
            self.noise = self.sensor.noise
            self.pose = self.sensor.pose
        else:
            self.sensor = None
            self.noise = StreamNoise(scenario, seed)
            period = scenario.pose_period_s if pose_period_s is None else pose_period_s
            self.pose = PoseEstimate(scenario, period, self.noise, self.x)

    # ---- physics -------------------------------------------------------------------

    def place(self, p, R) -> None:
        """Put the vehicle at rest at position ``p`` with attitude ``R`` (3, 3)."""
        x = self.x
        x[:] = 0.0
        x[0:3] = p
        x[6:15] = np.asarray(R).reshape(9)

    def actuate(self, u_cmd, motors_on: bool = True) -> np.ndarray:
        """This period's command through the delay line and the saturation; returns :attr:`u`."""
        if self.sensor is not None:
            self.sensor.commanded(u_cmd)  # the companion's estimator knows what it sent
        u = self.delay.push(u_cmd, self.u)
        if motors_on:
            np.clip(u, self._lo, self._hi, out=u)
        else:
            u[:] = 0.0
        return u

    def step(self) -> Touch | None:
        """One period under :attr:`u` and the gust; with a ground, the :class:`Touch` if any."""
        self.f_ext[:] = self.gust.force_at(self.k)
        self.k += 1
        x = self.x
        if not self.ground:
            self.stepper.advance()
            return None
        if x[2] <= REST_HEIGHT and self.u[0] * x[14] <= self._weight:
            # resting on the ground: the contact force balances the rest
            x[2] = 0.0
            x[3:6] = 0.0
            x[15:18] = 0.0
        else:
            self.stepper.advance()
        return self._contact()

    def _contact(self) -> Touch | None:
        x = self.x
        if x[2] > 0.0:
            return None
        touch = Touch(float(x[5]), math.degrees(math.acos(max(-1.0, min(1.0, x[14])))))
        x[2] = 0.0
        yaw = so3_yaw(x[6:15])
        x[3:6] = 0.0
        x[6:15] = so3_from_yaw(yaw).reshape(9)
        x[15:18] = 0.0
        return touch

    # ---- sensors -------------------------------------------------------------------

    def measure(self, i: int, out: np.ndarray) -> np.ndarray:
        """The simulator's measurement at step ``i`` into ``out`` (its ``Sensor``)."""
        return self.sensor.measure(i, self.x, out)

    def sample_pose(self) -> PoseEstimate:
        """A new pose sample of the true state (:attr:`pose`, updated)."""
        return self.pose.sample(self.x)

    def gyro(self, i: int = 0) -> np.ndarray:
        """Body rates (FLU, rad/s) with the gyro noise (step ``i`` of drawn noise)."""
        return self.x[15:18] + self.noise.gyro(i)

    def accelerometer(self, resting: bool) -> np.ndarray:
        """Specific force (body FLU, m/s^2) under :attr:`u`; ``resting``: on the ground."""
        return accelerometer(self.x, self.u, self.params, resting)
