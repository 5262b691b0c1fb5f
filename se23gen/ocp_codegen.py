"""Rendering of the stage-wise OCP QP solver (``templates/se23_ocp.{h,c}.j2``).

The solver's Riccati kernels are generated for a sparsity **structure** of the
stage matrices known at generation time: every entry of A_k (nx, nx) and B_k
(nx, nu) is a structural zero, a constant (the same at every stage, baked into
the code: exact ones need no multiply) or a varying value read from the
stage's data vector (``Av``, ``Bv``).  The products the recursion needs
(A'X, A'PA, XB, B'X, Ax, A'x, Bu, B'x) are unrolled over the nonzeros only.

* :func:`euler_structure` -- the project's forward-Euler SE_2(3) error model
  (se23gen.codegen._euler_structure): A = [[I,0,0,0], [hA21, I+hA22, 0, 0],
  [0, a_pv I, I+hA33, 0], [0, a_iv I, a_ip I, I]], B = [[0, b_w I], [b_f e3, 0],
  [0, 0], [0, 0]]; ``Av`` = the 27 values (hA21, I+hA22, I+hA33) row-major, the
  layout of se23_stage_model's ``blocks`` (so the MPC's model array is Av as is),
  B constant (4 nonzeros).
* :func:`dense_structure` -- everything varying (ZOH, or any model).

:func:`flops_per_stage` counts the floating-point operations of one stage of
the factorisation, of a pass and of a Schur sweep from the same structure (the
bench prints them); :func:`render` writes ``{prefix}_ocp.h`` / ``.c`` (and
``se23_types.h``).  Template context: see the header template's comment.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from se23gen import __version__
from se23gen.codegen import c_real, template_dir
from se23gen.exceptions import ConfigError, Se23genError

__all__ = [
    "Structure",
    "choose_solver",
    "structure_of",
    "varying_entries",
    "dense_structure",
    "flops_condensed",
    "flops_riccati",
    "euler_structure",
    "flops_per_stage",
    "render",
    "render_context",
]

ZERO, CONST, VAR = 0, 1, 2


@dataclass(frozen=True)
class Structure:
    """The sparsity of A_k (nx, nx) and B_k (nx, nu), the same at every stage.

    ``A_kind`` / ``B_kind``: ZERO (0), CONST (1) or VAR (2) per entry;
    ``A_val`` / ``B_val``: the constants (0 elsewhere); ``A_idx`` / ``B_idx``:
    the index of a varying entry in the stage's ``Av`` / ``Bv`` (-1 elsewhere).
    """

    name: str
    A_kind: np.ndarray
    A_val: np.ndarray
    A_idx: np.ndarray
    B_kind: np.ndarray
    B_val: np.ndarray
    B_idx: np.ndarray

    def __post_init__(self) -> None:
        nx = self.A_kind.shape[0]
        if self.A_kind.shape != (nx, nx) or self.B_kind.shape[0] != nx:
            raise ConfigError("Structure.A/B", "A (nx, nx), B (nx, nu)", self.A_kind.shape)
        for M, what in ((self.A_idx, "A"), (self.B_idx, "B")):
            kind = self.A_kind if what == "A" else self.B_kind
            idx = np.sort(M[kind == VAR])
            if not np.array_equal(idx, np.arange(idx.size)):
                raise ConfigError(f"Structure.{what}_idx", "0 .. n-1 on the varying entries", idx)

    @property
    def nx(self) -> int:
        return self.A_kind.shape[0]

    @property
    def nu(self) -> int:
        return self.B_kind.shape[1]

    @property
    def nav(self) -> int:
        return int(np.sum(self.A_kind == VAR))

    @property
    def nbv(self) -> int:
        return int(np.sum(self.B_kind == VAR))

    def matrices(self, Av, Bv) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of one stage from its varying values."""
        A = np.where(self.A_kind == CONST, self.A_val, 0.0)
        B = np.where(self.B_kind == CONST, self.B_val, 0.0)
        Av, Bv = np.asarray(Av, float).reshape(-1), np.asarray(Bv, float).reshape(-1)
        A[self.A_kind == VAR] = Av[self.A_idx[self.A_kind == VAR]]
        B[self.B_kind == VAR] = Bv[self.B_idx[self.B_kind == VAR]]
        return A, B

    def pack(self, A, B) -> tuple[np.ndarray, np.ndarray]:
        """(Av (N, nav), Bv (N, nbv)) of stage matrices A (N, nx, nx), B (N, nx, nu).

        Raises ConfigError naming the first entry that breaks the structure
        (a nonzero structural zero, a constant that differs)."""
        A = np.asarray(A, float)
        B = np.asarray(B, float)
        N = A.shape[0]
        if A.shape != (N, self.nx, self.nx) or B.shape != (N, self.nx, self.nu):
            want = f"A (N, {self.nx}, {self.nx}), B (N, {self.nx}, {self.nu})"
            raise ConfigError("Structure.pack", want, (A.shape, B.shape))
        pairs = ((A, self.A_kind, self.A_val, "A"), (B, self.B_kind, self.B_val, "B"))
        for M, kind, val, what in pairs:
            fixed = kind != VAR
            want = np.where(kind == CONST, val, 0.0)
            bad = fixed[None] & (M != want[None])
            if np.any(bad):
                k, i, j = np.argwhere(bad)[0]
                raise ConfigError(
                    f"Structure.pack: {what}[{k}][{i}, {j}]",
                    f"{want[i, j]!r} (structure {self.name!r})",
                    M[k, i, j],
                )
        Av = np.zeros((N, self.nav))
        Bv = np.zeros((N, self.nbv))
        Av[:, self.A_idx[self.A_kind == VAR]] = A[:, self.A_kind == VAR]
        Bv[:, self.B_idx[self.B_kind == VAR]] = B[:, self.B_kind == VAR]
        return Av, Bv

    def digest(self) -> str:
        """A hash of the structure (kinds, constants, indices)."""
        h = hashlib.sha256()
        for a in (self.A_kind, self.A_val, self.A_idx, self.B_kind, self.B_val, self.B_idx):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def _structure(name, A_kind, A_val, A_idx, B_kind, B_val, B_idx) -> Structure:
    dts = (np.int8, float, np.int64) * 2
    arrs = [
        np.array(a, dtype=dt) for a, dt in zip((A_kind, A_val, A_idx, B_kind, B_val, B_idx), dts)
    ]
    for a in arrs:
        a.setflags(write=False)
    return Structure(name, *arrs)


