"""Issue 11, the controllers: bad input never disables a controller, switches off a limit or
corrupts its state, in the generated C (CMPC, CLQR) and in the Python twins.

Cases (numbered as in the issue):
1. one absurd velocity sample (1e308, 1e6) is INVALID_INPUT and leaves no trace: later
   good samples give exactly what a controller that never saw it gives; the integral is
   clamped to integral_max; a failed step never advances it; 25 failures in a row reset
   the controller, which then recovers by itself (C: a failure-injected build);
2. a reference attitude R_r that is not a rotation is INVALID_INPUT (all C controllers
   and every Python one);
3. a reference thrust outside [thrust_min, thrust_max] is INVALID_INPUT with hover as
   the fallback; a reference built for another mass is refused where it enters
   (make_controller / make_c_controller / TVLQR) and by the C's window check;
9. wrapper corners: a non-finite / missing t right after construction, a closed
   controller, a complex state, the caller's gain array, lqr from another folder.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest
from conftest import folder_qp_source

from se23gen import build, codegen, reference, runtime, validate
from se23gen.controllers import RESET_AFTER_FAILS, make_controller
from se23gen.controllers import mpc as mpc_module
from se23gen.controllers.base import Status
from se23gen.controllers.common import fallback_input
from se23gen.controllers.lqr import TVLQR
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.model import QuadrotorParams
from se23gen.qp_reference import BoxQPResult

P = QuadrotorParams()
REF = reference.circle(params=P)
LO = np.array([P.thrust_min, *(-np.array(P.rate_max))])
HI = np.array([P.thrust_max, *P.rate_max])
HOVER = np.array([P.hover_thrust, 0.0, 0.0, 0.0])


def _within(u):
    return np.all(np.isfinite(u)) and np.all(u >= LO - 1e-12) and np.all(u <= HI + 1e-12)


def _make(kind: str):
    """A fresh controller by kind: C mpc / mpc-paper / lqr, Python mpc / lqr / pid / lqr-dare."""
    if kind == "c-mpc":
        return runtime.CMPC("mpc", params=P, dt=0.002)
    if kind == "c-mpc-paper":
        return runtime.CMPC("mpc-paper", params=P, dt=0.002)
    if kind == "c-lqr":
        return runtime.make_c_controller("lqr", REF, P, dt=0.002, duration=4.0)
    name = kind.removeprefix("py-")
    return make_controller(name, REF, P, dt=0.002, duration=4.0)


C_KINDS = ["c-mpc", "c-mpc-paper", "c-lqr"]
PY_KINDS = ["py-mpc", "py-lqr", "py-pid", "py-lqr-dare"]


def _sample(c, t, rng=None, err=0.02):
    W = REF.window(t, c.n_stages, c.window_step)
    s = W[0]
    x = np.zeros(18)
    rng = rng or np.random.default_rng(int(t * 1000))
    x[0:3] = s[0:3] + rng.normal(0, err, 3)
    x[3:6] = s[3:6] + rng.normal(0, err, 3)
    x[6:15] = (s[6:15].reshape(3, 3) @ so3_exp(rng.normal(0, err, 3))).reshape(9)
    x[15:18] = s[16:19]
    return x, W


# --------------------------------------------------------------------------------------
# 1. one absurd sample leaves no trace; the integral is bounded; failures recover
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["c-mpc", "c-lqr", "py-mpc", "py-lqr"])
@pytest.mark.parametrize("vx", [1e308, 1e6, 25.0])
def test_one_absurd_velocity_sample_leaves_no_trace(kind, vx):
    c, twin = _make(kind), _make(kind)
    steps = 40 if kind.startswith("py-mpc") else 200
    for k in range(steps):
        t = 1.0 + 0.002 * k
        x, W = _sample(c, t)
        if k == 5:
            bad = x.copy()
            bad[3] = vx
            u, info = c.step(t, bad, W)
            assert info.status == Status.INVALID_INPUT and _within(u)
            continue  # the twin never sees it
        u, info = c.step(t, x, W)
        u2, info2 = twin.step(t, x, W)
        assert info.status == info2.status == Status.OK, (k, info)
        np.testing.assert_allclose(u, u2, rtol=0, atol=1e-9)
    assert np.all(np.abs(c.xi_int) <= 2.0)
    np.testing.assert_allclose(c.xi_int, twin.xi_int, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["c-mpc", "c-lqr", "py-mpc", "py-lqr"])
def test_the_integral_is_clamped_to_integral_max(kind):
    """A plausible but persistent 10 m/s velocity error (within speed_max) for 1.2 s would
    wind the integral to 12 m; it stops at integral_max (2 m)."""
    c = _make(kind)
    steps = 600 if not kind.startswith("py-mpc") else 150
    dt = 1.2 / steps if kind.startswith("py-mpc") else 0.002
    if kind.startswith("py-mpc"):
        c.dt = dt  # integrate faster in the slow Python twin (the same clamp)
    peak = 0.0
    for k in range(steps):
        t = 1.0 + 0.002 * k
        x, W = _sample(c, t, err=0.0)
        x[3:6] = W[0, 3:6] + np.array([10.0, 0.0, 0.0])
        u, info = c.step(t, x, W)
        assert info.status in (Status.OK, Status.MAX_ITER) and _within(u)
        peak = max(peak, float(np.max(np.abs(c.xi_int))))
    assert peak == pytest.approx(2.0, abs=0.03)


def _fail_qp(*args, **kwargs):
    n = np.asarray(args[1]).size
    return BoxQPResult(np.full(n, np.nan), False, "NumericalError", 0, False, 0, 0.0)


def test_python_mpc_failed_steps_do_not_integrate_and_reset_after_a_run_of_failures(
    monkeypatch,
):
    c, twin = _make("py-mpc"), _make("py-mpc")
    for k in range(3):
        x, W = _sample(c, 1.0 + 0.002 * k)
        c.step(1.0 + 0.002 * k, x, W)
    assert np.any(c.xi_int != 0)
    before = c.xi_int.copy()
    monkeypatch.setattr(mpc_module, "solve_box_qp", _fail_qp)
    for _ in range(RESET_AFTER_FAILS - 1):
        u, info = c.step(2.0, *_sample(c, 2.0))
        assert info.status == Status.SOLVER_FAILED and _within(u)
        np.testing.assert_array_equal(c.xi_int, before)  # a failed step never integrates
    c.step(2.0, *_sample(c, 2.0))  # the 25th failure in a row: the controller resets
    assert c.auto_resets == 1 and np.all(c.xi_int == 0)
    monkeypatch.undo()
    for k in range(3):  # sane again: the same as a fresh controller
        t = 3.0 + 0.002 * k
        x, W = _sample(c, t)
        u, info = c.step(t, x, W)
        u2, _ = twin.step(t, x, W)
        assert info.status == Status.OK
        np.testing.assert_allclose(u, u2, rtol=0, atol=1e-9)


_FAIL_HOOKS = {
    "se23_qp.c": r"""
