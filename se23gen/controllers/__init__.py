"""Controllers behind the one interface of :mod:`se23gen.controllers.base`.

* ``lqr`` -- :class:`~se23gen.controllers.lqr.TVLQR`, the paper's baseline SE_2(3)
  LQR (time-varying, integral-augmented, eq:error-state-aug);
* ``lqr-dare`` -- :class:`~se23gen.controllers.lqr.DARELQR`, its infinite-horizon
  (constant-gain) form;
* ``mpc`` -- :class:`~se23gen.controllers.mpc.SE23MPC` with
  :func:`~se23gen.controllers.mpc.default_config` (the LQR's weights, integral
  state and the hover-stage DARE terminal cost; eq:mpc-cost, eq:mpc-matrix-rep);
* ``mpc-paper`` -- the same MPC with the paper's weights
  (:func:`~se23gen.controllers.mpc.paper_config`);
* ``mpc-preview`` -- ``mpc`` on a 1.08 s non-uniform prediction grid
  (:func:`~se23gen.controllers.mpc_config.preview_config`) on the stage-wise solver,
  its stages linearised along a rollout of the exact error dynamics each step
  (``MPCConfig.linearize = "rollout"``), with linearised stage constraints
  (:func:`~se23gen.controllers.mpc_config.preview_constraints`: the simulator hands
  it a run's geofence and tilt limit), stopping its stage-wise QP at the packaged
  folder's ``[qp] max_iter`` (:data:`~se23gen.controllers.mpc_config.PREVIEW_QP_MAX_ITER`);
* ``mpc-preview-free`` -- the same controller, not handed the run's constraints (its
  rows keep no limits: the unconstrained preview MPC, for comparison);
* ``pid`` -- :class:`~se23gen.controllers.piv.PIVController`, the cascaded PIV
  modelled on the QDrone default.

The modules, one job each:

* ``base`` -- the interface (``step(t, state, window) -> (u, StepInfo)``), the
  status codes shared with the generated C, :class:`InputLimits`;
* ``registry`` -- the controllers' names (no implementation imported);
* ``common`` -- the plumbing every controller shares: input checks, the
  error state of a measured state, saturation and the safe fallback, the
  vectorised stage models, weights;
* ``riccati`` -- the DARE (structured doubling, also in deterministic
  arithmetic for the generated terminal cost) and the Riccati recursion;
* ``lqr`` -- the TV-LQR and the DARE-LQR;
* ``mpc_config`` -- :class:`MPCConfig` and the two presets;
* ``mpc`` -- the MPC: hover terminal cost, condensing, bounds, the controller
  (its box QP is :mod:`se23gen.qp_reference`);
* ``piv`` -- the PIV baseline.
"""

from __future__ import annotations

import dataclasses

from se23gen.controllers.base import RESET_AFTER_FAILS, Controller, InputLimits, Status, StepInfo
from se23gen.controllers.common import check_reference_mass
from se23gen.controllers.lqr import DARELQR, TVLQR, dare
from se23gen.controllers.mpc import SE23MPC
from se23gen.controllers.mpc_config import (
    PREVIEW_QP_MAX_ITER,
    MPCConfig,
    default_config,
    paper_config,
    preview_config,
    preview_constraints,
)
from se23gen.controllers.piv import PIVController, PIVGains
from se23gen.controllers.registry import C_CONTROLLERS, CONTROLLERS
from se23gen.exceptions import ConfigError

__all__ = [
    "CONTROLLERS",
    "C_CONTROLLERS",
    "DARELQR",
    "MPCConfig",
    "PIVController",
    "PIVGains",
    "SE23MPC",
    "TVLQR",
    "Controller",
    "InputLimits",
    "RESET_AFTER_FAILS",
    "Status",
    "StepInfo",
    "dare",
    "default_config",
    "MPC_PRESETS",
    "make_controller",
    "models_drag",
    "paper_config",
    "preview_config",
    "preview_constraints",
]


