"""se23gen: SE_2(3) error-dynamics controllers for quadrotors, generated as C.

The package is layered one way (see README "Layout"): ``lie`` (group maps) ->
``model`` (vehicle parameters and dynamics) -> ``reference`` (flat-output
trajectories) -> ``error`` (left-invariant error, its dynamics, A and B).
"""

__version__ = "0.1.0"

from se23gen.exceptions import ConfigError, Se23genError, TrajectoryError  # noqa: E402

__all__ = ["ConfigError", "Se23genError", "TrajectoryError", "__version__"]
