"""``se23gen bench``: the generated MPC step against the Python reference, QP solvers and peers.

For each configuration (``mpc``, and ``mpc-paper`` on request) and horizon N
(10, 20, 40 by default) the bench records a closed-loop run flown by the
generated C controller, replays its inputs through every row, times each row
per control step, and scores every answer against a tight reference of the
same QP.  Rows, in table order (:data:`ROW_NAMES`):

* the whole step -- ``generated_c`` (a C harness, ``harness.c``),
  ``generated_ctypes`` (:class:`se23gen.runtime.CMPC`);
* the QP-level rows -- ``generated_qp_only`` (``se23_qp_solve`` alone),
  ``python_reference`` (:class:`se23gen.controllers.mpc.SE23MPC`),
  ``clarabel``, ``osqp``, ``daqp``, ``qpoases``, ``qrqp``, ``qrqp_codegen``,
  each also solving, untimed, QPs scaled until input bounds are active;
* the peers -- ``acados`` and ``tinympc``, in virtual environments of their
  own (a ``skipped`` row, with the reason, when they cannot be had).

Where things live (one job a module):

==============================  ===========================================================
module                          holds
==============================  ===========================================================
:mod:`~.options`                :class:`BenchOptions` (the CLI's flags), ``ERR_TOL``,
                                ``BOUND_TOL``, ``MIN_STEPS``, paths, the progress log
:mod:`~.library`                the generated code of (config, N): ``generated/NAME`` or
                                a cached generation in ``.bench/gen/``
:mod:`~.recording`              the closed-loop recording, the QPs the step built
                                (:class:`QPSet`), the active-bound set, du_0 of u
:mod:`~.timing`                 the timed loop (:func:`run_qp_solver`, budgets, spread
                                order, GC off) and :class:`RowData`
:mod:`~.steps` + ``harness.c``  the whole-step rows (C harness, ctypes) and the Python
                                reference adapter
:mod:`~.solvers`                the QP solver adapters and their registry ``QP_ROWS``
:mod:`~.scoring`                the tight reference U* (Clarabel 1e-12 + certified
                                polish), :func:`score`, the JSON row of a RowData
:mod:`~.peers`                  acados / TinyMPC: environments, stage data, the peer
                                registry ``PEER_ROWS``, and the scripts they run
:mod:`~.realtime`               the real-time factor and the ``se23gen sim`` subprocess
:mod:`~.table`                  targets, verdicts, machine and settings, the printed
                                table, the JSON file
:mod:`~.runner`                 :func:`bench_one` (one (config, N)), :func:`run`,
                                :func:`main`
==============================  ===========================================================

Each module's docstring says what it measures and how (budgets and orders in
:mod:`~.timing`, the reference and the scores in :mod:`~.scoring`).

**Adding a QP-level row** (a solver of the condensed QP, or of the stage-wise
OCP QP, e.g. the Riccati solver of :mod:`se23gen.ocp_qp`): write an adapter
with ``name``, ``warm``, ``prepare(qps, i)``, ``solve(args)``, ``result() ->
(U, ok, iterations)`` (optional ``timing`` and ``note``) in
:mod:`~.solvers`, and add one :class:`~.solvers.QPRow` to ``QP_ROWS`` at its
place in the table.  Its factory gets a :class:`~.solvers.SolverContext`
(config, library, sizes, the recording) and the :class:`QPSet` to solve;
``qps.step[i]`` is the recorded step of QP i, for the stage data (window,
A_k, B_k) of an OCP solver.  The row is timed, scored, checked on the
active-bound QPs and printed with no other change.

**Adding a peer configuration** (e.g. acados with partial condensing): add a
:class:`~.peers.Peer` (subclass, or an instance with other settings) to
``PEER_ROWS`` in :mod:`~.peers.rows`; its ``env`` names an environment of
``PEERS`` (a new one is an entry there), ``inputs()`` and ``args()`` say what
its script gets.
"""

from se23gen.bench.library import library_dir
from se23gen.bench.options import BOUND_TOL, DEFAULT_WORK, ERR_TOL, MIN_STEPS, BenchOptions
from se23gen.bench.peers import (
    PEER_ROWS,
    PEERS,
    check_model_layout,
    ensure_peer_env,
    peer_rows,
    stage_params,
)
from se23gen.bench.recording import QPSet, Recording, du0_of_u, extract_qps, record_closed_loop
from se23gen.bench.runner import ROW_NAMES, bench_one, main, run
from se23gen.bench.scoring import accuracy, reference_solutions, score, scored_row, skipped_row
from se23gen.bench.solvers import QP_ROWS, DaqpQP
from se23gen.bench.table import print_table
from se23gen.bench.timing import RowData, run_qp_solver, spread_order

__all__ = [
    "BOUND_TOL",
    "DEFAULT_WORK",
    "ERR_TOL",
    "MIN_STEPS",
    "PEERS",
    "PEER_ROWS",
    "QP_ROWS",
    "ROW_NAMES",
    "BenchOptions",
    "DaqpQP",
    "QPSet",
    "Recording",
    "RowData",
    "accuracy",
    "bench_one",
    "check_model_layout",
    "du0_of_u",
    "ensure_peer_env",
    "extract_qps",
    "library_dir",
    "main",
    "peer_rows",
    "print_table",
    "record_closed_loop",
    "reference_solutions",
    "run",
    "run_qp_solver",
    "score",
    "scored_row",
    "skipped_row",
    "spread_order",
    "stage_params",
]
