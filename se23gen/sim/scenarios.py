"""Simulation scenarios: what the plant is, what the controller believes and what it measures.

A :class:`Scenario` is a frozen, validated description of one simulated
experiment, independent of the controller and the trajectory: the control
period, the true plant parameters and the controller's belief about them, the
measurement model (motion-capture pose rate and noise, velocity estimator,
gyro), the actuation delay, a wind gust, an initial hover phase under a
take-off controller and the initial tracking error.  It serialises to
canonical JSON (sorted keys, no spaces) and back.

Four constructors:

* :func:`paper`: the paper's Sim-I / Sim-II: dt = 2 ms, plant mass 1 kg and
  rotor drag D = diag(0.26, 0.28, 0.42) N s/m, the other parameters the
  defaults of :class:`~se23gen.model.QuadrotorParams` (a 5 ms rate loop), the
  perfect state every step, no delay, noise or gust.  The controller params
  equal the plant params; the paper's model mismatch (drag neglected in A, B)
  is the controllers' own ``model_drag=False`` default.
* :func:`realistic`: sim-to-real defaults (listed in its docstring), each
  overridable by keyword.
* :func:`aggressive`: :func:`realistic`'s vehicle, sensing, delay and gust
  flown on the fast trajectories from the start of the trajectory, with state
  constraints (a geofence and a tilt limit, :mod:`se23gen.sim.constraints`);
* :func:`montecarlo_sample`: Cohen-style robustness draws around a base
  scenario (optionally with the start inside the base's geofence).

Measurement model (implemented in :mod:`se23gen.sim.sensors`).  A pose
(position and attitude) is sampled every ``pose_period_steps`` control steps
and held in between (zero-order hold); the body rates come from a gyro at
every step.  Noise: position N(0, pos_noise_m^2) per axis; attitude
``R_meas = R exp(skew(d))`` with d ~ N(0, att_noise^2 I) a body-frame rotation
vector (so each component of log(R^T R_meas) has std att_noise; the angle
|d| is chi-distributed with mean ~1.6 att_noise); gyro N(0, gyro_noise_rps^2).
Velocity estimators (``vel_estimator``):

* ``"sampled"``: the true velocity at the pose sample plus N(0, vel_noise^2)
  per axis;
* ``"fd_lowpass"``: a finite difference of consecutive noisy positions
  (period T) filtered by a first-order low-pass ``v <- v + alpha (fd - v)``.
  For white position noise of std s the filtered noise has std
  ``(alpha s / T) sqrt(2 / (2 - alpha))`` (the difference noise is MA(1);
  derivation in :func:`fd_lowpass_alpha`), so alpha is chosen to make that
  ``vel_noise_mps``.  Realistic numbers (s = 1 mm, T = 10 ms, 2 cm/s) give
  alpha = 0.190, a filter time constant T (1 - alpha) / alpha = 43 ms and an
  estimate that lags the truth by about T/2 + 43 ms = 48 ms.  The filter starts
  at the true velocity at the first pose sample.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from se23gen import validate
from se23gen.estimation import ESTIMATORS, EstimatorConfig
from se23gen.exceptions import ConfigError
from se23gen.model import QuadrotorParams
from se23gen.sim.constraints import ConstraintSpec

__all__ = [
    "AGGRESSIVE_TRAJECTORIES",
    "PAPER_DRAG",
    "VEL_ESTIMATORS",
    "Scenario",
    "aggressive",
    "fd_lowpass_alpha",
    "fd_lowpass_noise",
    "montecarlo_sample",
    "paper",
    "realistic",
]

#: The paper scenario's rotor drag (N s/m), diagonal.
PAPER_DRAG = (0.26, 0.28, 0.42)
#: The "model_kf" filter's default (accel_psd, bias_psd): EstimatorConfig's defaults.
DEFAULT_ESTIMATOR_PSD = (EstimatorConfig.accel_psd, EstimatorConfig.bias_psd)
#: Velocity estimators of the measurement model.
VEL_ESTIMATORS = ("sampled", "fd_lowpass")
_TOL = 1e-9
_CLS = "Scenario"


def fd_lowpass_noise(alpha: float, pos_sigma: float, period: float) -> float:
    """Std of the finite-difference + low-pass velocity estimate under white position noise.

    With position noise n_k (std s), x_k = (n_k - n_{k-1}) / T and
    y_k = (1 - alpha) y_{k-1} + alpha x_k, expanding y_k in the n's gives
    y_k = (alpha / T) (n_k - alpha sum_{j>=1} (1 - alpha)^(j-1) n_{k-j}), whose
    variance is (alpha s / T)^2 (1 + alpha / (2 - alpha)) = (alpha s / T)^2 2 / (2 - alpha).
    """
    return alpha * pos_sigma / period * math.sqrt(2.0 / (2.0 - alpha))


def fd_lowpass_alpha(vel_sigma: float, pos_sigma: float, period: float) -> float:
    """The alpha in (0, 1] with :func:`fd_lowpass_noise` = vel_sigma.

    Solves 2 alpha^2 = c (2 - alpha), c = (vel_sigma T / pos_sigma)^2.
    """
    c = (vel_sigma * period / pos_sigma) ** 2
    return (-c + math.sqrt(c * c + 16.0 * c)) / 4.0


def _nonneg(field: str, value: Any, unit: str) -> float:
    return validate.number(field, value, 0.0, allowed=f">= 0 {unit} (finite)")


def _vector3(field: str, value: Any, unit: str) -> tuple:
    return validate.vector(field, value, 3, allowed=f"3 finite numbers ({unit})")


def _multiple_of_dt(field: str, value: float, dt: float, unit: str = "s") -> int:
    """value / dt as an integer, or ConfigError naming the field."""
    k = value / dt
    if abs(k - round(k)) > _TOL * max(1.0, k):
        raise ConfigError(field, f"a multiple of dt = {dt:g} {unit} (>= 0)", value)
    return int(round(k))


def _params(field: str, value: Any) -> QuadrotorParams:
    if isinstance(value, QuadrotorParams):
        return value
    if isinstance(value, dict):
        try:
            return QuadrotorParams(**value)
        except TypeError as exc:
            raise ConfigError(field, "QuadrotorParams fields", value, str(exc)) from exc
    raise ConfigError(field, "a se23gen.model.QuadrotorParams (or its dict)", value)


@dataclass(frozen=True)
class Scenario:
    """One simulated experiment (module docstring), validated at construction.

    Fields (SI units):
        name: label put into the metrics.
        dt: control period (s), in (0, 0.1].
        plant: the true vehicle (:class:`QuadrotorParams`).
        controller_params: what the controller believes (a controller factory
            takes these; the runner never passes them to the plant).
        pose_rate_hz: motion-capture pose rate; None = a pose every control
            step.  1 / (pose_rate_hz dt) must be an integer >= 1.  With None
            and zero noise the controller sees the exact state.
        pos_noise_m, att_noise_deg, vel_noise_mps: noise sigmas (per axis; the
            attitude one per rotation-vector component).
        vel_estimator: "sampled" or "fd_lowpass" (module docstring);
            "fd_lowpass" needs 0 < vel_noise_mps <= sqrt(2) pos_noise_m / T.
        gyro_noise_rps: body-rate measurement noise sigma (rad/s), every step.
        actuation_delay_s: transport delay of the commands, a multiple of dt:
            the plant receives the command issued delay / dt steps earlier.
        gust_force_n: world-frame force of the gust (N).
        gust_start_frac: start of the gust as a fraction in [0, 1] of the
            tracked run (trajectory clock, after the hover phase).
        gust_duration_s: gust length (s), >= 0; 0 = no gust.  The gust acts on
            the control periods starting in [start, start + duration).
        hover_start_s: time (s, a multiple of dt) hovering at the trajectory's
            start point under a take-off controller before the controller under
            test takes over; 0 = start on the trajectory.
        init_pos_offset_m, init_vel_offset_mps: initial position and velocity
            errors added to the reference (world frame).
        init_att_offset_rad: initial attitude error as a body-frame rotation
            vector d, R0 = R_r exp(skew(d)); |d| <= pi.
        constraints: None (no state constraints), or a
            :class:`~se23gen.sim.constraints.ConstraintSpec` (or its dict): the
            geofence and tilt limit derived from the reference flown, whose
            violations the run's metrics report.  Left out of ``to_dict`` when
            None, so the JSON of a scenario without constraints is unchanged.
        estimator: what stands between the sensor and the controller, one of
            :data:`se23gen.estimation.ESTIMATORS`: "none" (the controller sees the
            measurement) or "model_kf" (the companion's model-aided Kalman filter
            of :mod:`se23gen.estimation` on the poses and the commanded thrust,
            with the controller's params and ``pos_noise_m``).  Left out of
            ``to_dict`` when "none" (the JSON of older scenarios is unchanged).
        estimator_psd: the "model_kf" filter's (accel_psd, bias_psd) (see
            :class:`se23gen.estimation.EstimatorConfig`); left out of ``to_dict``
            at its default.
    """

    name: str = "custom"
    dt: float = 0.002
    plant: QuadrotorParams = dataclasses.field(default_factory=QuadrotorParams)
    controller_params: QuadrotorParams = dataclasses.field(default_factory=QuadrotorParams)
    pose_rate_hz: float | None = None
    pos_noise_m: float = 0.0
    att_noise_deg: float = 0.0
    vel_noise_mps: float = 0.0
    vel_estimator: str = "sampled"
    gyro_noise_rps: float = 0.0
    actuation_delay_s: float = 0.0
    gust_force_n: tuple = (0.0, 0.0, 0.0)
    gust_start_frac: float = 0.5
    gust_duration_s: float = 0.0
    hover_start_s: float = 0.0
    init_pos_offset_m: tuple = (0.0, 0.0, 0.0)
    init_att_offset_rad: tuple = (0.0, 0.0, 0.0)
    init_vel_offset_mps: tuple = (0.0, 0.0, 0.0)
    constraints: ConstraintSpec | None = None
    estimator: str = "none"
    estimator_psd: tuple = DEFAULT_ESTIMATOR_PSD

    def __post_init__(self) -> None:
        s = object.__setattr__
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"{_CLS}.name", "a non-empty string", self.name)
        dt = validate.positive(f"{_CLS}.dt", self.dt, 0.1, allowed="a control period in (0, 0.1] s")
        s(self, "dt", dt)
        s(self, "plant", _params(f"{_CLS}.plant", self.plant))
        s(self, "controller_params", _params(f"{_CLS}.controller_params", self.controller_params))

        self._validate_sensing(dt)

        delay = _nonneg(f"{_CLS}.actuation_delay_s", self.actuation_delay_s, "s")
        _multiple_of_dt(f"{_CLS}.actuation_delay_s", delay, dt)
        s(self, "actuation_delay_s", delay)

        s(self, "gust_force_n", _vector3(f"{_CLS}.gust_force_n", self.gust_force_n, "N"))
        frac = validate.number(
            f"{_CLS}.gust_start_frac",
            self.gust_start_frac,
            0.0,
            1.0,
            allowed="a fraction in [0, 1]",
        )
        s(self, "gust_start_frac", frac)
        s(self, "gust_duration_s", _nonneg(f"{_CLS}.gust_duration_s", self.gust_duration_s, "s"))

        hover = _nonneg(f"{_CLS}.hover_start_s", self.hover_start_s, "s")
        _multiple_of_dt(f"{_CLS}.hover_start_s", hover, dt)
        s(self, "hover_start_s", hover)

        s(
            self,
            "init_pos_offset_m",
            _vector3(f"{_CLS}.init_pos_offset_m", self.init_pos_offset_m, "m"),
        )
        s(
            self,
            "init_vel_offset_mps",
            _vector3(f"{_CLS}.init_vel_offset_mps", self.init_vel_offset_mps, "m/s"),
        )
        att = _vector3(f"{_CLS}.init_att_offset_rad", self.init_att_offset_rad, "rad")
        if np.linalg.norm(att) > math.pi + _TOL:
            raise ConfigError(
                f"{_CLS}.init_att_offset_rad", "a rotation vector of norm <= pi rad", att
            )
        s(self, "init_att_offset_rad", att)
        s(self, "constraints", ConstraintSpec.of(f"{_CLS}.constraints", self.constraints))
        s(self, "estimator", validate.one_of(f"{_CLS}.estimator", self.estimator, ESTIMATORS))
        psd = validate.vector(f"{_CLS}.estimator_psd", self.estimator_psd, 2, 0.0)
        s(self, "estimator_psd", tuple(psd))
        try:  # the densities' ranges are EstimatorConfig's (one rule)
            self.estimator_config  # noqa: B018
        except ConfigError as exc:
            raise ConfigError(
                f"{_CLS}.estimator_psd", "(accel_psd, bias_psd) as " + str(exc), psd
            ) from None

    def _validate_sensing(self, dt: float) -> None:
        """The measurement model's fields (pose rate, noises, velocity estimator)."""
        s = object.__setattr__
        if self.pose_rate_hz is not None:
            allowed = f"None or a rate in (0, 1 / dt = {1.0 / dt:g}] Hz dividing 1 / dt"
            rate = validate.positive(
                f"{_CLS}.pose_rate_hz", self.pose_rate_hz, 1.0 / dt * (1.0 + _TOL), allowed=allowed
            )
            m = 1.0 / (rate * dt)
            if abs(m - round(m)) > _TOL * m:
                raise ConfigError(
                    f"{_CLS}.pose_rate_hz",
                    allowed,
                    self.pose_rate_hz,
                    f"1 / (rate dt) = {m:.6g} is not an integer",
                )
            s(self, "pose_rate_hz", rate)
        for f, unit in (
            ("pos_noise_m", "m"),
            ("att_noise_deg", "deg"),
            ("vel_noise_mps", "m/s"),
            ("gyro_noise_rps", "rad/s"),
        ):
            s(self, f, _nonneg(f"{_CLS}.{f}", getattr(self, f), unit))
        if self.vel_estimator not in VEL_ESTIMATORS:
            raise ConfigError(
                f"{_CLS}.vel_estimator",
                " | ".join(f'"{e}"' for e in VEL_ESTIMATORS),
                self.vel_estimator,
            )
        if self.vel_estimator == "fd_lowpass":
            T = self.pose_period_s
            vmax = math.sqrt(2.0) * self.pos_noise_m / T
            if not (self.pos_noise_m > 0.0 and 0.0 < self.vel_noise_mps <= vmax * (1 + _TOL)):
                raise ConfigError(
                    f"{_CLS}.vel_noise_mps",
                    f"(0, sqrt(2) pos_noise_m / T = {vmax:.4g}] m/s with pos_noise_m > 0 "
                    f'for vel_estimator "fd_lowpass" (T = {T:g} s); use "sampled" otherwise',
                    self.vel_noise_mps,
                )

    # ---- derived quantities --------------------------------------------------------

    @property
    def pose_period_steps(self) -> int:
        """Control steps per pose sample (1 when pose_rate_hz is None)."""
        if self.pose_rate_hz is None:
            return 1
        return int(round(1.0 / (self.pose_rate_hz * self.dt)))

    @property
    def pose_period_s(self) -> float:
        return self.pose_period_steps * self.dt

    @property
    def delay_steps(self) -> int:
        """actuation_delay_s / dt."""
        return int(round(self.actuation_delay_s / self.dt))

    @property
    def hover_steps(self) -> int:
        """hover_start_s / dt."""
        return int(round(self.hover_start_s / self.dt))

    @property
    def velocity_filter_alpha(self) -> float | None:
        """The fd_lowpass filter gain (None for the sampled estimator)."""
        if self.vel_estimator != "fd_lowpass":
            return None
        return fd_lowpass_alpha(self.vel_noise_mps, self.pos_noise_m, self.pose_period_s)

    @property
    def estimator_config(self) -> EstimatorConfig:
        """The "model_kf" estimator's noise figures: the pose's position sigma (at least
        0.1 mm: a noiseless pose still comes at the pose rate) and ``estimator_psd``."""
        qa, qb = self.estimator_psd
        return EstimatorConfig(pos_sigma_m=max(self.pos_noise_m, 1e-4), accel_psd=qa, bias_psd=qb)

    @property
    def perfect_state(self) -> bool:
        """True when the controller sees the exact state every step."""
        return (
            self.pose_period_steps == 1
            and self.vel_estimator == "sampled"
            and self.pos_noise_m == self.att_noise_deg == self.vel_noise_mps == 0.0
            and self.gyro_noise_rps == 0.0
        )

    def gust_steps(self, duration: float) -> tuple[int, int]:
        """[k0, k1): tracking steps whose period starts in [start, start + gust_duration_s).

        start = gust_start_frac * duration on the trajectory clock; step k starts
        at k dt.  (k0 == k1 when there is no gust.)
        """
        if self.gust_duration_s == 0.0 or not any(self.gust_force_n):
            return 0, 0
        t0 = self.gust_start_frac * duration
        k0 = math.ceil(t0 / self.dt - _TOL)
        k1 = math.ceil((t0 + self.gust_duration_s) / self.dt - _TOL)
        return k0, k1

    # ---- copies and serialisation --------------------------------------------------

    def replace(self, **changes: Any) -> Scenario:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if (f.name, v) in (
                ("constraints", None),
                ("estimator", "none"),
                ("estimator_psd", DEFAULT_ESTIMATOR_PSD),
            ):
                continue
            out[f.name] = v.to_dict() if isinstance(v, (QuadrotorParams, ConstraintSpec)) else v
        return out

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        if not isinstance(d, dict):
            raise ConfigError(_CLS, "a dict of Scenario fields", d)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"{_CLS}.{unknown[0]}", f"one of {sorted(names)}", unknown[0])
        return cls(**d)

    @classmethod
    def from_json(cls, text: str) -> Scenario:
        return cls.from_dict(json.loads(text))


