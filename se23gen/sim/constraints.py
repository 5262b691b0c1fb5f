"""State constraints of a run (geofence, tilt limit) and how far a flight breaks them.

One home for the numbers the simulator's metrics, the MPC (its linearised stage
constraints, :meth:`Constraints.stage_limits`) and the bridge (``--fence``,
``--tilt-max``) read:

* :class:`ConstraintSpec` is what a scenario says (``Scenario.constraints``): margins,
  independent of the trajectory;
* :meth:`ConstraintSpec.derive` turns it into the :class:`Constraints` of one reference
  flown for one run, by these definitions:

  - **geofence**: the axis-aligned bounding box of the reference positions p_r(t),
    sampled at the control period t = 0, dt, ..., n dt over the tracked run (n =
    round(duration / dt), the stages the runner compares against), grown by
    ``fence_margin_m`` on all six faces.  Its bottom face is the **altitude floor**
    (``Constraints.floor_m`` = the reference's lowest z less the margin);
  - **tilt limit**: the largest tilt of the reference over the same samples (the angle
    between the body z axis and world z, arccos(R_r[2, 2])) plus ``tilt_margin_deg``.

* :func:`violations` measures a trajectory against a :class:`Constraints`, for the
  geofence and the tilt limit separately: the samples outside, the worst excess (the
  Euclidean distance from the position to the box in m; the tilt above the limit in
  deg), the time outside (samples x dt, s) and its share of the samples (%).  A sample
  exactly on the boundary is inside.

:func:`reference_demand` is what the reference asks of the vehicle (peak thrust as a
fraction of thrust_max, peak tilt): the ``aggressive`` scenario's trajectories must
need >= 70 % and >= 35 deg.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from se23gen import validate
from se23gen.exceptions import ConfigError

__all__ = [
    "VIOLATION_FIELDS",
    "ConstraintSpec",
    "Constraints",
    "ReferenceDemand",
    "reference_demand",
    "tilt_deg",
    "violations",
]

#: Keys :func:`violations` returns, in order (a run's metrics carry them after the rest).
VIOLATION_FIELDS = (
    "fence_violation_samples",
    "fence_violation_worst_m",
    "fence_violation_time_s",
    "fence_violation_time_pct",
    "tilt_violation_samples",
    "tilt_violation_worst_deg",
    "tilt_violation_time_s",
    "tilt_violation_time_pct",
)
#: Largest tilt limit (deg): the bridge's ``--tilt-max`` range, (0, 90).
TILT_MAX_LIMIT_DEG = 90.0


def tilt_deg(R: Any) -> np.ndarray:
    """Tilt (deg) of each attitude: the angle between body z and world z, arccos(R[2, 2]).

    ``R`` is a stack of row-major 9-vectors (n, 9), of (n, 3, 3) matrices, or one of either.
    """
    r = np.asarray(R, dtype=float).reshape(-1, 9)
    return np.degrees(np.arccos(np.clip(r[:, 8], -1.0, 1.0)))


@dataclass(frozen=True)
class Constraints:
    """The geofence box and the tilt limit of one run, validated at construction.

    Fields:
        fence_min, fence_max: the box's corners (m, world frame), 3 finite numbers
            each, fence_min[i] < fence_max[i]; fence_min[2] is the altitude floor.
        tilt_max_deg: tilt limit, in (0, 90) deg (the bridge's ``--tilt-max`` range).
    """

    fence_min: tuple
    fence_max: tuple
    tilt_max_deg: float

    def __post_init__(self) -> None:
        s = object.__setattr__
        lo = validate.vector("Constraints.fence_min", self.fence_min, 3, unit="m")
        hi = validate.vector("Constraints.fence_max", self.fence_max, 3, unit="m")
        for i, axis in enumerate("xyz"):
            if not lo[i] < hi[i]:
                raise ConfigError(
                    "Constraints.fence_max",
                    "fence_min[i] < fence_max[i] on every axis",
                    hi,
                    f"{axis}: {lo[i]:g} >= {hi[i]:g}",
                )
        s(self, "fence_min", lo)
        s(self, "fence_max", hi)
        s(
            self,
            "tilt_max_deg",
            validate.number(
                "Constraints.tilt_max_deg",
                self.tilt_max_deg,
                0.0,
                TILT_MAX_LIMIT_DEG,
                lo_open=True,
                hi_open=True,
                unit="deg",
            ),
        )

    @property
    def floor_m(self) -> float:
        """The altitude floor (m): the box's bottom face."""
        return self.fence_min[2]

    def fence_tuple(self) -> tuple:
        """The box as (xmin, xmax, ymin, ymax, zmin, zmax): the bridge's ``--fence`` order."""
        lo, hi = self.fence_min, self.fence_max
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])

    def fence_excess(self, p: Any) -> np.ndarray:
        """Distance (m) from each position (n, 3) to the box; 0 inside and on it."""
        p = np.asarray(p, dtype=float).reshape(-1, 3)
        out = np.maximum(np.asarray(self.fence_min) - p, 0.0) + np.maximum(
            p - np.asarray(self.fence_max), 0.0
        )
        return np.linalg.norm(out, axis=1)

    def contains(self, p: Any) -> np.ndarray:
        """Per position (n, 3): inside the box (boundary included)."""
        return self.fence_excess(p) == 0.0

    def stage_limits(self) -> dict:
        """The limits an MPC with linearised stage constraints takes
        (``set_constraints``, :data:`se23gen.codegen_config.STAGE_CONSTRAINT_LIMITS`):
        the fence box, the floor (its bottom face) and the tilt limit; no speed limit."""
        return {
            "fence_lower": self.fence_min,
            "fence_upper": self.fence_max,
            "floor": self.floor_m,
            "tilt_max_deg": self.tilt_max_deg,
        }

    def to_dict(self) -> dict:
        return {
            "fence_min": list(self.fence_min),
            "fence_max": list(self.fence_max),
            "tilt_max_deg": self.tilt_max_deg,
        }


