"""The problem data handed to the peers: the stage blocks of every recorded window.

The acados peer takes the linear time-varying error model (the linearised error
dynamics of docs/CONVENTIONS.md, "Models") as discrete dynamics ``x+ = A(p_k) x + B(p_k) u``
with the stage parameter p_k holding what varies along the window
(:func:`stage_params`; the layouts are documented in ``acados_peer.py``):
``euler`` -- the three stage-dependent 3x3 blocks of the proved Euler
structure and a few constants; ``dense`` -- A_k and B_k row-major.
:func:`assemble_model` is the same layout read back, and
:func:`check_model_layout` compares it with :meth:`SE23MPC.models
<se23gen.controllers.mpc.SE23MPC.models>` before any peer is run.
"""

from __future__ import annotations

import numpy as np

from se23gen.bench.recording import Recording


def stage_params(cfg, rec: Recording) -> tuple[np.ndarray, str, dict]:
    """(p (K, N, n_p), mode, constants) of the window stages 0..N-1 of every step.

    ``euler`` for the proved Euler structure (the three varying blocks); ``dense`` for
    ZOH and for the generic model (a grid or the rate lag: the stage function of
    ``se23gen.codegen.model_functions`` gives the varying entries on each stage's step,
    and its structure puts them in place).  A rollout-linearised model's stages depend
    on the rollout, not on the window alone: refused."""
    import casadi as ca

    from se23gen import codegen
    from se23gen.exceptions import Se23genError

    fns, derived = codegen.model_functions(cfg)
    f_stage = fns[1]
    N = cfg.mpc.horizon
    F = f_stage.map(N)
    K = len(rec)
    if derived.get("rollout"):
        raise Se23genError(
            "stage_params: a rollout-linearised config's stages depend on the rollout"
        )
    if derived.get("generic"):
        st = derived["structure"]
        h = ca.DM(np.asarray(derived["steps"], float)).T  # (1, N): each stage's step
        nx = cfg.nx
        p = np.empty((K, N, nx * nx + 4 * nx))
        for i in range(K):
            Av, Bv = (np.asarray(o, float) for o in F(ca.DM(rec.window[i, :N].T), h))
            for k in range(N):
                A, B = st.matrices(Av[:, k], Bv[:, k])
                p[i, k] = np.concatenate([A.reshape(-1), B.reshape(-1)])
        return p, "dense", {}
    euler = cfg.mpc.discretization == "euler"
    n_p = 27 if euler else cfg.nx * cfg.nx + 4 * cfg.nx
    p = np.empty((K, N, n_p))
    for i in range(K):
        out = F(ca.DM(rec.window[i, :N].T))
        if euler:
            p[i] = np.asarray(out, float).T
        else:
            p[i] = np.concatenate([np.asarray(o, float) for o in out], axis=0).T
    consts = {k: float(derived[k]) for k in ("a_pv", "b_w", "b_f", "a_iv", "a_ip") if k in derived}
    return p, ("euler" if euler else "dense"), consts


def assemble_model(
    p: np.ndarray, mode: str, consts: dict, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one stage from its parameters (the layout the acados peer uses)."""
    if mode == "dense":
        return p[: nx * nx].reshape(nx, nx), p[nx * nx :].reshape(nx, 4)
    A = np.eye(nx)
    B = np.zeros((nx, 4))
    I3 = np.eye(3)
    A[3:6, 0:3] = p[0:9].reshape(3, 3)
    A[3:6, 3:6] = p[9:18].reshape(3, 3)
    A[6:9, 6:9] = p[18:27].reshape(3, 3)
    A[6:9, 3:6] = consts["a_pv"] * I3
    if nx == 12:
        A[9:12, 3:6] = consts["a_iv"] * I3
        A[9:12, 6:9] = consts["a_ip"] * I3
    B[0:3, 1:4] = consts["b_w"] * I3
    B[5, 0] = consts["b_f"]
    return A, B


def terminal_cost(cfg) -> np.ndarray:
    """The terminal weight P of the generated MPC (the DARE of the hover stage, or Q)."""
    from se23gen.controllers.mpc import hover_terminal_cost

    if cfg.mpc.terminal == "dare-hover":
        return hover_terminal_cost(cfg.mpc, cfg.params)
    return np.diag(np.asarray(cfg.mpc.Q, float))


def check_model_layout(cfg, rec: Recording, p, mode, consts) -> float:
    """max |A - A_py|, |B - B_py| over the stages of the first step (the peers' model
    against SE23MPC.models)."""
    from se23gen.controllers.mpc import SE23MPC

    py = SE23MPC(cfg.mpc, cfg.params, cfg.mpc.step)
    As, Bs = py.models(rec.window[0])
    worst = 0.0
    for k in range(cfg.mpc.horizon):
        A, B = assemble_model(p[0, k], mode, consts, cfg.nx)
        worst = max(worst, float(np.max(np.abs(A - As[k]))), float(np.max(np.abs(B - Bs[k]))))
    return worst
