"""The controllers' names: the one registry (no implementation is imported here).

:func:`se23gen.controllers.make_controller` builds each of :data:`CONTROLLERS`
in Python; :func:`se23gen.runtime.make_c_controller` builds each of
:data:`C_CONTROLLERS` from a generated folder.  The CLI, the named runs and the
companion read their choices from here.
"""

#: Controller names accepted by ``make_controller`` (the CLI's spelling).
CONTROLLERS = ("lqr", "lqr-dare", "mpc", "mpc-paper", "mpc-preview", "mpc-preview-free", "pid")
#: Controllers with a generated-C backend; the others (the PIV baseline, the
#: constant-gain LQR) run in Python under ``--backend c`` and say so in their metrics.
#: The MPCs, one packaged config each (``se23gen/configs/NAME.toml``, ``generated/NAME/``).
MPC_CONFIGS = ("mpc", "mpc-paper", "mpc-preview")
#: Variants of a packaged MPC: the same generated folder, flown differently
#: (``mpc-preview-free``: the run's constraints are not handed to it).
MPC_VARIANTS = {"mpc-preview-free": "mpc-preview"}
C_CONTROLLERS = ("lqr", *MPC_CONFIGS, *MPC_VARIANTS)