@dataclass(frozen=True)
class ReferenceDemand:
    """What a reference asks of the vehicle over a run's samples (:func:`reference_demand`)."""

    thrust_peak_n: float
    thrust_max_n: float
    tilt_peak_deg: float
    p_min: tuple
    p_max: tuple

    @property
    def thrust_peak_frac(self) -> float:
        """Peak f_r as a fraction of thrust_max."""
        return self.thrust_peak_n / self.thrust_max_n

    def to_dict(self) -> dict:
        return {
            "thrust_peak_n": self.thrust_peak_n,
            "thrust_max_n": self.thrust_max_n,
            "thrust_peak_frac": self.thrust_peak_frac,
            "tilt_peak_deg": self.tilt_peak_deg,
            "p_min": list(self.p_min),
            "p_max": list(self.p_max),
        }


def _sample_times(duration: float, dt: float) -> np.ndarray:
    dt = validate.positive("constraints.dt", dt, 0.1, unit="s")
    duration = validate.positive("constraints.duration", duration, 1e5, unit="s")
    n = max(1, int(round(duration / dt)))
    return dt * np.arange(n + 1)


def reference_demand(ref, duration: float, dt: float) -> ReferenceDemand:
    """Peak thrust, peak tilt and the position box of ``ref`` at t = 0, dt, ..., n dt.

    n = round(duration / dt); thrust_max is the reference's vehicle's (``ref.params``).
    """
    S = ref.stages(_sample_times(duration, dt))
    return ReferenceDemand(
        thrust_peak_n=float(np.max(S[:, 15])),
        thrust_max_n=float(ref.params.thrust_max),
        tilt_peak_deg=float(np.max(tilt_deg(S[:, 6:15]))),
        p_min=tuple(float(x) for x in S[:, 0:3].min(axis=0)),
        p_max=tuple(float(x) for x in S[:, 0:3].max(axis=0)),
    )