# --------------------------------------------------------------------------------------
# Constructors
# --------------------------------------------------------------------------------------


def paper(**overrides: Any) -> Scenario:
    """The paper's Sim-I / Sim-II (module docstring); keywords override fields."""
    params = QuadrotorParams(mass=1.0, drag=PAPER_DRAG)
    base = Scenario(name="paper", dt=0.002, plant=params, controller_params=params)
    return base.replace(**overrides) if overrides else base


#: realistic()'s defaults, also the Monte Carlo draws' estimation noise.
REALISTIC_SENSING = {
    "pose_rate_hz": 100.0,
    "pos_noise_m": 1e-3,
    "att_noise_deg": 0.5,
    "vel_noise_mps": 0.02,
    "vel_estimator": "fd_lowpass",
    "gyro_noise_rps": 0.005,
}


def realistic(**overrides: Any) -> Scenario:
    """Sim-to-real defaults; keywords override fields (the defaults below stay fixed).

    * dt = 2 ms; the controller runs every dt on the latest measurement;
    * motion capture at 100 Hz, held between samples: position noise 1 mm,
      attitude noise 0.5 deg (rotation-vector components); velocity by the
      fd_lowpass estimator tuned to 2 cm/s of noise (alpha = 0.190, ~48 ms lag);
      gyro body rates every step with 0.005 rad/s noise;
    * 10 ms actuation delay (the plant receives the command of 5 steps earlier);
    * plant: the paper's vehicle with mass 1.05 kg (+5 %, unknown to the
      controller, whose params keep 1.0 kg) and a 30 ms rate loop;
    * a 1 N gust along world x for 1 s starting at half the tracked run;
    * 2 s of hover at the trajectory's start under the take-off (PIV) controller.
    """
    believed = QuadrotorParams(mass=1.0, drag=PAPER_DRAG)
    plant = believed.replace(mass=1.05, rate_time_constant=0.030)
    base = Scenario(
        name="realistic",
        dt=0.002,
        plant=plant,
        controller_params=believed,
        actuation_delay_s=0.010,
        gust_force_n=(1.0, 0.0, 0.0),
        gust_start_frac=0.5,
        gust_duration_s=1.0,
        hover_start_s=2.0,
        **REALISTIC_SENSING,
    )
    return base.replace(**overrides) if overrides else base