#include "se23_qp.h"
int mpc_test_fail = 0;
int mpc_test_qp_solve(mpc_qp_workspace* ws, const mpc_real* H, const mpc_real* g,
                       const mpc_real* lb, const mpc_real* ub, mpc_real* U, int max_iter,
                       int* iterations) {
  if (mpc_test_fail) {
    *iterations = 0;
    return MPC_SOLVER_FAILED;
  }
  return mpc_qp_solve(ws, H, g, lb, ub, U, max_iter, iterations);
}
""",
    "se23_ocp.c": r"""
#include "se23_ocp.h"
int mpc_test_fail = 0;
int mpc_test_ocp_solve(mpc_ocp_workspace* ws, const mpc_ocp_qp* qp, mpc_real* u, mpc_real* x,
                       int max_iter, int* iterations) {
  if (mpc_test_fail) {
    *iterations = 0;
    return MPC_SOLVER_FAILED;
  }
  return mpc_ocp_solve(ws, qp, u, x, max_iter, iterations);
}
""",
}


@pytest.fixture(scope="module")
def failing_c(tmp_path_factory):
    """The committed generated/mpc with its QP solve behind a switch (mpc_test_fail):
    se23_mpc.c compiled with -Dmpc_qp_solve=mpc_test_qp_solve (or mpc_ocp_solve of a
    "riccati" folder; its prefix: mpc), nothing else changed."""
    d = build.generated_root() / "mpc"
    out = tmp_path_factory.mktemp("failc")
    qp_src = folder_qp_source(d)
    solve = "mpc_qp_solve" if qp_src == "se23_qp.c" else "mpc_ocp_solve"
    (out / "hook.c").write_text(_FAIL_HOOKS[qp_src])
    flags = ["-O2", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fPIC"]
    flags += ["-DSE23_NO_TIMER", f"-I{d}"]
    objs = []
    for src, extra in (
        (d / "se23_mpc.c", [f"-D{solve}={solve.replace('mpc_', 'mpc_test_', 1)}"]),
        (d / qp_src, []),
        (d / "se23_model.c", []),
        (out / "hook.c", []),
    ):
        obj = out / (src.stem + ".o")
        subprocess.run(["gcc", *flags, *extra, "-c", str(src), "-o", str(obj)], check=True)
        objs.append(str(obj))
    so = out / "libfail.so"
    subprocess.run(["gcc", "-shared", "-o", str(so), *objs, "-lm"], check=True)
    lib = ctypes.CDLL(str(so))
    vp, Pd = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)
    lib.mpc_mpc_create.restype = vp
    lib.mpc_mpc_create.argtypes = []
    lib.mpc_mpc_free.argtypes = [vp]
    lib.mpc_mpc_step.restype = ctypes.c_int
    lib.mpc_mpc_step.argtypes = [vp, Pd, Pd, ctypes.c_double, Pd, Pd, vp]
    lib.mpc_mpc_get_integral.argtypes = [vp, Pd]
    return lib


def _c_step(lib, ws, x, W, u):
    P_ = ctypes.POINTER(ctypes.c_double)
    x = np.ascontiguousarray(x[:15])
    W = np.ascontiguousarray(W)
    return lib.mpc_mpc_step(
        ws, x.ctypes.data_as(P_), None, 0.002, W.ctypes.data_as(P_), u.ctypes.data_as(P_), None
    )


def _c_integral(lib, ws):
    out = np.zeros(3)
    lib.mpc_mpc_get_integral(ws, out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
    return out


def test_c_mpc_failed_steps_do_not_integrate_and_reset_after_a_run_of_failures(failing_c):
    lib = failing_c
    flag = ctypes.c_int.in_dll(lib, "mpc_test_fail")
    ws, twin = lib.mpc_mpc_create(), lib.mpc_mpc_create()
    u, u2 = np.zeros(4), np.zeros(4)
    c = runtime.CMPC("mpc", params=P, dt=0.002)  # only for n_stages / window_step
    try:
        for k in range(5):
            assert _c_step(lib, ws, *_sample(c, 1.0 + 0.002 * k), u) == 0
        flag.value = 1
        assert _c_step(lib, ws, *_sample(c, 1.01), u) == 3  # integrates the last good rate
        held = _c_integral(lib, ws)
        assert np.any(held != 0) and _within(u)
        for _ in range(RESET_AFTER_FAILS - 2):
            assert _c_step(lib, ws, *_sample(c, 1.01), u) == 3 and _within(u)
            np.testing.assert_array_equal(_c_integral(lib, ws), held)  # no integration
        assert _c_step(lib, ws, *_sample(c, 1.01), u) == 3  # the 25th: reset
        assert np.all(_c_integral(lib, ws) == 0)
        flag.value = 0
        for k in range(5):  # sane again: the same as a fresh workspace
            x, W = _sample(c, 2.0 + 0.002 * k)
            assert _c_step(lib, ws, x, W, u) == 0 and _c_step(lib, twin, x, W, u2) == 0
            np.testing.assert_allclose(u, u2, rtol=0, atol=1e-12)
    finally:
        lib.mpc_mpc_free(ws)
        lib.mpc_mpc_free(twin)


# --------------------------------------------------------------------------------------
# 2. R_r not a rotation; 3. f_r outside the thrust limits, another vehicle's reference
# --------------------------------------------------------------------------------------

BAD_R = {
    "shear": [1, 5, 0, 0, 1, 0, 0, 0, 1],
    "zero": [0] * 9,
    "2I": [2, 0, 0, 0, 2, 0, 0, 0, 2],
    "reflection": [1, 0, 0, 0, 1, 0, 0, 0, -1],
}


@pytest.mark.parametrize("kind", C_KINDS + PY_KINDS)
@pytest.mark.parametrize("bad", sorted(BAD_R))
def test_a_reference_attitude_that_is_not_a_rotation_is_invalid(kind, bad):
    c = _make(kind)
    x, W = _sample(c, 1.0, err=0.0)  # zero error: the controller would follow w_r
    W = W.copy()
    W[0, 16:19] = [0.0, 0.0, 3.0]  # a yaw-rate feed-forward the bad stage would pass on
    for rows in (slice(0, 1), slice(None)):
        Wb = W.copy()
        Wb[rows, 6:15] = BAD_R[bad]
        u, info = c.step(1.0, x, Wb)
        assert info.status == Status.INVALID_INPUT, (kind, bad, rows)
        assert _within(u)
    u, info = c.step(1.0, x, W)  # the controller is untouched
    assert info.status == Status.OK


@pytest.mark.parametrize("kind", C_KINDS + PY_KINDS)
@pytest.mark.parametrize("f_r", [1e18, P.thrust_max + 0.01, P.thrust_min - 0.01, 0.0, -5.0])
def test_a_reference_thrust_outside_the_limits_is_invalid_and_falls_back_to_hover(kind, f_r):
    c = _make(kind)
    x, W = _sample(c, 1.0)
    Wb = W.copy()
    Wb[0, 15] = f_r
    u, info = c.step(1.0, x, Wb)
    assert info.status == Status.INVALID_INPUT
    np.testing.assert_allclose(u, HOVER, rtol=0, atol=1e-12)  # never 24 N or 0.5 N
    np.testing.assert_allclose(fallback_input(Wb, P), HOVER)


def test_a_reference_for_another_mass_is_refused_where_it_enters():
    heavy = P.replace(mass=2.0, thrust_max=40.0)
    one_kg = reference.circle()  # the factory's default vehicle: 1 kg
    for name in ("mpc", "lqr", "pid", "mpc-paper"):
        with pytest.raises(ConfigError, match="reference built for the controller's vehicle"):
            make_controller(name, one_kg, heavy, dt=0.002, duration=1.0)
    with pytest.raises(ConfigError, match="reference built for"):
        TVLQR(one_kg, heavy, 0.002, duration=1.0)
    for name in ("mpc", "lqr"):
        with pytest.raises(ConfigError, match="reference built for"):
            runtime.make_c_controller(name, one_kg, heavy, dt=0.002, duration=1.0)


@pytest.mark.parametrize("kind", ["c-mpc", "c-mpc-paper", "py-mpc"])
def test_a_window_for_another_mass_is_invalid_in_the_step(kind):
    """The MPC window's thrust against the controller's mass (thrust_mass_tol = 25 %): a
    2 kg vehicle's circle into a 1 kg controller is INVALID_INPUT; 10 % off is flown."""
    c = _make(kind)
    for mass, want in ((2.0, Status.INVALID_INPUT), (0.7, Status.INVALID_INPUT)):
        other = reference.circle(params=P.replace(mass=mass))
        W = other.window(1.0, c.n_stages, c.window_step)
        x, _ = _sample(c, 1.0)
        assert c.step(1.0, x, W)[1].status == want, mass
    other = reference.circle(params=P.replace(mass=1.1))
    W = other.window(1.0, c.n_stages, c.window_step)
    assert c.step(1.0, _sample(c, 1.0)[0], W)[1].status == Status.OK