@dataclass(frozen=True)
class ConstraintSpec:
    """A scenario's constraints, as margins around the reference it flies (module docstring).

    Fields:
        fence_margin_m: how far the geofence lies outside the reference's bounding box
            (m), in (0, 100].
        tilt_margin_deg: how far the tilt limit lies above the reference's peak tilt
            (deg), in (0, 90).
    """

    fence_margin_m: float = 0.3
    tilt_margin_deg: float = 5.0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(
            self,
            "fence_margin_m",
            validate.positive(
                "ConstraintSpec.fence_margin_m", self.fence_margin_m, 100.0, unit="m"
            ),
        )
        s(
            self,
            "tilt_margin_deg",
            validate.positive(
                "ConstraintSpec.tilt_margin_deg",
                self.tilt_margin_deg,
                TILT_MAX_LIMIT_DEG,
                hi_open=True,
                unit="deg",
            ),
        )

    def derive(self, ref, duration: float, dt: float) -> Constraints:
        """The :class:`Constraints` of ``ref`` flown for ``duration`` s at period ``dt``."""
        return self.from_demand(reference_demand(ref, duration, dt))

    def from_demand(self, demand: ReferenceDemand) -> Constraints:
        """The :class:`Constraints` around a reference's box and peak tilt."""
        m = self.fence_margin_m
        tilt = demand.tilt_peak_deg + self.tilt_margin_deg
        if not tilt < TILT_MAX_LIMIT_DEG:
            raise ConfigError(
                "ConstraintSpec.tilt_margin_deg",
                f"< {TILT_MAX_LIMIT_DEG:g} deg - the reference's peak tilt "
                f"{demand.tilt_peak_deg:.4g} deg",
                self.tilt_margin_deg,
            )
        return Constraints(
            fence_min=tuple(x - m for x in demand.p_min),
            fence_max=tuple(x + m for x in demand.p_max),
            tilt_max_deg=tilt,
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def of(cls, field: str, value: Any) -> ConstraintSpec | None:
        """``value`` as a spec: a ConstraintSpec, a dict of its fields, or None."""
        if value is None or isinstance(value, cls):
            return value
        if isinstance(value, dict):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise ConfigError(f"{field}.{unknown[0]}", f"one of {sorted(names)}", unknown[0])
            return cls(**value)
        raise ConfigError(field, "None, a ConstraintSpec or a dict of its fields", value)


def violations(
    constraints: Constraints, p: Any, R: Any, dt: float, n_samples: int | None = None
) -> dict:
    """Geofence and tilt violations of a sampled trajectory (module docstring).

    ``p`` (n, 3) positions, ``R`` (n, 9) row-major attitudes, one row per control period
    ``dt``; rows with a non-finite position or attitude are left out (a run with one is
    diverged).  ``n_samples`` is the denominator of the percentages (default n).
    Returns the keys of :data:`VIOLATION_FIELDS`.
    """
    if not isinstance(constraints, Constraints):
        raise ConfigError("violations.constraints", "a Constraints", type(constraints).__name__)
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    R = np.asarray(R, dtype=float).reshape(-1, 9)
    if p.shape[0] != R.shape[0]:
        raise ConfigError("violations.R", f"{p.shape[0]} rows, as p", R.shape[0])
    dt = validate.positive("violations.dt", dt, unit="s")
    n = p.shape[0] if n_samples is None else validate.integer("violations.n_samples", n_samples, 0)
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(R), axis=1)
    fence = constraints.fence_excess(p[ok])
    tilt = tilt_deg(R[ok]) - constraints.tilt_max_deg
    out = {}
    for name, excess, unit in (("fence", fence, "m"), ("tilt", tilt, "deg")):
        outside = excess > 0.0
        k = int(np.count_nonzero(outside))
        out[f"{name}_violation_samples"] = k
        out[f"{name}_violation_worst_{unit}"] = float(np.max(excess[outside])) if k else 0.0
        out[f"{name}_violation_time_s"] = k * dt
        out[f"{name}_violation_time_pct"] = 100.0 * k / n if n else math.nan
    return out
