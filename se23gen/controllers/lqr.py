"""SE_2(3) LQR on the integral-augmented error dynamics (Cohen et al., the paper's baseline).

The paper's Section III: the left-invariant error ``xi = log(X^-1 X_r)^vee``
(eq:inv-error, eq:algebra-error), its linearised dynamics ``xi' = A xi + B du``
(eq:error-se23) with the input error ``du = (f_r - f, dR w_r - w)``
(eq:inputs-quad), augmented with the integral state ``xi_int' = c1 xi_p + xi_v``
(eq:error-state-aug), discretised by forward Euler as the paper says.

* :class:`TVLQR` -- the baseline: a finite-horizon, time-varying discrete LQR
  over the whole trajectory.  ``A_k, B_k`` come from the reference stage at
  ``t_k = start + k dt`` (one vectorised CasADi evaluation of
  :func:`se23gen.error.linearization_function`, augmented and discretised, mapped
  over all stages); the gains come from the backward Riccati recursion::

      K_k = (R + B_k' P_{k+1} B_k)^-1 B_k' P_{k+1} A_k
      P_k = Q + A_k' P_{k+1} (A_k - B_k K_k)

  with ``P_N`` the DARE solution of the final stage's model.  The gain table
  ``gains`` (n_steps, 4, 12) is plain numpy data (the C export loads it).
* :class:`DARELQR` -- infinite-horizon: one constant gain from the DARE of a
  stationary stage (hover by default).
* the DARE and the Riccati recursion live in :mod:`se23gen.controllers.riccati`
  (:func:`dare` is re-exported here).

Control law of both: ``du = -K_k [xi; xi_int]``, ``u = (f_r - du_f, dR w_r -
du_w)`` (eq:inputs-quad solved for u), then u is clamped to the vehicle limits
(thrust in [thrust_min, thrust_max], |w_i| <= rate_max_i; the attribute
``saturated`` tells whether the last step clamped).  The integral state
accumulates with the control period after the control is computed,
``xi_int += dt (c1 xi_p + xi_v)``, clamped to ``|xi_int_i| <= integral_max``
(anti-windup), unless ``freeze_integral`` is set (e.g. on the ground).  An
input that is not finite, not a rotation or implausible
(:class:`~se23gen.controllers.base.InputLimits`: |v|, |p|, the reference
thrust within the vehicle's limits, R_r a rotation) is INVALID_INPUT and
changes nothing.  The controllers' model ignores rotor drag unless
``model_drag=True`` (the paper's mismatch: drag only in the plant).

The plumbing every controller shares (input checks, the error state and dR
of a measured state against a stage, saturation, the vectorised stage models)
is :mod:`se23gen.controllers.common`.
"""

from __future__ import annotations

import time

import numpy as np

from se23gen import error, validate
from se23gen.controllers.base import InputLimits, Status, StepInfo
from se23gen.controllers.common import (
    PAPER_C1,
    check_reference_mass,
    check_step,
    error_and_rotation,
    fallback_input,
    hover_stage,
    input_limits,
    saturate,
    stage_models,
    weight_matrix,
)
from se23gen.controllers.riccati import dare, lqr_gain, riccati_recursion
from se23gen.exceptions import ConfigError
from se23gen.model import QuadrotorParams
from se23gen.reference import STAGE_SIZE

__all__ = [
    "DARELQR",
    "PAPER_C1",
    "PAPER_LQR_Q",
    "PAPER_LQR_R",
    "TVLQR",
    "dare",
    "error_and_rotation",
    "hover_stage",
    "lqr_gain",
    "riccati_recursion",
    "saturate",
    "stage_models",
]

#: The paper's LQR weights (Section IV-A): Q = diag(10 I, 10 I, 100 I, 0.1 I)
#: over (theta, v, p, int) and R = diag(0.05, 2.5, 2.5, 2.5) over (f, w); the
#: integral constant c1 = :data:`PAPER_C1` = 0.01.
PAPER_LQR_Q = (10.0,) * 3 + (10.0,) * 3 + (100.0,) * 3 + (0.1,) * 3
PAPER_LQR_R = (0.05, 2.5, 2.5, 2.5)
#: weights of the rate errors (rad/s) when the rate loop is in the model: those of
#: the rate inputs, so a rate error costs what the same rate command would
RATE_LAG_Q = (2.5,) * 3