def dense_structure(nx: int, nu: int) -> Structure:
    """Every entry varying: Av = A row-major (nx*nx), Bv = B row-major (nx*nu)."""
    if not (isinstance(nx, int) and nx >= 1 and isinstance(nu, int) and nu >= 1):
        raise ConfigError("dense_structure", "nx >= 1, nu >= 1 (integers)", (nx, nu))
    return _structure(
        "dense",
        np.full((nx, nx), VAR),
        np.zeros((nx, nx)),
        np.arange(nx * nx).reshape(nx, nx),
        np.full((nx, nu), VAR),
        np.zeros((nx, nu)),
        np.arange(nx * nu).reshape(nx, nu),
    )


def structure_of(name: str, Ad, Bd, symbols) -> Structure:
    """The structure of symbolic stage matrices (CasADi SX): an entry is ZERO when it is
    structurally zero, CONST when it depends on none of ``symbols`` (its value baked),
    VAR otherwise; the varying entries are numbered row-major, A's then B's (the order
    of the stage function's ``Av``, ``Bv`` outputs: :func:`varying_entries`)."""
    import casadi as ca

    kinds, vals, idxs = [], [], []
    for M in (Ad, Bd):
        n, m = M.shape
        kind = np.zeros((n, m), np.int8)
        val = np.zeros((n, m))
        idx = np.full((n, m), -1)
        nv = 0
        for i in range(n):
            for j in range(m):
                e = M[i, j]
                if e.is_zero():
                    continue
                if any(ca.depends_on(e, sym) for sym in symbols):
                    kind[i, j], idx[i, j] = VAR, nv
                    nv += 1
                    continue
                v = float(ca.evalf(e))
                if v != 0.0:
                    kind[i, j], val[i, j] = CONST, v
        kinds.append(kind)
        vals.append(val)
        idxs.append(idx)
    return _structure(name, kinds[0], vals[0], idxs[0], kinds[1], vals[1], idxs[1])


