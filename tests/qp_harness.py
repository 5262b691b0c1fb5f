"""Helpers of tests/test_qp.py (and the timing script): render and compile the QP
templates, call them through ctypes, and build seeded QP instances.

Not a test module (no ``test_`` prefix).  Everything is seeded.
"""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import jinja2
import numpy as np
from conftest import ARM_FLAGS, STRICT_FLAGS, have, in_ci  # noqa: F401 (re-exported)

ROOT = Path(__file__).resolve().parents[1]
TEMPLATES = ROOT / "templates"
WARN_FLAGS = STRICT_FLAGS

# A test-only translation unit compiled beside the solver: the workspace size
# for ctypes (the template exports only the se23_qp_* API).
_SIZEOF_C = """#include "se23_qp.h"
#include <stddef.h>
size_t se23_qp_test_sizeof(void) { return sizeof(se23_qp_workspace); }
"""


def render(out_dir: Path, n: int, banner: str = "test") -> Path:
    """Write se23_types.h, se23_qp.h, se23_qp.c (StrictUndefined) into out_dir."""
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATES)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
    )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ctx = {"banner": banner, "n": int(n)}
    (out_dir / "se23_types.h").write_text(env.get_template("se23_types.h.j2").render(banner=banner))
    (out_dir / "se23_qp.h").write_text(env.get_template("se23_qp.h.j2").render(**ctx))
    (out_dir / "se23_qp.c").write_text(env.get_template("se23_qp.c.j2").render(**ctx))
    (out_dir / "sizeof.c").write_text(_SIZEOF_C)
    return out_dir


def compiler_cmd(cc: str, src_dir: Path, real: str, extra=()) -> list[str]:
    return [
        cc,
        "-O2",
        *WARN_FLAGS,
        "-DSE23_NO_TIMER",
        f"-DSE23_REAL={real}",
        f"-I{src_dir}",
        *extra,
    ]


