"""SE_2(3) error MPC (the paper's Section III-B), condensed to a box-constrained QP.

The problem of eq:mpc-cost / eq:mpc-restriction-1, with the time-varying
linear error model of eq:error-se23 (optionally the integral form of
eq:error-state-aug) discretised at every window stage::

    min   sum_{k=1..N} xi_k' Q_k xi_k + sum_{k=0..N-1} du_k' R du_k
    s.t.  xi_{k+1} = A_k xi_k + B_k du_k,   xi_0 = log(dX_0)^vee,
          du_min,k <= du_k <= du_max,k

with Q_k = Q, except Q_N = P: the DARE solution of the stage-N model when
``terminal="dare"`` (solved every step), or of the hover-stage model when
``terminal="dare-hover"`` (solved once, :func:`hover_terminal_cost`; the
generated C bakes the same matrix as data).  (The paper's sum runs over
du_1..du_N; the input applied is the first one, so it is du_0 here.)
Condensing eliminates the states,
``Xi = Abar xi_0 + Bbar U`` with ``Abar`` rows ``Phi(k, 0)`` and ``Bbar`` blocks
``(k, j) = Phi(k, j + 1) B_j`` for j < k, ``Phi(k, j) = A_{k-1} ... A_j``; the QP
of eq:mpc-matrix-rep is::

    min 1/2 U' H U + g' U,   lb <= U <= ub
    H = 2 (Bbar' Qbar Bbar + Rbar),   g = 2 Bbar' Qbar Abar xi_0

(eq:Q-bar-mpc, eq:R-bar-mpc; the paper prints G with a spurious transpose of
its \\mathcal{A} and a constant A; here A_k varies along the window).  The box
comes from the vehicle limits (:func:`qp_bounds`); the QP is solved by
Clarabel, optionally tightened and polished on its active set
(:func:`se23gen.qp_reference.solve_box_qp`, the reference the generated C
solver is tested against).

``u = (f_r - du_f, dR w_r - du_w)`` (eq:inputs-quad) from the first du.

The configuration and its presets (:class:`MPCConfig`, :func:`default_config`,
:func:`paper_config`) live in :mod:`se23gen.controllers.mpc_config` and the
box QP in :mod:`se23gen.qp_reference`; both are re-exported here.
"""

from __future__ import annotations

import time
from functools import lru_cache

import casadi as ca
import numpy as np

from se23gen import error, validate
from se23gen.controllers import stage_constraints
from se23gen.controllers.base import RESET_AFTER_FAILS, InputLimits, Status, StepInfo
from se23gen.controllers.common import (
    check_step,
    error_and_rotation,
    fallback_input,
    hover_stage,
    input_limits,
    model_drag_matrix,
    rollout_stage_function,
    saturate,
    stage_models,
    weight_matrix,
)
from se23gen.controllers.mpc_config import (
    DEFAULT_MPC_C1,
    DEFAULT_MPC_INTEGRAL_BAND,
    DEFAULT_MPC_Q,
    TERMINALS,
    MPCConfig,
    check_rate_lag_steps,
    default_config,
    paper_config,
    preview_config,
)
from se23gen.controllers.riccati import sda, sda_exact
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.model import QuadrotorParams
from se23gen.qp_reference import (
    SOLVED,
    STOPPED,
    BoxQPResult,
    kkt_residuals,
    solve_box_qp,
)
from se23gen.reference import STAGE_SIZE

__all__ = [
    "DEFAULT_MPC_C1",
    "DEFAULT_MPC_INTEGRAL_BAND",
    "DEFAULT_MPC_Q",
    "TERMINALS",
    "BoxQPResult",
    "MPCConfig",
    "SE23MPC",
    "condense",
    "default_config",
    "preview_config",
    "hover_terminal_cost",
    "kkt_residuals",
    "paper_config",
    "qp_bounds",
    "solve_box_qp",
]


# --------------------------------------------------------------------------------------
# Terminal cost of the hover stage (deterministic: baked into the generated C)
# --------------------------------------------------------------------------------------


