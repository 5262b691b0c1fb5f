"""The compiled stage-wise OCP QP solver through ctypes: render, compile, load, call.

The C of :mod:`se23gen.ocp_codegen` (``{prefix}_ocp.{h,c}``) is rendered into a
directory with a small translation unit beside it (``helper.c``) that exports
sizeof and offsetof of every struct field the ctypes side touches, so nothing
here mirrors the C structs by hand; :func:`compile_so` builds both into a
shared library (gcc -O3 -std=c99 -Wall -Wextra -Werror -pedantic -fPIC
-shared) and :class:`COCP` is one solver and one workspace loaded from it.

Used by ``se23gen bench`` (the ``ocp_riccati`` row: :mod:`se23gen.bench.solvers`)
and by the OCP tests (``tests/ocp_c_harness.py``, ``tests/ocp_callgrind.py``).
Like :mod:`se23gen.runtime` it never imports Jinja2 unless it renders.
"""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import numpy as np

from se23gen import ocp_codegen as ocg
from se23gen import ocp_qp as oq
from se23gen.build import OPT_LEVEL

__all__ = ["COCP", "QP_FIELDS", "WARN_FLAGS", "WS_FIELDS", "compile_so", "compiler_cmd", "render"]

WARN_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]

QP_FIELDS = ("Av", "Bv", "b", "Q", "q", "R", "r", "P", "p", "x0", "lbu", "ubu", "C", "D",
             "lc", "uc", "z", "Z", "soft")  # fmt: skip
WS_FIELDS = ("ustate", "cstate", "E", "m", "warm", "u", "x", "s", "lam_u", "lam_c",
             "xb", "ub", "xd", "ud", "xf", "uf", "kdirty")  # fmt: skip

_HELPER = """#include "{pfx}_ocp.h"
#include <stddef.h>
size_t {pfx}_ocp_test_size(int which) {{
    return which == 0 ? sizeof({pfx}_ocp_qp) : sizeof({pfx}_ocp_workspace);
}}
size_t {pfx}_ocp_test_offset(int which, int field) {{
    static const size_t qp[] = {{ {qp_offsets} }};
    static const size_t ws[] = {{ {ws_offsets} }};
    return which == 0 ? qp[field] : ws[field];
}}
"""


