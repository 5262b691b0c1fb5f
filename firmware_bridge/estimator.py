"""The companion's state estimate: the last accepted pose, predicted forward to each cycle.

Between pose samples (100 Hz against the loop's 500 Hz) the state is predicted
forward from the last accepted sample's validity time with the paper's control
model (``docs/CONVENTIONS.md``, "Models": ``p' = v``,
``v' = -g e3 + f R e3 / m - R D R^T v / m``, with the last commanded thrust f)
and the gyro (``R' = R skew(w)``, integrated as ``R <- R exp(skew(w h))``, the
SO(3) exponential of :mod:`se23gen.lie`), in steps of at most one period.

Velocity, by ``estimator`` (``se23gen fly --estimator``):

* ``"fd_lowpass"`` (default): the source's when it carries one; otherwise
  (ATT_POS_MOCAP) a finite difference of consecutive positions, on the sender's
  timestamps, through the first-order low-pass ``v <- v + alpha (dp/dt - v)``;
  alpha = 0.19 by default (the ``realistic`` scenario's estimator: about 2 cm/s of
  noise for 1 mm of position noise at 100 Hz, and a lag of about
  T/2 + T (1 - alpha) / alpha = 48 ms);
* ``"model_kf"``: the model-aided Kalman filter of :mod:`se23gen.estimation` (the
  simulator's, one implementation) on the poses alone -- a source's velocity is
  not used, since a motion-capture or EKF velocity carries its own filter's lag.
  The filter's state lives at the samples' validity times: each sample is
  predicted to from the previous one under the thrust last commanded, then
  corrected; the prediction to each cycle below starts from it and adds the
  filter's bias (the acceleration the model misses).

Body rates: the gyro when it is fresh (under 0.1 s old), else the commanded rates.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_bridge import safety as sf
from se23gen.estimation import BRIDGE_ESTIMATORS

__all__ = ["ESTIMATORS", "PREDICT_MAX_STEPS", "StateEstimator"]

#: ``se23gen fly --estimator`` choices (module docstring; named once, in se23gen.estimation).
ESTIMATORS = BRIDGE_ESTIMATORS

#: The estimator's prediction takes at most this many steps per call.
PREDICT_MAX_STEPS = 64
#: A gyro sample older than this (s) is not used: the commanded rates are.
GYRO_FRESH_S = 0.1
#: Past this age (s) of the last sample only the attitude is predicted (the
#: translational model would integrate a stale velocity into a drift).
TRANSLATION_HORIZON_S = 0.5


class StateEstimator:
    """Last accepted pose, predicted forward with the model and the gyro (module docstring).

    ``floor``: the ground height (m) below which the prediction does not sink
    while ``on_ground_clamp`` holds (set once the flight is planned).
    """

    def __init__(
        self, params, max_step: float, vel_alpha: float, estimator: str = "fd_lowpass",
        pos_sigma_m: float = 1e-3,
    ) -> None:  # fmt: skip
        # (imported here: se23gen.lie loads CasADi, which importing the bridge should not)
        # so3_exp_fast: the scalar Rodrigues (~10 us; so3_exp's general path costs ~80 us,
        # 3.5 % of a 2 ms period)
        from se23gen.lie import so3_exp_fast

        self._so3_exp = so3_exp_fast
        self.m = float(params.mass)
        self.g = float(params.g)
        self.D = np.asarray(params.D, float)
        self.max_step = float(max_step)
        self.alpha = float(vel_alpha)
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.w = np.zeros(3)
        self.t = math.nan
        self.t_sample = -math.inf
        self.valid = False
        self.f_cmd = self.m * self.g
        self.w_cmd = np.zeros(3)
        self.gyro = np.zeros(3)
        self.t_gyro = -math.inf
        self._fd_prev = None
        self.v_fd = np.zeros(3)
        self.on_ground_clamp = True
        self.floor = -math.inf
        self.kf = None  # the model-aided filter (estimator "model_kf"), at t_sample
        self.bias = np.zeros(3)  # its unmodelled acceleration, used by the prediction
        if estimator == "model_kf":
            from se23gen.estimation import EstimatorConfig, ModelAidedKF

            self.kf = ModelAidedKF(params, EstimatorConfig(pos_sigma_m=pos_sigma_m))
        elif estimator != "fd_lowpass":
            raise ValueError(f"estimator {estimator!r}: allowed {', '.join(ESTIMATORS)}")

    def gyro_sample(self, w: np.ndarray, t_rx: float) -> None:
        self.gyro = w
        self.t_gyro = t_rx

    def _filtered(self, s: sf.PoseSample) -> np.ndarray:
        """The model-aided filter's velocity at the sample's validity time (p and R of
        the filter too: the sample's position, filtered)."""
        kf = self.kf
        h = s.t_valid - self.t_sample
        if not kf.started or not (0.0 <= h < TRANSLATION_HORIZON_S):
            x18 = np.zeros(18)
            x18[0:3] = s.p
            x18[3:6] = self.v if (self.valid and kf.started) else 0.0
            x18[6:15] = s.R.reshape(9)
            kf.reset(x18)  # a first sample, or one after a gap the model cannot bridge
        else:
            kf.predict(h, self.f_cmd, self._rates(s.t_valid))
            kf.correct(s.p, s.R)
        self.bias = kf.bias
        return kf.x[1].copy()

    def accept(self, s: sf.PoseSample, now: float) -> None:
        """Take a validated sample as the state at its validity time; predict to ``now``."""
        if self.kf is not None:
            v = self._filtered(s)
            s_p = self.kf.x[0].copy()
        elif s.v is None:
            # finite difference + low-pass on the sender's clock
            if self._fd_prev is None:
                self.v_fd = np.zeros(3) if not self.valid else self.v.copy()
            else:
                p0, t0 = self._fd_prev
                h = s.t_src - t0
                if 1e-4 < h < 0.5:
                    self.v_fd = self.v_fd + self.alpha * ((s.p - p0) / h - self.v_fd)
            self._fd_prev = (s.p.copy(), s.t_src)
            v = self.v_fd
        else:
            v = s.v
        if self.kf is None:
            s_p = s.p.copy()
        self.p = s_p
        self.v = np.array(v, float)
        self.R = s.R.copy()
        if s.w is not None:
            self.gyro = s.w
            self.t_gyro = s.t_rx
        self.t = s.t_valid
        self.t_sample = s.t_valid
        self.valid = True
        self.predict(now)

    def _rates(self, now: float) -> np.ndarray:
        return self.gyro if now - self.t_gyro < GYRO_FRESH_S else self.w_cmd

    def predict(self, now: float) -> None:
        """Carry the state forward to ``now`` (nothing before the first sample)."""
        if not self.valid:
            return
        if now - self.t > 1.0:  # far too old to integrate: keep attitude moving only
            self.t = now - 1.0
        w = self._rates(now)
        full = (now - self.t_sample) <= TRANSLATION_HORIZON_S
        m, g, D = self.m, self.g, self.D
        # steps of at most one period, and at most PREDICT_MAX_STEPS of them per call (a
        # late sample costs a bounded time; steps lengthen only past that span)
        max_step = max(self.max_step, (now - self.t) / PREDICT_MAX_STEPS)
        # every step but the last is max_step long: one exponential serves them all
        h_exp, rot = math.nan, None
        while now - self.t > 1e-9:
            h = min(max_step, now - self.t)
            R = self.R
            if full:
                a = (self.f_cmd / m) * R[:, 2] - (R @ (D @ (R.T @ self.v))) / m + self.bias
                a[2] -= g
                self.p = self.p + self.v * h + 0.5 * h * h * a
                self.v = self.v + a * h
                if self.on_ground_clamp and self.p[2] < self.floor:
                    self.p[2] = self.floor
                    if self.v[2] < 0:
                        self.v[2] = 0.0
            if h != h_exp:
                h_exp, rot = h, self._so3_exp(w * h)
            self.R = R @ rot
            self.t += h
        self.w = w

    def state18(self) -> np.ndarray:
        """``[p, v, R row-major, w]``: the controllers' 18-state (docs/CONVENTIONS.md)."""
        x = np.empty(18)
        x[0:3] = self.p
        x[3:6] = self.v
        x[6:15] = self.R.reshape(9)
        x[15:18] = self.w
        return x
