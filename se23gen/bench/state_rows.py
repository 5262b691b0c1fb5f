"""The bench problem with active state constraints: a soft position-error tube.

The problem of one horizon N is the bench's configuration at N (``mpc``) with
the state-bound set of :func:`tube_bounds` added (``[[qp.state_bounds]]``: a soft
row ``-TUBE_M <= xi_p,i <= TUBE_M`` on each position-error component, slack weights
l1 = TUBE_L1 = 1e3, l2 = 1e2 (why not the default 1e6: :data:`TUBE_L1`), at stages
1..N-1 and the terminal stage; the
generation is cached as ``.bench/gen/NAME-tube``: :func:`tube_config`), flown in
closed loop by that generated C step on ``circle-fast`` under the ``aggressive``
scenario with its velocity estimate the finite-difference low-pass filter
(:func:`scenario`: :data:`SCENARIO`, :data:`ESTIMATOR`, :data:`TRAJECTORY`; the
scenario's own model-aided filter tracks to ~20 mm, inside any tube worth
benchmarking), whose 0.2-0.3 m tracking error (the estimate's 50 ms lag) reaches
the tube: the rows bind on part of the
QPs, in bursts where the error peaks, then along most of the horizon on one
component (the run's ``reference`` counts them per QP and per stage).  The
problem's steps start just before the first burst (:func:`binding_window`).
Its rows in the JSON and the table have ``config`` = ``mpc+tube``
(:func:`problem_label`).

The rows' QP is the step's condensed QP (H, g, the input box) plus the
tube's rows on the predicted error, x_k = F_k U + f_k (F, f from the stage
blocks A_k, B_k of :func:`se23gen.bench.peers.stage_data.stage_params`), each
with one slack s >= 0 penalised by ``l1 s + 1/2 l2 s^2``::

    min  1/2 U'HU + g'U + sum_j (z_j s_j + 1/2 Z_j s_j^2)
    s.t. lb <= U <= ub,   lc_j - s_j <= C_j x_k(U) <= uc_j + s_j,   s >= 0

-- the stage-wise OCP QP of :mod:`se23gen.ocp_qp` (Q = 2 diag(Q_cfg), the rows of
:func:`se23gen.controllers.mpc._state_rows`, as the generated step and the
Python twin build them) condensed; :func:`slack_qp` builds it.  The tight
reference is Clarabel at 1e-12 on that form, refined on its active set and
certified by the KKT conditions (:func:`polish`; at the exact penalty's
l1 = 1e6 a slack > 0 dominates the objective and Clarabel's U alone is off by up
to 1e-4 of the range), :func:`reference_with_rows`, and a row's answer is scored
against it as on the box problem (max |U - U*| / (ub - lb)).
:func:`active_rows` counts the rows the reference holds at a bound (or past it).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from se23gen.bench.recording import QPSet

#: The tube's half-width on each position-error component, m.
TUBE_M = 0.25
#: The slack weights of the tube's rows, l1 s + 1/2 l2 s^2.  l1 is 1e3, not the
#: exact-penalty default 1e6: at 1e6 acados' HPIPM fails 52 of 600 QPs at N = 10
#: (status 4, QP failure, with 200 iterations allowed), so the peer could not be
#: shown to solve the same problem; 1e3 is 10x the ``mpc`` config's largest state
#: weight (the rows may give a little where their multiplier exceeds it).
TUBE_L1 = 1e3
TUBE_L2 = 1e2
#: The scenario, its velocity estimator and the trajectory the state-row problem is
#: recorded on ("none": the sensor's fd_lowpass estimate alone, whose lag makes the
#: error reach the tube; :func:`scenario`).
SCENARIO = "aggressive"
ESTIMATOR = "none"
TRAJECTORY = "circle-fast"
#: The row budget of the state-row problem's rows, s (at most BenchOptions.row_budget_s).
STATE_ROW_BUDGET_S = 5.0
#: The closed loop is flown this many steps longer than the problem's steps, and the
#: problem starts BINDING_MARGIN steps before the first one whose position error
#: reaches TUBE_M (:func:`binding_window`): the spin-up before it binds no row,
#: and rows that stop at their budget see the tube bind early on.
EXTRA_STEPS = 1000
BINDING_MARGIN = 50
#: A row is counted active when the reference's C x_k is within this fraction of the
#: row's width (uc - lc) of a bound, or past it.
ACTIVE_TOL = 1e-7


def scenario():
    """The scenario the state-row problem is flown on: :data:`SCENARIO` with
    :data:`ESTIMATOR` in place of its own estimator."""
    from se23gen.sim import scenarios

    return scenarios.make(SCENARIO).replace(estimator=ESTIMATOR)


def tube_bounds(half_width: float = TUBE_M, l1: float = TUBE_L1, l2: float = TUBE_L2):
    """The ``[[qp.state_bounds]]`` of the tube: soft |xi_p,i| <= half_width, slack cost
    l1 s + 1/2 l2 s^2."""
    w = float(half_width)
    return tuple(
        {"state": f"p_{a}", "lower": -w, "upper": w, "soft": True, "l1": l1, "l2": l2}
        for a in "xyz"
    )


def tube_config(cfg, bounds=None):
    """``cfg`` with the tube's state bounds (its name ends in ``-tube``: the cache key)."""
    qp = dataclasses.replace(cfg.qp, state_bounds=tube_bounds() if bounds is None else bounds)
    return dataclasses.replace(cfg, name=f"{cfg.name}-tube", qp=qp)