def hover_terminal_cost(config: MPCConfig, params: QuadrotorParams) -> np.ndarray:
    """P of the DARE of the hover-stage model (``terminal="dare-hover"``), (nx, nx).

    The model is the controller's own (``config``'s integral state, c1, step --
    the last stage's on a non-uniform grid, with its cost weight --,
    discretisation and ``model_drag``) at the stationary hover stage of
    ``params`` (R_r = I, v_r = 0, f_r = m g, w_r = 0; at hover A, B do not
    depend on position or yaw).  Solved by
    :func:`~se23gen.controllers.riccati.sda_exact`, the doubling algorithm in
    deterministic pure-Python arithmetic: codegen bakes the result into C, and a
    regeneration must be byte identical.  Cached per (model, weights, params);
    returns a copy.
    """
    if not isinstance(config, MPCConfig):
        raise ConfigError("hover_terminal_cost.config", "an MPCConfig", config)
    if not isinstance(params, QuadrotorParams):
        raise ConfigError("hover_terminal_cost.params", "a QuadrotorParams", params)
    c = float(config.cost_scale[-1])  # a non-uniform grid: the last stage's step and weight
    key = (
        (config.integral, config.rate_lag),
        config.c1,
        float(config.grid[-1]),
        config.discretization,
        config.model_drag,
        tuple(c * q for q in config.Q),
        tuple(c * r for r in config.R),
    )
    return _hover_terminal_cost(key, params).copy()


@lru_cache(maxsize=16)
def _hover_terminal_cost(key, params: QuadrotorParams) -> np.ndarray:
    (integral, rate_lag), c1, h, method, model_drag, Q, R = key
    As, Bs = stage_models(
        hover_stage(params),
        params,
        model_drag=model_drag,
        integral=integral,
        c1=c1,
        h=h,
        method=method,
        rate_lag=rate_lag,
    )
    P = sda_exact(As[0], Bs[0], Q, R)
    if P is None:
        raise Se23genError(
            "hover_terminal_cost: no stabilising DARE solution for the hover-stage model"
        )
    P.setflags(write=False)
    return P


# --------------------------------------------------------------------------------------
# Condensing and bounds
# --------------------------------------------------------------------------------------


def condense(As, Bs, Q, R, P_terminal, xi0):
    """(H, g, Abar, Bbar) of the condensed MPC QP (eq:mpc-matrix-rep).

    ``As`` (N, n, n), ``Bs`` (N, n, m) are A_0..A_{N-1}, B_0..B_{N-1}; Q (n values
    or (n, n)), R (m values or (m, m)); ``P_terminal`` replaces Q at k = N (None:
    Q); ``xi0`` (n,).  Row block k - 1 of Abar and Bbar predicts xi_k, k = 1..N::

        Abar_k = Phi(k, 0),   Bbar_{k, j} = Phi(k, j + 1) B_j  (j < k),  0 otherwise

    built by the recursion Abar_k = A_{k-1} Abar_{k-1}, Bbar_{k, j} = A_{k-1}
    Bbar_{k-1, j} (j < k - 1), Bbar_{k, k-1} = B_{k-1} (O(N^2) blocks), and
    H = 2 (Bbar' Qbar Bbar + Rbar), g = 2 Bbar' Qbar Abar xi0.
    """
    As = np.asarray(As, dtype=float)
    Bs = np.asarray(Bs, dtype=float)
    if As.ndim == 2:
        As = As[None]
    if Bs.ndim == 2:
        Bs = Bs[None]
    N, n, _ = As.shape
    m = Bs.shape[2]
    if As.shape != (N, n, n) or Bs.shape != (N, n, m):
        raise ConfigError("condense.As/Bs", "As (N, n, n) and Bs (N, n, m)", (As.shape, Bs.shape))
    Qm = weight_matrix("condense.Q", Q, n)
    Rm = weight_matrix("condense.R", R, m)
    Pm = Qm if P_terminal is None else weight_matrix("condense.P_terminal", P_terminal, n)
    x0 = np.asarray(xi0, dtype=float).reshape(n)
    return _condense(As, Bs, Qm, Rm, Pm, x0)


def _condense(As, Bs, Qm, Rm, Pm, x0, scale=None):
    """:func:`condense` on validated arrays (the controller's per-step path); ``scale``
    (N,): stage k's cost weight (a non-uniform grid's h_k / h_0; None: ones)."""
    N, n, _ = As.shape
    m = Bs.shape[2]
    Abar = np.empty((N * n, n))
    Bbar = np.zeros((N * n, N * m))
    Phi = np.eye(n)
    for k in range(1, N + 1):
        row = slice((k - 1) * n, k * n)
        A = As[k - 1]
        Phi = A @ Phi
        Abar[row] = Phi
        if k > 1:
            prev = slice((k - 2) * n, (k - 1) * n)
            Bbar[row, : (k - 1) * m] = A @ Bbar[prev, : (k - 1) * m]
        Bbar[row, (k - 1) * m : k * m] = Bs[k - 1]

    QBbar = np.empty_like(Bbar)
    QAbar = np.empty_like(Abar)
    for k in range(1, N + 1):
        row = slice((k - 1) * n, k * n)
        W = Pm if k == N else (Qm if scale is None else scale[k] * Qm)
        QBbar[row] = W @ Bbar[row]
        QAbar[row] = W @ Abar[row]
    Rbar = np.kron(np.eye(N) if scale is None else np.diag(scale), Rm)
    H = 2.0 * (Bbar.T @ QBbar + Rbar)
    H = 0.5 * (H + H.T)
    g = 2.0 * (Bbar.T @ (QAbar @ x0))
    return H, g, Abar, Bbar