# --------------------------------------------------------------------------------------
# 9. wrapper corners
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", C_KINDS)
@pytest.mark.parametrize("t", [float("nan"), float("inf"), None, "1.0", True])
def test_a_bad_time_right_after_construction_is_invalid(kind, t):
    c = _make(kind)
    x, W = _sample(c, 1.0)
    u, info = c.step(t, x, W)
    assert info.status == Status.INVALID_INPUT and _within(u)
    assert c.step(1.0, x, W)[1].status == Status.OK  # and it changed nothing


@pytest.mark.parametrize("kind", C_KINDS)
def test_a_closed_controller_raises_instead_of_answering(kind):
    c = _make(kind)
    x, W = _sample(c, 1.0)
    assert c.step(1.0, x, W)[1].status == Status.OK
    c.close()
    c.close()  # twice is fine
    assert c.closed
    for call in (
        lambda: c.step(1.002, x, W),
        c.reset,
        lambda: c.xi_int,
        lambda: setattr(c, "freeze_integral", True),
    ):
        with pytest.raises(runtime.ClosedError, match="closed"):
            call()
    if isinstance(c, runtime.CMPC):
        with pytest.raises(runtime.ClosedError):
            c.step_raw(x[:15], None, 0.002, W)


@pytest.mark.parametrize("kind", C_KINDS)
def test_a_complex_state_or_window_is_refused_not_truncated(kind):
    c = _make(kind)
    x, W = _sample(c, 1.0)
    for xs, Ws in ((x + 0j, W), (x, W + 0j), (x + 1e-3j, W)):
        u, info = c.step(1.0, xs, Ws)
        assert info.status == Status.INVALID_INPUT and _within(u)
    if isinstance(c, runtime.CMPC):
        with pytest.raises(runtime.InputError, match="real"):
            c.step_raw(list(x[:15] + 0j), None, 0.002, W)