def render(out_dir: Path, st: ocg.Structure, N: int, nc: int = 0, ncN: int = 0, **kw) -> Path:
    """Write {prefix}_ocp.{h,c}, se23_types.h and the layout helper into out_dir
    (``kw``: :func:`se23gen.ocp_codegen.render`'s options; ``banner`` defaults to
    "test")."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prefix = kw.get("prefix", "se23")
    files = ocg.render(st, N, nc, ncN, banner=kw.pop("banner", "test"), **kw)
    for name, text in files.items():
        (out_dir / name).write_text(text)
    helper = _HELPER.format(
        pfx=prefix,
        qp_offsets=", ".join(f"offsetof({prefix}_ocp_qp, {f})" for f in QP_FIELDS),
        ws_offsets=", ".join(f"offsetof({prefix}_ocp_workspace, {f})" for f in WS_FIELDS),
    )
    (out_dir / "helper.c").write_text(helper)
    return out_dir


def compiler_cmd(cc: str, real: str, src_dir: Path, extra=()) -> list[str]:
    """The compile command's head: ``cc`` at se23gen.build.OPT_LEVEL, the warning flags,
    the scalar type, -I."""
    return [cc, OPT_LEVEL, *WARN_FLAGS, f"-DSE23_REAL={real}", f"-I{src_dir}", *extra]


def compile_so(src_dir: Path, real="double", cc="gcc", prefix="se23", extra=()) -> Path:
    """Build ``lib{prefix}ocp_{cc}_{real}.so`` in ``src_dir`` from a :func:`render`."""
    src_dir = Path(src_dir)
    so = src_dir / f"lib{prefix}ocp_{cc}_{real}.so"
    cmd = compiler_cmd(cc, real, src_dir, ["-fPIC", "-shared", *extra])
    cmd += [str(src_dir / f"{prefix}_ocp.c"), str(src_dir / "helper.c"), "-o", str(so), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{res.stdout}{res.stderr}")
    return so


class COCP:
    """One compiled solver and one workspace, through ctypes.

    ``solve(qp)`` packs an :class:`se23gen.ocp_qp.OCPQP` into the C problem (A, B
    through the structure), runs ..._ocp_solve, and returns (u, x, status,
    iterations); ``state()`` reads the working set and multipliers back."""

    def __init__(self, so: Path, st: ocg.Structure, N, nc, ncN, *, real="double",
                 prefix="se23", tv_cost=True, max_active=None, method="eliminate"):  # fmt: skip
        self.lib = ctypes.CDLL(str(so))
        self.st, self.N, self.nc, self.ncN = st, N, nc, ncN
        self.nx, self.nu = st.nx, st.nu
        self.ng = N * nc + ncN
        self.tv_cost = tv_cost
        self.max_active = min(self.ng, N * st.nu) if max_active is None else max_active
        ctx = ocg.render_context(st, N, nc, ncN, max_active=self.max_active, method=method)
        #: the twin's method and capacities of this build (oq.solve(qp, **c.twin))
        self.method = method
        self.max_handed = ctx["max_handed"]
        self.twin = {"max_active": self.max_active, "method": method}
        if method == "eliminate":
            self.twin["max_handed"] = self.max_handed
        self.dtype = np.float32 if real == "float" else np.float64
        self.creal = ctypes.c_float if real == "float" else ctypes.c_double
        self.p = prefix
        lib = self.lib
        f = lambda name: getattr(lib, f"{prefix}_ocp_{name}")  # noqa: E731
        self._size = f("test_size")
        self._size.restype = ctypes.c_size_t
        self._size.argtypes = [ctypes.c_int]
        self._off = f("test_offset")
        self._off.restype = ctypes.c_size_t
        self._off.argtypes = [ctypes.c_int, ctypes.c_int]
        self._init = f("init")
        self._init.argtypes = [ctypes.c_void_p]
        self._shift = f("shift")
        self._shift.argtypes = [ctypes.c_void_p]
        self._solve = f("solve")
        self._solve.restype = ctypes.c_int
        vp = ctypes.c_void_p
        self._solve.argtypes = [vp, vp, vp, vp, ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
        self.qp_buf = ctypes.create_string_buffer(self._size(0))
        self.ws_buf = ctypes.create_string_buffer(self._size(1))
        self.qp_off = {n: self._off(0, i) for i, n in enumerate(QP_FIELDS)}
        self.ws_off = {n: self._off(1, i) for i, n in enumerate(WS_FIELDS)}
        self.init()

    # -- raw field access ----------------------------------------------------------------
    def _view(self, buf, off, dtype, count):
        return np.frombuffer(buf, dtype=dtype, count=count, offset=off)

    def qp_field(self, name, count, dtype=None):
        return self._view(self.qp_buf, self.qp_off[name], dtype or self.dtype, count)

    def ws_field(self, name, count, dtype=None):
        return self._view(self.ws_buf, self.ws_off[name], dtype or self.dtype, count)

    def init(self):
        self._init(self.ws_buf)

    def shift(self):
        self._shift(self.ws_buf)

    def load(self, qp: oq.OCPQP, *, check_structure=True):
        """Write qp into the C problem struct."""
        N, nx, nu, ng = self.N, self.nx, self.nu, self.ng
        if check_structure:
            Av, Bv = self.st.pack(qp.A, qp.B)
        else:  # unvalidated data: take the varying entries as they are
            Av = qp.A[:, self.st.A_kind == ocg.VAR][
                :, np.argsort(self.st.A_idx[self.st.A_kind == ocg.VAR])
            ]
            Bv = qp.B[:, self.st.B_kind == ocg.VAR][
                :, np.argsort(self.st.B_idx[self.st.B_kind == ocg.VAR])
            ]
        nav1, nbv1 = max(self.st.nav, 1), max(self.st.nbv, 1)
        z = lambda n: np.zeros(n)  # noqa: E731
        avp, bvp = z(N * nav1).reshape(N, nav1), z(N * nbv1).reshape(N, nbv1)
        avp[:, : self.st.nav] = Av
        bvp[:, : self.st.nbv] = Bv
        stage, C, D, lc, uc, soft, zz, ZZ = qp.rows()
        nq = N if self.tv_cost else 1
        vals = {
            "Av": avp, "Bv": bvp, "b": qp.b, "Q": qp.Q[:nq], "q": qp.q, "R": qp.R[:nq],
            "r": qp.r, "P": qp.P, "p": qp.p, "x0": qp.x0, "lbu": qp.lbu, "ubu": qp.ubu,
        }  # fmt: skip
        sizes = {"Av": N * nav1, "Bv": N * nbv1, "b": N * nx, "Q": nq * nx * nx, "q": N * nx,
                 "R": nq * nu * nu, "r": N * nu, "P": nx * nx, "p": nx, "x0": nx,
                 "lbu": N * nu, "ubu": N * nu}  # fmt: skip
        for name, v in vals.items():
            self.qp_field(name, sizes[name])[:] = np.asarray(v, float).reshape(-1)
        g1 = max(ng, 1)
        Cf = np.zeros(g1 * nx)
        Cf[: ng * nx] = C.reshape(-1)
        self.qp_field("C", g1 * nx)[:] = Cf
        ns1 = max(N * self.nc, 1)
        Df = np.zeros(ns1 * nu)
        Df[: N * self.nc * nu] = D[: N * self.nc].reshape(-1)
        self.qp_field("D", ns1 * nu)[:] = Df
        for name, v in (("lc", lc), ("uc", uc), ("z", zz), ("Z", ZZ)):
            a = np.zeros(g1)
            a[:ng] = v
            self.qp_field(name, g1)[:] = a
        s = np.zeros(g1, np.int8)
        s[:ng] = soft
        self.qp_field("soft", g1, np.int8)[:] = s

    def solve(self, qp: oq.OCPQP, max_iter=None, *, load=True, check_structure=True,
              null_x=False):  # fmt: skip
        """(u (N, nu), x (N+1, nx), status, iterations)."""
        if load:
            self.load(qp, check_structure=check_structure)
        N, nx, nu = self.N, self.nx, self.nu
        if max_iter is None:
            max_iter = oq.default_max_iter(N, nu, self.nc, self.ncN)
        u = np.full(N * nu, np.nan, dtype=self.dtype)
        x = np.full((N + 1) * nx, np.nan, dtype=self.dtype)
        it = ctypes.c_int(-1)
        status = self._solve(
            self.ws_buf, self.qp_buf, u.ctypes.data, None if null_x else x.ctypes.data,
            int(max_iter), ctypes.byref(it),
        )  # fmt: skip
        return (u.reshape(N, nu).astype(float), x.reshape(N + 1, nx).astype(float),
                int(status), int(it.value))  # fmt: skip

    def state(self) -> dict:
        N, nu, ng = self.N, self.nu, self.ng
        g1 = max(ng, 1)
        m = int(self.ws_field("m", 1, np.int32)[0])
        return {
            "ustate": self.ws_field("ustate", N * nu, np.int8).reshape(N, nu).copy(),
            "cstate": self.ws_field("cstate", g1, np.int8)[:ng].copy(),
            "E": [int(g) for g in self.ws_field("E", self.max_active + 1, np.int32)[:m]],
            "warm": bool(self.ws_field("warm", 1, np.int32)[0]),
            "u": self.ws_field("u", N * nu).reshape(N, nu).astype(float),
            "x": self.ws_field("x", (N + 1) * self.nx).reshape(N + 1, self.nx).astype(float),
            "s": self.ws_field("s", g1)[:ng].astype(float),
            "lam_u": self.ws_field("lam_u", N * nu).reshape(N, nu).astype(float),
            "lam_c": self.ws_field("lam_c", g1)[:ng].astype(float),
        }

    def working_set(self) -> oq.WorkingSet:
        s = self.state()
        return oq.WorkingSet(s["ustate"], s["cstate"], s["E"], s["u"], s["x"], s["warm"])