def bounds_function(params: QuadrotorParams, horizon: int, name: str = "se23_bounds",
                    steps=None):  # fmt: skip
    """``se23_bounds(window[(N+1)*19], dR[9] row-major) -> (lb[4N], ub[4N])``: the box on
    U = (du_0, ..., du_{N-1}) from the vehicle limits, one CasADi expression (the generated
    C's ``PREFIX_bounds`` and :func:`qp_bounds`, the Python MPC's, are its two forms).

    With f = f_r - du_f and w = c - du_w::

        du_f,k in [f_r,k - thrust_max, f_r,k - thrust_min]
        du_w,k in [c_k - rate_max, c_k + rate_max],  c_0 = dR w_r,0, c_k = w_r,k (k >= 1)

    Stage 0 is exact (the applied u then respects the limits); later stages take dR ~ I,
    as on the nominal trajectory.  With ``steps`` (the N stage lengths of a model with the
    rate lag, tau = ``params.rate_time_constant``) the rates are the commands
    w_cmd_r,k = w_r,k + tau (w_r,k+1 - w_r,k) / h_k (:func:`se23gen.error.
    reference_rate_command`, SE23MPC._rate_references), and a third output ``w0`` (3) is
    w_cmd_r,0, the rate the applied input is taken about.
    """
    limits = _box_limits(params)
    return _box_function(limits, int(horizon), name, None if steps is None else tuple(steps))


def _box_limits(params: QuadrotorParams) -> tuple:
    """The values of the params the box reads: (thrust_min, thrust_max, rate_max, tau)."""
    rate_max = tuple(float(x) for x in params.rate_max)
    return (
        float(params.thrust_min),
        float(params.thrust_max),
        rate_max,
        float(params.rate_time_constant),
    )


def _box_function(limits: tuple, N: int, name: str, steps: tuple | None) -> ca.Function:
    """:func:`bounds_function` of the limits (thrust_min, thrust_max, rate_max (3), tau)."""
    thrust_min, thrust_max, rm, tau = limits
    W = ca.SX.sym("window", (N + 1) * STAGE_SIZE)
    dRv = ca.SX.sym("dR", 9)
    dR = ca.reshape(dRv, 3, 3).T

    def w_ref(k):
        st, nxt = W[k * STAGE_SIZE : (k + 1) * STAGE_SIZE], W[(k + 1) * STAGE_SIZE :]
        if steps is None:
            return st[16:19]
        w_dot = (nxt[16:19] - st[16:19]) / float(steps[k])
        return error.reference_rate_command(st[16:19], w_dot, tau)

    lb, ub = [], []
    for k in range(N):
        st = W[k * STAGE_SIZE : (k + 1) * STAGE_SIZE]
        f_r = st[15]
        c = dR @ w_ref(k) if k == 0 else w_ref(k)
        lb.append(f_r - thrust_max)
        ub.append(f_r - thrust_min)
        for a in range(3):
            lb.append(c[a] - rm[a])
            ub.append(c[a] + rm[a])
    outs, names = [ca.vertcat(*lb), ca.vertcat(*ub)], ["lb", "ub"]
    if steps is not None:  # the rate the applied input is taken about
        outs, names = [*outs, w_ref(0)], [*names, "w0"]
    return ca.Function(name, [W, dRv], outs, ["window", "dR"], names)


@lru_cache(maxsize=64)
def _bounds_of(limits: tuple, N: int, steps: tuple | None) -> ca.Function:
    return _box_function(limits, N, "se23_bounds", steps)


def qp_bounds(window, dR, params: QuadrotorParams, horizon: int | None = None, steps=None):
    """(lb, ub) (4 N,) of :func:`bounds_function` (its rule; evaluated numerically).

    ``window`` holds the stages k = 0..N (the controller's N + 1; ``horizon``
    overrides N, default ``len(window) - 1``, at least 1; N stages suffice without
    ``steps``); ``steps`` (N,) the stage lengths of a model with the rate lag (the
    rates become its rate commands).
    """
    W = np.asarray(window, dtype=float).reshape(-1, STAGE_SIZE)
    N = max(1, W.shape[0] - 1) if horizon is None else int(horizon)
    need = N if steps is None else N + 1
    if N < 1 or W.shape[0] < need:
        raise ConfigError("qp_bounds.window", f"at least {need} stages", W.shape)
    if W.shape[0] == N:  # stage N is not read without steps
        W = np.vstack([W, W[-1:]])
    limits = _box_limits(params)
    fn = _bounds_of(limits, N, None if steps is None else tuple(float(h) for h in steps))
    dR = np.asarray(dR, dtype=float).reshape(9)
    out = fn(W[: N + 1].reshape(-1), dR)
    return np.asarray(out[0]).reshape(-1), np.asarray(out[1]).reshape(-1)