def varying_entries(st: Structure, Ad, Bd):
    """(Av, Bv): the VAR entries of symbolic Ad, Bd in the structure's index order."""
    import casadi as ca

    out = []
    for M, kind, idx in ((Ad, st.A_kind, st.A_idx), (Bd, st.B_kind, st.B_idx)):
        order = sorted((int(idx[i, j]), i, j) for i, j in zip(*np.nonzero(kind == VAR)))
        out.append(ca.vertcat(*[M[i, j] for _, i, j in order]) if order else ca.SX(0, 1))
    return out[0], out[1]


def euler_structure(nx: int, consts: dict) -> Structure:
    """The forward-Euler SE_2(3) error model (9 or 12 states, 4 inputs).

    ``consts``: a_pv, b_w, b_f (and a_iv, a_ip for nx = 12), the constants that
    se23gen.codegen._euler_structure proves; Av = (hA21, I+hA22, I+hA33) row-major.
    """
    if nx not in (9, 12):
        raise ConfigError("euler_structure.nx", "9 or 12", nx)
    need = ("a_pv", "b_w", "b_f") + (("a_iv", "a_ip") if nx == 12 else ())
    for key in need:
        if key not in consts or not np.isfinite(float(consts[key])):
            raise ConfigError(f"euler_structure.consts.{key}", "a finite number", consts.get(key))
    Ak = np.zeros((nx, nx), np.int8)
    Av = np.zeros((nx, nx))
    Ai = np.full((nx, nx), -1)
    for blk, (bi, bj) in enumerate(((1, 0), (1, 1), (2, 2))):
        for a in range(3):
            for b in range(3):
                i, j = 3 * bi + a, 3 * bj + b
                Ak[i, j], Ai[i, j] = VAR, 9 * blk + 3 * a + b
    diag = [(0, 0, 1.0), (2, 1, float(consts["a_pv"]))]
    if nx == 12:
        diag += [(3, 1, float(consts["a_iv"])), (3, 2, float(consts["a_ip"])), (3, 3, 1.0)]
    for bi, bj, v in diag:
        for a in range(3):
            if v != 0.0:
                Ak[3 * bi + a, 3 * bj + a], Av[3 * bi + a, 3 * bj + a] = CONST, v
    Bk = np.zeros((nx, 4), np.int8)
    Bc = np.zeros((nx, 4))
    for a in range(3):
        Bk[a, 1 + a], Bc[a, 1 + a] = CONST, float(consts["b_w"])
    Bk[5, 0], Bc[5, 0] = CONST, float(consts["b_f"])
    return _structure("euler", Ak, Av, Ai, Bk, Bc, np.full((nx, 4), -1))


# --------------------------------------------------------------------------------------
# Flop counts
# --------------------------------------------------------------------------------------


def _nz(kind) -> int:
    return int(np.sum(kind != ZERO))


def _mults(kind, val) -> int:
    """Products of one application: constants of +-1 need none."""
    one = (kind == CONST) & (np.abs(val) == 1.0)
    return int(np.sum((kind != ZERO) & ~one))