#: The trajectories the ``aggressive`` scenario is flown on (``se23gen compare``'s default).
AGGRESSIVE_TRAJECTORIES = ("circle-fast", "lemniscate-fast")


def aggressive(**overrides: Any) -> Scenario:
    """:func:`realistic` near the vehicle's limits, with a geofence and a tilt limit.

    * vehicle, sensing, delay and gust: :func:`realistic`'s (mass +5 % unknown to
      the controller, 30 ms rate loop, 100 Hz motion capture with the fd_lowpass
      velocity, 10 ms actuation delay, a 1 N gust along x for 1 s at half the run);
    * no hover phase: the run starts on the trajectory (position, velocity,
      attitude and rates of p_r(0)), since the fast references start at speed
      (4.7 m/s on ``circle-fast``, 8.1 m/s on ``lemniscate-fast``) and a switch from
      hover would be a step of that size;
    * ``constraints``: a geofence 0.3 m outside the reference's bounding box (its
      bottom face the altitude floor) and a tilt limit 5 deg above the reference's
      peak tilt (definitions in :mod:`se23gen.sim.constraints`);
    * ``estimator = "model_kf"``: the controller sees the companion's model-aided
      filter (:mod:`se23gen.estimation`) on those poses, not the fd_lowpass
      velocity, whose 48 ms lag is 0.7 m/s of error at these speeds and dominated
      every controller's tracking (``estimator="none"`` flies without it;
      ``python tests/estimator_lag.py`` prints both).

    Meant for :data:`AGGRESSIVE_TRAJECTORIES` (the reference needs >= 70 % of
    thrust_max and >= 35 deg of tilt); any trajectory can be flown on it.
    """
    base = realistic(
        name="aggressive",
        hover_start_s=0.0,
        constraints=ConstraintSpec(fence_margin_m=0.3, tilt_margin_deg=5.0),
        estimator="model_kf",
    )
    return base.replace(**overrides) if overrides else base