class _ErrorStateLQR:
    """Shared step logic of the gain-scheduled LQRs: du = -K [xi; xi_int]."""

    name = "lqr"
    n_stages = 1

    def __init__(
        self, params, dt, Q, R, c1, integral, model_drag, integral_max=2.0, limits=None,
        rate_lag=False,
    ):  # fmt: skip
        if not isinstance(params, QuadrotorParams):
            raise ConfigError(f"{type(self).__name__}.params", "a QuadrotorParams", params)
        self.params = params
        self.dt = validate.positive(f"{type(self).__name__}.dt", dt, unit="s")
        self.window_step = self.dt
        self.integral = validate.boolean(f"{type(self).__name__}.integral", integral)
        self.rate_lag = validate.boolean(f"{type(self).__name__}.rate_lag", rate_lag)
        self.nx = error.NXI_AUG if self.integral else error.NXI
        if self.rate_lag:
            # the rate errors xi_w = dR w_r - w (measured rates) are states; the step
            # reads w_r' from the window's first two stages for the rate command
            self.nx += error.NXI_LAG
            self.n_stages = 2
            if len(np.atleast_1d(Q)) == self.nx - error.NXI_LAG and np.ndim(Q) == 1:
                Q = tuple(Q) + RATE_LAG_Q
        self.c1 = validate.positive(f"{type(self).__name__}.c1", c1)
        self.integral_max = validate.positive(
            f"{type(self).__name__}.integral_max", integral_max, 1e6, unit="m"
        )
        self.limits = input_limits(f"{type(self).__name__}.limits", limits)
        self.model_drag = validate.boolean(f"{type(self).__name__}.model_drag", model_drag)
        self.Q = weight_matrix(f"{type(self).__name__}.Q", Q, self.nx)
        self.R = weight_matrix(f"{type(self).__name__}.R", R, error.NU)
        if np.min(np.linalg.eigvalsh(self.R)) <= 0:
            raise ConfigError(f"{type(self).__name__}.R", "positive definite", R)
        self.freeze_integral = False
        self.saturated = False
        self.xi_int = np.zeros(3)

    def reset(self) -> None:
        self.xi_int = np.zeros(3)
        self.saturated = False

    def _stage_models(self, stages, discretization: str) -> tuple[np.ndarray, np.ndarray]:
        """(A_k, B_k) of ``stages`` in this controller's model (its integral state, c1,
        drag and step dt)."""
        return stage_models(
            stages,
            self.params,
            model_drag=self.model_drag,
            integral=self.integral,
            c1=self.c1,
            h=self.dt,
            method=discretization,
            rate_lag=self.rate_lag,
        )

    def _gain(self, t: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        t_start = time.perf_counter()
        checked = check_step(t, state, window, self.n_stages, self.params, self.limits)
        if checked is None:
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        t, x, W = checked
        if self.rate_lag and x.size < 18:  # the rate errors need the measured rates
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        stage = W[0]
        xi, dR = error_and_rotation(x, stage)
        z = np.concatenate([xi, self.xi_int]) if self.integral else xi
        w_r = stage[16:19]
        if self.rate_lag:
            z = np.concatenate([z, dR @ w_r - x[15:18]])
            w_r_dot = (W[1, 16:19] - w_r) / self.window_step
            w_r = error.reference_rate_command(w_r, w_r_dot, self.params.rate_time_constant)
        du = -(self._gain(t) @ z)
        u_raw = error.input_from_error(du, stage[15], w_r, dR)
        u = saturate(u_raw, self.params)
        self.saturated = bool(np.any(u != u_raw))
        if self.integral and not self.freeze_integral:
            lim = self.integral_max
            self.xi_int = np.clip(self.xi_int + self.dt * (self.c1 * xi[6:9] + xi[3:6]), -lim, lim)
        return u, StepInfo(Status.OK, time.perf_counter() - t_start, 0)


class TVLQR(_ErrorStateLQR):
    """Finite-horizon time-varying LQR over the whole reference (the paper's baseline).

    Args:
        ref: a :class:`~se23gen.reference.Reference`; stages at
            ``t_k = ref.start + k dt``, k = 0 .. n_steps - 1, covering ``duration``.
        params: the controller's vehicle parameters (mass; limits for clamping).
        dt: control period = discretisation step (s), default 0.002.
        Q, R: weights, 12 (or 9 without ``integral``) and 4 diagonal values or
            matrices; default the paper's (:data:`PAPER_LQR_Q`, :data:`PAPER_LQR_R`).
        c1: integral-state constant (eq:error-state-aug), default 0.01.
        duration: horizon in s (default ``ref.duration``); after it the last
            (DARE) gain is held.
        terminal_cost: P_N; default the DARE solution of the final stage's model.
        model_drag: include the params' rotor drag D in A, B (default False).
        discretization: "euler" (the paper's) or "zoh".
        integral_max: anti-windup clamp of each |xi_int_i| (m), default 2.
        limits: :class:`~se23gen.controllers.base.InputLimits` (plausibility of the
            inputs; default limits).
        rate_lag: the vehicle's body-rate loop (first order, ``params.rate_time_constant``)
            in the model: three more states, the rate errors dR w_r - w of the
            measured rates (weights :data:`RATE_LAG_Q` appended to a Q of 12 / 9
            values), and rate commands w_r + tau w_r' (the window then has two
            stages).  Python only: the generated C has no rate states yet.

    ``ref`` must have been built for ``params``' mass (ConfigError otherwise).

    Attributes:
        gains: (n_steps, 4, nx) numpy gain table, K_k for t_k.
        times: (n_steps,) the t_k.
    """

    name = "lqr"

    def __init__(
        self,
        ref,
        params: QuadrotorParams,
        dt: float = 0.002,
        *,
        Q=PAPER_LQR_Q,
        R=PAPER_LQR_R,
        c1: float = PAPER_C1,
        integral: bool = True,
        duration: float | None = None,
        terminal_cost=None,
        model_drag: bool = False,
        discretization: str = "euler",
        integral_max: float = 2.0,
        limits: InputLimits | None = None,
        rate_lag: bool = False,
    ) -> None:
        super().__init__(params, dt, Q, R, c1, integral, model_drag, integral_max, limits, rate_lag)
        check_reference_mass("TVLQR.ref", ref, params)
        T = (
            ref.duration
            if duration is None
            else validate.positive("TVLQR.duration", duration, unit="s")
        )
        self.t0 = float(ref.start)
        n = int(round(T / self.dt)) + 1
        self.times = self.t0 + self.dt * np.arange(n)
        As, Bs = self._stage_models(ref.stages(self.times), discretization)
        if terminal_cost is None:
            P = dare(As[-1], Bs[-1], self.Q, self.R)
        else:
            P = weight_matrix("TVLQR.terminal_cost", terminal_cost, self.nx)
        self.terminal_cost = P
        self.gains = riccati_recursion(As, Bs, self.Q, self.R, P)

    def _gain(self, t: float) -> np.ndarray:
        k = int(round((t - self.t0) / self.dt))
        k = min(max(k, 0), self.gains.shape[0] - 1)
        return self.gains[k]


class DARELQR(_ErrorStateLQR):
    """Infinite-horizon LQR: one constant gain from the DARE at a stationary stage.

    ``stage`` (19,) defaults to hover (R_r = I, v_r = 0, f_r = m g, w_r = 0); at
    hover A, B do not depend on the position or the yaw.  Other arguments as
    for :class:`TVLQR`.
    """

    name = "lqr-dare"

    def __init__(
        self,
        params: QuadrotorParams,
        dt: float = 0.002,
        *,
        Q=PAPER_LQR_Q,
        R=PAPER_LQR_R,
        c1: float = PAPER_C1,
        integral: bool = True,
        stage=None,
        model_drag: bool = False,
        discretization: str = "euler",
        integral_max: float = 2.0,
        limits: InputLimits | None = None,
        rate_lag: bool = False,
    ) -> None:
        super().__init__(params, dt, Q, R, c1, integral, model_drag, integral_max, limits, rate_lag)
        s = hover_stage(params) if stage is None else np.asarray(stage, float).reshape(STAGE_SIZE)
        As, Bs = self._stage_models(s, discretization)
        self.P = dare(As[0], Bs[0], self.Q, self.R)
        self.gain = lqr_gain(As[0], Bs[0], self.P, self.R)

    def _gain(self, t: float) -> np.ndarray:
        return self.gain