# --------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------


#: the Python MPC's QP solvers: the Clarabel reference on the condensed QP, or the
#: stage-wise OCP twin (:mod:`se23gen.ocp_qp`, the Riccati recursion) on the same QP
QP_SOLVERS = ("clarabel", "riccati")
_OCP_STATUS = {0: Status.OK, 1: Status.MAX_ITER, 3: Status.SOLVER_FAILED, 4: Status.INFEASIBLE}


def _state_bounds(rows, config: MPCConfig, solver: str) -> tuple:
    """The validated :class:`~se23gen.codegen_config.StateBound` rows of an SE23MPC."""
    from se23gen.codegen_config import QPSettings, check_state_bounds

    rows = QPSettings(solver="riccati", state_bounds=tuple(rows)).state_bounds
    if rows and solver != "riccati":
        raise ConfigError("SE23MPC.state_bounds", "empty unless solver = 'riccati'", rows)
    check_state_bounds(rows, config, "SE23MPC.state_bounds")
    return rows


def _constraints(constraints, solver: str, linearize: str):
    """The validated :class:`~se23gen.codegen_config.StageConstraints` of an SE23MPC."""
    from se23gen.codegen_config import StageConstraints, check_row_points

    cons = StageConstraints.of("SE23MPC.constraints", constraints)
    if cons is not None and solver != "riccati":
        raise ConfigError("SE23MPC.constraints", "None unless solver = 'riccati'", constraints)
    check_row_points(cons, linearize, "SE23MPC.constraints")
    return cons


def _state_rows(rows, N: int, nx: int, constraints=None, window=None, points=None) -> dict:
    """The OCP rows of a step (the generated step's, se23_mpc_ocp_constants / _ocp_data),
    imposed at stages 1 .. N (stage 0 is measured; its rows are free): first the state
    bounds (row j of stage k is xi_k[index_j]), then with ``constraints`` (a
    :class:`~se23gen.codegen_config.StageConstraints`) its linearised rows at the
    window's stage k reference (:func:`~se23gen.controllers.stage_constraints.window_rows`)
    on the first 9 components of xi_k (at the reference also with ``linearize =
    "rollout"``, unless ``constraints.points = "rollout"``: then the position rows at
    the rollout's ``points`` (N + 1, 9) of stages 1 .. N)."""
    nb = len(rows)
    nl = 0 if constraints is None else stage_constraints.NCONS
    nc = nb + nl
    if nc == 0:
        return {}
    C = np.zeros((N + 1, nc, nx))  # stage N: the terminal rows
    lo = np.empty((N + 1, nc))
    hi = np.empty((N + 1, nc))
    soft = np.empty(nc, dtype=bool)
    z = np.empty(nc)
    Z = np.empty(nc)
    for j, r in enumerate(rows):
        C[:, j, r.index] = 1.0
        lo[:, j] = -np.inf if r.lower is None else r.lower
        hi[:, j] = np.inf if r.upper is None else r.upper
        soft[j], z[j], Z[j] = r.soft, r.l1, r.l2
    if nl:
        at = None if constraints.points == "reference" else points[1 : N + 1]
        Ck, lk, hk = stage_constraints.window_rows(
            window[1 : N + 1], constraints.limits_vector(), at
        )
        C[1:, nb:, :9] = Ck
        lo[1:, nb:], hi[1:, nb:] = lk, hk
        soft[nb:], z[nb:], Z[nb:] = constraints.soft, constraints.l1, constraints.l2
    z = np.where(soft, z, 0.0)
    Z = np.where(soft, Z, 1.0)
    lo[0], hi[0] = -np.inf, np.inf
    return {
        "C": C[:N], "D": np.zeros((N, nc, 4)), "lc": lo[:N], "uc": hi[:N],
        "soft": np.tile(soft, (N, 1)), "z": np.tile(z, (N, 1)), "Z": np.tile(Z, (N, 1)),
        "CN": C[N], "lcN": lo[N], "ucN": hi[N], "softN": soft, "zN": z, "ZN": Z,
    }  # fmt: skip