def flops_per_stage(st: Structure, *, nf: int | None = None, affine: bool = False) -> dict:
    """Floating-point operations (multiplications + additions) of one stage.

    ``factor``: one stage of the Riccati factorisation (``nf`` free inputs,
    default all; no penalised rows; ``affine``: with the P b product);
    ``pass``: one backward + forward pass of the linear terms; ``sweep``: one
    stage of a Schur row's backward sweep; and the parts of ``factor``.
    Counts follow the generated code (structural zeros skipped, unit constants
    not multiplied)."""
    nx, nu = st.nx, st.nu
    nf = nu if nf is None else int(nf)
    colsA = [st.A_kind[:, r] for r in range(nx)]
    nzA = _nz(st.A_kind)
    mA = _mults(st.A_kind, st.A_val)
    nzB = _nz(st.B_kind)
    mB = _mults(st.B_kind, st.B_val)
    # one application of A' to a vector: mA products, (nzA - nx_nonempty) additions
    rowsA = sum(1 for r in range(nx) if np.any(colsA[r] != ZERO))
    at_vec = mA + (nzA - rowsA)
    rowsB = sum(1 for c in range(nu) if np.any(st.B_kind[:, c] != ZERO))
    bt_vec = mB + (nzB - rowsB)  # B' x (nu outputs)
    browsB = sum(1 for i in range(nx) if np.any(st.B_kind[i] != ZERO))
    b_vec = mB + (nzB - browsB) + browsB  # y += B u
    a_vec = mA + (nzA - sum(1 for i in range(nx) if np.any(st.A_kind[i] != ZERO)))
    parts = {
        "PB = P B": nx * bt_vec,
        "M = R + B'PB": nu * bt_vec + nu * nu,
        "T = A'P": nx * at_vec,
        "G = (T B)'": nx * bt_vec,
        "A'PA (lower)": sum(
            (r + 1) * (_mults(colsA[r], st.A_val[:, r]) + max(_nz(colsA[r]) - 1, 0))
            for r in range(nx)
        ),  # fmt: skip
        "chol(M_FF)": sum(2 * j + 1 for j in range(nf)) + nf * (nf - 1) * (nf + 1) // 3,
        "Kt = Ls^-1 G_F": nx * nf * nf,
        "P = Q + A'PA - Kt'Kt": nx * (nx + 1) // 2 * (2 * nf + 1),
    }
    if affine:
        parts["Pb = P b"] = 2 * nx * nx
    factor = int(sum(parts.values()))
    # pass: backward w = p (+ w0), l = r + B'w, lt = Ls^-1 l, p = q + A'w - Kt'lt;
    #       forward u = -Ls^-T (Kt x + lt), x+ = A x + B u (+ b)
    backward = nx + nu + bt_vec + nf * nf + at_vec + 2 * nx * nf + nx
    forward = 2 * nx * nf + nf * nf + nf + a_vec + b_vec + (nx if affine else 0)
    sweep = bt_vec + nf * nf + at_vec + 2 * nx * nf + 2 * nx + 2
    return {
        "factor": factor,
        "pass": int(backward + forward),
        "sweep": int(sweep),
        "parts": {k: int(v) for k, v in parts.items()},
        "nnz_A": nzA,
        "nnz_B": nzB,
    }


def flops_condensed(st: Structure, N: int) -> dict:
    """Floating-point operations of one condensed step (se23_mpc.c's condensing + the box QP).

    ``condense``: the structured Hessian recursion (per block row i: L_i B_i and
    B_i'L B_i; per block (i, j < i): E A_{j+1} and E B_j; per stage the cost-to-go
    L_i = Q + A'LA) and the gradient's forward / adjoint passes; ``qp``: one
    Cholesky factorisation of the (N nu)^2 Hessian and two triangular solves (a
    warm solve whose working set does not change; each change adds an update).
    Counts follow the generated code (structural zeros skipped)."""
    nx, nu = st.nx, st.nu
    nzA, nzB = _nz(st.A_kind), _nz(st.B_kind)
    L_B, Et_B = 2 * nx * nzB, 2 * nu * nzB
    At_x4, At_xn = 2 * nzA * nu, 2 * nzA * nx
    hessian = (
        N * (L_B + Et_B + nu * nu) + N * (N - 1) // 2 * (At_x4 + Et_B) + (N - 1) * (2 * At_xn + nx)
    )
    gradient = N * (2 * nzA + 2 * nzB + 2 * nx) + 2 * nx * nx
    nv = N * nu
    qp = nv**3 // 3 + 2 * nv * nv
    return {
        "condense": int(hessian + gradient),
        "qp": int(qp),
        "total": int(hessian + gradient + qp),
    }


def flops_riccati(st: Structure, N: int) -> dict:
    """Floating-point operations of one Riccati step: N stages of the factorisation and
    two passes (the unconstrained minimiser and one direction); no row held."""
    f = flops_per_stage(st)
    return {"factor": N * f["factor"], "pass": 2 * N * f["pass"],
            "total": N * (f["factor"] + 2 * f["pass"])}  # fmt: skip


