"""The simulated measurement: what a controller sees of the true plant state.

Implements the measurement model of :mod:`se23gen.sim.scenarios`: a motion-capture
pose (position, attitude) at the pose rate, a velocity estimate updated with
each pose sample ("sampled" or "fd_lowpass"), gyro body rates and an
accelerometer.  One model, two noise sources:

* :class:`DrawnNoise` (the simulator's): every sample drawn up front from
  independent streams of one seed (one stream per source: position, attitude,
  velocity, gyro), so changing one sigma leaves the other sources' noise
  unchanged (common random numbers across scenarios) and a run is reproducible
  from its seed alone;
* :class:`StreamNoise` (the SITL's): one generator, drawn on demand in the
  order the samples are taken (a pose sample draws position, then attitude when
  its sigma is > 0, then velocity for the "sampled" estimator; each gyro read
  draws its own).

:class:`PoseEstimate` is the pose sample and the velocity estimator, on either
source; :class:`Sensor` is the simulator's per-step measurement (pose every
``pose_period_steps`` steps, held in between; gyro every step), and, when the
scenario names one (``Scenario.estimator = "model_kf"``), the companion-side
estimator after it (:class:`se23gen.estimation.ModelAidedKF`: the controller then
sees the filter's p, v, R, predicted every step from the commanded thrust and the
gyro and corrected at each pose; the vehicle tells it each command,
:meth:`Sensor.commanded`).  The SITL
samples a :class:`PoseEstimate` on its own clock (``firmware_bridge/sitl``).
"""

from __future__ import annotations

import math

import numpy as np

from se23gen.estimation import ModelAidedKF
from se23gen.lie import so3_exp_fast
from se23gen.model import QuadrotorParams
from se23gen.sim.scenarios import Scenario

__all__ = [
    "DrawnNoise",
    "PoseEstimate",
    "Sensor",
    "StreamNoise",
    "accelerometer",
]