def _status_of(res: BoxQPResult) -> Status:
    """The step's status from the QP's: OK (solved or KKT-certified), MAX_ITER (Clarabel
    stopped at its cap, U its last iterate), INFEASIBLE, else SOLVER_FAILED."""
    if res.usable and (res.kkt_certified or res.status in SOLVED):
        return Status.OK
    if res.usable and res.status in STOPPED:
        return Status.MAX_ITER
    if "Infeasible" in res.status:
        return Status.INFEASIBLE
    return Status.SOLVER_FAILED


class SE23MPC:
    """The SE_2(3) error MPC behind the one controller interface.

    ``n_stages = N + 1`` stages at spacing ``window_step = h``: stages 0..N-1
    give A_k, B_k (and the bounds), stage N the terminal DARE model when
    ``terminal="dare"`` (with ``"dare-hover"`` the terminal cost is the
    constant :func:`hover_terminal_cost`, computed at construction).  The
    integral state (when ``config.integral``) accumulates with the control
    period ``dt`` as in the LQR: ``xi_int += dt (c1 xi_p + xi_v)`` after each
    step unless ``freeze_integral``.

    Status: OK when Clarabel solved (or the polished solution is KKT-certified);
    MAX_ITER when Clarabel hit its cap (u from its last iterate, clipped to the
    box); otherwise SOLVER_FAILED (or INFEASIBLE) with a safe fallback u: the
    previous solution shifted by the elapsed time, else du = 0 (u = (f_r, dR
    w_r)).  A non-finite, malformed or implausible state/window
    (:class:`~se23gen.controllers.base.InputLimits`: |v|, |p|, f_r within the
    thrust limits, R_r a rotation, the window's thrust flyable by the
    controller's mass) gives INVALID_INPUT and u = (f_r, w_r) clamped (or
    hover), and changes nothing in the controller.  u is always finite and
    within the limits.

    Integral and recovery: the integral advances only after an OK / MAX_ITER
    step and is clamped to ``|xi_int_i| <= config.integral_max``; after
    :data:`~se23gen.controllers.base.RESET_AFTER_FAILS` failed steps in a row
    (SOLVER_FAILED / INFEASIBLE) the controller resets itself (integral 0, no
    previous solution; ``auto_resets`` counts it), so it recovers by itself
    once the inputs are sane again.
    ``StepInfo.solve_time_s`` is the whole step (model, condensing, QP).

    ``solver``: "clarabel" (default: the reference interior point on the condensed
    QP) or "riccati" (the same QP in its stage-wise form, solved by the OCP twin
    :mod:`se23gen.ocp_qp`, warm-started from the shifted working set: the solver
    the long-horizon and state-constrained MPC will use; its statuses map to the
    step's, its ``last_result`` is a :class:`BoxQPResult` with ``status`` "ocp:K").
    ``state_bounds`` ("riccati" only): :class:`~se23gen.codegen_config.StateBound`
    rows (or their tables) on the predicted error xi_1 .. xi_N, the generated
    step's ``[[qp.state_bounds]]``.  ``constraints`` ("riccati" only): a
    :class:`~se23gen.codegen_config.StageConstraints` (or its table), the generated
    step's ``[constraints]``: tilt, speed, floor and geofence linearised along the
    window (:mod:`se23gen.controllers.stage_constraints`); its limits change at run
    time by :meth:`set_constraints` (kept across :meth:`reset`).
    ``accepts_constraints`` says whether the simulator hands a run's geofence and
    tilt limit over (:func:`se23gen.sim.simulate`).  ``qp_max_iter`` ("riccati"): the
    stage-wise solver's iteration cap (default :func:`se23gen.ocp_qp.default_max_iter`;
    a generated folder's ``[qp] max_iter`` makes the twin stop where the C stops).

    Attributes after a step: ``saturated`` (a bound on du_0 is active, i.e.
    the applied input sits at a vehicle limit), ``last_qp`` (H, g, lb, ub, xi0,
    dR of the QP) and ``last_result`` (:class:`BoxQPResult`).
    """

    def __init__(
        self,
        config: MPCConfig | None = None,
        params: QuadrotorParams | None = None,
        dt: float = 0.002,
        *,
        name: str = "mpc",
        limits: InputLimits | None = None,
        solver: str = "clarabel",
        state_bounds=(),
        constraints=None,
        accepts_constraints: bool = True,
        qp_max_iter: int | None = None,
    ) -> None:
        self.config = default_config() if config is None else config
        self.solver = validate.one_of("SE23MPC.solver", solver, QP_SOLVERS)
        if not isinstance(self.config, MPCConfig):
            raise ConfigError("SE23MPC.config", "an MPCConfig", config)
        if self.config.linearize == "rollout" and self.solver != "riccati":
            raise ConfigError(
                "SE23MPC.solver", "'riccati' with config.linearize='rollout' (the affine "
                "terms of the rollout's linearisation are the stage-wise QP's)", solver,
            )  # fmt: skip
        #: the stage-wise solver's iteration cap (a generated folder's [qp] max_iter;
        #: None: ocp_qp.default_max_iter)
        self.qp_max_iter = (
            None if qp_max_iter is None
            else validate.integer("SE23MPC.qp_max_iter", qp_max_iter, 1, 100000)
        )  # fmt: skip
        self.state_bounds = _state_bounds(state_bounds, self.config, self.solver)
        self.constraints = _constraints(constraints, self.solver, self.config.linearize)
        self.accepts_constraints = self.constraints is not None and validate.boolean(
            "SE23MPC.accepts_constraints", accepts_constraints
        )
        self.params = QuadrotorParams() if params is None else params
        if not isinstance(self.params, QuadrotorParams):
            raise ConfigError("SE23MPC.params", "a QuadrotorParams", params)
        self.dt = validate.positive("SE23MPC.dt", dt, unit="s")
        check_rate_lag_steps(self.config, self.params, "SE23MPC.config")
        self.limits = input_limits("SE23MPC.limits", limits)
        self.name = name
        c = self.config
        self.N = c.horizon
        self.n_stages = c.horizon + 1
        self.window_step = c.step
        #: the window's stage times relative to stage 0 (a non-uniform grid's; None: uniform)
        self.window_offsets = None if c.uniform else c.offsets
        self._cost_scale = None if c.uniform else c.cost_scale
        #: the drag the model carries (zero unless model_drag): the window check's too
        self.model_drag = model_drag_matrix(self.params, c.model_drag)
        self.nx = c.nx
        self.Q = np.diag(c.Q)
        self.R = np.diag(c.R)
        self.freeze_integral = False
        self.last_qp: dict | None = None
        self.last_result: BoxQPResult | None = None
        self._terminal_key = None
        self._terminal_P = None
        if self.config.terminal == "dare-hover":
            self._terminal_P = hover_terminal_cost(self.config, self.params)
        self.reset()

    def reset(self) -> None:
        self.xi_int = np.zeros(3)
        self.saturated = False
        self._prev_U = None
        self._prev_t = None
        self.failures = 0  # consecutive SOLVER_FAILED / INFEASIBLE steps
        self.auto_resets = 0  # times the failure rule reset the controller
        self._ocp_ws = None  # the stage-wise solver's working set (solver="riccati")

    # -- pieces, public for tests and the C comparison --------------------------------

    def models(self, window: np.ndarray, first: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(A_k, B_k) of stages first..N-1 of a window (and stage N's appended when
        terminal = "dare", whose DARE needs it)."""
        c = self.config
        n = self.n_stages if c.terminal == "dare" else self.N
        return stage_models(
            window[first:n],
            self.params,
            model_drag=c.model_drag,
            integral=c.integral,
            c1=c.c1,
            h=c.step if c.uniform else np.append(c.grid, c.grid[-1])[first:n],
            method=c.discretization,
            rate_lag=c.rate_lag,
        )

    def rollout_models(self, window: np.ndarray, xi: np.ndarray) -> tuple:
        """(A_k, B_k, b_k, xi_k) of stages 0..N-1 linearised along the rollout
        (``config.linearize = "rollout"``, :func:`~se23gen.controllers.common.
        rollout_stage_expr`): from the measured error xi_0 = ``xi``, stage k at
        (xi_k, du_k) with du_k the previous usable solution shifted one stage (its
        stage min(k + 1, N - 1); zero without one) and xi_{k+1} the rollout's next
        point (xi_k (N + 1, 9): the points); the generated step runs the same loop on
        the same expression."""
        c, N = self.config, self.N
        fn = rollout_stage_function(bool(c.integral), float(c.c1))
        prev = None if self._prev_U is None else np.asarray(self._prev_U).reshape(N, 4)
        As = np.empty((N, self.nx, self.nx))
        Bs = np.empty((N, self.nx, 4))
        b = np.empty((N, self.nx))
        points = np.empty((N + 1, 9))
        points[0] = np.asarray(xi, dtype=float).reshape(9)
        p = self.params
        for k in range(N):
            du = np.zeros(4) if prev is None else prev[min(k + 1, N - 1)]
            Ad, Bd, bk, x = fn(window[k], c.grid[k], points[k], du, p.mass, self.model_drag, p.g)
            As[k], Bs[k], b[k] = np.asarray(Ad), np.asarray(Bd), np.asarray(bk).reshape(-1)
            points[k + 1] = np.asarray(x).reshape(9)
        return As, Bs, b, points

    def terminal_cost(self, A_N=None, B_N=None) -> np.ndarray | None:
        """Q_N: the DARE P of the stage-N model (cached on the model) for "dare",
        the constant hover P for "dare-hover" (A_N, B_N unused), None for "none"."""
        if self.config.terminal == "dare-hover":
            return self._terminal_P
        if self.config.terminal != "dare":
            return None
        key = (A_N.tobytes(), B_N.tobytes())
        if key != self._terminal_key:
            c = 1.0 if self._cost_scale is None else float(self._cost_scale[-1])
            P = sda(A_N, B_N, c * self.Q, c * self.R)
            if P is None:
                raise Se23genError("SE23MPC: no stabilising DARE solution for the stage-N model")
            self._terminal_P = P
            self._terminal_key = key
        return self._terminal_P

    def set_constraints(self, limits) -> None:
        """New limits of the linearised rows: a mapping of some of
        :data:`~se23gen.codegen_config.STAGE_CONSTRAINT_LIMITS` (absent names keep their
        value, None removes a limit) or a :class:`se23gen.sim.Constraints` (its fence,
        floor and tilt limit); validated, ConfigError naming the field (limits unchanged).
        """
        if self.constraints is None:
            raise ConfigError(
                "SE23MPC.set_constraints", "a controller made with constraints=", None
            )
        self.constraints = self.constraints.with_limits(limits, "SE23MPC.set_constraints")

    def _fallback(self, t, stage, dR) -> np.ndarray:
        du = np.zeros(4)
        if self._prev_U is not None and self._prev_t is not None:
            j = int(round((t - self._prev_t) / self.window_step))
            if 0 <= j < self.N:
                du = self._prev_U[4 * j : 4 * j + 4]
        u = error.input_from_error(du, stage[15], stage[16:19], dR)
        if not np.all(np.isfinite(u)):
            u = np.concatenate([[stage[15]], stage[16:19]])
        return saturate(u, self.params)

    def _integrating(self, xi: np.ndarray) -> bool:
        """Conditional integration: inside the band (squared, as the C compares it)."""
        band = self.config.integral_band
        xp = xi[6:9]
        return band == 0.0 or float(xp[0] * xp[0] + xp[1] * xp[1] + xp[2] * xp[2]) <= band * band

    def _advance_integral(self, xi: np.ndarray) -> None:
        """One control period of the integral (as the C applies its rate): inside the band
        xi_int' = c1 xi_p + xi_v, outside it -integral_leak xi_int (0: it holds)."""
        c = self.config
        if self._integrating(xi):
            rate = c.c1 * xi[6:9] + xi[3:6]
        else:
            rate = -c.integral_leak * self.xi_int
        lim = c.integral_max
        self.xi_int = np.clip(self.xi_int + self.dt * rate, -lim, lim)

    def _rate_references(self, W: np.ndarray) -> np.ndarray:
        """(N, 3) the rates the input errors are taken about: the reference rates w_r,k,
        or with ``rate_lag`` the commands w_cmd_r,k = w_r,k + tau (w_r,k+1 - w_r,k) / h_k
        under which the lagged rate follows w_r (:func:`se23gen.error.reference_rate_command`)."""
        w = W[: self.N, 16:19]
        if not self.config.rate_lag:
            return w
        w_dot = (W[1 : self.N + 1, 16:19] - w) / self.config.grid[:, None]
        return error.reference_rate_command(w, w_dot, self.params.rate_time_constant)

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        t_start = time.perf_counter()
        checked = check_step(
            t, state, window, self.n_stages, self.params, self.limits,
            self.window_step if self._cost_scale is None else self.config.grid,
            self.model_drag,
        )  # fmt: skip
        if checked is None:
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        t, x, W = checked
        if self.config.rate_lag and x.size < 18:  # the rate errors need the measured rates
            u = fallback_input(window, self.params)
            return u, StepInfo(Status.INVALID_INPUT, time.perf_counter() - t_start, 0)
        stage = W[0]
        xi, dR = error_and_rotation(x, stage)
        w_ref = self._rate_references(W)  # w_r, or the rate commands w_cmd_r with the lag
        try:
            b = points = None
            if self.config.linearize == "rollout":  # stages 0..N-1 along the rollout
                As, Bs, b, points = self.rollout_models(W, xi)
                if self.config.terminal == "dare":  # stage N's model at the reference
                    A_N, B_N = self.models(W, first=self.N)
                    As, Bs = np.concatenate([As, A_N]), np.concatenate([Bs, B_N])
            else:
                As, Bs = self.models(W)
            if self.config.terminal == "dare":
                P = self.terminal_cost(As[self.N], Bs[self.N])
            else:
                P = self._terminal_P  # None for "none"
            x0 = np.concatenate([xi, self.xi_int]) if self.config.integral else xi
            if self.config.rate_lag:
                x0 = np.concatenate([x0, dR @ stage[16:19] - x[15:18]])
            H, g, _, _ = _condense(
                As[: self.N], Bs[: self.N], self.Q, self.R, self.Q if P is None else P, x0,
                self._cost_scale,
            )  # fmt: skip
            lag_steps = self.config.grid if self.config.rate_lag else None
            lb, ub = qp_bounds(W, dR, self.params, horizon=self.N, steps=lag_steps)
        except (Se23genError, np.linalg.LinAlgError, ValueError):
            u = self._fallback(t, stage, dR)
            self._failed()
            return u, StepInfo(Status.SOLVER_FAILED, time.perf_counter() - t_start, 0)
        # with "rollout" H, g leave out the affine terms b (the stage-wise QP has them)
        self.last_qp = {"H": H, "g": g, "lb": lb, "ub": ub, "xi0": x0, "dR": dR, "b": b}
        c = self.config
        if self.solver == "riccati":
            res, status = self._solve_stagewise(As, Bs, P, x0, lb, ub, W, b, points)
        else:
            res = solve_box_qp(
                H, g, lb, ub, tight=c.tight, polish=c.polish, tol=c.tol, max_iter=c.max_iter
            )
            status = _status_of(res)
        self.last_result = res
        if res.usable:
            u_raw = error.input_from_error(res.U[:4], stage[15], w_ref[0], dR)
            u = saturate(u_raw, self.params)
            self.saturated = bool(
                np.any(res.U[:4] <= lb[:4] + 1e-9 * (ub[:4] - lb[:4]))
                or np.any(res.U[:4] >= ub[:4] - 1e-9 * (ub[:4] - lb[:4]))
            )
            self._prev_U = res.U
            self._prev_t = t
        else:
            u = self._fallback(t, stage, dR)
        if status in (Status.OK, Status.MAX_ITER):
            self.failures = 0
            if c.integral and not self.freeze_integral:
                self._advance_integral(xi)
        else:
            self._failed()  # a failed step never advances the integral
        return u, StepInfo(status, time.perf_counter() - t_start, res.iterations)

    def _solve_stagewise(
        self, As, Bs, P, x0, lb, ub, W, b=None, points=None
    ) -> tuple[BoxQPResult, Status]:
        """The same QP in its stage-wise form (x_{k+1} = A_k x_k + B_k du_k (+ b_k with
        "rollout", whose ``points`` the rows may be linearised at), stage costs 2 Q
        (k >= 1), 2 R, terminal 2 P: the condensed H, g are its Hessian and gradient),
        solved by the OCP twin, warm-started from the shifted working set."""
        from se23gen import ocp_qp

        t0 = time.perf_counter()
        N = self.N
        sc = np.ones(N) if self._cost_scale is None else self._cost_scale
        qp = ocp_qp.OCPQP(
            A=As[:N], B=Bs[:N], x0=x0, b=b,
            Q=2.0 * self.Q if self._cost_scale is None else 2.0 * sc[:, None, None] * self.Q,
            R=2.0 * self.R if self._cost_scale is None else 2.0 * sc[:, None, None] * self.R,
            P=2.0 * (self.Q if P is None else P),
            lbu=lb.reshape(N, 4), ubu=ub.reshape(N, 4),
            **_state_rows(self.state_bounds, N, self.nx, self.constraints, W, points),
        )  # fmt: skip
        nc = len(self.state_bounds) + (0 if self.constraints is None else stage_constraints.NCONS)
        ws = None if self._ocp_ws is None else ocp_qp.shift(self._ocp_ws, nc)  # as the C shifts
        r = ocp_qp.solve(qp, ws, max_iter=self.qp_max_iter)
        self._ocp_ws = r.ws if r.status in (ocp_qp.OK, ocp_qp.MAX_ITER) else None
        status = _OCP_STATUS.get(r.status, Status.SOLVER_FAILED)
        usable = status in (Status.OK, Status.MAX_ITER) and bool(np.all(np.isfinite(r.u)))
        res = BoxQPResult(
            U=r.u.reshape(-1), usable=usable, status=f"ocp:{r.status}", iterations=r.iterations,
            kkt_certified=r.status == ocp_qp.OK, polish_iterations=0,
            solve_time_s=time.perf_counter() - t0,
        )  # fmt: skip
        return res, status

    def _failed(self) -> None:
        """Count a failed step; after RESET_AFTER_FAILS in a row, reset (the C's rule)."""
        self.failures += 1
        if self.failures >= RESET_AFTER_FAILS:
            n = self.auto_resets + 1
            frozen = self.freeze_integral
            self.reset()
            self.freeze_integral = frozen
            self.auto_resets = n