def compile_so(
    src_dir: Path, real: str = "double", cc: str = "gcc", name: str | None = None
) -> Path:
    """Build the solver (+ the sizeof helper) into a shared library; return its path."""
    src_dir = Path(src_dir)
    so = src_dir / (name or f"libse23qp_{cc}_{real}.so")
    cmd = compiler_cmd(cc, src_dir, real, ["-fPIC", "-shared"])
    cmd += [str(src_dir / "se23_qp.c"), str(src_dir / "sizeof.c"), "-o", str(so), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{res.stdout}{res.stderr}")
    return so


def compile_check(
    src_dir: Path, real: str, cc: str, extra=(), opt: str = "-O2"
) -> subprocess.CompletedProcess:
    """Compile se23_qp.c to an object with the pedantic warning flags (no link)."""
    src_dir = Path(src_dir)
    obj = src_dir / f"se23_qp_{cc}_{real}.o"
    cmd = compiler_cmd(cc, src_dir, real, [*extra, "-c"])
    cmd = [cmd[0], opt, *cmd[2:]] + [str(src_dir / "se23_qp.c"), "-o", str(obj)]
    return subprocess.run(cmd, capture_output=True, text=True)


def workspace_struct(n: int, creal) -> type:
    """A ctypes mirror of se23_qp_workspace (field order of se23_qp.h)."""
    return type(
        f"se23_qp_workspace_{n}",
        (ctypes.Structure,),
        {
            "_fields_": [
                ("L", creal * (n * n)),
                ("x", creal * n),
                ("dinv", creal * n),
                ("d", creal * n),
                ("r", creal * n),
                ("p", creal * n),
                ("c", creal * n),
                ("s", creal * n),
                ("perm", ctypes.c_int * n),
                ("state", ctypes.c_byte * n),
                ("m", ctypes.c_int),
                ("warm", ctypes.c_int),
            ]
        },
    )


class CQP:
    """The compiled solver through ctypes: one workspace, the three API calls.

    ``view`` reads the workspace fields (state, x, warm) through a ctypes
    mirror of the struct, whose size is checked against sizeof in C.
    """

    def __init__(self, so_path: Path, n: int, real: str = "double") -> None:
        self.path = Path(so_path)
        self.lib = ctypes.CDLL(str(so_path))
        self.n = n
        self.dtype = np.float32 if real == "float" else np.float64
        creal = ctypes.c_float if real == "float" else ctypes.c_double
        preal = ctypes.POINTER(creal)
        self.preal = preal
        lib = self.lib
        lib.se23_qp_test_sizeof.argtypes = []
        lib.se23_qp_test_sizeof.restype = ctypes.c_size_t
        lib.se23_qp_init.argtypes = [ctypes.c_void_p]
        lib.se23_qp_init.restype = None
        lib.se23_qp_shift.argtypes = [ctypes.c_void_p, ctypes.c_int]
        lib.se23_qp_shift.restype = None
        lib.se23_qp_solve.argtypes = [
            ctypes.c_void_p,
            preal,
            preal,
            preal,
            preal,
            preal,
            ctypes.c_int,
            ctypes.POINTER(ctypes.c_int),
        ]
        lib.se23_qp_solve.restype = ctypes.c_int
        size = int(lib.se23_qp_test_sizeof())
        self.Struct = workspace_struct(n, creal)
        self.struct_size_ok = ctypes.sizeof(self.Struct) == size
        self.ws = ctypes.create_string_buffer(size)
        self.init()

    @property
    def view(self):
        return self.Struct.from_buffer(self.ws)

    def state(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """(state, x, warm) as stored in the workspace."""
        v = self.view
        return np.array(v.state[:], dtype=np.int8), np.array(v.x[:]), bool(v.warm)

    def init(self) -> None:
        self.lib.se23_qp_init(self.ws)

    def shift(self, block: int) -> None:
        self.lib.se23_qp_shift(self.ws, int(block))

    def _arr(self, a, size):
        a = np.ascontiguousarray(np.asarray(a, dtype=self.dtype).reshape(-1))
        assert a.size == size
        return a

    def solve(self, H, g, lb, ub, max_iter: int | None = None, *, null_iterations=False):
        """(U, status, iterations); max_iter defaults to 10 n (SE23_QP_DEFAULT_MAX_ITER).

        ``null_iterations`` passes NULL for ``iterations`` (then -1 is returned)."""
        n = self.n
        Ha, ga, la, ua = (
            self._arr(H, n * n),
            self._arr(g, n),
            self._arr(lb, n),
            self._arr(ub, n),
        )
        U = np.full(n, np.nan, dtype=self.dtype)
        it = ctypes.c_int(-1)
        p = self.preal
        status = self.lib.se23_qp_solve(
            self.ws,
            Ha.ctypes.data_as(p),
            ga.ctypes.data_as(p),
            la.ctypes.data_as(p),
            ua.ctypes.data_as(p),
            U.ctypes.data_as(p),
            10 * n if max_iter is None else int(max_iter),
            None if null_iterations else ctypes.byref(it),
        )
        return U.astype(np.float64), int(status), int(it.value)


# --------------------------------------------------------------------------------------
# Instances
# --------------------------------------------------------------------------------------


def random_qp(
    rng: np.random.Generator,
    n: int,
    log_cond_m: float,
    log_scale: float,
    *,
    degenerate: bool = False,
):
    """(H, g, lb, ub, U_true) with a known solution and 10-60 % active bounds.

    H = D M D: M = Q diag(ev) Q' (Q random orthogonal, ev log-spaced over
    10^-log_cond_m .. 1) and D = diag(10^uniform(+-log_scale / 4)) (bad scaling,
    as the MPC weights give), so cond(H) <= 10^(log_cond_m + log_scale), and the
    Jacobi-scaled cond(H) is about cond(M).
    The solution is drawn first: a random 10-60 % of the variables sit on a
    random bound with a strictly complementary multiplier, the others inside;
    g = lam - H U_true.  ``degenerate``: all multipliers zero instead (U_true is
    the unconstrained minimiser, with bounds passing exactly through it).
    """
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = np.logspace(0.0, -log_cond_m, n)
    rng.shuffle(ev)
    M = (Q * ev) @ Q.T
    D = 10.0 ** rng.uniform(-log_scale / 4, log_scale / 4, n)  # cond(D)^2 <= 10^log_scale
    H = D[:, None] * M * D[None, :]
    H = 0.5 * (H + H.T)
    w = np.sqrt(ev.mean()) / D
    lb = -rng.uniform(0.5, 2.0, n) * w
    ub = rng.uniform(0.5, 2.0, n) * w
    n_act = min(max(int(round(rng.uniform(0.1, 0.6) * n)), 1), n - 1)
    act = np.zeros(n, dtype=bool)
    act[rng.permutation(n)[:n_act]] = True
    side = np.where(rng.random(n) < 0.5, -1, 1)
    U = lb + (ub - lb) * rng.uniform(0.05, 0.95, n)
    lo, up = act & (side < 0), act & (side > 0)
    U[lo], U[up] = lb[lo], ub[up]
    dH = np.diag(H)
    mag = dH * (ub - lb) * rng.uniform(0.01, 1.0, n)
    lam = np.where(lo, mag, np.where(up, -mag, 0.0))
    if degenerate:
        lam[:] = 0.0
    g = lam - H @ U
    return H, g, lb, ub, U


def closed_loop_flight(config, steps: int, *, offset=0.05, rotvec=0.1, velocity=0.0, period=5.0):
    """An SE23MPC flying a circle from a perturbed state: yields ``(controller, window)``
    after each of ``steps`` control steps (``controller.last_qp`` is that step's QP).

    The control model (no drag) is integrated with RK4 at the 2 ms control
    period; the initial state is the reference's first stage moved by
    ``offset`` m, rotated by ``rotvec`` rad and pushed by ``velocity`` m/s
    (fixed directions).
    """
    from se23gen import lie, reference
    from se23gen.controllers.mpc import SE23MPC
    from se23gen.model import QuadrotorParams, control_model_function

    params = QuadrotorParams()
    ref = reference.circle(radius=1.0, period=period, params=params)
    f = control_model_function()
    D0 = np.zeros((3, 3))
    c = SE23MPC(config, params)
    s0 = ref.stages(np.array([0.0]))[0]
    R0 = lie.so3_exp(rotvec * np.array([0.5, -0.3, 1.0])) @ s0[6:15].reshape(3, 3)
    x = np.concatenate(
        [
            s0[:3] + offset * np.array([0.6, 0.64, 0.48]),
            s0[3:6] + velocity * np.array([1.0, -1.0, 0.5]),
            R0.reshape(9),
        ]
    )
    dt = 0.002

    def rhs(x, u):
        return np.asarray(f(x, u, params.mass, D0, params.g)).reshape(15)

    for k in range(steps):
        t = k * dt
        W = ref.window(t, c.n_stages, c.window_step)
        u, _ = c.step(t, x, W)
        yield c, W
        k1 = rhs(x, u)
        k2 = rhs(x + 0.5 * dt * k1, u)
        k3 = rhs(x + 0.5 * dt * k2, u)
        k4 = rhs(x + dt * k3, u)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def closed_loop_qps(config, steps: int, **flight):
    """The QPs (H, g, lb, ub) of :func:`closed_loop_flight` (``last_qp`` of every step)."""
    qps = []
    for c, _ in closed_loop_flight(config, steps, **flight):
        q = c.last_qp
        qps.append((q["H"].copy(), q["g"].copy(), q["lb"].copy(), q["ub"].copy()))
    return qps


def kkt_check(H, g, lb, ub, U, rtol: float = 1e-9) -> dict:
    """Direct KKT residuals at U, Jacobi-scaled (d_i = sqrt(H_ii)), relative to
    scale = max_i (sum_j d_j |U_j| + |g_i| / d_i):

    ``stationarity``: max |grad_i| / d_i over the free components;
    ``wrong_sign``: max wrong-sign multiplier / d_i on the fixed ones (lam >= 0
    at lb, <= 0 at ub); ``violation``: max bound violation / (ub - lb).
    A component counts as fixed when within rtol (ub - lb) of a bound.
    """
    H = np.asarray(H, float)
    grad = H @ U + g
    d = np.sqrt(np.diag(H))
    span = np.maximum(ub - lb, 1e-300)
    at_lo = U <= lb + rtol * span
    at_up = (U >= ub - rtol * span) & ~at_lo
    free = ~(at_lo | at_up)
    scale = float(np.max(np.dot(d, np.abs(U)) + np.abs(g) / d))
    gs = grad / d / scale
    st = float(np.max(np.abs(gs[free]), initial=0.0))
    ws = float(max(np.max(-gs[at_lo], initial=0.0), np.max(gs[at_up], initial=0.0)))
    viol = float(np.max(np.maximum(lb - U, 0) / span + np.maximum(U - ub, 0) / span))
    return {"stationarity": st, "wrong_sign": ws, "violation": viol}
