"""The bench's rate-lag problem (``NAME+lag``): the configuration with the body-rate loop
in its prediction model.

The same configuration as the ``mpc`` run plus ``[mpc] rate_lag = true``
(:class:`se23gen.controllers.mpc_config.MPCConfig`; the paper's error dynamics, eq. (8)
of Cohen et al. as :mod:`se23gen.error` states them, with three rate-error states
xi_w = dR w_r - w of a first-order rate loop w' = (w_cmd - w) / tau, tau the vehicle's
``rate_time_constant``): 15 states with the integral, 4 inputs, the rate errors
weighted as the LQR weighs them (:data:`se23gen.controllers.lqr.RATE_LAG_Q`).  Its
stage model is no longer the 9 / 12-state Euler pattern, so its generated step embeds
the Riccati solver rendered on the structure read off the symbolic model
(``se23gen.codegen.model_functions``, "generic"); the peers take its A_k, B_k dense
(:func:`se23gen.bench.peers.stage_data.stage_params`).  It is flown and replayed as the
``mpc`` run is (the `paper` circle, the active-bound sequence), on ``--lag-steps``
closed-loop steps; ``ocp_riccati`` is the standalone solver rendered on that same generic
structure (:class:`se23gen.bench.solvers.OcpRiccatiQP`, its stages packed from the dense
A_k, B_k outside the timed call).
"""

from __future__ import annotations

import dataclasses


def problem_label(config: str) -> str:
    """The ``config`` field of the rate-lag problem's rows (``mpc`` -> ``mpc+lag``)."""
    return f"{config}+lag"


def lag_config(cfg):
    """``cfg`` with the rate loop in its model (its name ends in ``-lag``: the cache key)."""
    mc = cfg.mpc
    if mc.rate_lag:
        return cfg
    mpc = mc.replace(rate_lag=True, Q=tuple(mc.Q) + _rate_q())
    return dataclasses.replace(cfg, name=f"{cfg.name}-lag", mpc=mpc)


def without_lag(cfg):
    """``cfg`` without the rate loop (the inverse of :func:`lag_config`; ``cfg`` itself
    when it has none)."""
    mc = cfg.mpc
    if not mc.rate_lag:
        return cfg
    mpc = mc.replace(rate_lag=False, Q=tuple(mc.Q)[: -len(_rate_q())])
    name = cfg.name[: -len("-lag")] if cfg.name.endswith("-lag") else f"{cfg.name}-nolag"
    return dataclasses.replace(cfg, name=name, mpc=mpc)


def _rate_q() -> tuple:
    from se23gen.controllers.lqr import RATE_LAG_Q

    return tuple(RATE_LAG_Q)
