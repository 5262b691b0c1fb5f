"""Numpy twin of the generated stage-wise OCP QP solver (``templates/se23_ocp.c.j2``).

The problem (N stages, x_k in R^nx, u_k in R^nu, x_0 given)::

    min  sum_{k<N} [ 1/2 x_k'Q_k x_k + q_k'x_k + 1/2 u_k'R_k u_k + r_k'u_k ]
           + 1/2 x_N'P x_N + p'x_N + sum_soft ( z_j s_j + 1/2 Z_j s_j^2 )
    s.t. x_{k+1} = A_k x_k + B_k u_k + b_k,
         lbu_k <= u_k <= ubu_k                               (hard box),
         lc_j - s_j <= C_j x_k + D_j u_k <= uc_j + s_j        (general, k = 0..N),
         s_j = 0 (hard rows),  s_j >= 0 (soft rows)

(k = 0 rows constrain u_0 only, since x_0 is given; the terminal rows have no
D.  lc_j = -inf / uc_j = +inf drop a side.)  Q_k, P positive semidefinite,
R_k positive definite, all read through their lower triangle; a soft row
needs z_j >= 0 and Z_j > 0.  z_j is an exact L1 penalty: once it exceeds the
row's multiplier in the hard problem, the soft row is met exactly whenever
the hard one can be.

The algorithm: a dual active-set method on the Riccati recursion
------------------------------------------------------------------
Goldfarb-Idnani's dual method over y = (u, s) (the states are the Riccati
recursion's business), written so that every iterate is computed afresh from
the working set W (residual form, no accumulated updates):

* the **equality-constrained problem EQP(W)** is the LQ problem with
  - the box rows in W eliminated: those inputs sit exactly on their bound and
    the Riccati recursion runs on the free inputs of each stage;
  - the *penalised* soft rows (c-side in W, slack free) folded into the stage
    cost as ``z h + 1/2 Z h^2``, h = sigma (c - beta) (Q, S, R, q, r change at
    that stage);
  - the remaining rows of W (hard rows and soft rows at their bound with the
    slack fixed at 0: the set E) imposed through a **Schur complement**
    S_EE = G K^-1 G' built from backward sweeps of the Riccati factors: row e
    at stage k_e gives l~_k^(e) = Ls_k^-1 l_k^(e) for k <= k_e and
    S_ef = sum_k l~_k^(e) . l~_k^(f) (the curvature of the value function in
    the multipliers).
  The Riccati factors are kept per stage and recomputed only from the highest
  stage whose box / penalty set changed downwards (a change at stage k leaves
  stages > k alone).
* the method starts from the unconstrained minimiser (W = {} cold: **one
  Riccati pass; if it meets every row it is optimal, KKT-exact**) or from the
  shifted working set of the previous solve (warm), made dual feasible by
  dropping rows with a multiplier of the wrong sign (rounds of drops);
* before that, when the problem has soft rows, the **penalty predictor**
  (``_Solver.predict``, C ``..._ocp_predict``): rounds of EQP(W) that set the
  penalty state of every soft row outside E from the iterate at once (an
  inactive row with a violated side becomes penalised, a penalised row whose
  side is met with room inactive; a row changes at most PREDICT_FLIPS = 2
  times, PREDICT_ROUNDS = 6 rounds at most, each round that changes states an
  iteration; it stops at a violated hard row, which is the dual method's).
  The dual method alone takes a row that binds with a positive slack through
  two iterations (0 -> +-1 -> +-2), one row at a time: on the bench's tube
  (``tests/tube_profile.py --N 50``) that was 36 iterations a step (median
  of the steps with rows), 1 with the predictor (1143 -> ~200 us a step, a
  noisy ctypes measurement; the bench has the figures).  The solution and the
  statuses stay the dual method's (it starts from the predictor's working set);
* a pass: if every row outside W is met (within tau), the point is optimal.
  Otherwise the most violated row p (largest violation / ||(C_j, D_j)||, box
  rows by 1; first in stage order on ties) becomes *pending*: its multiplier
  lam_p grows from 0 while W stays satisfied.  The primal direction and the
  multiplier rates of W come from the same machinery (a sweep of p, the Schur
  complement, one homogeneous pass); the step is the smaller of the full step
  (p met with equality: it joins W) and the first multiplier of W reaching 0
  (that row leaves W: a partial step, p stays pending).  When p depends
  linearly on W (its Schur pivot <= DEP_FACTOR eps S_pp) only the partial step
  exists; with no row to drop the hard rows are **infeasible** (status
  INFEASIBLE, certified by the dual ray).  Each step is one *iteration*.

Soft rows in the working set: each has a c-side (``cstate`` -1 / +1 at lc /
uc) and a slack bound s >= 0.  0 = inactive (slack bound in W), +-1 = at the
bound (both in W: an equality of E, multiplier lam in [0, z]), +-2 =
penalised (c-side in W, slack free, s = h > 0, lam = z + Z s: in the Riccati
cost), 3 = transient (neither; s = -z/Z, left at once by adding the slack
bound).  The slack bound of a row at its bound leaves W when lam reaches z
(+-1 -> +-2); adding it back is the step +-2 -> +-1.  Soft rows never make
the problem infeasible (the slack bound always has a multiplier to give up).

Tolerances (eps of the scalar type, scale-relative): a box row is violated
when sigma (u - bound) > TOL_FACTOR eps (|bound| + |u|), a general row when
sigma (c - beta) - s > TOL_FACTOR eps (|beta| + |C||x| + |D||u| + |s|); a
multiplier is of the wrong sign (warm start) below -TOL_FACTOR eps max|lam|;
a multiplier rate blocks a step only below -TOL_FACTOR eps times the size of
the direction's forcing (||a_p|| + sum |dlam_e| ||a_e||: smaller rates are the
round-off of a zero rate); the pending row depends on W when its Schur pivot
is <= DEP_FACTOR eps times the larger of S_pp and its uncancelled size (the
sweep's sum of (||B_k|| ||p_k+1||)^2 / min Ls_ii^2), and then it does not move
the primal iterate (its direction is round-off, which lam_p would amplify);
a Riccati pivot L_jj^2 <= PIVOT_FACTOR eps M_jj fails (R + B'PB not positive
definite on the free inputs: SOLVER_FAILED).

Termination: the dual objective never decreases and strictly increases with
each full step; between full steps at most |W| rows leave.  ``max_iter``
caps the steps: MAX_ITER returns the current (dual) iterate's inputs clipped
to the box, with x simulated from them (a dual method's iterate meets W but
not necessarily the other rows).

Warm start: :class:`WorkingSet` keeps the box states, the row states and the
solution; :func:`shift` moves them one stage ahead (stage k takes stage k+1,
the last stage repeats; terminal rows keep theirs; transient rows become
inactive).

Statuses are the C codes (``se23_types.h``): OK = 0, MAX_ITER = 1,
INVALID_INPUT = 2 (a non-finite entry -- lc / uc may be -inf / +inf --, lbu >
ubu, lc > uc, lc = +inf, uc = -inf, a soft row with z < 0 or Z <= 0,
max_iter < 0), SOLVER_FAILED = 3 (a bad Riccati pivot; more than
``max_active`` rows in E; u = clip(0), the working set turns cold), INFEASIBLE =
4 (hard rows that cannot be met; u = the iterate's inputs clipped).  u is
always finite and within [lbu, ubu] (INVALID_INPUT: clip(0) where the box is
valid, else a finite bound, else 0; x = 0).

The C (``se23_ocp.c``) runs the same decisions (same working sets and
iteration counts) as ``solve(method="eliminate")`` (:mod:`se23gen.ocp_qp.eliminating`:
the rows of E eliminated stage by stage inside the Riccati recursion, every pass
O(N) whatever |E|); ``ocp_codegen.render(method="schur")`` still renders the C of
the Schur method, the twin's ``method="schur"`` (the default of :func:`solve`), kept
as the reference the tests compare the elimination with.  Its Riccati kernels are
generated for the known sparsity of A_k, B_k (:mod:`se23gen.ocp_codegen`), so
results agree to round-off, not bitwise.  The eliminate C has one more capacity,
``..._OCP_MAX_HANDED`` (rows handed down to one stage, default min(MAX_ACTIVE, nx +
max(nc, ncN))): more is SOLVER_FAILED, in the twin too (``solve(max_handed=)``).

Measurements (``tests/ocp_callgrind.py``; callgrind instructions per solve,
gcc 12 -O2, the project's ``mpc`` weights, nx = 12, nu = 4, Euler structure,
closed loops of 40 steps on the circle, warm-started through shift; the
condensed path is se23_mpc_condense + se23_qp_solve of the generated MPC at the
same horizon, warm, on the same QPs).  Flops per stage (no rows): factorisation
2189 (the dense 12 x 4 stage: 8628), pass 400.  "elim" is the C of
``method="eliminate"``, "Schur" that of ``method="schur"`` (the default render)
(warm; the same QPs up to the closed loop's own inputs).

==== ============================ =========== =========== =========== ===========
N    run                          elim, cold  elim, warm  Schur, warm condensed
==== ============================ =========== =========== =========== ===========
10   quiet (no bound binds)             100 k       100 k        91 k       153 k
20   quiet                              200 k       200 k       181 k       689 k
50   quiet                              500 k       500 k       452 k     7 090 k
100  quiet                            1 026 k     1 025 k       947 k    49 180 k
10   box (thrust, rates saturate)     2 302 k       111 k       106 k       103 k
20   box                              8 953 k       241 k       229 k       382 k
50   box                             36 897 k       646 k       614 k     3 281 k
100  box                            103 962 k     1 567 k     1 525 k    24 857 k
10   box + xi_v rows (fixed)          5 827 k       487 k       280 k           -
20   box + xi_v rows (fixed)         33 311 k     1 309 k       786 k           -
50   box + xi_v rows (fixed)        330 492 k     2 868 k     2 561 k           -
100  box + xi_v rows (fixed)      1 638 768 k 1 081 536 k    45 265 k           -
10   box + xi_v rows (moving)         5 827 k       480 k       298 k           -
20   box + xi_v rows (moving)        33 311 k     1 914 k       978 k           -
50   box + xi_v rows (moving)       330 492 k     9 445 k     5 521 k           -
100  box + xi_v rows (moving)     1 638 768 k    42 069 k    51 682 k           -
==== ============================ =========== =========== =========== ===========

(warm = mean over steps 2..40; the rows: soft, exact-penalty weight, xi_v <=
xi_v(0) + (0.1, 0.05, 0.15) m/s at stages 1..N, with the first step's xi_v(0)
(fixed) or each step's (moving); they bind over most of the horizon.  The Schur
column: ``python tests/ocp_callgrind.py --method schur --steps 40 --no-condensed``
after the sweeps' checkpoints (below); the other columns are the earlier run's,
their code unchanged.  The Schur C cold, N = 10 / 20 / 50 / 100: box 2 295 k /
8 904 k / 36 021 k / 102 364 k, rows 4 257 k / 20 726 k / 137 240 k / 601 770 k.)

With the penalty predictor (this table is from before it; ``python tests/ocp_callgrind.py
--N 50 100 --steps 40 --method schur --runs quiet box rows rows-fixed --no-condensed``):
quiet and box unchanged to the instruction (452 k / 614 k at N = 50, 947 k / 1 525 k at
100: no soft rows, the predictor returns at once); the exact-penalty rows, which end at
their bound (in E), Schur warm N = 50 moving 5 521 k -> 3 716 k, fixed 2 561 k -> 2 604 k,
N = 100 moving 51 682 k -> 51 265 k, fixed 45 265 k -> 47 127 k; cold N = 50 / 100
137 M / 602 M -> 95 M / 576 M.  The predictor is for rows that bind with a positive
slack (the bench's tube, ``tests/tube_profile.py``); rows held in E at N = 100 still cost
the Schur complement's O(m^2 N) per refactorisation.

Where the Schur method's warm step with rows goes (``--profile``, N = 50 moving:
7 iterations, 25 EQP solves, about 4 refactorisations a step -- the shift's, then a
stage whose box or penalty changes, typically a penalised row going inactive (-c,
+s) or a rate saturating; N = 100: ~10): every refactorisation at stage k re-sweeps
the rows of E (m ~ 37 at N = 50, ~ 88 at 100), rebuilds S_EE (m^2 / 2 dots of O(N))
and refactors it (m^3 / 6).  What the C does to keep that cheap, with the same
operations in the same order as before (its inputs and iteration counts on these
runs are bit for bit those of the C before; the twin is unchanged): a sweep
restarts from the lowest checkpoint of its adjoint (and partial ref) at or above
the changed stage, kept every 4 stages (``..._OCP_NCK`` per row), instead of from
the row's stage; the adjoint updates and the S_EE dots run over all NU (Kt's rows
and l~'s entries past nf are zero); S_EE's rows and S_Ep are computed four dots at
a time; the Cholesky of S_EE runs by rows from the first row that changed (a row
joining E appends one row, a row leaving refactors from its position), four
entries of a row at a time.  N = 50 moving: 8.0 M -> 5.5 M a step (sweeps 2.3 M ->
1.3 M, S_EE dots 2.2 M -> ~0.9 M); N = 100 moving: 92 M -> 52 M, where S_EE's dots
and its Cholesky still lead: ~10 refactorisations a step, each O(m^2 N + m^3).
Updating S_EE in place for the low stages only (subtract the old low sums, add the
new: not the same operations) gained 2-7 % and was left out.  The open item is to
stop rebuilding S_EE at all on a one-stage change: a penalty leaving or a box row
joining is a rank-one change of the KKT matrix, so S_EE and its Cholesky take a
rank-one update (O(m N + m^2)) if the sweeps are kept on the old factors and
corrected the same way -- a change of method the twin would have to follow.

A pass
costs O(N) in both methods when no row is held (quiet: 1 025 k / 500 k = 2.05
from N = 50 to 100); a warm step costs about one factorisation plus a few
partial refactorisations (box: 0.5-0.7 working-set changes per step).  With
rows held the elimination's pass stays O(N) (the Schur method's S_EE is O(m N +
m^2 N), m ~ N), but each pass is refined (1-2 corrections of a pass and its
residuals on these rows) and each pending row costs a trial factorisation of
W + the row, so at N = 10-50 the Schur method is the cheaper one (N = 100 moving: the
elimination, 42 M against 60 M).  Two costs are
not linear in N in either method: a cold start adds O(N) rows one
partial refactorisation each (O(N^2)), and the iterations a warm step takes grow
with N where the rows move (moving rows: 7.0 a step at N = 50, 11.4 at 100).

The N = 100 fixed-rows run shows a failure of the elimination's dependence test,
not of its cost per pass: from step 13 on, the shifted working set (101 rows of
E) is numerically dependent; the Schur method's pivot test (pivot <= DEP_FACTOR
eps of the uncancelled size) detects it on entry and drops one row (10
iterations), the elimination finds no row left at stage 0 (the near-dependent
row is absorbed through a weak but not negligible coupling), its multipliers are
ill-determined and it takes 780-850 iterations a step (the twin's
``method="eliminate"`` takes the same 844 on step 13: the C is faithful).  A
dependence test of the elimination equivalent to the Schur pivot test is the
open item.  An interior-point method on the same kernels would pay one
factorisation and two passes per iteration, ~10-12 iterations on these problems
(Clarabel's counts at 1e-8: 7 quiet, 10.6 box, 12 rows at N = 50), about 6-7 M
instructions per step at N = 50 for every run.
"""

