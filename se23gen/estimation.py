"""The companion's translational estimate from the pose: a model-aided Kalman filter.

A motion-capture pose carries no velocity.  Differencing it and low-passing the
difference (the ``fd_lowpass`` estimator of :mod:`se23gen.sim.scenarios` and the
bridge's fallback) buys 2 cm/s of noise at 1 mm of position noise with ~48 ms of
lag -- at 4.7 m/s on a 1.5 m circle that lag alone is 0.7 m/s of velocity error,
and it dominates every controller's tracking error on the ``aggressive``
scenario.  The vehicle's own model knows better: between two poses the
acceleration is what the commanded thrust does (the paper's control model,
``docs/CONVENTIONS.md``, "Models")::

    p' = v,   v' = f R e3 / m - g e3 - R D R^T v / m + b,   b' = w_b,

with ``b`` the world-frame acceleration the model misses (a mass error, a gust,
drag mismatch: a random walk) and ``f`` the thrust the companion commanded.  The
filter is a Kalman filter on ``(p, v, b)`` per world axis:

* **predict** (every control step of ``h`` s): the state by the model above with
  the measured attitude (propagated between poses by the gyro, ``R <- R exp(w h)``);
  the covariance by the kinematic chain ``p' = v, v' = b + n_a, b' = n_b`` (white
  acceleration noise of spectral density ``accel_psd``, bias random walk
  ``bias_psd``).  The drag's damping ``D / m`` (<~ 0.4 /s) is left out of the
  covariance: over a pose period it changes the gain by well under 1 %.  The
  three axes share one 3x3 covariance, since their models and noises are equal;
* **correct** (each pose): the position with noise ``pos_sigma_m``; the attitude
  is the pose's (the filter does not estimate it).

It depends on nothing but the vehicle parameters the controller believes (mass,
g, D) and the three noise figures, so the simulator and the bridge use the same
filter on any plant.  Numbers: ``python tests/estimator_lag.py`` prints the lag
and noise against the fd_lowpass estimator on the aggressive references.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from se23gen import validate
from se23gen.exceptions import ConfigError

__all__ = ["BRIDGE_ESTIMATORS", "ESTIMATORS", "EstimatorConfig", "ModelAidedKF"]

#: The companion-side estimators a run may put between the sensor and the controller:
#: "none" (the controller sees the measurement as sampled) or "model_kf" (this module).
ESTIMATORS = ("none", "model_kf")
#: The bridge's velocity estimators (``se23gen fly --estimator``, firmware_bridge.estimator):
#: "fd_lowpass" (the source's velocity, else a low-passed difference) or "model_kf".
BRIDGE_ESTIMATORS = ("fd_lowpass", "model_kf")
_CLS = "EstimatorConfig"


@dataclass(frozen=True)
class EstimatorConfig:
    """The filter's noise figures, validated at construction (SI units).

    Fields:
        pos_sigma_m: std of a pose's position, per axis, in (0, 1] m.
        accel_psd: spectral density of the unmodelled acceleration,
            in (0, 1e4] (m/s^2)^2 s.
        bias_psd: spectral density of the bias's random walk, in [0, 1e4] (m/s^3)^2 s.
    """

    pos_sigma_m: float = 1e-3
    # (the aggressive scenario's tracking is flat in both over 0.25..4: these are the
    # quietest that lose nothing there; python tests/estimator_lag.py)
    accel_psd: float = 0.25
    bias_psd: float = 1.0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(
            self,
            "pos_sigma_m",
            validate.positive(f"{_CLS}.pos_sigma_m", self.pos_sigma_m, 1.0, unit="m"),
        )
        s(
            self,
            "accel_psd",
            validate.positive(f"{_CLS}.accel_psd", self.accel_psd, 1e4, unit="(m/s^2)^2 s"),
        )
        s(
            self,
            "bias_psd",
            validate.number(f"{_CLS}.bias_psd", self.bias_psd, 0.0, 1e4, unit="(m/s^3)^2 s"),
        )


class ModelAidedKF:
    """Position, velocity and acceleration bias from poses and the commanded thrust.

    ``ModelAidedKF(params, config)``; :meth:`reset` from an 18-state, then per control
    step :meth:`predict` (the step's length, the thrust commanded over it, the body
    rates) and, when a pose arrived, :meth:`correct`.  :meth:`state18` is the
    estimate in the controllers' layout ``[p, v, R row-major, w]``.
    """

    def __init__(self, params, config: EstimatorConfig | None = None) -> None:
        from se23gen.lie import so3_exp_fast  # (loads CasADi lazily, as the bridge wants)

        self._so3_exp = so3_exp_fast
        self.config = EstimatorConfig() if config is None else config
        if not isinstance(self.config, EstimatorConfig):
            raise ConfigError("ModelAidedKF.config", "an EstimatorConfig", self.config)
        self.m = float(params.mass)
        self.g = float(params.g)
        self.D = np.asarray(params.D, float)
        self.x = np.zeros((3, 3))  # rows: p, v, b; columns: world x, y, z
        self.P = np.zeros((3, 3))
        self.R = np.eye(3)
        self.w = np.zeros(3)
        self.started = False

    def reset(self, x18: np.ndarray, vel_sigma: float = 1.0, bias_sigma: float = 1.0) -> None:
        """Start at the 18-state ``x18`` (p, v, R, w), with these prior stds of v and b."""
        x18 = np.asarray(x18, float)
        self.x[0] = x18[0:3]
        self.x[1] = x18[3:6]
        self.x[2] = 0.0
        self.R = x18[6:15].reshape(3, 3).copy()
        self.w = x18[15:18].copy()
        self.P = np.diag([self.config.pos_sigma_m**2, vel_sigma**2, bias_sigma**2])
        self.started = True

    def acceleration(self, thrust: float) -> np.ndarray:
        """The model's acceleration at the estimate under ``thrust`` (N), bias included."""
        R, v = self.R, self.x[1]
        a = (thrust / self.m) * R[:, 2] - (R @ (self.D @ (R.T @ v))) / self.m + self.x[2]
        a[2] -= self.g
        return a

    def predict(self, h: float, thrust: float, rates: np.ndarray) -> None:
        """Carry the estimate ``h`` s forward under ``thrust`` (N) and body ``rates`` (rad/s)."""
        if not (self.started and h > 0.0):
            return
        # (a command the companion could not send is no information: hover thrust instead)
        a = self.acceleration(thrust if math.isfinite(thrust) else self.m * self.g)
        self.x[0] += h * self.x[1] + 0.5 * h * h * a
        self.x[1] += h * a
        w = np.asarray(rates, float)
        if np.all(np.isfinite(w)):
            self.R = self.R @ self._so3_exp(w * h)
            self.w = w.copy()
        F = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
        qa, qb = self.config.accel_psd, self.config.bias_psd
        # the exact discretisation of the white noises through the chain (Van Loan's
        # integral, closed form): n_a enters v, n_b enters b
        Q = qa * np.array([[h**3 / 3, h**2 / 2, 0.0], [h**2 / 2, h, 0.0], [0.0, 0.0, 0.0]])
        Q += qb * np.array(
            [
                [h**5 / 20, h**4 / 8, h**3 / 6],
                [h**4 / 8, h**3 / 3, h**2 / 2],
                [h**3 / 6, h**2 / 2, h],
            ]
        )
        self.P = F @ self.P @ F.T + Q

    def correct(self, p: np.ndarray, R: np.ndarray) -> None:
        """Take a pose: position ``p`` (3,) by the Kalman update, attitude ``R`` (3, 3) as is."""
        P = self.P
        K = P[:, 0] / (P[0, 0] + self.config.pos_sigma_m**2)  # one gain serves the three axes
        self.x += np.outer(K, np.asarray(p, float) - self.x[0])
        self.P = P - np.outer(K, P[0])
        self.P = 0.5 * (self.P + self.P.T)
        self.R = np.asarray(R, float).reshape(3, 3).copy()

    def state18(self) -> np.ndarray:
        out = np.empty(18)
        out[0:3] = self.x[0]
        out[3:6] = self.x[1]
        out[6:15] = self.R.reshape(9)
        out[15:18] = self.w
        return out

    @property
    def bias(self) -> np.ndarray:
        """The estimated unmodelled acceleration b (m/s^2, world)."""
        return self.x[2].copy()