class DrawnNoise:
    """The simulator's noise: drawn up front, one independent stream per source.

    ``pos(j)``, ``att(j)``, ``vel(j)`` of pose sample j (of ``n_steps //
    pose_period_steps + 1``), ``gyro(i)`` of control step i (of ``n_steps + 1``);
    each a (3,) array already scaled by its sigma.
    """

    def __init__(self, scenario: Scenario, n_steps: int, seed) -> None:
        sc = scenario
        n_samples = -(-int(n_steps) // sc.pose_period_steps) + 1
        ss = np.random.SeedSequence(seed)
        g_pos, g_att, g_vel, g_gyro = (np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(4))
        self._pos = sc.pos_noise_m * g_pos.standard_normal((n_samples, 3))
        self._att = math.radians(sc.att_noise_deg) * g_att.standard_normal((n_samples, 3))
        self._vel = sc.vel_noise_mps * g_vel.standard_normal((n_samples, 3))
        self._gyro = sc.gyro_noise_rps * g_gyro.standard_normal((int(n_steps) + 1, 3))

    def pos(self, j: int) -> np.ndarray:
        return self._pos[j]

    def att(self, j: int) -> np.ndarray:
        return self._att[j]

    def vel(self, j: int) -> np.ndarray:
        return self._vel[j]

    def gyro(self, i: int) -> np.ndarray:
        return self._gyro[i]


class StreamNoise:
    """The SITL's noise: one generator (``numpy.random.default_rng(seed)``), drawn on demand.

    Same methods as :class:`DrawnNoise`; the index is ignored, each call draws
    the next three normals of the one stream.
    """

    def __init__(self, scenario: Scenario, seed) -> None:
        self.rng = np.random.default_rng(seed)
        self.pos_sigma = scenario.pos_noise_m
        self.att_sigma = math.radians(scenario.att_noise_deg)
        self.vel_sigma = scenario.vel_noise_mps
        self.gyro_sigma = scenario.gyro_noise_rps

    def pos(self, j: int = 0) -> np.ndarray:
        return self.pos_sigma * self.rng.standard_normal(3)

    def att(self, j: int = 0) -> np.ndarray:
        return self.att_sigma * self.rng.standard_normal(3)

    def vel(self, j: int = 0) -> np.ndarray:
        return self.vel_sigma * self.rng.standard_normal(3)

    def gyro(self, i: int = 0) -> np.ndarray:
        return self.gyro_sigma * self.rng.standard_normal(3)


class PoseEstimate:
    """The latest pose sample and velocity estimate: ``p`` (3,), ``v`` (3,), ``R`` (3, 3).

    ``PoseEstimate(scenario, period_s, noise, x0)``: ``period_s`` is the time
    between samples the "fd_lowpass" estimator differences over; ``x0`` (the
    18-state) gives the values before the first sample (p and R of x0, v = 0).
    :meth:`sample` takes a new sample of the true 18-state ``x``:
    ``p = p_true + pos``, ``R = R_true exp(skew(att))`` (R_true itself, a view of
    ``x``, when the attitude sigma is 0), and ``v = v_true + vel`` ("sampled")
    or the low-pass of the finite difference of consecutive ``p``
    ("fd_lowpass", started at ``v_true`` on the first sample).
    """

    def __init__(self, scenario: Scenario, period_s: float, noise, x0: np.ndarray) -> None:
        self.noise = noise
        self.period_s = float(period_s)
        self.fd_lowpass = scenario.vel_estimator == "fd_lowpass"
        self.alpha = scenario.velocity_filter_alpha or 1.0
        self.use_att = math.radians(scenario.att_noise_deg) > 0.0
        self.reset(x0)

    def reset(self, x0: np.ndarray) -> None:
        """Before any sample: p and R of ``x0``, v = 0; the estimator starts afresh."""
        self.p = x0[0:3].copy()
        self.v = np.zeros(3)
        self.R = x0[6:15].reshape(3, 3).copy()
        self._p_prev: np.ndarray | None = None

    def sample(self, x: np.ndarray, j: int = 0) -> PoseEstimate:
        """Sample ``x`` (pose sample number ``j`` for :class:`DrawnNoise`); returns self."""
        p = x[0:3] + self.noise.pos(j)
        R = x[6:15].reshape(3, 3)
        if self.use_att:
            R = R @ so3_exp_fast(self.noise.att(j))
        if self.fd_lowpass:
            if self._p_prev is None:
                v = x[3:6].copy()
            else:
                v = self.v + self.alpha * ((p - self._p_prev) / self.period_s - self.v)
            self._p_prev = p
        else:
            v = x[3:6] + self.noise.vel(j)
        self.p, self.v, self.R = p, v, R
        return self


def accelerometer(x: np.ndarray, u: np.ndarray, plant: QuadrotorParams, resting: bool):
    """Specific force (m/s^2, body FLU) of state ``x`` under applied input ``u``.

    In flight the thrust and the rotor drag, ``(0, 0, f / m) - D v_b / m``; at
    rest on the ground the reaction to gravity, ``R^T (0, 0, g)``.
    """
    R = x[6:15].reshape(3, 3)
    if resting:
        return R.T @ np.array([0.0, 0.0, plant.g])
    v_b = R.T @ x[3:6]
    return np.array([0.0, 0.0, u[0] / plant.mass]) - (plant.D @ v_b) / plant.mass


class Sensor:
    """The simulator's measurement of an 18-state [p, v, R row-major, w] for one run.

    ``Sensor(scenario, n_steps, seed)``; :meth:`measure` is called once per
    control step with the step index and the true state and writes the measured
    18-state into ``out``: the pose of the latest sample (every
    ``pose_period_steps`` steps, :class:`DrawnNoise`), held in between, and the
    gyro of this step.  A perfect-state scenario measures the state itself.
    """

    def __init__(self, scenario: Scenario, n_steps: int, seed) -> None:
        self.period = scenario.pose_period_steps
        self.perfect = scenario.perfect_state
        self.noise = DrawnNoise(scenario, n_steps, seed)
        self.pose = PoseEstimate(scenario, scenario.pose_period_s, self.noise, np.zeros(18))
        self._held = np.zeros(15)
        self.dt = scenario.dt
        # the companion's estimator (scenario.estimator): fed the poses and the commands
        self.kf = None
        if scenario.estimator == "model_kf" and not self.perfect:
            self.kf = ModelAidedKF(scenario.controller_params, scenario.estimator_config)
        self.thrust_cmd = scenario.controller_params.mass * scenario.controller_params.g

    def commanded(self, u_cmd: np.ndarray) -> None:
        """The command the controller issued this step (what the companion knows it sent)."""
        self.thrust_cmd = float(u_cmd[0])

    def measure(self, i: int, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the measurement of true state ``x`` at control step ``i`` into ``out``
        (with the scenario's estimator: its estimate from the measurements so far)."""
        if self.perfect:
            out[:] = x
            return out
        held = self._held
        new_pose = i % self.period == 0
        if new_pose:
            pose = self.pose.sample(x, i // self.period)
            held[0:3] = pose.p
            held[3:6] = pose.v
            held[6:15] = pose.R.reshape(9)
        out[0:15] = held
        out[15:18] = x[15:18] + self.noise.gyro(i)
        kf = self.kf
        if kf is not None:
            if not kf.started:
                kf.reset(out)
            else:
                kf.predict(self.dt, self.thrust_cmd, out[15:18])
                if new_pose:
                    kf.correct(held[0:3], held[6:15])
            out[0:15] = kf.state18()[0:15]
        return out
