"""What one solve leaves for the next (:mod:`se23gen.ocp_qp`): working set, shift, result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------------------
# Working set, result
# --------------------------------------------------------------------------------------


@dataclass
class WorkingSet:
    """What the C workspace remembers between solves.

    ``ustate`` (N, nu) int8: -1 at lbu, +1 at ubu, 0 free; ``cstate`` (ng,)
    int8 per general row (flat, :meth:`OCPQP.rows` order): 0 inactive, -1 / +1
    at lc / uc (slack 0), -2 / +2 penalised (soft, slack > 0), 3 transient;
    ``E`` the order of the Schur rows (the +-1 rows, in the order they joined);
    ``u`` (N, nu), ``x`` (N+1, nx) the last solution; ``warm``.
    """

    ustate: np.ndarray
    cstate: np.ndarray
    E: list
    u: np.ndarray
    x: np.ndarray
    warm: bool = False

    def copy(self) -> WorkingSet:
        return WorkingSet(
            self.ustate.copy(), self.cstate.copy(), list(self.E), self.u.copy(), self.x.copy(),
            self.warm,
        )  # fmt: skip


def init_state(N: int, nx: int, nu: int, nc: int, ncN: int) -> WorkingSet:
    """A cold working set (C: ..._ocp_reset)."""
    return WorkingSet(
        np.zeros((N, nu), np.int8),
        np.zeros(N * nc + ncN, np.int8),
        [],
        np.zeros((N, nu)),
        np.zeros((N + 1, nx)),
        False,
    )


def shift(ws: WorkingSet, nc: int) -> WorkingSet:
    """..._ocp_shift: stage k takes stage k + 1's states and solution, the last stage
    repeats; terminal rows keep theirs; transient rows (3) become inactive.  Cold: unchanged."""
    out = ws.copy()
    if not ws.warm:
        return out
    N = out.ustate.shape[0]
    if N > 1:
        out.ustate[:-1] = ws.ustate[1:]
        out.u[:-1] = ws.u[1:]
        out.x[:-1] = ws.x[1:]
        if nc:
            cs = out.cstate[: N * nc].reshape(N, nc)
            cs[:-1] = ws.cstate[: N * nc].reshape(N, nc)[1:]
    out.cstate[out.cstate == 3] = 0
    # the Schur order follows its rows: stage row g moves to g - nc (the old stage-0
    # rows go), terminal rows stay; the repeated last-stage rows follow in index order
    if N > 1 and nc:
        newE = [g - nc if g < N * nc else g for g in ws.E if g >= nc]
        newE += [g for g in range((N - 1) * nc, N * nc) if abs(int(out.cstate[g])) == 1]
        out.E = [g for g in newE if abs(int(out.cstate[g])) == 1]
    else:
        out.E = [g for g in ws.E if abs(int(out.cstate[g])) == 1]
    return out


@dataclass(frozen=True)
class OCPResult:
    """Result of :func:`solve`.

    ``u`` (N, nu), ``x`` (N+1, nx); ``s`` (ng,) slacks of the general rows (0 on
    hard rows); ``lam_u`` (N, nu) and ``lam_c`` (ng,) signed multipliers
    (positive at an upper bound, negative at a lower one: the Lagrangian
    gradient of f is  grad f + [box] lam_u + [C D]' lam_c  plus the dynamics
    terms; they are 0 unless the status is OK); ``status``, ``iterations``;
    ``ws`` the working set for the next solve (:func:`shift` it first).
    """

    u: np.ndarray
    x: np.ndarray
    s: np.ndarray
    lam_u: np.ndarray
    lam_c: np.ndarray
    status: int
    iterations: int
    ws: WorkingSet