_MPC_FIELDS = {f.name for f in dataclasses.fields(MPCConfig)}
#: The MPC names' preset configs (each packaged config equals its preset; a test pins it).
MPC_PRESETS = {
    "mpc": default_config,
    "mpc-paper": paper_config,
    "mpc-preview": preview_config,
    "mpc-preview-free": preview_config,
}


def models_drag(name: str, **options) -> bool:
    """Whether the named controller's model carries rotor drag (``model_drag``; ``options``
    as given to :func:`make_controller`): its reference must then be drag-aware, a
    trajectory of the same model (docs/CONVENTIONS.md, "Models")."""
    if name not in MPC_PRESETS:
        return bool(options.get("model_drag", False))
    config = options.get("config")
    if config is not None:
        return bool(config.model_drag)
    return bool(options.get("model_drag", MPC_PRESETS[name]().model_drag))


def _mpc(base: MPCConfig, name: str, params, dt: float, options: dict, **preset) -> SE23MPC:
    config = options.pop("config", None)
    limits = options.pop("limits", None)
    solver = options.pop("solver", preset.pop("solver", "clarabel"))
    for key in ("constraints", "accepts_constraints", "qp_max_iter"):
        if key in options:
            preset[key] = options.pop(key)
    if config is None:
        overrides = {k: options.pop(k) for k in list(options) if k in _MPC_FIELDS}
        overrides.setdefault("step", dt)  # h = dt unless told otherwise
        config = base.replace(**overrides)
    if options:
        raise ConfigError(
            f"make_controller({name!r}).options",
            f"config=, solver=, constraints=, accepts_constraints=, qp_max_iter= or MPCConfig "
            f"fields "
            f"({', '.join(sorted(_MPC_FIELDS))})",
            sorted(options),
        )
    return SE23MPC(config, params, dt, name=name, limits=limits, solver=solver, **preset)


def make_controller(
    name: str, ref, params, dt: float = 0.002, duration: float | None = None, **options
) -> Controller:
    """A controller by name (:data:`CONTROLLERS`: "lqr", "lqr-dare", "mpc", "mpc-paper",
    "mpc-preview", "mpc-preview-free", "pid").

    ``ref`` is the reference trajectory (used by "lqr" for its gain table; the
    others read the reference only through the window passed to ``step``);
    ``duration`` is the length of the run in s: the "lqr" gain table covers
    [ref.start, ref.start + duration] (default ``ref.duration``), the other
    controllers do not need it.  ``options`` go to the constructor: TVLQR /
    DARELQR / PIVController keyword arguments, or for the MPCs
    ``config=MPCConfig(...)`` or MPCConfig fields overriding the preset
    (``step`` defaults to ``dt``) and ``qp_max_iter=`` (the stage-wise solver's cap);
    every controller takes ``limits=InputLimits(...)``.  ``ref`` (when given) must have
    been built for ``params``' mass: ConfigError otherwise.
    """
    options = dict(options)
    if params is not None:
        check_reference_mass(f"make_controller({name!r}).ref", ref, params)
    try:
        if name == "lqr":
            return TVLQR(ref, params, dt, duration=duration, **options)
        if name == "lqr-dare":
            return DARELQR(params, dt, **options)
        if name == "pid":
            return PIVController(params, dt, **options)
    except TypeError as exc:
        raise ConfigError(
            f"make_controller({name!r}).options",
            "the constructor's keywords",
            sorted(options),
            str(exc),
        ) from exc
    if name == "mpc":
        return _mpc(MPC_PRESETS[name](), name, params, dt, options)
    if name == "mpc-paper":
        return _mpc(MPC_PRESETS[name](), name, params, dt, options)
    if name in ("mpc-preview", "mpc-preview-free"):  # the packaged config's solver and rows
        options.setdefault("qp_max_iter", PREVIEW_QP_MAX_ITER)
        return _mpc(MPC_PRESETS[name](), name, params, dt, options, solver="riccati",
                    constraints=preview_constraints(),
                    accepts_constraints=name == "mpc-preview")  # fmt: skip
    raise ConfigError("controller", " | ".join(f'"{c}"' for c in CONTROLLERS), name)
