"""The MPC's configuration: :class:`MPCConfig` (validated, every error names its field)
and the two presets, :func:`default_config` (the project's ``mpc``) and
:func:`paper_config` (the paper's, Section IV-A).

The fields set the problem of :mod:`se23gen.controllers.mpc` (eq:mpc-cost,
eq:mpc-restriction-1): horizon and step, the weights Q and R, the terminal
cost, the integral state of eq:error-state-aug and its anti-windup, the
discretisation, and the Clarabel reference solver's tolerances.  A config's
canonical JSON (:meth:`MPCConfig.to_json`) is part of what codegen hashes, so
its fields and their defaults are a format.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from se23gen import error, validate
from se23gen.controllers.lqr import PAPER_C1, PAPER_LQR_Q, PAPER_LQR_R
from se23gen.exceptions import ConfigError

__all__ = [
    "DEFAULT_MPC_C1",
    "DEFAULT_MPC_INTEGRAL_BAND",
    "DEFAULT_MPC_Q",
    "PREVIEW_C1",
    "PREVIEW_STEPS",
    "TERMINALS",
    "MPCConfig",
    "default_config",
    "check_rate_lag_steps",
    "paper_config",
    "preview_config",
    "preview_constraints",
]


#: Terminal costs of :class:`MPCConfig` (``terminal``).
TERMINALS = ("none", "dare", "dare-hover")
#: Linearisation points of :class:`MPCConfig` (``linearize``).
LINEARIZATIONS = ("reference", "rollout")


@dataclass(frozen=True)
class MPCConfig:
    """Validated configuration of :class:`SE23MPC` (every error names its field).

    Fields:
        horizon: N, integer in [1, 200].
        step: h, the prediction step in s (> 0, <= 1); the window's stage spacing.
        Q: diagonal state weights, 9 values (theta, v, p) or 12 with ``integral``
            (theta, v, p, int); >= 0, and > 0 with a DARE terminal cost.
        R: 4 diagonal input weights (f, w), > 0.
        terminal: "none" (Q_N = Q), "dare" (Q_N = DARE solution of the stage-N
            model, every step) or "dare-hover" (Q_N = DARE solution of the
            hover-stage model, constant: :func:`hover_terminal_cost`).
        integral: use the 12-state integral-augmented model (eq:error-state-aug).
        c1: the integral-state constant, > 0.
        integral_band: conditional integration (anti-windup): the integral state
            advances only while |xi_p| <= integral_band (m); 0 = always.  Without
            it, a large initial error (Cohen's 1 m / 90 deg Monte-Carlo starts)
            winds the fast integral up and the recovery overshoots.
        integral_leak: outside the band, the integral decays at this rate instead of
            holding (xi_int' = -integral_leak xi_int, 1/s), in [0, 1]; 0 (the default)
            holds it.  A hold keeps what a recovery wound up: the held integral's bias
            can keep the error outside the band for good (``mpc-preview``, draw 64 of
            the aggressive Monte-Carlo settled 0.26 m off); the leak lets it go.  Needs
            ``integral_band > 0``; at most 1/s so that one step of the C's longest
            accepted elapsed time (1 s) decays it, never flips its sign.
        integral_max: anti-windup clamp: every |xi_int_i| <= integral_max (m),
            in (0, 1e6]; default 2 (the integral of the project's flights stays
            below 0.13).
        discretization: "euler" (the paper's) or "zoh".
        model_drag: put the params' rotor drag D in A, B (default False: D = 0).
        tight: Clarabel tolerances tol_gap_abs/rel, tol_feas = 1e-12 (else ``tol``).
        polish: refine Clarabel's answer on its active set, accepted when the KKT
            conditions certify it.
        tol: Clarabel tolerances (gap, feasibility) when not ``tight``, in (0, 1e-3].
        max_iter: Clarabel iteration cap, integer in [1, 10000].
        steps: a non-uniform prediction grid (h_0, .., h_{N-1}) in s, or None (the
            default: every stage ``step``).  N values in (0, 1], h_0 = ``step`` (the
            first stage is the control period: the warm start shifts by it).
            Stage k's cost is weighted by h_k / h_0 (the integral of the running
            cost, as acados scales a non-uniform grid's stages); the terminal cost
            is the DARE of the hover model at h_{N-1} with those weights.  The
            window's stages sit at the grid's times (:attr:`offsets`).
        rate_lag: the vehicle's body-rate loop in the model (first order, time
            constant ``params.rate_time_constant``; :func:`se23gen.error.with_rate_lag`):
            three more states, the rate errors xi_w = dR w_r - w of the measured
            rates (last, so Q has 15 values with ``integral``, 12 without), and the
            inputs become rate commands about w_cmd_r = w_r + tau w_r'.
        linearize: where the stage models are linearised.  "reference" (default, the
            paper's): at the reference, xi = 0, du = 0 (:func:`se23gen.error.
            linearize`).  "rollout": each step, along a rollout of the exact error
            dynamics from the measured error under the previous solution's inputs
            shifted one stage (as acados's SQP-RTI linearises at its shifted
            iterate), with the affine term b_k of that linearisation
            (:func:`se23gen.controllers.common.rollout_stage_expr`; the stage
            constraints stay linearised at the reference); it matters when
            the error is large (a 90 deg attitude error is far outside the region
            the reference's linearisation describes) and equals "reference" at
            xi = 0, du = 0.  Needs the stage-wise solver (``solver="riccati"``),
            Euler stages and no ``rate_lag``.
    """

    horizon: int = 10
    step: float = 0.002
    Q: tuple = PAPER_LQR_Q
    R: tuple = PAPER_LQR_R
    terminal: str = "dare"
    integral: bool = True
    c1: float = PAPER_C1
    integral_band: float = 0.0
    integral_leak: float = 0.0
    integral_max: float = 2.0
    discretization: str = "euler"
    model_drag: bool = False
    tight: bool = False
    polish: bool = True
    tol: float = 1e-8
    max_iter: int = 200
    steps: tuple | None = None
    rate_lag: bool = False
    linearize: str = "reference"

    def __post_init__(self) -> None:
        cls = "MPCConfig"
        s = object.__setattr__
        for name in ("integral", "model_drag", "tight", "polish", "rate_lag"):
            s(self, name, validate.boolean(f"{cls}.{name}", getattr(self, name)))
        s(self, "horizon", validate.integer(f"{cls}.horizon", self.horizon, 1, 200))
        s(self, "step", validate.positive(f"{cls}.step", self.step, 1.0, unit="s"))
        validate.choice(f"{cls}.terminal", self.terminal, TERMINALS)
        validate.choice(f"{cls}.discretization", self.discretization, ("euler", "zoh"))
        validate.choice(f"{cls}.linearize", self.linearize, LINEARIZATIONS)
        if self.linearize == "rollout" and (self.discretization != "euler" or self.rate_lag):
            raise ConfigError(
                f"{cls}.linearize",
                "'reference' with discretization='zoh' or rate_lag=True ('rollout' "
                "linearises Euler stages of the base model)",
                self.linearize,
            )
        nq = self.nx
        what = ("(theta, v, p, int" if self.integral else "(theta, v, p") + (
            ", w)" if self.rate_lag else ")"
        )
        strict = self.terminal != "none"
        lag = ", rate_lag=True" if self.rate_lag else ""
        allowed = f"{nq} finite diagonal weights {what} for integral={self.integral}{lag}, " + (
            f"> 0 (terminal={self.terminal!r})" if strict else ">= 0"
        )
        s(self, "Q", validate.vector(f"{cls}.Q", self.Q, nq, 0.0, lo_open=strict, allowed=allowed))
        allowed_r = "4 finite diagonal weights (f, w) > 0"
        s(self, "R", validate.vector(f"{cls}.R", self.R, 4, 0.0, lo_open=True, allowed=allowed_r))
        s(self, "c1", validate.positive(f"{cls}.c1", self.c1))
        s(
            self,
            "integral_band",
            validate.number(f"{cls}.integral_band", self.integral_band, 0.0, unit="m"),
        )
        s(
            self,
            "integral_leak",
            validate.number(f"{cls}.integral_leak", self.integral_leak, 0.0, 1.0, unit="1/s"),
        )
        if self.integral_leak > 0 and self.integral_band == 0:
            raise ConfigError(
                f"{cls}.integral_leak",
                "0 with integral_band = 0 (it acts outside the band only)",
                self.integral_leak,
            )
        s(
            self,
            "integral_max",
            validate.positive(f"{cls}.integral_max", self.integral_max, 1e6, unit="m"),
        )
        s(self, "tol", validate.positive(f"{cls}.tol", self.tol, 1e-3))
        s(self, "max_iter", validate.integer(f"{cls}.max_iter", self.max_iter, 1, 10000))
        if self.steps is not None:
            allowed = f"{self.horizon} steps (one per stage) in (0, 1] s"
            steps = validate.vector(f"{cls}.steps", self.steps, self.horizon, 0.0, 1.0,
                                    lo_open=True, allowed=allowed)  # fmt: skip
            if steps[0] != self.step:
                raise ConfigError(
                    f"{cls}.steps[0]", f"= step = {self.step!r} s (the control period)", steps[0]
                )
            s(self, "steps", tuple(float(h) for h in steps))

    @property
    def nx(self) -> int:
        base = error.NXI_AUG if self.integral else error.NXI
        return base + (error.NXI_LAG if self.rate_lag else 0)

    @property
    def uniform(self) -> bool:
        """Every stage of the grid is ``step`` long."""
        return self.steps is None or all(h == self.step for h in self.steps)

    @property
    def grid(self) -> np.ndarray:
        """(N,) the stage lengths h_0 .. h_{N-1} (s)."""
        return np.full(self.horizon, self.step) if self.steps is None else np.array(self.steps)

    @property
    def offsets(self) -> np.ndarray:
        """(N + 1,) the window's stage times relative to stage 0: 0, h_0, h_0 + h_1, .. (s)."""
        return np.concatenate([[0.0], np.cumsum(self.grid)])

    @property
    def cost_scale(self) -> np.ndarray:
        """(N,) the weight of stage k's cost, h_k / h_0 (ones on a uniform grid)."""
        return self.grid / self.step

    def replace(self, **changes: Any) -> MPCConfig:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if d["steps"] is None:  # absent when uniform: the hashes of the grid-less configs stay
            del d["steps"]
        if not d["rate_lag"]:  # likewise
            del d["rate_lag"]
        if d["linearize"] == "reference":  # likewise
            del d["linearize"]
        if d["integral_leak"] == 0:  # likewise
            del d["integral_leak"]
        return d

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): the form hashed by codegen."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))


def paper_config() -> MPCConfig:
    """The paper's MPC (Section IV-A): N = 10, h = 0.002 s, 9 states, no terminal cost.

    Q = diag(1e5 I, 5e6 I, 1e9 diag(7, 9, 4)), R = diag(1e3, 10, 10, 10).
    """
    return MPCConfig(
        horizon=10,
        step=0.002,
        Q=(1e5,) * 3 + (5e6,) * 3 + (7e9, 9e9, 4e9),
        R=(1e3, 10.0, 10.0, 10.0),
        terminal="none",
        integral=False,
    )


#: The project's ``mpc`` weights: the LQR's, with a 1000x stronger, faster integral.
DEFAULT_MPC_Q = (10.0,) * 3 + (10.0,) * 3 + (100.0,) * 3 + (100.0,) * 3
DEFAULT_MPC_C1 = 1.0
#: Conditional-integration band of the project's ``mpc`` (m).
DEFAULT_MPC_INTEGRAL_BAND = 0.2


def default_config() -> MPCConfig:
    """The project's ``mpc``: the LQR's weights, an offset-free integral, hover-DARE terminal.

    Q = diag(10 I, 10 I, 100 I, 100 I), R = diag(0.05, 2.5, 2.5, 2.5), c1 = 1,
    N = 10, h = 0.002 s (= the control period).  Chosen by measurement (30 s
    circle, seed 0, ``se23gen.runs.run_named``): with the paper's LQR
    integral (Q_int = 0.1, c1 = 0.01) the integral mode has a time constant of
    about an hour, so the plant's drag (``paper``) and the unknown +5 % mass
    (``realistic``) leave 8 mm and 15 mm of steady-state error; with
    Q_int = 100, c1 = 1 both drop to 2 mm, with no bound violation.
    Unconstrained, on a stationary hover reference, this is the
    infinite-horizon LQR of the same weights.

    Terminal cost ``"dare-hover"``: the DARE solution of the hover-stage model,
    computed once (:func:`hover_terminal_cost`) and baked into the generated C
    as data.  Measured against the per-step DARE of the stage-N model
    (``"dare"``) on the same 30 s circle runs: steady-state position error
    1.9612 vs 1.9612 mm (``paper``) and 1.9977 vs 1.9977 mm (``realistic``),
    identical maxima, no bound violations, and ~0.7 ms less per Python step.
    """
    return MPCConfig(
        Q=DEFAULT_MPC_Q,
        c1=DEFAULT_MPC_C1,
        terminal="dare-hover",
        integral_band=DEFAULT_MPC_INTEGRAL_BAND,
    )


#: The ``mpc-preview`` grid: h_0 = 2 ms (the control period), each stage 1.25 x the last,
#: 22 stages, 1.08 s of preview (the last stage 0.22 s).
PREVIEW_STEPS = tuple(0.002 * 1.25**k for k in range(22))
#: The ``mpc-preview`` integral-state constant (``mpc``'s is DEFAULT_MPC_C1 = 1; why 3:
#: :func:`preview_config`).
PREVIEW_C1 = 3.0
#: The ``mpc-preview`` integral's leak outside its band (1/s; why: :func:`preview_config`).
PREVIEW_INTEGRAL_LEAK = 0.5


def preview_config() -> MPCConfig:
    """The project's ``mpc-preview``: ``mpc``'s weights on a 1.08 s non-uniform grid.

    The grid (:data:`PREVIEW_STEPS`) was chosen by measurement
    (``python tests/preview_grid.py --duration 10 --scenario aggressive``:
    circle-fast, the C step): with ~1 s of preview every candidate survives where the
    20 ms ``mpc`` is marginal; among them the geometric grid (fine where the
    warm start shifts, coarse where only the trend matters) tracked best (242 mm RMS
    against 249-260 mm for 5-10 stages of 2 ms then 50-100 ms ones) at 2.1x ``mpc``'s
    step time; a coarser ratio (1.4, last stage 0.31 s) diverges (Euler at 0.3 s).
    Solved by the stage-wise Riccati solver (a grid has no condensed form here).
    Its model carries the rotor drag of the vehicle's params (``model_drag``; the named
    runs and the bridge give it the drag-aware reference): over a second of preview at
    5-8 m/s the drag is 1.2-2 N, which a drag-free plan would leave to the integral.
    Its integral is 3x faster than ``mpc``'s (c1 = :data:`PREVIEW_C1`, Q_int = 100
    unchanged), by measurement (``python tests/preview_integral.py``: 30 s, seed 0,
    C step; the 1 N gust's second dominated the RMS, 74 % of it on circle-fast at
    c1 = 1): c1 = 1 / 3 / 5 flew circle-fast 8.8 / 7.6 / 6.4 mm, lemniscate-fast 19.0
    / 11.6 / 8.9 mm and realistic's circle 17.9 / 12.5 / 10.3 mm RMS, 2.9 / 1.97 /
    1.79 mm steady (Q_int = 300 or 1000 at c1 = 3: realistic's steady error 1.90 /
    2.12 mm).  Not 5: on the bridge's entry into circle-fast from hover (the ramped
    reference, lockstep, ``tests/test_aggressive.py``) c1 = 5 drove the tilt into the
    bridge's limit for 6 cycles, c1 = 3 stays inside.
    Its stages are linearised along a rollout of the exact error dynamics
    (``linearize = "rollout"``), by measurement (``se23gen montecarlo --scenario
    aggressive --controller mpc-preview --runs 500 --backend c``, rows at l1 = 1e5): 455
    converged, 18 diverged, 186 exits past 5 cm against 437 / 37 / 171 linearised at the
    reference;
    the nominal runs move by 0.1 mm, the step costs about 2.7x.  Its input guess is the
    previous solution shifted one stage (a time-consistent guess, each stage's average of
    the previous plan over the same time, flew the campaign worse: 449 / 23 / 196 at
    l1 = 1e5).
    Its integral leaks outside the band (``integral_leak`` = :data:`PREVIEW_INTEGRAL_LEAK`
    = 0.5/s) instead of holding, by the same campaign (rows at l1 = 1e4): 459 converged,
    14 diverged, 181 exits against 458 / 14 / 181 holding it.  The draw it turns (64) had
    wound the integral up in its recovery (xi_int,z = 0.37) and settled 0.26 m off,
    outside the 0.2 m band, held there by its own integral; with the leak it converges
    (3.8 mm).  The nominal runs never leave the band.
    """
    return default_config().replace(
        horizon=len(PREVIEW_STEPS), steps=PREVIEW_STEPS, model_drag=True, c1=PREVIEW_C1,
        linearize="rollout", integral_leak=PREVIEW_INTEGRAL_LEAK,
    )  # fmt: skip


#: The ``mpc-preview`` config's ``[qp] max_iter``: the generated step's iteration cap,
#: which the Python ``mpc-preview`` also stops at (``make_controller``), so that twin and
#: C agree on the steps that reach it (the Monte-Carlo's cold 90 deg starts do).
PREVIEW_QP_MAX_ITER = 200


#: The ``mpc-preview`` rows' slack penalty l1 (the default is
#: :data:`~se23gen.codegen_config.DEFAULT_STAGE_L1` = 1e5), by measurement below.
PREVIEW_L1 = 1e4


def preview_constraints():
    """The ``mpc-preview`` config's ``[constraints]``: soft linearised stage rows with no
    limits of their own (the simulator sets a run's geofence, floor and tilt limit at
    run time, ``set_constraints``), the default l2 and l1 = :data:`PREVIEW_L1`
    (:class:`~se23gen.codegen_config.StageConstraints`).

    l1 = 1e4 rather than the default 1e5, by measurement (``se23gen montecarlo
    --scenario aggressive --controller mpc-preview --runs 500 --backend c``): 458
    converged, 14 diverged, 181 exits past 5 cm against 455 / 18 / 186 at 1e5.  From
    the Monte-Carlo's 90 deg starts many draws force an exit anyway, and at 1e5 the
    rows bought millimetres of excess with the lead (7 of the 18 divergences at 1e5
    converge with the rows off); on the nominal runs the rows do not bind and the two
    fly the same, and 1e4 is exact on the scenario's limits (README "Stage
    constraints")."""
    from se23gen.codegen_config import StageConstraints

    return StageConstraints(soft=True, l1=PREVIEW_L1)


def check_rate_lag_steps(config: MPCConfig, params, field: str) -> None:
    """ConfigError unless the config's discretisation of the rate lag is sound: with
    ``rate_lag`` and Euler every stage must be at most the lag's time constant tau
    (``params.rate_time_constant``): the lag's Euler factor 1 - h / tau turns negative
    beyond it (and unstable beyond 2 tau); ZOH is exact at any h."""
    if not config.rate_lag or config.discretization != "euler":
        return
    tau = float(params.rate_time_constant)
    h = float(np.max(config.grid))
    if h > tau:
        raise ConfigError(
            f"{field}.steps" if config.steps is not None else f"{field}.step",
            f"every stage <= rate_time_constant = {tau:g} s with rate_lag and "
            "discretization = 'euler' (or discretization = 'zoh')",
            h,
            "the lag's Euler factor 1 - h / tau is negative beyond tau",
        )