def choose_solver(requested: str, st: Structure, N: int, n_rows: int = 0) -> str:
    """The QP solver of a generated step: ``requested`` unless it is "auto"; auto is
    "riccati" with state rows (the condensed box QP has none), else the solver of
    fewer flops by :func:`flops_condensed` / :func:`flops_riccati` (condensed on a tie:
    the older path)."""
    from se23gen import validate
    from se23gen.codegen_config import QP_SOLVERS

    validate.choice("qp.solver", requested, QP_SOLVERS)
    if requested != "auto":
        return requested
    if n_rows > 0:
        return "riccati"
    cheaper = flops_riccati(st, N)["total"] < flops_condensed(st, N)["total"]
    return "riccati" if cheaper else "condensed"


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


def _coef(kind: int, val: float, idx: int, arr: str) -> str:
    """The C factor of one nonzero, with its trailing ' * ' ('' for exactly 1)."""
    if kind == VAR:
        return f"{arr}[{idx}] * "
    if val == 1.0:
        return ""
    return f"((se23_real){c_real(val)}) * "


def _terms(kinds, vals, idxs, arr: str) -> list:
    return [
        (int(i), _coef(int(k), float(v), int(j), arr))
        for i, (k, v, j) in enumerate(zip(kinds, vals, idxs))
        if k != ZERO
    ]


