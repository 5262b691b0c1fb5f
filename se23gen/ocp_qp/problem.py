"""The OCP QP of :mod:`se23gen.ocp_qp`: statuses, tolerances, the problem, its objective."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from se23gen.exceptions import ConfigError

OK = 0
MAX_ITER = 1
INVALID_INPUT = 2
SOLVER_FAILED = 3
INFEASIBLE = 4

EPS = float(np.finfo(np.float64).eps)
#: primal / dual tolerances, in units of eps times the scale of the terms (C: ..._OCP_TOL_FACTOR)
TOL_FACTOR = 1024.0
#: a Schur pivot d_p <= DEP_FACTOR eps S_pp: the pending row depends on W (C: ..._OCP_DEP_FACTOR)
DEP_FACTOR = 1024.0
#: a Riccati pivot L_jj^2 <= PIVOT_FACTOR eps M_jj fails (C: ..._OCP_PIVOT_FACTOR)
PIVOT_FACTOR = 64.0


def default_max_iter(N: int, nu: int, nc: int, ncN: int) -> int:
    """The generous cap 4 (N nu + N nc + ncN) + 10 (C: ..._OCP_DEFAULT_MAX_ITER)."""
    return 4 * (N * nu + N * nc + ncN) + 10


# --------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------


def _arr(name: str, value, shape: tuple, *, allow_inf: bool = False, check: bool = True):
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(name, f"a real array of shape {shape}", value) from exc
    if a.shape != shape:
        try:
            a = np.broadcast_to(a, shape).copy()
        except ValueError as exc:
            raise ConfigError(name, f"an array of shape {shape}", a.shape) from exc
    if check:
        bad = np.isnan(a) if allow_inf else ~np.isfinite(a)
        if np.any(bad):
            what = "no NaN (+-inf allowed)" if allow_inf else "finite values"
            raise ConfigError(name, what, f"entry {np.argwhere(bad)[0].tolist()} = {a[bad][0]}")
    a.setflags(write=False)
    return a


def lower_sym(M: np.ndarray) -> np.ndarray:
    """The symmetric matrix of M's lower triangle (the C reads only that)."""
    L = np.tril(M)
    return L + np.swapaxes(np.tril(M, -1), -1, -2)


