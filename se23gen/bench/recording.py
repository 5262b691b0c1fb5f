"""The closed-loop recording every row replays, and the QPs the generated step built from it.

* :func:`record_closed_loop` -- a closed-loop circle of ``steps`` control steps
  (``paper`` scenario, seed 0, dt = h = 2 ms; the state-row problem flies
  ``circle-fast`` under ``aggressive``) flown by the generated C
  controller of one (config, N); every step's time, measured state (18: [p, v,
  R, w]) and reference window (N + 1 stages) is kept, with the elapsed time
  the runtime passes to the step (its control period).
* :func:`extract_qps` -- the condensed box QP of every recorded step
  (``se23_mpc_get_qp`` after a ctypes replay): H, g, lb, ub and xi_0.
* :func:`active_bound_set` -- a run of consecutive recorded QPs with the
  initial error scaled until input bounds bind on every one
  (the circle's own QPs may have none): every QP-level row and peer is timed
  on it too.
* :func:`du0_of_u` -- the applied input u back to du_0 = (f_r - f, dR w_r - w)
  (docs/CONVENTIONS.md, "Tracking error and inputs"), which is what the rows
  of the whole step are compared by.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from se23gen.exceptions import Se23genError


@dataclass
class Recording:
    """The inputs of every control step of one closed-loop run (K steps)."""

    t: np.ndarray  # (K,)
    state: np.ndarray  # (K, 18) measured [p, v, R row-major, w]
    window: np.ndarray  # (K, N + 1, 19)
    dt: np.ndarray  # (K,) the elapsed time the runtime passes to se23_mpc_step

    def __len__(self) -> int:
        return int(self.t.size)


class _Recorder:
    """A controller proxy that keeps every step's inputs."""

    def __init__(self, ctrl, K: int) -> None:
        self.ctrl = ctrl
        self.name = ctrl.name
        self.n_stages = ctrl.n_stages
        self.window_step = ctrl.window_step
        self.t = np.empty(K)
        self.state = np.empty((K, 18))
        self.window = np.empty((K, ctrl.n_stages, 19))
        self.k = 0

    def reset(self) -> None:
        self.ctrl.reset()

    def step(self, t, state, window):
        k = self.k
        if k < self.t.size:
            self.t[k] = t
            self.state[k] = state
            self.window[k] = window[: self.n_stages]
            self.k = k + 1
        return self.ctrl.step(t, state, window)


def record_closed_loop(
    lib_dir: Path,
    steps: int,
    seed: int = 0,
    scenario="paper",
    trajectory: str = "circle",
) -> Recording:
    """Fly ``trajectory`` (default the circle) of ``scenario`` (a name, default ``paper``,
    or a :class:`~se23gen.sim.scenarios.Scenario`) with the C controller of ``lib_dir``."""
    from se23gen import reference
    from se23gen.runtime import CMPC
    from se23gen.sim import scenarios, simulate

    sc = scenarios.make(scenario) if isinstance(scenario, str) else scenario
    params = sc.controller_params
    duration = steps * sc.dt
    ref = reference.named(trajectory, params, duration)
    ctrl = CMPC(directory=lib_dir, params=params, dt=sc.dt)
    rec = _Recorder(ctrl, steps)
    simulate(rec, ref, sc, duration, seed, None, backend="c", trajectory=trajectory)
    ctrl.close()
    K = rec.k
    t = rec.t[:K].copy()
    # The elapsed time se23gen.runtime.CMPC passes to se23_mpc_step: its control
    # period dt every step (the C ignores it on the first step after create / reset).
    # The harness replays with it; the JSON's max_abs_u_vs_ctypes checks that the
    # two replays agree.
    dt = np.full(K, float(ctrl.dt))
    return Recording(t=t, state=rec.state[:K].copy(), window=rec.window[:K].copy(), dt=dt)


@dataclass
class QPSet:
    """The condensed QPs of the generated step at recorded steps."""

    H: np.ndarray  # (K, n, n)
    g: np.ndarray  # (K, n)
    lb: np.ndarray  # (K, n)
    ub: np.ndarray  # (K, n)
    xi0: np.ndarray  # (K, nx)
    #: (K,) the recorded step each QP was built at (for adapters that need the step's
    #: own data, e.g. its window); None: QP i is recorded step i.
    step: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.g.shape[0])

    @property
    def n(self) -> int:
        return int(self.g.shape[1])