def binding_window(rec, steps: int, half_width: float = TUBE_M) -> slice:
    """The ``steps`` recorded steps of the problem: from BINDING_MARGIN steps before the
    first whose position error |p - p_ref| reaches half_width (the start when none
    does; at most ``len(rec) - steps``)."""
    err = np.linalg.norm(rec.state[:, :3] - rec.window[:, 0, :3], axis=1)
    hit = np.flatnonzero(err >= half_width)
    a = max(int(hit[0]) - BINDING_MARGIN, 0) if hit.size else 0
    a = min(a, max(len(rec) - int(steps), 0))
    return slice(a, a + int(steps))


def trimmed(rec, sl: slice):
    """The recording's steps ``sl`` (a Recording; the replays start cold there)."""
    from se23gen.bench.recording import Recording

    return Recording(t=rec.t[sl], state=rec.state[sl], window=rec.window[sl], dt=rec.dt[sl])


def problem_label(config: str) -> str:
    """The ``config`` field of the state-row problem's rows (``mpc`` -> ``mpc+tube``)."""
    return f"{config}+tube"


def stage_models(p: np.ndarray, mode: str, consts: dict, nx: int) -> tuple[np.ndarray, np.ndarray]:
    """(A (N, nx, nx), B (N, nx, 4)) of one step's stage parameters p (N, n_p)."""
    from se23gen.bench.peers.stage_data import assemble_model

    AB = [assemble_model(p[k], mode, consts, nx) for k in range(p.shape[0])]
    return np.array([a for a, _ in AB]), np.array([b for _, b in AB])


