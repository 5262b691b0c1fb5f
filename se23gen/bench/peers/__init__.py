"""The peers of ``se23gen bench``: solvers run as scripts in virtual environments of their own.

* ``acados_peer.py`` -- acados (PyPI ``comma-deps-acados``, Python 3.12, its own
  CasADi): SQP-RTI on the same linear time-varying error model, the stage
  blocks as parameters, timed by acados' own ``time_tot``; one script for the
  three rows ``acados`` (FULL_CONDENSING_HPIPM), ``acados_pcond``
  (PARTIAL_CONDENSING_HPIPM, ``qp_solver_cond_N`` swept and the best kept) and
  ``acados_qpoases`` (FULL_CONDENSING_QPOASES), the QP solver its
  ``--qp-solver`` option;
* ``tinympc_peer.py`` -- TinyMPC (PyPI ``tinympc``, which pins an old numpy):
  ADMM on the LTI hover-stage model, the per-step xi_0 and input box.

The scripts import only the standard library, numpy and their solver at run
time, never se23gen (their environments do not have it, and acados' CasADi is
not the project's pinned one).  The se23gen side:

* :mod:`~se23gen.bench.peers.environments` -- ``PEERS`` (package, Python,
  import check of each environment) and :func:`ensure_peer_env`, which creates
  ``.bench/venv-acados`` and ``.bench/venv-tinympc`` with a time limit on the
  install;
* :mod:`~se23gen.bench.peers.stage_data` -- the stage blocks of every recorded
  window, in the layout the acados peer reads, checked against the Python model;
* :mod:`~se23gen.bench.peers.rows` -- ``PEER_ROWS`` (one :class:`Peer` per row:
  environment, script, inputs, outputs), :func:`run_peer` (an ``.npz`` of the
  recorded problem data in, an ``.npz`` of answers and timings out) and
  :func:`peer_rows`; :func:`serve_peer` starts a peer in ``--serve`` mode;
* :mod:`~se23gen.bench.peers.server` -- :class:`PeerServer` (that subprocess and its
  line protocol) and :class:`PeerBlocks` (one of its QP sequences in blocks), with
  which the bench times ``acados_best`` in turn with the generated code (the paired
  ratios of :mod:`se23gen.bench.paired`).

An environment that does not install within the time limit, or a peer that
fails, gives a row with a ``skipped`` reason.  Adding a peer configuration
(e.g. acados with partial condensing): a :class:`Peer` subclass or instance in
``PEER_ROWS`` (its ``env`` an existing key of ``PEERS``, or a new entry there);
a new script option goes through :meth:`Peer.inputs` or :meth:`Peer.args`.
"""

from se23gen.bench.peers.environments import PEERS, ensure_peer_env, python_for, run_limited
from se23gen.bench.peers.rows import (
    ACADOS_ROWS,
    PEER_ROWS,
    PEERS_DIR,
    AcadosPeer,
    Peer,
    PeerProblem,
    PeerSkip,
    TinympcPeer,
    cond_n_candidates,
    peer_inputs,
    peer_rows,
    run_peer,
    serve_peer,
)
from se23gen.bench.peers.server import PeerBlocks, PeerServer
from se23gen.bench.peers.stage_data import (
    assemble_model,
    check_model_layout,
    stage_params,
    terminal_cost,
)

__all__ = [
    "ACADOS_ROWS",
    "PEERS",
    "PEERS_DIR",
    "PEER_ROWS",
    "AcadosPeer",
    "Peer",
    "PeerBlocks",
    "PeerProblem",
    "PeerServer",
    "PeerSkip",
    "TinympcPeer",
    "assemble_model",
    "check_model_layout",
    "cond_n_candidates",
    "ensure_peer_env",
    "peer_inputs",
    "peer_rows",
    "python_for",
    "run_limited",
    "run_peer",
    "serve_peer",
    "stage_params",
    "terminal_cost",
]
