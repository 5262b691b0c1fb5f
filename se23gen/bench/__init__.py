"""``se23gen bench``: the generated MPC step against the Python reference, QP solvers and peers.

For each configuration (``mpc``, and ``mpc-paper`` on request) and horizon N
(10, 20, 50, 100 by default) the bench records a closed-loop run flown by the
generated C controller (``--steps``, capped per N by the memory of its QPs:
:func:`~.options.steps_at`), replays its inputs through every row, times each
row per control step, and scores every answer against a tight reference of
the same QP.  Every QP-level row and peer is also timed and scored on the
*active-bound sequence*: ``--active-qps`` consecutive recorded QPs with the
initial error scaled until input bounds bind on each
(:func:`~.recording.active_bound_set`).  Rows, in table order
(:data:`ROW_NAMES`):

* the whole step -- ``generated_c`` (a C harness, ``harness.c``),
  ``generated_ctypes`` (:class:`se23gen.runtime.CMPC`), each step's time its
  median over ``--step-replays`` replays spread over the section
  (:class:`~.steps.StepReplays`);
* the QP-level rows -- ``generated_qp_only`` (``se23_qp_solve`` alone),
  ``python_reference`` (:class:`se23gen.controllers.mpc.SE23MPC`),
  ``clarabel``, ``osqp``, ``daqp``, ``qpoases``, ``qrqp``, ``qrqp_codegen``
  (the cold dense ones up to N = 50 only: ``QPRow.max_N``), ``ocp_riccati``
  (the generated stage-wise OCP solver, :mod:`se23gen.ocp_codegen`, on the
  same QPs in stage-wise form, loaded by :mod:`se23gen.ocp_runtime`);
* the peers -- ``acados`` (FULL_CONDENSING_HPIPM), ``acados_pcond``
  (PARTIAL_CONDENSING_HPIPM, ``qp_solver_cond_N`` swept, the best kept),
  ``acados_qpoases`` (FULL_CONDENSING_QPOASES), the computed row
  ``acados_best`` (the fastest right one of the three at that N, which the
  ``>= 3x`` targets use) and ``tinympc``, in virtual environments of their own
  (a ``skipped`` row, with the reason, when they cannot be had).

Each row at the largest horizon carries its growth ratio t(N) / t(previous N)
(t(100) / t(50) by default: :func:`~.table.growth`).  Those rows were timed
minutes apart, so for ``ocp_riccati`` the growth is also timed *paired*
(:mod:`~.paired`, ``--paired-rounds``): the two horizons' solvers replay their
sequences in alternating blocks, and the growth is the median ratio of paired
blocks (the document's ``paired_growth``).  The same holds for the ``>= 3x``
targets, a ratio of the generated rows to ``acados_best`` timed apart: once a
(config, N) is scored, ``acados_best``'s configuration is rebuilt as a server
(:mod:`~.peers.server`) and timed in turn with ``ocp_riccati`` (blocks of the same
QPs, per sequence) and with the whole step (whole replays of the recording against
the same QPs), and the targets read those paired ratios (the ``acados_best`` row's
``paired``), the rows' ratio printed beside them.

**The problem with active state rows** (:mod:`~.state_rows`, ``--state-steps``,
0 = skip): at every N, the same configuration plus a soft position-error tube
(``[[qp.state_bounds]]``), flown by its own generated C step on ``circle-fast``
under ``aggressive`` where the tube binds; its rows have ``config`` =
``mpc+tube``: ``generated_c``, ``generated_ctypes``, ``ocp_riccati`` (with the
same rows), ``daqp`` (the condensed QP with the rows and their slacks as
variables) and the acados configurations (the same rows as ``idxbx`` /
``idxsbx`` with matched slack weights), scored against a tight reference with
the rows; their ``active_bounds`` are their times and scores on the steps with an
active state row.  The other condensed box-QP rows and TinyMPC are skipped there,
saying why (``QPRow.make_rows``: the factory of a row on that problem).

**The rate-lag problem** (:mod:`~.rate_lag`, ``--lag-steps``, 0 = skip): at every
N, the same configuration with the body-rate loop in its model (``[mpc] rate_lag``:
15 states, its Riccati solver rendered on the structure read off the symbolic
model), flown and replayed as the configuration's own run is; its rows have
``config`` = ``mpc+lag``.  Its step never condenses, so its condensed QPs are
condensed here from the same stage function (:func:`~.recording.condensed_cost`),
and the peers take its A_k, B_k dense.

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
:mod:`~.state_rows`             the problem with state rows: the tube, its recording
                                window, the condensed rows, the tight reference with rows
:mod:`~.rate_lag`               the rate-lag problem's configuration and label
:mod:`~.paired`                 the paired growth of ``ocp_riccati``: two horizons timed
                                in alternating blocks (:func:`~.paired.paired_growth`)
:mod:`~.realtime`               the real-time factor and the ``se23gen sim`` subprocess
:mod:`~.table`                  targets, verdicts, machine and settings, the printed
                                table, the JSON file
:mod:`~.runner`                 :func:`bench_one` (one (config, N)),
                                :func:`~.runner.bench_state_rows` (its state-row
                                problem), :func:`~.runner.bench_rate_lag` (its
                                rate-lag problem), :func:`run`, :func:`main`
==============================  ===========================================================

Each module's docstring says what it measures and how (budgets and orders in
:mod:`~.timing`, the reference and the scores in :mod:`~.scoring`).

**Adding a QP-level row** (a solver of the condensed QP, or of the stage-wise
OCP QP, as ``ocp_riccati`` is): write an adapter
with ``name``, ``warm``, ``prepare(qps, i)``, ``solve(args)``, ``result() ->
(U, ok, iterations)`` (optional ``timing`` and ``note``) in
:mod:`~.solvers`, and add one :class:`~.solvers.QPRow` to ``QP_ROWS`` at its
place in the table.  Its factory gets a :class:`~.solvers.SolverContext`
(config, library, sizes, the recording) and the :class:`QPSet` to solve;
``qps.step[i]`` is the recorded step of QP i, for the stage data (window,
A_k, B_k: ``ctx.stage_blocks()``) of an OCP solver.  The row is timed, scored,
timed and checked on the active-bound sequence and printed with no other
change.
On the state-row problem the row runs only with a ``make_rows``
factory (given the configuration with its ``[[qp.state_bounds]]``).

**Adding a peer configuration** (as ``acados_pcond`` and ``acados_qpoases``
are): add a :class:`~.peers.Peer` (subclass, or an instance with other
settings, e.g. ``AcadosPeer(name, qp_solver)``) to ``PEER_ROWS`` in
:mod:`~.peers.rows`; its ``env`` names an environment of ``PEERS`` (a new one
is an entry there), ``inputs()`` and ``args()`` say what its script gets.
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