def test_clqr_copies_the_callers_gain_table():
    tv = TVLQR(REF, P, 0.002, duration=1.0)
    G = tv.gains.copy()
    c = runtime.CLQR(G, t0=tv.t0, dt=tv.dt, c1=tv.c1, params=P)
    x, W = _sample(c, 0.5)
    u0, _ = c.step(0.5, x, W)
    G[:] = 1e6  # the caller reuses its array
    c.reset()
    u1, _ = c.step(0.5, x, W)
    np.testing.assert_array_equal(u0, u1)
    assert not c.gains.flags.writeable
    with pytest.raises(runtime.InputError, match="real"):
        runtime.CLQR(G + 0j, params=P)


def test_make_c_controller_lqr_takes_another_vehicles_generated_folder(tmp_path):
    """Like the mpc path: ``directory=`` points the LQR at any generated folder; its baked
    params then are the ones the flight's params must equal."""
    heavy = P.replace(mass=1.2)
    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    cfg = codegen.CodegenConfig(name="heavy", mpc=cfg.mpc, params=heavy, qp=cfg.qp)
    d = tmp_path / "heavy"
    codegen.generate(cfg, d)
    ref = reference.circle(params=heavy)
    c = runtime.make_c_controller("lqr", ref, heavy, dt=0.002, duration=1.0, directory=d)
    assert isinstance(c, runtime.CLQR) and c.params == heavy
    W = ref.window(0.5, 1, 0.002)
    x = np.concatenate([W[0, 0:15], W[0, 16:19]])
    assert c.step(0.5, x, W)[1].status == Status.OK
    with pytest.raises(ConfigError, match="make codegen"):
        runtime.make_c_controller("lqr", REF, P, dt=0.002, duration=1.0, directory=d)
    m = runtime.make_c_controller("mpc", ref, heavy, dt=0.002, directory=d)
    assert m.params == heavy
    shutil.rmtree(d)


