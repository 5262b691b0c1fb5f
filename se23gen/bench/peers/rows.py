"""The peer rows: what each peer script is given, how it is run, and the row it makes.

A peer row is a :class:`Peer`: the environment it runs in (a key of
:data:`~se23gen.bench.peers.environments.PEERS`), its script beside this file,
the inputs it adds to the common ones (:meth:`Peer.inputs`; raising
:class:`PeerSkip` makes it a skipped row), and how its outputs read as a
:class:`~se23gen.bench.timing.RowData`.  :data:`PEER_ROWS` lists them in
table order; :func:`peer_rows` runs those whose environment was asked for.

Every peer is given, per recorded step, ``N``, the weights ``Q`` and ``R``
(diagonals), ``xi0``, ``lb`` / ``ub`` (K, 4N), ``budget_s`` (the row budget),
and with active-bound QPs ``active_xi0``, ``active_lb``, ``active_ub`` (the acados
peer also the state rows of the configuration: :func:`state_bound_inputs`); it
writes ``U``, ``time_us``, ``meta`` (JSON text), ``U_active`` and
``time_us_active`` back (:func:`run_peer`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from se23gen.bench.options import log
from se23gen.bench.peers.environments import run_limited
from se23gen.bench.peers.server import PeerServer
from se23gen.bench.peers.stage_data import check_model_layout, stage_params, terminal_cost
from se23gen.bench.recording import QPSet, Recording
from se23gen.bench.scoring import skipped_row
from se23gen.bench.timing import RowData

#: The folder of the peer scripts.
PEERS_DIR = Path(__file__).resolve().parent


class PeerSkip(Exception):
    """A peer row that cannot run on this problem; the message is the reason."""


@dataclass
class PeerProblem:
    """What a peer's inputs are made from: one (config, N)'s recording and QPs."""

    cfg: object
    rec: Recording
    qps: QPSet
    active_qps: QPSet | None = None
    active_idx: np.ndarray | None = None
    _stage: tuple | None = None

    def stage_params(self) -> tuple:
        """(p, mode, consts) of :func:`stage_params`, checked against the Python model
        (PeerSkip when the layout differs); computed once for every acados row."""
        if self._stage is None:
            p, mode, consts = stage_params(self.cfg, self.rec)
            worst = check_model_layout(self.cfg, self.rec, p, mode, consts)
            if worst > 1e-12:
                raise PeerSkip(f"model layout check failed ({worst:.2e})")
            self._stage = (p, mode, consts)
        return self._stage

    @property
    def has_active(self) -> bool:
        return self.active_qps is not None and len(self.active_qps) > 0

    def common_inputs(self, budget_s: float) -> dict:
        """The inputs every peer is given (see the module docstring)."""
        mc, q = self.cfg.mpc, self.qps
        inputs = {
            "N": mc.horizon,
            "Q": np.asarray(mc.Q, float),
            "R": np.asarray(mc.R, float),
            "xi0": q.xi0,
            "lb": q.lb,
            "ub": q.ub,
            "budget_s": budget_s,
        }
        if self.has_active:
            aq = self.active_qps
            inputs.update(active_xi0=aq.xi0, active_lb=aq.lb, active_ub=aq.ub)
        return inputs


class Peer:
    """One peer row (subclass it, or instantiate with other settings, to add one)."""

    name = ""  # the row's name (and its run directory .bench/peers/NAME-TAG)
    env = ""  # the key of PEERS: the virtual environment the script runs in
    script = ""  # the script, in PEERS_DIR
    label = ""  # how the progress log names it
    timing = ""
    note = ""
    iterations_key = "iterations"  # the output holding each step's iteration count

    def inputs(self, problem: PeerProblem) -> dict:
        """The inputs this peer adds to the common ones (raise PeerSkip to skip it)."""
        return {}

    def args(self, run_dir: Path) -> list:
        """Command-line arguments after ``--input IN --output OUT``."""
        return []

    def solver_ok(self, res: dict) -> np.ndarray:
        """The peer solver's own success flag per step."""
        raise NotImplementedError

    def extra(self, res: dict) -> dict:
        """Fields of the JSON row beyond the common ones (before ``peer``)."""
        return {}

    def row(self, res: dict, env_info: dict) -> RowData:
        meta = json.loads(str(res["meta"]))
        k = res["U"].shape[0]
        return RowData(
            name=self.name,
            idx=np.arange(k),
            times_us=res["time_us"],
            U=res["U"],
            iterations=res[self.iterations_key],
            solver_ok=self.solver_ok(res),
            timing=self.timing,
            note=self.note,
            extra={**self.extra(res), "peer": {**meta, "env": env_info}},
            U_active=res.get("U_active"),
            active_times_us=res.get("time_us_active"),
        )