#: Named scenarios (the CLI's ``--scenario`` spelling); the one registry.
SCENARIOS = {"paper": paper, "realistic": realistic, "aggressive": aggressive}


def make(name: str) -> Scenario:
    """The named scenario with its defaults; ConfigError for an unknown name."""
    return SCENARIOS[validate.one_of("scenario", name, SCENARIOS)]()


#: Ranges of the Monte Carlo draws.
MC_POS_RADIUS_M = 1.0
MC_ATT_MAX_RAD = 0.5 * math.pi
MC_VEL_RADIUS_MPS = 0.2
MC_MASS_FRAC = 0.10
MC_DRAG_FRAC = 0.50


def _uniform_ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    return d * radius * rng.random() ** (1.0 / 3.0)


#: Draws of the initial position before :func:`montecarlo_sample` gives up on a fence.
MC_FENCE_TRIES = 10_000


def _offset_inside(rng: np.random.Generator, fence, start) -> np.ndarray:
    """A position offset uniform in the 1 m ball with start + offset inside ``fence``."""
    from se23gen.sim.constraints import Constraints

    if not isinstance(fence, Constraints):
        raise ConfigError("montecarlo_sample.fence", "a se23gen.sim.constraints.Constraints", fence)
    p0 = np.array(validate.vector("montecarlo_sample.start", start, 3, unit="m"))
    for _ in range(MC_FENCE_TRIES):
        dp = _uniform_ball(rng, MC_POS_RADIUS_M)
        if fence.contains(p0 + dp)[0]:
            return dp
    raise ConfigError(
        "montecarlo_sample.fence",
        f"a box that holds a start within {MC_POS_RADIUS_M:g} m of start = {tuple(p0)}",
        fence.fence_tuple(),
        f"none in {MC_FENCE_TRIES} draws",
    )