@pytest.mark.parametrize("bad", [True, "1", None, 1 + 0j, float("nan"), float("inf"), 10**400])
def test_validate_is_finite_real_is_the_rule_of_number(bad):
    """The predicate of the real-time path refuses what validate.number refuses
    (a huge int too, instead of an OverflowError out of a step)."""
    assert not validate.is_finite_real(bad)
    with pytest.raises(ConfigError, match="x"):
        validate.number("x", bad)
    assert validate.is_finite_real(np.float32(2.5)) and validate.is_finite_real(3)
    assert validate.is_number(float("nan")) and not validate.is_number(np.bool_(True))


def test_validate_positive_and_one_of_name_the_field_and_the_range():
    assert validate.positive("dt", 0.1, 0.1) == 0.1
    with pytest.raises(ConfigError, match=r"dt = 0\.0 is invalid: allowed > 0 s \(finite\)"):
        validate.positive("dt", 0.0, unit="s")
    with pytest.raises(ConfigError, match=r"h = 2 is invalid: allowed \(0\.0, 1\] s"):
        validate.positive("h", 2, 1, unit="s")
    with pytest.raises(ConfigError, match=r"h = 1 is invalid: allowed \(0\.0, 1\) s"):
        validate.positive("h", 1, 1, hi_open=True, unit="s")
    assert validate.one_of("scenario", "paper", ("paper", "realistic")) == "paper"
    for bad in ("Paper", ["paper"], None):
        with pytest.raises(ConfigError, match=r"scenario = .* allowed one of paper, realistic"):
            validate.one_of("scenario", bad, {"paper": 1, "realistic": 2})