def extract_qps(lib_dir: Path, rec: Recording, cfg=None) -> tuple[QPSet, np.ndarray]:
    """(QPs, u) of a ctypes replay of ``rec``: se23_mpc_get_qp after every step.

    A generic model's step (a grid or the rate lag) solves its QP stage-wise and never
    condenses it: its lb, ub, xi0 are the C's and its H, g the condensing of the same
    stage models (``cfg``, the library's config, is then needed:
    :func:`condensed_cost`).  Every row's score against the reference of these QPs then
    also checks that they are the step's QPs."""
    from se23gen.runtime import CMPC

    c = CMPC(directory=lib_dir)
    K, n, nx = len(rec), c.nv, c.nx
    need = K * n * n * 8
    if need > 8 * 2**30:
        raise Se23genError(
            f"bench: {K} steps at N = {c.N} need {need / 2**30:.1f} GiB of QP data; use --steps"
        )
    H = np.empty((K, n, n))
    g = np.empty((K, n))
    lb = np.empty((K, n))
    ub = np.empty((K, n))
    xi0 = np.empty((K, nx))
    u = np.empty((K, 4))
    stages = None
    c.reset()
    for i in range(K):
        u[i], info = c.step(rec.t[i], rec.state[i], rec.window[i])
        q = c.last_qp()
        if q is None and int(info.status) in (0, 1) and cfg is not None:
            q = c.last_qp(cost=False)  # a generic model: H, g condensed here
            if q is not None:
                if stages is None:
                    from se23gen.bench.peers.stage_data import stage_params

                    stages = stage_params(cfg, rec)[0]
                q["H"], q["g"] = condensed_cost(cfg, stages[i], q["xi0"])
        if q is None or int(info.status) not in (0, 1):
            raise Se23genError(
                f"bench: the generated step returned status {int(info.status)} at recorded "
                f"step {i} (no QP of its own to compare)"
            )
        H[i], g[i], lb[i], ub[i], xi0[i] = q["H"], q["g"], q["lb"], q["ub"], q["xi0"]
    c.close()
    return QPSet(H=H, g=g, lb=lb, ub=ub, xi0=xi0, step=np.arange(K)), u


def condensed_cost(cfg, p: np.ndarray, xi0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, g) of one step's condensed QP (eq:mpc-matrix-rep) from its dense stage
    parameters ``p`` (N, nx nx + 4 nx; :func:`se23gen.bench.peers.stage_data.stage_params`)
    and xi_0: stage costs Q, R weighted by the grid's cost scale, terminal P
    (:func:`se23gen.controllers.mpc._condense`, the twin's condensing)."""
    from se23gen.bench.peers.stage_data import terminal_cost
    from se23gen.bench.state_rows import stage_models
    from se23gen.controllers.mpc import _condense

    mc, nx = cfg.mpc, cfg.nx
    if mc.terminal == "dare":  # the stage-N DARE of every step: not what terminal_cost gives
        raise Se23genError("bench: condensed_cost takes terminal 'dare-hover' or 'none' only")
    As, Bs = stage_models(p, "dense", {}, nx)
    scale = None if mc.uniform else np.asarray(mc.cost_scale, float)
    Q = np.diag(np.asarray(mc.Q, float))
    R = np.diag(np.asarray(mc.R, float))
    H, g, _, _ = _condense(As, Bs, Q, R, terminal_cost(cfg), np.asarray(xi0, float), scale)
    return H, g


def du0_of_u(u: np.ndarray, rec: Recording, qps: QPSet) -> np.ndarray:
    """du_0 = (f_r - f, dR w_r - w) of applied inputs u (K, 4); dR w_r is the centre of
    the stage-0 rate box (lb = dR w_r - rate_max, ub = dR w_r + rate_max)."""
    du = np.empty_like(u)
    du[:, 0] = rec.window[: len(u), 0, 15] - u[:, 0]
    c = 0.5 * (qps.lb[: len(u), 1:4] + qps.ub[: len(u), 1:4])
    du[:, 1:4] = c - u[:, 1:4]
    return du


#: The active-bound sequence's initial error: this many times the scale at which a
#: QP's unconstrained minimiser touches its box.
ACTIVE_FACTOR = 3.0


def _scale_to_active(H, g, lb, ub, f: float) -> float:
    """f s*, where s* is the scale of g at which the unconstrained minimiser -H^-1 g
    first touches the box [lb, ub] (1 when it never does)."""
    U = np.linalg.solve(H, -g)
    with np.errstate(divide="ignore", invalid="ignore"):
        hit = np.where(U > 0, ub / U, np.where(U < 0, lb / U, np.inf))
    hit = hit[np.isfinite(hit) & (hit > 0)]
    s_star = float(np.min(hit)) if hit.size else 1.0
    return s_star * f


def active_bound_set(qps: QPSet, m: int) -> tuple[QPSet, np.ndarray, np.ndarray]:
    """(QPs, idx, scale): m consecutive recorded QPs (from the first with g != 0) with the
    initial error scaled until input bounds are active at the optimum of every one: the
    sequence the rows are timed on "with active bounds" (warm starts see a run).

    g and xi_0 are linear in each other (g = 2 Bbar' Qbar Abar xi_0), so scaling
    g by s is the same QP at the initial error s xi_0 (a larger disturbance).
    s_i = ACTIVE_FACTOR s*_i, where s*_i is the scale at which the unconstrained
    minimiser -H^-1 g of QP i first touches its box: every QP is the same factor
    past that point, so consecutive QPs keep similar active sets.
    """
    nz = np.flatnonzero(np.max(np.abs(qps.g), axis=1) > 0)  # g = 0 (xi_0 = 0) cannot scale
    a = int(nz[0]) if nz.size else len(qps)
    m = min(max(int(m), 0), len(qps) - a)
    idx = np.arange(a, a + m)
    scale = np.array(
        [_scale_to_active(qps.H[i], qps.g[i], qps.lb[i], qps.ub[i], ACTIVE_FACTOR) for i in idx]
    )
    sl = slice(a, a + m)
    out = QPSet(  # H, lb, ub: views of the run's (the sequence is m consecutive steps)
        H=qps.H[sl],
        g=qps.g[sl] * scale[:, None],
        lb=qps.lb[sl],
        ub=qps.ub[sl],
        xi0=qps.xi0[sl] * scale[:, None],
        step=idx if qps.step is None else qps.step[sl],
    )
    return out, idx, scale
