"""CasADi-native closed-loop simulator of the SE_2(3) controllers.

* :mod:`~se23gen.sim.plant`: the full plant (rotor drag, rotational dynamics,
  body-rate loop) as one fused RK4 CasADi Function per control period;
* :mod:`~se23gen.sim.scenarios`: validated, JSON-serialisable scenarios
  (:func:`paper`, :func:`realistic`, :func:`aggressive`, :func:`montecarlo_sample`);
* :mod:`~se23gen.sim.constraints`: a run's geofence and tilt limit (derived from
  the reference by the scenario's :class:`ConstraintSpec`) and their violations;
* :mod:`~se23gen.sim.sensors`: the measurement model (motion capture, velocity
  estimator, gyro, accelerometer) and its two noise sources (drawn up front /
  on demand);
* :mod:`~se23gen.sim.vehicle`: the one simulated vehicle, free of MAVLink
  (plant, actuation delay, saturation, gust, optional ground, sensors), flown
  by :func:`simulate` and wrapped by the SITL (``firmware_bridge/sitl``);
* :mod:`~se23gen.sim.runner`: :func:`simulate` and :class:`SimResult` with its
  per-run :meth:`~SimResult.metrics`.

Controllers are used only through the interface of
:mod:`se23gen.controllers.base`.
"""

from se23gen.sim.constraints import VIOLATION_FIELDS, Constraints, ConstraintSpec
from se23gen.sim.plant import (
    PlantStepper,
    default_substeps,
    make_stepper,
    orthonormality_error,
    stiffness,
)
from se23gen.sim.runner import (
    DIVERGENCE_POS_ERR_M,
    METRIC_FIELDS,
    SimResult,
    WindowSampler,
    attitude_error_deg,
    simulate,
)
from se23gen.sim.scenarios import (
    Scenario,
    aggressive,
    fd_lowpass_alpha,
    fd_lowpass_noise,
    montecarlo_sample,
    paper,
    realistic,
)
from se23gen.sim.sensors import Sensor
from se23gen.sim.vehicle import DelayLine, Gust, Touch, Vehicle

__all__ = [
    "DIVERGENCE_POS_ERR_M",
    "VIOLATION_FIELDS",
    "ConstraintSpec",
    "Constraints",
    "DelayLine",
    "Gust",
    "METRIC_FIELDS",
    "PlantStepper",
    "Scenario",
    "Sensor",
    "SimResult",
    "Touch",
    "Vehicle",
    "WindowSampler",
    "aggressive",
    "attitude_error_deg",
    "default_substeps",
    "fd_lowpass_alpha",
    "fd_lowpass_noise",
    "make_stepper",
    "montecarlo_sample",
    "orthonormality_error",
    "paper",
    "realistic",
    "simulate",
    "stiffness",
]