@pytest.mark.parametrize("kind", ["c", "py"])
def test_a_drag_aware_window_passes_the_mass_check_of_a_model_that_carries_drag(kind):
    """mpc-preview models the rotor drag (model_drag): its one-second window of the
    drag-aware aggressive circle carries 1-2 N of drag in f_r R_r e3, which the check's
    force balance subtracts (C: R_r D R_r' v_r baked; Python: common.window_mass_plausible
    with the model's D), so the window is flown; the same window for a 2 kg vehicle is
    still INVALID_INPUT."""
    from se23gen.sim.runner import WindowSampler

    if kind == "c":
        c = runtime.CMPC("mpc-preview", params=P, dt=0.002)
    else:
        c = make_controller("mpc-preview", REF, P, dt=0.002, duration=2.0)
    t = 1.0

    def status(params, drag_aware):
        ref = reference.named("circle-fast", params, 3.0, drag_aware=drag_aware)
        W = WindowSampler.of(ref, c)(t)
        s = W[0]
        x = np.zeros(18)
        x[0:15], x[15:18] = s[0:15], s[16:19]
        return c.step(t, x, W)[1].status

    assert status(P, True) == Status.OK
    assert status(P.replace(mass=2.0, thrust_max=40.0), True) == Status.INVALID_INPUT


def test_the_c_and_python_mass_checks_agree_on_drag_free_and_drag_aware_windows():
    """The C window check is the twin of common.window_mass_plausible with the model's D:
    both controllers judge the same windows alike, at speeds where the drag decides."""
    from se23gen.sim.runner import WindowSampler

    cc = runtime.CMPC("mpc-preview", params=P, dt=0.002)
    pc = make_controller("mpc-preview", REF, P, dt=0.002, duration=2.0)
    seen = set()
    for drag_aware in (False, True):
        for mass in (0.78, 0.8, 0.85, 1.0, 1.2, 1.3):
            ref = reference.named("circle-fast", P.replace(mass=mass), 3.0, drag_aware=drag_aware)
            W = WindowSampler.of(ref, cc)(1.0)
            x = np.zeros(18)
            x[0:15], x[15:18] = W[0][0:15], W[0][16:19]
            a, b = cc.step(1.0, x, W)[1].status, pc.step(1.0, x, W)[1].status
            assert a == b, (drag_aware, mass, a, b)
            seen.add(a)
    assert seen == {Status.OK, Status.INVALID_INPUT}  # both sides of the tolerance met