# The rooms: problem (statuses, tolerances, OCPQP, objective, simulate), working_set
# (WorkingSet, init_state, shift, OCPResult), solver (the method with E by its Schur
# complement; solve), eliminating (the same method with E eliminated stage by stage
# in the recursion: solve(method="eliminate")), eq_riccati (that recursion alone).
from se23gen.ocp_qp.problem import (
    DEP_FACTOR,
    EPS,
    INFEASIBLE,
    INVALID_INPUT,
    MAX_ITER,
    OCPQP,
    OK,
    PIVOT_FACTOR,
    SOLVER_FAILED,
    TOL_FACTOR,
    default_max_iter,
    objective,
    simulate,
)
from se23gen.ocp_qp.solver import solve
from se23gen.ocp_qp.working_set import OCPResult, WorkingSet, init_state, shift

__all__ = [
    "DEP_FACTOR",
    "EPS",
    "INFEASIBLE",
    "INVALID_INPUT",
    "MAX_ITER",
    "OK",
    "PIVOT_FACTOR",
    "SOLVER_FAILED",
    "TOL_FACTOR",
    "OCPQP",
    "OCPResult",
    "WorkingSet",
    "default_max_iter",
    "init_state",
    "objective",
    "shift",
    "simulate",
    "solve",
]