def render_context(
    st: Structure,
    N: int,
    nc: int,
    ncN: int,
    *,
    prefix: str = "se23",
    banner: str = "",
    tv_cost: bool = True,
    max_active: int | None = None,
    method: str = "schur",
    max_handed: int | None = None,
    embedded: bool = False,
) -> dict:
    """The Jinja2 context of the OCP templates (see templates/se23_ocp.h.j2).

    ``embedded``: the solver of a generated MPC folder (``se23_ocp.h`` / ``.c``
    beside ``se23_mpc.c``, whose workspace holds the solver's: no create / free;
    the folder's ``se23_names.h`` gives ``se23_real`` and the status codes their
    prefixed names).  Else a standalone solver, ``{prefix}_ocp.h`` / ``.c``.

    ``method``: how the rows held as equalities (E) are imposed, "schur" (their
    Schur complement, the default; the twin's ``solve(method="schur")``) or
    "eliminate" (stage by stage inside the Riccati recursion, O(N) a pass; the
    twin's ``solve(method="eliminate")``).  Schur stays the default until the
    elimination's dependence test matches the Schur pivot test (see
    :mod:`se23gen.ocp_qp`: a numerically dependent shifted working set at N = 100
    costs the elimination 844 iterations, the Schur method 10).  ``max_handed``
    (eliminate): the capacity of the rows handed down to one stage, default
    min(max_active, nx + max(nc, ncN)) (more than nx rows on one state are
    dependent); more is SOLVER_FAILED."""
    if not isinstance(st, Structure):
        raise ConfigError("render.structure", "a Structure", st)
    for name, v, lo in (("N", N, 1), ("nc", nc, 0), ("ncN", ncN, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ConfigError(f"render.{name}", f"an integer >= {lo}", v)
    if not (isinstance(prefix, str) and prefix.isidentifier() and prefix.islower()):
        raise ConfigError("render.prefix", "a lower-case C identifier", prefix)
    ng = N * nc + ncN
    cap = min(ng, N * st.nu)
    if max_active is None:
        max_active = cap
    if isinstance(max_active, bool) or not isinstance(max_active, (int, np.integer)):
        raise ConfigError("render.max_active", "an integer >= 0", max_active)
    max_active = int(min(max(max_active, 0), cap))
    if method not in ("eliminate", "schur"):
        raise ConfigError("render.method", '"eliminate" | "schur"', method)
    nx, nu = st.nx, st.nu
    hcap = max(min(max_active, nx + max(nc, ncN)), 1)
    if max_handed is None:
        max_handed = hcap
    if isinstance(max_handed, bool) or not isinstance(max_handed, (int, np.integer)):
        raise ConfigError("render.max_handed", "an integer >= 1", max_handed)
    max_handed = int(max(max_handed, 1))
    Ak, Av, Ai = st.A_kind, st.A_val, st.A_idx
    Bk, Bv, Bi = st.B_kind, st.B_val, st.B_idx
    at_rows = [_terms(Ak[:, r], Av[:, r], Ai[:, r], "a") for r in range(nx)]  # column r of A
    a_rows = [_terms(Ak[i], Av[i], Ai[i], "a") for i in range(nx)]
    b_cols = [_terms(Bk[:, c], Bv[:, c], Bi[:, c], "bv") for c in range(nu)]
    b_rows = [_terms(Bk[i], Bv[i], Bi[i], "bv") for i in range(nx)]
    b_cols_abs = [_terms(Bk[:, c], np.abs(Bv[:, c]), Bi[:, c], "bva") for c in range(nu)]
    bconst = float(np.sum(np.where(Bk == CONST, Bv, 0.0) ** 2))
    return {
        "banner": banner,
        "prefix": prefix,
        "st": {
            "name": st.name,
            "nav": st.nav,
            "nbv": st.nbv,
            "at_rows": at_rows,
            "a_rows": a_rows,
            "b_cols": b_cols,
            "b_rows": b_rows,
            "b_cols_abs": b_cols_abs,
            "b_var": [(int(j)) for j in Bi[Bk == VAR]],
            "b_const_sq": c_real(bconst),
            "digest": st.digest(),
        },
        "N": int(N),
        "nx": nx,
        "nu": nu,
        "nc": int(nc),
        "ncN": int(ncN),
        "tv_cost": bool(tv_cost),
        "max_active": max_active,
        "method": method,
        "max_handed": max_handed,
        "embedded": bool(embedded),
        "header": "se23_ocp.h" if embedded else f"{prefix}_ocp.h",
    }


def _env(tdir: Path):
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(tdir)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        autoescape=False,
    )
    env.filters["c_real"] = c_real
    return env


def render(
    st: Structure,
    N: int,
    nc: int = 0,
    ncN: int = 0,
    *,
    prefix: str = "se23",
    banner: str | None = None,
    tv_cost: bool = True,
    max_active: int | None = None,
    method: str = "schur",
    max_handed: int | None = None,
    embedded: bool = False,
    templates=None,
) -> dict[str, str]:
    """{file name: text} of ``{prefix}_ocp.h``, ``{prefix}_ocp.c`` and ``se23_types.h``
    (``embedded``: ``se23_ocp.h`` and ``se23_ocp.c`` of an MPC folder, which has its
    own ``se23_types.h``; see :func:`render_context`).

    ``banner`` defaults to a do-not-edit line with the generator version and the
    sha256 of the inputs (structure, dimensions, options); no timestamp."""
    tdir = Path(templates) if templates is not None else template_dir()
    ctx = render_context(st, N, nc, ncN, prefix=prefix, banner="", tv_cost=tv_cost,
                         max_active=max_active, method=method, max_handed=max_handed,
                         embedded=embedded)  # fmt: skip
    if banner is None:
        key = json.dumps({k: v for k, v in ctx.items() if k != "banner"}, sort_keys=True)
        digest = hashlib.sha256(key.encode()).hexdigest()
        banner = (
            f"Generated by se23gen {__version__} (se23gen.ocp_codegen) from inputs "
            f"sha256:{digest}. DO NOT EDIT: change the inputs or templates/ and regenerate."
        )
    ctx["banner"] = banner
    env = _env(tdir)
    out = {}
    stem = "se23_ocp" if embedded else f"{prefix}_ocp"
    files = [(f"{stem}.h", "se23_ocp.h.j2"), (f"{stem}.c", "se23_ocp.c.j2")]
    if not embedded:
        files.append(("se23_types.h", "se23_types.h.j2"))
    for fname, tname in files:
        # se23_types.h as the OCP's sources spell it (se23_real, SE23_OK, ...): the OCP's
        # templates prefix their own names, the shared header keeps the default's (the
        # MPC folders' prefixed form needs their se23_names.h, which the OCP has not)
        tctx = {**ctx, "prefix": "se23"} if tname == "se23_types.h.j2" else ctx
        try:
            text = env.get_template(tname).render(**tctx)
        except Exception as exc:  # noqa: BLE001 - a template error names the template
            if type(exc).__name__ == "TemplateNotFound":
                raise Se23genError(f"ocp_codegen: template {tdir / tname} is missing") from exc
            raise
        out[fname] = text if text.endswith("\n") else text + "\n"
    return out