def cond_n_candidates(N: int) -> list[int]:
    """The qp_solver_cond_N values the partial-condensing row tries at horizon N:
    {1, 2, 5, 10, N/4, N/2, N} clipped to [1, N], deduplicated, ascending."""
    return sorted({min(max(int(c), 1), N) for c in (1, 2, 5, 10, N // 4, N // 2, N)})


class AcadosPeer(Peer):
    """acados: SQP-RTI with one of its QP solvers (``qp_solver``), on the LTV error model
    with the stage blocks as parameters; timed by acados' own ``time_tot``.  With a
    partial-condensing solver the script sweeps ``qp_solver_cond_N`` over
    :func:`cond_n_candidates` (``sweep_steps`` steps each) and times the best."""

    env = "acados"
    script = "acados_peer.py"
    timing = "acados get_stats('time_tot') of each SQP-RTI solve"
    note = "LTV error model as DISCRETE dynamics, stage blocks as parameters"
    iterations_key = "qp_iter"

    def __init__(
        self,
        name: str = "acados",
        qp_solver: str = "FULL_CONDENSING_HPIPM",
        sweep_steps: int = 200,
    ) -> None:
        self.name = name
        self.qp_solver = qp_solver
        self.label = f"{name} (SQP-RTI, {qp_solver})"
        self.partial = qp_solver.startswith("PARTIAL_CONDENSING")
        self.sweep_steps = int(sweep_steps)
        if self.partial:
            self.note += "; qp_solver_cond_N: the best of a sweep (peer.cond_n_sweep)"

    def inputs(self, problem: PeerProblem) -> dict:
        cfg = problem.cfg
        p, mode, consts = problem.stage_params()
        inputs = {
            "nx": cfg.nx,
            "h": cfg.mpc.step,
            "mode": mode,
            "P": terminal_cost(cfg),
            "p": p,
            "consts": json.dumps(consts),
        }
        inputs.update(state_bound_inputs(cfg))
        if self.partial:
            inputs["cond_n"] = np.asarray(cond_n_candidates(cfg.mpc.horizon), np.int64)
            inputs["sweep_steps"] = self.sweep_steps
        if problem.has_active:
            inputs["active_p"] = p[problem.active_idx]
        return inputs

    def args(self, run_dir: Path) -> list:
        return ["--workdir", run_dir / "acados", "--qp-solver", self.qp_solver]

    def solver_ok(self, res: dict) -> np.ndarray:
        return res["status"] == 0

    def extra(self, res: dict) -> dict:
        meta = json.loads(str(res["meta"]))
        out = {"wall_us_median": float(np.median(res["wall_us"]))}
        if self.partial:
            out["qp_solver_cond_N"] = meta.get("qp_solver_cond_N")
        return out


#: What stands for a missing side of a state bound in acados (its ACADOS_INFTY).
ACADOS_INFTY = 1e10
#: acados' QP iteration cap on the state-row problem (its default 50 leaves 19 of 600
#: QPs of the tube at N = 10 at the cap, up to 0.15 of the range off, status 0).
STATE_ROWS_QP_ITER_MAX = 200


def state_bound_inputs(cfg) -> dict:
    """The acados peer's inputs of ``cfg``'s ``[[qp.state_bounds]]`` ({} without): the
    components ``sbx_idx`` (idxbx at stages 1..N-1 and idxbx_e), their bounds
    ``sbx_lo`` / ``sbx_hi`` (a missing side: -/+ACADOS_INFTY), ``sbx_soft`` and the
    slack weights ``sbx_z`` (l1, acados' zl = zu) and ``sbx_Z`` (l2, Zl = Zu): acados'
    slack cost zl' sl + 1/2 sl' diag(Zl) sl is the OCP's z s + 1/2 Z s^2 (the stage
    costs are not rescaled: unit time steps, see acados_peer.py); and ``qp_iter_max``
    (STATE_ROWS_QP_ITER_MAX)."""
    rows = cfg.qp.state_bounds
    if not rows:
        return {}
    return {
        "qp_iter_max": STATE_ROWS_QP_ITER_MAX,
        "sbx_idx": np.array([r.index for r in rows], np.int64),
        "sbx_lo": np.array([-ACADOS_INFTY if r.lower is None else r.lower for r in rows]),
        "sbx_hi": np.array([ACADOS_INFTY if r.upper is None else r.upper for r in rows]),
        "sbx_soft": np.array([r.soft for r in rows], np.int64),
        "sbx_z": np.array([r.l1 for r in rows], float),
        "sbx_Z": np.array([r.l2 for r in rows], float),
    }


class TinympcPeer(Peer):
    """TinyMPC: ADMM on the LTI hover-stage model, the per-step xi_0 and input box."""

    name = "tinympc"
    env = "tinympc"
    script = "tinympc_peer.py"
    label = "tinympc"
    timing = "the pybind solve() call of TinyMPC"
    note = "LTI hover-stage model (TinyMPC takes no time-varying A_k, B_k), default settings"

    def inputs(self, problem: PeerProblem) -> dict:
        from se23gen.controllers.lqr import hover_stage, stage_models

        cfg = problem.cfg
        if cfg.qp.state_bounds:
            raise PeerSkip(
                "the state-row problem: TinyMPC's state bounds are hard boxes of its ADMM "
                "(no L1 / L2 slack penalty), and its model is the LTI hover stage"
            )
        mc = cfg.mpc
        As, Bs = stage_models(
            hover_stage(cfg.params),
            cfg.params,
            model_drag=mc.model_drag,
            integral=mc.integral,
            c1=mc.c1,
            h=mc.step,
            method=mc.discretization,
            rate_lag=mc.rate_lag,
        )
        return {"A": As[0], "B": Bs[0]}

    def solver_ok(self, res: dict) -> np.ndarray:
        return res["solved"] == 1


#: The peer rows, in table order: acados with full condensing + HPIPM, partial
#: condensing + HPIPM (cond_N swept), full condensing + qpOASES; TinyMPC.
PEER_ROWS: tuple[Peer, ...] = (
    AcadosPeer(),
    AcadosPeer("acados_pcond", "PARTIAL_CONDENSING_HPIPM"),
    AcadosPeer("acados_qpoases", "FULL_CONDENSING_QPOASES"),
    TinympcPeer(),
)
#: The rows ``acados_best`` is the fastest of (the acados configurations).
ACADOS_ROWS = tuple(p.name for p in PEER_ROWS if p.env == "acados")


def run_peer(
    peer: Peer, python: str, inputs: dict, work: Path, tag: str, timeout_s: float
) -> tuple[dict | None, str]:
    """Run a peer script on ``inputs`` in its venv: (outputs, '') or (None, reason)."""
    name = peer.name
    d = Path(work) / "peers" / f"{name}-{tag}"
    d.mkdir(parents=True, exist_ok=True)
    inp, out, log_path = d / "in.npz", d / "out.npz", d / "run.log"
    np.savez(inp, **inputs)
    if out.exists():
        out.unlink()
    log_path.write_text("")
    cmd = [python, PEERS_DIR / peer.script, "--input", inp, "--output", out, *peer.args(d)]
    rc, tail = run_limited(cmd, timeout_s, log_path, cwd=d, env=_peer_env())
    if rc is None:
        return None, f"{name} peer exceeded the {timeout_s:g} s limit"
    if rc != 0 or not out.is_file():
        return None, f"{name} peer failed (exit {rc}): {tail}"
    with np.load(out, allow_pickle=False) as z:
        res = {k: z[k] for k in z.files}
    out.unlink()
    inp.unlink()  # kept (with run.log) when the peer fails, to rerun it by hand
    return res, ""


def peer_rows(
    cfg,
    config: str,
    rec: Recording,
    qps: QPSet,
    opts,
    envs: dict,
    tag: str,
    active=None,
) -> list[RowData | dict]:
    """The peer rows of one (config, N) whose environment is in ``envs`` (name ->
    (python or None, info)): RowData, or a skipped dict.  ``active``: (QPs, idx)."""
    N = cfg.mpc.horizon
    aq, a_idx = active if active is not None else (None, None)
    problem = PeerProblem(cfg, rec, qps, aq, a_idx)
    out: list = []
    for peer in PEER_ROWS:
        if peer.env not in envs:
            continue
        py, info = envs[peer.env]
        if py is None:
            out.append(skipped_row(peer.name, N, config, info["reason"]))
            continue
        try:
            inputs = peer_inputs(peer, problem, opts.row_budget_s)
        except PeerSkip as why:
            out.append(skipped_row(peer.name, N, config, str(why)))
            continue
        log(f"{tag}: {peer.label} in {py}")
        res, why = run_peer(peer, py, inputs, opts.work, tag, opts.peer_run_timeout_s)
        if res is None:
            out.append(skipped_row(peer.name, N, config, why))
        else:
            out.append(peer.row(res, info))
    return out


def _peer_env() -> dict:
    """The environment a peer script runs in: ours without PYTHONPATH / PYTHONHOME."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}


def peer_inputs(peer: Peer, problem: PeerProblem, budget_s: float) -> dict:
    """Everything ``peer``'s script is given on ``problem`` (PeerSkip: it cannot run)."""
    return {**problem.common_inputs(budget_s), **peer.inputs(problem)}


def serve_peer(
    peer: AcadosPeer, python: str, inputs: dict, work: Path, tag: str, cond_n: int | None
) -> PeerServer:
    """``peer``'s script in ``--serve`` mode on ``inputs`` (its ``qp_solver_cond_N``
    ``cond_n`` where it condenses partially), built and ready to answer; its files in
    ``WORK/peers/NAME-TAG-serve`` (Se23genError when it fails or times out)."""
    d = Path(work) / "peers" / f"{peer.name}-{tag}-serve"
    d.mkdir(parents=True, exist_ok=True)
    inp = d / "in.npz"
    np.savez(inp, **inputs)
    cmd = [python, PEERS_DIR / peer.script, "--input", inp, "--output", d / "unused.npz",
           *peer.args(d), "--serve"]  # fmt: skip
    if cond_n is not None and peer.partial:
        cmd += ["--cond-n", int(cond_n)]
    log_path = d / "serve.log"
    log_path.write_text("")
    return PeerServer(cmd, log_path, d, _peer_env())