def prediction(A: np.ndarray, B: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F (N, nx, N nu), f (N, nx)): x_k = F[k-1] U + f[k-1] for k = 1..N."""
    N, nx, nu = B.shape
    F = np.zeros((N, nx, N * nu))
    f = np.zeros((N, nx))
    Fk = np.zeros((nx, N * nu))
    fk = np.asarray(x0, float)
    for k in range(N):
        Fk = A[k] @ Fk
        Fk[:, k * nu : (k + 1) * nu] += B[k]
        fk = A[k] @ fk
        F[k], f[k] = Fk, fk
    return F, f


@dataclasses.dataclass
class RowSet:
    """The general rows of one QP on U: lc - s <= G U + c <= uc + s (s: soft rows only)."""

    G: np.ndarray  # (m, n)
    c: np.ndarray  # (m,)
    lc: np.ndarray  # (m,) -inf: no lower side
    uc: np.ndarray  # (m,) +inf: no upper side
    soft: np.ndarray  # (m,) bool
    z: np.ndarray  # (m,) L1 weight (soft rows)
    Z: np.ndarray  # (m,) L2 weight (soft rows)
    stage: np.ndarray  # (m,) the stage k of each row (1..N)


def row_set(rows: dict, F: np.ndarray, f: np.ndarray) -> RowSet:
    """The rows of :func:`se23gen.controllers.mpc._state_rows` (stage rows at k = 1..N-1,
    terminal rows at N; the stage-0 rows are absent) on U through x_k = F U + f."""
    N = F.shape[0]
    G, c, lc, uc, soft, z, Z, stage = [], [], [], [], [], [], [], []
    for k in range(1, N + 1):
        if k < N:
            C, lo, hi = rows["C"][k], rows["lc"][k], rows["uc"][k]
            sf, zz, ZZ = rows["soft"][k], rows["z"][k], rows["Z"][k]
        else:
            C, lo, hi = rows["CN"], rows["lcN"], rows["ucN"]
            sf, zz, ZZ = rows["softN"], rows["zN"], rows["ZN"]
        G.append(C @ F[k - 1])
        c.append(C @ f[k - 1])
        lc.append(lo)
        uc.append(hi)
        soft.append(sf)
        z.append(zz)
        Z.append(ZZ)
        stage.append(np.full(C.shape[0], k))
    cat = np.concatenate
    return RowSet(
        G=np.vstack(G), c=cat(c), lc=cat(lc), uc=cat(uc), soft=cat(soft).astype(bool),
        z=cat(z), Z=cat(Z), stage=cat(stage),
    )  # fmt: skip


def slack_qp(H, g, lb, ub, rs: RowSet):
    """(P, q, A, b, cones, n) of the QP of the module docstring over y = (U, s_soft) for
    Clarabel (objective scaled by 1 / max diag H; P upper triangular)."""
    import clarabel
    import scipy.sparse as sp

    n = g.size
    si = np.flatnonzero(rs.soft)
    ns = si.size
    nv = n + ns
    sc = float(np.max(np.abs(np.diag(H))))
    sc = sc if np.isfinite(sc) and sc > 0 else 1.0
    Hy = np.zeros((nv, nv))
    Hy[:n, :n] = H
    Hy[n + np.arange(ns), n + np.arange(ns)] = rs.Z[si]
    qy = np.concatenate([g, rs.z[si]])
    S = np.zeros((rs.c.size, ns))  # the slack of each row (soft rows)
    S[si, np.arange(ns)] = 1.0
    blocks, rhs = [np.eye(n, nv), -np.eye(n, nv)], [ub, -lb]
    up, lo = np.isfinite(rs.uc), np.isfinite(rs.lc)
    blocks += [np.hstack([rs.G, -S])[up], np.hstack([-rs.G, -S])[lo]]
    rhs += [(rs.uc - rs.c)[up], (rs.c - rs.lc)[lo]]
    if ns:
        blocks.append(np.hstack([np.zeros((ns, n)), -np.eye(ns)]))
        rhs.append(np.zeros(ns))
    A = sp.csc_matrix(np.vstack(blocks))
    b = np.concatenate(rhs)
    P = sp.triu(sp.csc_matrix(Hy / sc), format="csc")
    return P, qy / sc, A, b, [clarabel.NonnegativeConeT(b.size)], n


def kkt_polish(H, g, lb, ub, rs: RowSet, U0, max_iter: int = 50) -> tuple[np.ndarray, bool]:
    """The optimum of the QP with rows (module docstring) from the active sets that U0
    suggests, certified by its KKT conditions; (U, certified).

    Each box entry is free or fixed at a bound; each row inactive, at a bound (an
    equality, slack 0, multiplier lam in [0, z] for a soft row) or penalised (a soft
    row past its bound: s = sigma (C x - bound) > 0 enters the cost as z s + 1/2 Z s^2,
    lam = z + Z s).  The equality-constrained problem in U is solved; entries whose
    bound or multiplier it violates change state, until none does (the QP is strictly
    convex: that point is its minimiser) or ``max_iter`` passes.  Tolerances: 1e-9 of
    the range for the bounds, of the row's width for the rows, of the largest
    multiplier for the signs (the objective scaled by 1 / max diag H)."""
    sc = float(np.max(np.abs(np.diag(H))))
    sc = sc if np.isfinite(sc) and sc > 0 else 1.0
    H, g, z, Z = H / sc, g / sc, rs.z / sc, rs.Z / sc
    G, c, lc, uc, soft = rs.G, rs.c, rs.lc, rs.uc, rs.soft
    tol_b = 1e-9 * np.maximum(ub - lb, 1e-300)
    width = np.where(np.isfinite(uc - lc), uc - lc, 1.0)
    tol_r = 1e-9 * width
    U = np.asarray(U0, float)
    box = np.where(U >= ub - tol_b, 1, 0) - np.where(U <= lb + tol_b, 1, 0)
    v = G @ U + c
    st = np.where(v >= uc - tol_r, 1, 0) - np.where(v <= lc + tol_r, 1, 0)
    st = np.where(soft & ((v > uc + tol_r) | (v < lc - tol_r)), 2 * st, st)
    for _ in range(max_iter):
        sig = np.sign(st)
        beta = np.where(sig > 0, uc, np.where(sig < 0, lc, 0.0))
        pen, E = np.abs(st) == 2, np.abs(st) == 1
        Gp = G[pen]
        Hm = H + (Gp.T * Z[pen]) @ Gp
        qv = g + Gp.T @ (z[pen] * sig[pen] + Z[pen] * (c[pen] - beta[pen]))
        fr, fx = box == 0, box != 0
        U = np.where(box > 0, ub, lb).astype(float)
        GE = G[E]
        nf, mE = int(np.count_nonzero(fr)), int(np.count_nonzero(E))
        K = np.zeros((nf + mE, nf + mE))
        K[:nf, :nf] = Hm[np.ix_(fr, fr)]
        K[:nf, nf:] = GE[:, fr].T
        K[nf:, :nf] = GE[:, fr]
        rhs = np.concatenate(
            [-(qv[fr] + Hm[np.ix_(fr, fx)] @ U[fx]), beta[E] - c[E] - GE[:, fx] @ U[fx]]
        )
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        U[fr], nu = sol[:nf], sol[nf:]
        r = Hm @ U + qv + GE.T @ nu
        mu = np.where(box > 0, -r, r)  # box multipliers (fixed entries)
        lam = np.zeros(st.size)
        lam[E] = sig[E] * nu
        v = G @ U + c
        s_pen = sig * (v - beta)
        tol_m = 1e-9 * max(1.0, float(np.max(np.abs(mu[fx]), initial=0.0)),
                           float(np.max(np.abs(lam), initial=0.0)))  # fmt: skip
        new_box = box.copy()
        new_box[fr & (U > ub + tol_b)] = 1
        new_box[fr & (U < lb - tol_b)] = -1
        new_box[fx & (mu < -tol_m)] = 0
        new = st.copy()
        new[(st == 0) & (v > uc + tol_r)] = 1
        new[(st == 0) & (v < lc - tol_r)] = -1
        new[E & (lam < -tol_m)] = 0
        new[E & soft & (lam > z + tol_m)] = 2 * sig[E & soft & (lam > z + tol_m)]
        new[pen & (s_pen < -tol_r)] = sig[pen & (s_pen < -tol_r)]
        if np.array_equal(new, st) and np.array_equal(new_box, box):
            return U, bool(np.all(np.isfinite(U)))
        st, box = new, new_box
    return U, False


def solve_with_rows(H, g, lb, ub, rs: RowSet) -> tuple[np.ndarray, str]:
    """(U, status) of the QP with rows: Clarabel at 1e-12, refined by :func:`kkt_polish`
    (status ``...+polished`` where it certifies); U all NaN unless solved."""
    from se23gen.qp_reference import SOLVED, _clarabel_settings, clarabel_solve

    P, q, A, b, cones, n = slack_qp(H, g, lb, ub, rs)
    try:
        sol = clarabel_solve(P, q, A, b, cones, _clarabel_settings(True, 1e-12, 500))
    except Exception:  # noqa: BLE001 - a failed solve leaves the step unreferenced
        return np.full(n, np.nan), "Exception"
    status = str(sol.status).split(".")[-1]
    if status not in SOLVED:
        return np.full(n, np.nan), status
    U = np.clip(np.asarray(sol.x, float)[:n], lb, ub)
    Up, ok = kkt_polish(H, g, lb, ub, rs, U)
    return (Up, status + "+polished") if ok else (U, status)


def active_rows(U: np.ndarray, rs: RowSet) -> np.ndarray:
    """Per row: held at a bound or past it by U (within ACTIVE_TOL of its width)."""
    v = rs.G @ U + rs.c
    width = np.where(np.isfinite(rs.uc - rs.lc), rs.uc - rs.lc, 1.0)
    tol = ACTIVE_TOL * width
    with np.errstate(invalid="ignore"):
        return (v >= rs.uc - tol) | (v <= rs.lc + tol)


#: What the forked workers of the reference read (set for the duration of the call).
_DATA: dict = {}


def qp_rows(qps: QPSet, i: int, rows: dict, stage: tuple) -> RowSet:
    """The rows of QP i on its U (stage data ``stage`` = (p, mode, consts))."""
    p, mode, consts = stage
    step = int(qps.step[i]) if qps.step is not None else i
    A, B = stage_models(p[step], mode, consts, qps.xi0.shape[1])
    F, f = prediction(A, B, qps.xi0[i])
    return row_set(rows, F, f)


def _reference_one(item):
    """(U, status, active rows, their stages) of QP i: ``("tight", i)`` Clarabel +
    polish, ``("seed", i)`` the polish seeded from the seed (status "seed" or
    "uncertified")."""
    how, i = item
    d = _DATA
    q: QPSet = d["qps"]
    rs = qp_rows(q, i, d["rows"], d["stage"])
    if how == "tight":
        U, status = solve_with_rows(q.H[i], q.g[i], q.lb[i], q.ub[i], rs)
    else:
        U, ok = kkt_polish(q.H[i], q.g[i], q.lb[i], q.ub[i], rs, d["seeds"][i])
        status = "seed+polished" if ok else "uncertified"
    act = active_rows(U, rs) if np.all(np.isfinite(U)) else np.zeros(rs.c.size, bool)
    return U, status, act, rs.stage


def reference_with_rows(
    qps: QPSet, rows: dict, stage: tuple, seeds=None, budget_s: float = 0.0, workers: int = 2
):
    """(U* (K, n), info) of every QP with the rows ``rows`` (``_state_rows``), stage data
    ``stage`` = (p, mode, consts) of the recording.

    As the box problem's reference (:func:`se23gen.bench.scoring.reference_solutions`):
    Clarabel + polish (:func:`solve_with_rows`) in spread order for ``budget_s`` s of
    wall time (all QPs without ``seeds`` or with budget 0), the other QPs by the
    KKT-certified polish seeded from ``seeds`` (a row's answers), those it does not
    certify by Clarabel + polish too; where both ran, their largest difference is
    ``max_polish_vs_tight``.  ``info`` also counts the active rows per QP (median,
    max, QPs with any) and the stages they sit at."""
    from se23gen.bench.scoring import _map
    from se23gen.bench.timing import spread_order

    global _DATA
    K = len(qps)
    t0 = time.perf_counter()
    _DATA = {"qps": qps, "rows": rows, "stage": stage, "seeds": seeds}
    res: dict = {}
    try:
        order = spread_order(K)
        limit = budget_s if seeds is not None else 0.0
        tight = _map(_reference_one, [("tight", int(i)) for i in order], workers, limit, min(K, 20))
        res.update(zip(order[: len(tight)].tolist(), tight))
        check = 0.0
        if seeds is not None:
            seeded = _map(_reference_one, [("seed", i) for i in range(K)], workers)
            span = np.maximum(qps.ub - qps.lb, 1e-300)
            redo = []
            for i, o in enumerate(seeded):
                if i in res:
                    if o[1] != "uncertified" and np.all(np.isfinite(res[i][0])):
                        check = max(check, float(np.max(np.abs(o[0] - res[i][0]) / span[i])))
                elif o[1] == "uncertified":
                    redo.append(i)
                else:
                    res[i] = o
            res.update(zip(redo, _map(_reference_one, [("tight", i) for i in redo], workers)))
    finally:
        _DATA = {}
    out = [res[i] for i in range(K)]
    Ustar = np.array([o[0] for o in out]).reshape(K, qps.n)
    statuses = [o[1] for o in out]
    act = np.array([np.count_nonzero(o[2]) for o in out])
    stages = np.concatenate([o[3][o[2]] for o in out]) if out else np.zeros(0, int)
    N = qps.n // 4
    info = {
        "method": "Clarabel 1e-12 on the condensed QP with the rows and their slacks "
        "(bench.state_rows.slack_qp) + KKT-certified active-set polish; elsewhere the "
        "same polish seeded from ocp_riccati's answer",
        "tight_steps": int(sum(not s.startswith("seed") for s in statuses)),
        "certified_polish_steps": int(sum(s == "seed+polished" for s in statuses)),
        "tight_not_kkt_certified": int(sum(not s.endswith("+polished") for s in statuses)),
        "max_polish_vs_tight": check,
        "unresolved_steps": int(np.count_nonzero(~np.all(np.isfinite(Ustar), axis=1))),
        "rows_per_qp": int(out[0][2].size) if out else 0,
        "active_rows_median": float(np.median(act)) if act.size else 0.0,
        "active_rows_max": int(np.max(act)) if act.size else 0,
        "active_rows_mean": float(np.mean(act)) if act.size else 0.0,
        "active_rows_median_where_any": float(np.median(act[act > 0])) if np.any(act) else 0.0,
        "qps_with_active_rows": int(np.count_nonzero(act)),
        "active_stage_median": float(np.median(stages)) if stages.size else None,
        "active_stages_histogram": np.bincount(stages, minlength=N + 1)[1:].tolist(),
        "wall_s": time.perf_counter() - t0,
    }
    return Ustar, info, act > 0


def active_rows_entry(Ustar, qps: QPSet, act: np.ndarray):
    """A row's ``active_bounds`` on the state-row problem: its score against U* and its
    times on the steps it did where the reference holds a state row (``act``), as
    :func:`se23gen.bench.scoring.active_bounds_entry` (``subset`` says which)."""
    from se23gen.bench.scoring import active_bounds_entry

    def entry(rd) -> dict:
        keep = act[rd.idx]
        idx = rd.idx[keep]
        m = 4 if rd.du0_only else qps.n
        sub = QPSet(H=qps.H[:0], g=qps.g[:, :m], lb=qps.lb[:, :m], ub=qps.ub[:, :m], xi0=qps.xi0)
        out = active_bounds_entry(rd.U[keep], Ustar[:, :m], sub, idx, rd.times_us[keep])
        out["subset"] = "steps with an active state row"
        return out

    return entry


def describe(cfg) -> dict:
    """The run's ``state_rows``: the tube, where it was flown, what each row means."""
    return {
        "state_bounds": [r.to_dict() for r in cfg.qp.state_bounds],
        "stages": "1..N-1 and the terminal stage N (stage 0 is measured)",
        "scenario": SCENARIO,
        "estimator": ESTIMATOR,
        "trajectory": TRAJECTORY,
        "active_bounds_means": "the steps where the reference holds a state row at a bound "
        "(or past it, slack > 0)",
    }