def montecarlo_sample(
    rng: np.random.Generator, base: Scenario | None = None, *, fence=None, start=None
) -> Scenario:
    """One robustness draw around ``base`` (default :func:`paper`), after Cohen et al.

    * initial position offset uniform in the ball of radius 1 m; with ``fence`` (a
      :class:`~se23gen.sim.constraints.Constraints`) and ``start`` (the reference's
      p_r(0)), uniform in the part of that ball whose start ``start + offset`` lies
      inside the fence (drawn again until it does; without ``fence`` the draws are
      exactly those of before);
    * initial attitude offset: an angle uniform in [0, 90 deg] about a uniformly
      random axis (so yaw errors included);
    * initial velocity offset uniform in the ball of radius 0.2 m/s (chosen here);
    * plant mass x U(0.9, 1.1) and each plant drag coefficient x U(0.5, 1.5)
      (the controller params stay base's);
    * sensing as :func:`realistic`'s (100 Hz pose, 1 mm / 0.5 deg, 2 cm/s
      fd_lowpass velocity, gyro 0.005 rad/s).
    """
    if not isinstance(rng, np.random.Generator):
        raise ConfigError("montecarlo_sample.rng", "a numpy.random.Generator", rng)
    base = paper() if base is None else base
    if not isinstance(base, Scenario):
        raise ConfigError("montecarlo_sample.base", "a Scenario", base)
    dp = _uniform_ball(rng, MC_POS_RADIUS_M) if fence is None else _offset_inside(rng, fence, start)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    dth = axis * rng.uniform(0.0, MC_ATT_MAX_RAD)
    dv = _uniform_ball(rng, MC_VEL_RADIUS_MPS)
    mass = base.plant.mass * rng.uniform(1.0 - MC_MASS_FRAC, 1.0 + MC_MASS_FRAC)
    drag = np.diag(base.plant.D) * rng.uniform(1.0 - MC_DRAG_FRAC, 1.0 + MC_DRAG_FRAC, 3)
    return base.replace(
        name=f"{base.name}-mc",
        plant=base.plant.replace(mass=float(mass), drag=tuple(float(x) for x in drag)),
        init_pos_offset_m=tuple(float(x) for x in dp),
        init_att_offset_rad=tuple(float(x) for x in dth),
        init_vel_offset_mps=tuple(float(x) for x in dv),
        **REALISTIC_SENSING,
    )
