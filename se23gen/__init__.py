"""se23gen: SE_2(3) error-dynamics controllers for quadrotors, generated as C.

The package is layered one way (docs/ARCHITECTURE.md is the map):

* the expressions -- ``lie`` (SO(3) / SE_2(3) maps) -> ``model`` (vehicle
  parameters and dynamics) -> ``reference`` (flat-output trajectories) ->
  ``error`` (left-invariant error, its dynamics, A and B);
* the controllers -- ``controllers`` (LQR, MPC, PIV behind one interface), the
  QP solvers' twins ``qp`` / ``qp_reference`` / ``ocp_qp``;
* the generated C -- ``codegen_config``, ``codegen``, ``ocp_codegen``, ``build``,
  ``runtime`` (ctypes);
* the experiments -- ``sim`` (the simulated vehicle and the runner), ``runs``,
  ``montecarlo``, ``report``, ``verify``, ``bench``;
* the shared rules -- ``validate``, ``exceptions``; the command -- ``cli``.
"""

__version__ = "0.1.0"

from se23gen.exceptions import ConfigError, Se23genError, TrajectoryError  # noqa: E402

__all__ = ["ConfigError", "Se23genError", "TrajectoryError", "__version__"]
