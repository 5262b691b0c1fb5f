"""The one controller interface every controller (LQR, MPC, PIV, generated C) implements.

``step(t, state, window) -> (u, info)``:

* ``t``: time in s (the reference's clock);
* ``state``: the measured vehicle state, numpy (18,) = [p(3), v(3), R(9, row-major),
  w(3) measured body rates], world frame of docs/CONVENTIONS.md;
* ``window``: numpy (n_stages, 19) reference stages [p_r, v_r, R_r row-major, f_r,
  w_r] at ``t + k * window_step`` for k = 0 .. n_stages - 1, where ``n_stages`` and
  ``window_step`` are the controller's own attributes (the caller samples the
  reference accordingly) -- or at ``t + window_offsets[k]`` when the controller has
  a ``window_offsets`` attribute that is not None (a non-uniform prediction grid,
  ``MPCConfig.steps``; :meth:`se23gen.sim.runner.WindowSampler.of` applies the rule);
* returns ``u = (f, w)`` numpy (4,) (thrust N, body rates rad/s), always finite and
  within the vehicle's limits, and a :class:`StepInfo`.

Status codes are shared with the generated C (``se23_status`` in ``se23_mpc.h``).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class Status(enum.IntEnum):
    OK = 0
    MAX_ITER = 1  # iteration cap reached; u is the best feasible iterate
    INVALID_INPUT = 2  # non-finite or out-of-range state / reference
    SOLVER_FAILED = 3  # no usable solution; u is a safe fallback
    INFEASIBLE = 4


@dataclass(frozen=True)
class StepInfo:
    status: Status = Status.OK
    solve_time_s: float = 0.0
    iterations: int = 0


@dataclass(frozen=True)
class InputLimits:
    """Plausibility limits of a controller's inputs (INVALID_INPUT beyond them).

    A state or window outside these is refused before anything in the
    controller changes (the same tests in the generated C, baked from the
    codegen config's ``[limits]``):

    * ``speed_max``: |v| of the measured state and |v_r| of every stage, m/s;
    * ``position_max``: every |p_i| of the state and |p_r,i| of every stage, m;
    * ``thrust_mass_tol``: windows of two or more stages must be flyable by the
      controller's mass m: with the window's mean acceleration
      a = (v_r,N - v_r,0) / (N h), |m (a + g e3) - mean_k f_r,k R_r,k e3| <=
      thrust_mass_tol * m g (a reference built for another vehicle, e.g.
      ``reference.circle()`` for 1 kg flown by a 2 kg controller, is refused;
      the tolerance leaves room for drag-aware thrust and a few % of mass error).

    Besides these, every stage's R_r must be a rotation and its f_r within
    [thrust_min, thrust_max] of the controller's vehicle parameters.
    """

    speed_max: float = 20.0
    position_max: float = 100.0
    thrust_mass_tol: float = 0.25

    def __post_init__(self) -> None:
        from se23gen import validate

        for name, hi, unit in (
            ("speed_max", 1e4, "m/s"),
            ("position_max", 1e7, "m"),
            ("thrust_mass_tol", 10.0, ""),
        ):
            v = validate.number(
                f"limits.{name}", getattr(self, name), 0.0, hi, lo_open=True, unit=unit
            )
            object.__setattr__(self, name, v)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


#: Consecutive failed steps (SOLVER_FAILED / INFEASIBLE) after which a controller
#: resets its integral state and warm start by itself (the generated C does the same,
#: SE23_MPC_RESET_AFTER_FAILS).
RESET_AFTER_FAILS = 25


@runtime_checkable
class Controller(Protocol):
    name: str
    n_stages: int
    window_step: float

    def step(
        self, t: float, state: np.ndarray, window: np.ndarray
    ) -> tuple[np.ndarray, StepInfo]: ...

    def reset(self) -> None: ...