@dataclass(frozen=True)
class OCPQP:
    """A validated OCP QP (see the module docstring).  Every error names its field.

    Required: ``A`` (N, nx, nx), ``B`` (N, nx, nu), ``x0`` (nx), ``lbu``,
    ``ubu`` (N, nu) finite with lbu <= ubu, ``R`` (nu, nu) or (N, nu, nu).
    Optional (default zero / none): ``b`` (N, nx); ``Q`` (nx, nx) or (N, nx,
    nx); ``q`` (N, nx); ``r`` (N, nu); ``P`` (nx, nx), ``p`` (nx) terminal;
    stage rows ``C`` (N, nc, nx), ``D`` (N, nc, nu), ``lc``, ``uc`` (N, nc)
    with ``soft`` (N, nc) bool, ``z`` (>= 0), ``Z`` (> 0 on soft rows) (N, nc);
    terminal rows ``CN`` (ncN, nx), ``lcN``, ``ucN``, ``softN``, ``zN``,
    ``ZN`` (ncN).  lc, uc may hold -inf / +inf (that side is absent); lc <= uc.
    Symmetric weights are read through their lower triangle.

    ``OCPQP.unvalidated(**fields)`` only normalises shapes (for feeding the
    solver bad values on purpose: it then answers INVALID_INPUT as the C does).
    """

    A: np.ndarray
    B: np.ndarray
    x0: np.ndarray
    lbu: np.ndarray
    ubu: np.ndarray
    R: np.ndarray
    b: np.ndarray | None = None
    Q: np.ndarray | None = None
    q: np.ndarray | None = None
    r: np.ndarray | None = None
    P: np.ndarray | None = None
    p: np.ndarray | None = None
    C: np.ndarray | None = None
    D: np.ndarray | None = None
    lc: np.ndarray | None = None
    uc: np.ndarray | None = None
    soft: np.ndarray | None = None
    z: np.ndarray | None = None
    Z: np.ndarray | None = None
    CN: np.ndarray | None = None
    lcN: np.ndarray | None = None
    ucN: np.ndarray | None = None
    softN: np.ndarray | None = None
    zN: np.ndarray | None = None
    ZN: np.ndarray | None = None
    validate: bool = field(default=True, repr=False, compare=False)

    @classmethod
    def unvalidated(cls, **fields) -> OCPQP:
        return cls(**fields, validate=False)

    def __post_init__(self) -> None:
        chk = self.validate
        s = object.__setattr__
        c = "OCPQP"
        try:
            A0 = np.asarray(self.A, dtype=float)
            B0 = np.asarray(self.B, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{c}.A/B", "real arrays (N, nx, nx), (N, nx, nu)", "?") from exc
        if A0.ndim != 3 or A0.shape[1] != A0.shape[2] or A0.shape[0] < 1 or A0.shape[1] < 1:
            raise ConfigError(f"{c}.A", "an array (N, nx, nx), N >= 1, nx >= 1", A0.shape)
        N, nx = A0.shape[0], A0.shape[1]
        if B0.ndim != 3 or B0.shape[:2] != (N, nx) or B0.shape[2] < 1:
            raise ConfigError(f"{c}.B", f"an array ({N}, {nx}, nu), nu >= 1", B0.shape)
        nu = B0.shape[2]
        s(self, "A", _arr(f"{c}.A", A0, (N, nx, nx), check=chk))
        s(self, "B", _arr(f"{c}.B", B0, (N, nx, nu), check=chk))
        s(self, "x0", _arr(f"{c}.x0", self.x0, (nx,), check=chk))
        for name, shape in (("b", (N, nx)), ("q", (N, nx)), ("r", (N, nu)), ("p", (nx,))):
            v = getattr(self, name)
            s(self, name, _arr(f"{c}.{name}", 0.0 if v is None else v, shape, check=chk))
        for name, n in (("Q", nx), ("R", nu)):
            v = getattr(self, name)
            v = np.zeros((nx, nx)) if v is None else np.asarray(v, dtype=float)
            shape = (N, n, n)
            if v.shape == (n, n):
                v = np.broadcast_to(v, shape)
            s(self, name, _arr(f"{c}.{name}", lower_sym(np.array(v)), shape, check=chk))
        P = np.zeros((nx, nx)) if self.P is None else self.P
        s(self, "P", _arr(f"{c}.P", lower_sym(np.asarray(P, dtype=float)), (nx, nx), check=chk))
        lbu = _arr(f"{c}.lbu", self.lbu, (N, nu), check=chk)
        ubu = _arr(f"{c}.ubu", self.ubu, (N, nu), check=chk)
        if chk and np.any(lbu > ubu):
            raise ConfigError(f"{c}.lbu/ubu", "lbu <= ubu", np.argwhere(lbu > ubu)[0].tolist())
        s(self, "lbu", lbu)
        s(self, "ubu", ubu)

        nc = 0 if self.C is None else int(np.asarray(self.C).reshape(N, -1, nx).shape[1])
        ncN = 0 if self.CN is None else int(np.asarray(self.CN).reshape(-1, nx).shape[0])
        self._rows("", N, nc, nx, nu, stage=True)
        self._rows("N", N, ncN, nx, nu, stage=False)

    def _rows(self, suf: str, N: int, nc: int, nx: int, nu: int, *, stage: bool) -> None:
        chk = self.validate
        s = object.__setattr__
        c = "OCPQP"
        lead = (N, nc) if stage else (nc,)
        get = lambda n: getattr(self, n + suf)  # noqa: E731
        C = np.zeros(lead + (nx,)) if get("C") is None else np.asarray(get("C"), dtype=float)
        s(self, "C" + suf, _arr(f"{c}.C{suf}", C.reshape(lead + (nx,)), lead + (nx,), check=chk))
        if stage:
            D = np.zeros(lead + (nu,)) if self.D is None else self.D
            s(self, "D", _arr(f"{c}.D", D, lead + (nu,), check=chk))
        lc = np.full(lead, -np.inf) if get("lc") is None else get("lc")
        uc = np.full(lead, np.inf) if get("uc") is None else get("uc")
        lc = _arr(f"{c}.lc{suf}", lc, lead, allow_inf=True, check=chk)
        uc = _arr(f"{c}.uc{suf}", uc, lead, allow_inf=True, check=chk)
        if chk:
            for bad, what in (
                (lc > uc, "lc <= uc"),
                (lc == np.inf, "lc < +inf"),
                (uc == -np.inf, "uc > -inf"),
            ):
                if np.any(bad):
                    raise ConfigError(f"{c}.lc{suf}/uc{suf}", what, np.argwhere(bad)[0].tolist())
        s(self, "lc" + suf, lc)
        s(self, "uc" + suf, uc)
        soft = np.zeros(lead, bool) if get("soft") is None else get("soft")
        try:
            soft = np.broadcast_to(np.asarray(soft, dtype=bool), lead).copy()
        except ValueError as exc:
            raise ConfigError(f"{c}.soft{suf}", f"booleans of shape {lead}", soft) from exc
        soft.setflags(write=False)
        s(self, "soft" + suf, soft)
        z = _arr(f"{c}.z{suf}", 0.0 if get("z") is None else get("z"), lead, check=chk)
        Z = _arr(f"{c}.Z{suf}", 0.0 if get("Z") is None else get("Z"), lead, check=chk)
        if chk and np.any(soft & (z < 0)):
            raise ConfigError(f"{c}.z{suf}", ">= 0 on soft rows", np.argwhere(soft & (z < 0))[0])
        if chk and np.any(soft & ~(Z > 0)):
            raise ConfigError(f"{c}.Z{suf}", "> 0 on soft rows", np.argwhere(soft & ~(Z > 0))[0])
        s(self, "z" + suf, z)
        s(self, "Z" + suf, Z)

    # -- dimensions ---------------------------------------------------------------------
    @property
    def N(self) -> int:
        return self.A.shape[0]

    @property
    def nx(self) -> int:
        return self.A.shape[1]

    @property
    def nu(self) -> int:
        return self.B.shape[2]

    @property
    def nc(self) -> int:
        return self.C.shape[1]

    @property
    def ncN(self) -> int:
        return self.CN.shape[0]

    @property
    def ng(self) -> int:
        """All general rows: N nc stage rows (stage-major) then ncN terminal rows."""
        return self.N * self.nc + self.ncN

    def rows(self):
        """The general rows flat: (stage (ng,), C (ng, nx), D (ng, nu), lc, uc, soft, z, Z)."""
        N, nc, ncN = self.N, self.nc, self.ncN
        stage = np.concatenate([np.repeat(np.arange(N), nc), np.full(ncN, N)]).astype(int)
        C = np.concatenate([self.C.reshape(N * nc, self.nx), self.CN])
        D = np.concatenate([self.D.reshape(N * nc, self.nu), np.zeros((ncN, self.nu))])
        cat = lambda a, b: np.concatenate([a.reshape(-1), b.reshape(-1)])  # noqa: E731
        return (
            stage,
            C,
            D,
            cat(self.lc, self.lcN),
            cat(self.uc, self.ucN),
            cat(self.soft, self.softN).astype(bool),
            cat(self.z, self.zN),
            cat(self.Z, self.ZN),
        )


def objective(qp: OCPQP, u, x=None, s=None) -> float:
    """The objective at inputs u (N, nu) (x simulated when not given), slacks s (ng)."""
    u = np.asarray(u, float).reshape(qp.N, qp.nu)
    x = simulate(qp, u) if x is None else np.asarray(x, float)
    f = 0.0
    for k in range(qp.N):
        f += 0.5 * x[k] @ qp.Q[k] @ x[k] + qp.q[k] @ x[k]
        f += 0.5 * u[k] @ qp.R[k] @ u[k] + qp.r[k] @ u[k]
    f += 0.5 * x[qp.N] @ qp.P @ x[qp.N] + qp.p @ x[qp.N]
    if s is not None:
        _, _, _, _, _, soft, z, Z = qp.rows()
        sv = np.asarray(s, float)
        f += float(np.sum(np.where(soft, z * sv + 0.5 * Z * sv * sv, 0.0)))
    return float(f)


def simulate(qp: OCPQP, u) -> np.ndarray:
    """x (N+1, nx) of the dynamics from x0 under inputs u (N, nu)."""
    u = np.asarray(u, float).reshape(qp.N, qp.nu)
    x = np.empty((qp.N + 1, qp.nx))
    x[0] = qp.x0
    for k in range(qp.N):
        x[k + 1] = qp.A[k] @ x[k] + qp.B[k] @ u[k] + qp.b[k]
    return x
