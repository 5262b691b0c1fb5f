"""The ctypes runtime (se23gen.runtime) over the committed generated/ libraries:
C step vs the Python MPC, closed loop vs the Python backend, bad inputs, the LQR law,
missing / stale libraries and parameter checks."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from se23gen import build, codegen_config, reference, runs, runtime
from se23gen.build import GeneratedCodeError
from se23gen.controllers import make_controller
from se23gen.controllers.base import Status
from se23gen.controllers.lqr import TVLQR
from se23gen.controllers.mpc import SE23MPC
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.model import QuadrotorParams

PARAMS = QuadrotorParams()
SPAN = np.array([PARAMS.thrust_max - PARAMS.thrust_min, *(2 * np.array(PARAMS.rate_max))])
LO = np.array([PARAMS.thrust_min, *(-np.array(PARAMS.rate_max))])
HI = np.array([PARAMS.thrust_max, *PARAMS.rate_max])


@pytest.fixture(scope="module")
def cmpc():
    return {name: runtime.CMPC(name, params=PARAMS, dt=0.002) for name in ("mpc", "mpc-paper")}


def _perturbed(rng, stage, pos, vel, att):
    x = np.zeros(18)
    x[0:3] = stage[0:3] + rng.normal(0, pos, 3)
    x[3:6] = stage[3:6] + rng.normal(0, vel, 3)
    x[6:15] = (stage[6:15].reshape(3, 3) @ so3_exp(rng.normal(0, att, 3))).reshape(9)
    x[15:18] = stage[16:19] + rng.normal(0, 0.1, 3)
    return x


def _within_limits(u):
    return np.all(np.isfinite(u)) and np.all(u >= LO - 1e-12) and np.all(u <= HI + 1e-12)


# --------------------------------------------------------------------------------------
# The step against the Python reference
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mpc", "mpc-paper"])
def test_c_step_equals_the_tight_python_mpc(cmpc, name):
    c = cmpc[name]
    cfg = codegen_config.load_config(codegen_config.CONFIG_DIR / f"{name}.toml")
    py = SE23MPC(cfg.mpc.replace(tight=True), PARAMS, 0.002, name=name)
    rng = np.random.default_rng(2024)
    refs = [reference.circle(params=PARAMS), reference.lemniscate(params=PARAMS)]
    worst, active = 0.0, 0
    for trial in range(60):
        ref = refs[trial % 2]
        t = float(rng.uniform(0, 20))
        W = ref.window(t, c.n_stages, c.window_step)
        scale = (0.02, 0.2, 1.0)[trial % 3]  # small, medium, large errors (bounds active)
        x = _perturbed(rng, W[0], scale, 2 * scale, scale)
        c.reset()
        py.reset()
        for k in range(2):  # a cold and a warm-started step (same integral in both)
            uc, ic = c.step(t + 0.002 * k, x, W)
            up, ip = py.step(t + 0.002 * k, x, W)
            assert ic.status == Status.OK and ip.status == Status.OK
            assert _within_limits(uc)
            worst = max(worst, float(np.max(np.abs(uc - up) / SPAN)))
            q, pq = c.last_qp(), py.last_qp
            assert np.max(np.abs(q["H"] - pq["H"])) <= 1e-10 * np.max(np.abs(pq["H"]))
            assert np.max(np.abs(q["g"] - pq["g"])) <= 1e-10 * max(np.max(np.abs(pq["g"])), 1e-12)
            np.testing.assert_allclose(q["lb"], pq["lb"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(q["ub"], pq["ub"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(q["xi0"], pq["xi0"], rtol=0, atol=1e-12)
            U = py.last_result.U
            active += bool(np.any(U <= pq["lb"] + 1e-9) or np.any(U >= pq["ub"] - 1e-9))
    assert worst <= 1e-6
    assert active >= 10  # the comparison covers QPs with active bounds


def test_integral_state_and_freeze_follow_the_python_mpc(cmpc):
    c = cmpc["mpc"]
    py = make_controller("mpc", None, PARAMS, dt=0.002)
    ref = reference.circle(params=PARAMS)
    rng = np.random.default_rng(1)
    c.reset()
    py.reset()
    c.freeze_integral = False
    for k in range(6):
        t = 0.002 * k
        W = ref.window(t, c.n_stages, c.window_step)
        x = _perturbed(rng, W[0], 0.05, 0.05, 0.05)
        if k == 3:
            c.freeze_integral = py.freeze_integral = True
        uc, _ = c.step(t, x, W)
        up, _ = py.step(t, x, W)
        np.testing.assert_allclose(uc, up, rtol=0, atol=1e-9)
    np.testing.assert_allclose(c.xi_int, py.xi_int, rtol=1e-12, atol=1e-15)
    assert np.any(c.xi_int != 0)
    c.freeze_integral = False
    c.reset()
    assert np.all(c.xi_int == 0)


def test_conditional_integration_band_follows_the_python_mpc(cmpc):
    """Outside integral_band the C integral holds, as the Python twin's does."""
    c = cmpc["mpc"]
    py = make_controller("mpc", None, PARAMS, dt=0.002)
    band = py.config.integral_band
    ref = reference.circle(params=PARAMS)
    c.reset()
    py.reset()
    c.freeze_integral = False
    offsets = [1.5 * band, 1.5 * band, 0.5 * band, 2.0 * band, 0.3 * band, 0.3 * band]
    held, c_hist, py_hist = [], [], []
    for k, off in enumerate(offsets):
        t = 0.002 * k
        W = ref.window(t, c.n_stages, c.window_step)
        x = np.zeros(18)
        x[0:3] = W[0, 0:3] + np.array([off, 0.0, 0.0])
        x[3:6], x[6:15], x[15:18] = W[0, 3:6], W[0, 6:15], W[0, 16:19]
        before = c.xi_int.copy()
        c.step(t, x, W)
        py.step(t, x, W)
        held.append(bool(np.all(c.xi_int == before)))
        c_hist.append(c.xi_int.copy())
        py_hist.append(py.xi_int.copy())
    # the C applies step k's rate over the next elapsed time, the Python at the end of
    # step k: both solve step k + 1 with the same integral
    for k in range(len(offsets) - 1):
        np.testing.assert_allclose(c_hist[k + 1], py_hist[k], rtol=1e-12, atol=1e-15)
    # so the C integral moves only after the in-band steps 2 and 4
    assert held[:3] == [True, True, True] and not held[3] and held[4] is True and not held[5]
    c.reset()


def test_the_c_integral_leak_follows_the_python_mpc(tmp_path):
    """mpc with integral_leak = 0.5: outside the band the C integral decays as the Python
    twin's does (1 - leak dt a step), inside it integrates; both hold it when frozen."""
    import dataclasses

    from se23gen import codegen

    cfg = codegen_config.load_config(codegen_config.CONFIG_DIR / "mpc.toml")
    cfg = dataclasses.replace(cfg, name="t-mpc-leak", mpc=cfg.mpc.replace(integral_leak=0.5))
    codegen.generate(cfg, tmp_path / cfg.name)
    c = runtime.CMPC(directory=tmp_path / cfg.name, params=PARAMS, dt=0.002)
    py = SE23MPC(cfg.mpc, PARAMS, 0.002)
    band = cfg.mpc.integral_band
    ref = reference.circle(params=PARAMS)
    offsets = [0.5 * band, 0.5 * band, 2.0 * band, 2.0 * band, 2.0 * band, 2.0 * band]
    c_hist, py_hist = [], []
    for k, off in enumerate(offsets):
        t = 0.002 * k
        c.freeze_integral = py.freeze_integral = k == 4  # step 4 holds in both
        W = ref.window(t, c.n_stages, c.window_step)
        x = np.zeros(18)
        x[0:3] = W[0, 0:3] + np.array([off, 0.0, 0.0])
        x[3:6], x[6:15], x[15:18] = W[0, 3:6], W[0, 6:15], W[0, 16:19]
        c.step(t, x, W)
        py.step(t, x, W)
        c_hist.append(c.xi_int.copy())
        py_hist.append(py.xi_int.copy())
    # the C applies step k's rate over the next elapsed time, the Python at the end of step k
    for k in range(len(offsets) - 1):
        np.testing.assert_allclose(c_hist[k + 1], py_hist[k], rtol=1e-12, atol=1e-15)
    assert np.linalg.norm(py_hist[1]) > 0
    np.testing.assert_allclose(py_hist[2], (1 - 0.5 * 0.002) * py_hist[1], rtol=1e-14)
    np.testing.assert_array_equal(py_hist[4], py_hist[3])  # frozen
    np.testing.assert_allclose(py_hist[5], (1 - 0.5 * 0.002) * py_hist[4], rtol=1e-14)


def test_the_hot_step_equals_the_checked_call_and_leaves_its_argtypes(cmpc):
    """step's handle without argtypes (runtime._hot_handle) gives what the argtypes call
    gives (step_raw, the same workspace state: two fresh controllers), with 18 and 15
    states; the library's own handle keeps its argtypes for every other caller."""
    ref = reference.circle(params=PARAMS)
    a = runtime.CMPC("mpc", params=PARAMS, dt=0.002)
    b = runtime.CMPC("mpc", params=PARAMS, dt=0.002)
    assert a._hot_step.argtypes is None and a._lib.mpc_step.argtypes is not None
    rng = np.random.default_rng(11)
    for k in range(6):
        t = 0.002 * k
        W = ref.window(t, a.n_stages, a.window_step)
        x = _perturbed(rng, W[0], 0.05, 0.05, 0.05)
        if k % 2:
            ua, ia = a.step(t, x[:15], W)
            ub, ib = b.step_raw(x[:15], None, 0.002, W)
        else:
            ua, ia = a.step(t, x, W)
            ub, ib = b.step_raw(x[:15], x[15:], 0.002, W)
        assert ia.status == ib.status == Status.OK and ia.iterations == ib.iterations
        np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(a.xi_int, b.xi_int)
    assert np.any(a.xi_int != 0)
    a.close()
    b.close()


def test_step_raw_integrates_over_the_elapsed_time(cmpc):
    """step_raw's dt is the elapsed time: equal to a Python MPC whose period is that dt."""
    c = cmpc["mpc"]
    cfg = codegen_config.load_config(codegen_config.CONFIG_DIR / "mpc.toml")
    py = SE23MPC(cfg.mpc, PARAMS, 0.006)
    ref = reference.circle(params=PARAMS)
    rng = np.random.default_rng(4)
    c.reset()
    for k in range(5):
        t = 0.006 * k
        W = ref.window(t, c.n_stages, c.window_step)
        x = _perturbed(rng, W[0], 0.05, 0.05, 0.05)
        before = py.xi_int.copy()  # C integrates at the start of a step, Python at the end
        uc, ic = c.step_raw(x[:15], x[15:18], 0.006 if k else 123.0, W)  # first: ignored
        up, _ = py.step(t, x, W)
        assert ic.status == Status.OK
        np.testing.assert_allclose(uc, up, rtol=0, atol=1e-9)
        np.testing.assert_allclose(c.xi_int, before, rtol=1e-12, atol=1e-15)
    assert np.all(c.xi_int != 0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mpc-paper", "mpc", "lqr"])
def test_closed_loop_c_backend_reproduces_the_python_trajectory(name):
    rc = runs.run_named(name, "circle", "paper", 3.0, 0, backend="c")
    rp = runs.run_named(name, "circle", "paper", 3.0, 0, backend="python")
    assert rc.backend == "c" and not rc.diverged and len(rc) == len(rp)
    assert np.max(np.abs(rc.state[:, 0:3] - rp.state[:, 0:3])) < 1e-6
    assert np.all(rc.status == 0)
    assert rc.metrics()["bound_violations"] == 0


# --------------------------------------------------------------------------------------
# Bad inputs
# --------------------------------------------------------------------------------------


def _good(c, t=1.0):
    ref = reference.circle(params=PARAMS)
    W = ref.window(t, c.n_stages, c.window_step)
    x = _perturbed(np.random.default_rng(3), W[0], 0.05, 0.05, 0.05)
    return x, W


def test_bad_inputs_give_invalid_input_and_a_safe_u(cmpc):
    c = cmpc["mpc"]
    x, W = _good(c)
    c.reset()
    u_ref, info = c.step(1.0, x, W)
    assert info.status == Status.OK
    fallback = np.clip(W[0, 15:19], LO, HI)
    R_bad = x.copy()
    R_bad[6:15] *= 1.01
    reflect = x.copy()
    reflect[6:15] = -reflect[6:15]
    cases = {
        "nan state": np.r_[np.nan, x[1:]],
        "inf velocity": np.r_[x[:3], np.inf, x[4:]],
        "nan rates": np.r_[x[:15], np.nan, 0.0, 0.0],
        "not orthonormal": R_bad,
        "reflection": reflect,
    }
    for label, xb in cases.items():
        c.reset()
        u, info = c.step(1.0, xb, W)
        assert info.status == Status.INVALID_INPUT, label
        np.testing.assert_allclose(u, fallback, rtol=0, atol=0, err_msg=label)
    Wn = W.copy()
    Wn[4, 7] = np.nan
    u, info = c.step(1.0, x, Wn)
    assert info.status == Status.INVALID_INPUT and np.array_equal(u, fallback)
    Wf = W.copy()
    Wf[:, 15] = np.nan  # no usable reference input either: hover
    u, info = c.step(1.0, x, Wf)
    assert info.status == Status.INVALID_INPUT
    np.testing.assert_allclose(u, [PARAMS.hover_thrust, 0, 0, 0])
    # an invalid step leaves the workspace untouched: the next step is a fresh one
    c.reset()
    c.step(1.0, np.r_[np.nan, x[1:]], W)
    u, info = c.step(1.002, x, W)
    assert info.status == Status.OK and np.array_equal(u, u_ref)


def test_bad_elapsed_times_and_sizes_through_step_raw(cmpc):
    c = cmpc["mpc"]
    x, W = _good(c)
    c.reset()
    assert c.step_raw(x[:15], x[15:18], 0.0, W)[1].status == Status.OK
    for dt in (-1e-3, float("nan"), float("inf"), 10.0):
        u, info = c.step_raw(x[:15], x[15:18], dt, W)
        assert info.status == Status.INVALID_INPUT and _within_limits(u), dt
    u, info = c.step_raw(x[:15], None, 0.002, W)  # no gyro: rates NULL
    assert info.status == Status.OK and _within_limits(u)
    with pytest.raises(runtime.InputError, match="state"):
        c.step_raw(x[:14], None, 0.0, W)
    with pytest.raises(runtime.InputError, match="window"):
        c.step_raw(x[:15], None, 0.0, W[:-1])
    with pytest.raises(runtime.InputError, match="dtype"):
        c.step_raw(x[:15].astype(np.float32), None, 0.0, W)
    with pytest.raises(runtime.InputError, match="rates"):
        c.step_raw(x[:15], x[15:17], 0.0, W)
    with pytest.raises(runtime.InputError, match="dt"):
        c.step_raw(x[:15], None, "soon", W)


def test_controller_interface_never_raises_on_malformed_arrays(cmpc):
    c = cmpc["mpc-paper"]
    x, W = _good(c)
    for state, window in [
        (x[:10], W),
        (x, W[:3]),
        (x, W[:, :10]),
        ("state", W),
        (x, None),
        (np.array(["a"] * 18), W),
    ]:
        u, info = c.step(0.0, state, window)
        assert info.status == Status.INVALID_INPUT and _within_limits(u)
    u, info = c.step(float("nan"), x, W)
    assert info.status == Status.INVALID_INPUT  # t not finite: the elapsed time is not
    c.reset()
    u, info = c.step(0.0, x[:15], np.vstack([W, W[-1:]]))  # 15-state, extra stage: fine
    assert info.status == Status.OK and _within_limits(u)


def test_extreme_states_are_refused_with_finite_limited_inputs(cmpc):
    """Implausible states (|p| > position_max, |v| > speed_max) are INVALID_INPUT (issue 11)."""
    c = cmpc["mpc"]
    x, W = _good(c)
    for xb in (np.r_[1e300, x[1:]], np.r_[x[:3], 1e150, x[4:]], np.r_[x[:3], -1e8, x[4:]]):
        c.reset()
        u, info = c.step(1.0, xb, W)
        assert info.status == Status.INVALID_INPUT
        assert _within_limits(u)


# --------------------------------------------------------------------------------------
# The LQR gain-table law
# --------------------------------------------------------------------------------------


def test_c_lqr_equals_the_python_tvlqr():
    ref = reference.lemniscate(params=PARAMS)
    tv = TVLQR(ref, PARAMS, 0.002, duration=2.0)
    c = runtime.make_c_controller("lqr", ref, PARAMS, dt=0.002, duration=2.0)
    assert isinstance(c, runtime.CLQR) and c.n_stages == 1 and c.window_step == 0.002
    rng = np.random.default_rng(9)
    tv.reset()
    c.reset()
    for k in range(40):
        t = 0.002 * k
        W = ref.window(t, 1, 0.002)
        x = _perturbed(rng, W[0], 0.3, 0.3, 0.5)
        if k == 30:
            c.freeze_integral = tv.freeze_integral = True
        uc, ic = c.step(t, x, W)
        up, ip = tv.step(t, x, W)
        assert ic.status == Status.OK
        np.testing.assert_allclose(uc, up, rtol=0, atol=1e-9)
    np.testing.assert_allclose(c.xi_int, tv.xi_int, rtol=1e-12, atol=1e-15)
    assert np.any(c.xi_int != 0)
    u, info = c.step(100.0, x, W)  # past the table: its last gain
    assert info.status == Status.OK and _within_limits(u)
    np.testing.assert_allclose(u, tv.step(100.0, x, W)[0], rtol=0, atol=1e-9)
    u, info = c.step(float("inf"), x, W)
    assert info.status == Status.INVALID_INPUT and _within_limits(u)
    u, info = c.step(0.0, np.r_[np.nan, x[1:]], W)
    assert info.status == Status.INVALID_INPUT and _within_limits(u)
    with pytest.raises(runtime.InputError):
        runtime.CLQR(np.zeros((3, 4, 7)))
    with pytest.raises(ConfigError):
        runtime.CLQR(np.zeros((3, 4, 12)), dt=-1.0)


# --------------------------------------------------------------------------------------
# Loading: missing / stale sources and builds, parameter checks
# --------------------------------------------------------------------------------------


@pytest.fixture()
def gen_root(tmp_path, monkeypatch):
    root = tmp_path / "generated"
    root.mkdir()
    shutil.copytree(
        build.generated_root() / "mpc", root / "mpc", ignore=shutil.ignore_patterns("build")
    )
    monkeypatch.setattr(build, "generated_root", lambda: root)
    return root


def test_missing_generated_code_says_run_make_codegen(gen_root):
    with pytest.raises(GeneratedCodeError, match="make codegen"):
        runtime.CMPC("mpc-paper")  # not in this root
    (gen_root / "mpc" / "manifest.json").unlink()
    with pytest.raises(GeneratedCodeError, match="make codegen"):
        runtime.CMPC("mpc")


def test_edited_source_says_run_make_codegen(gen_root):
    path = gen_root / "mpc" / "se23_mpc.c"
    path.write_text(path.read_text() + "\n/* edited */\n")
    with pytest.raises(GeneratedCodeError, match=r"se23_mpc\.c does not match .*make codegen"):
        runtime.CMPC("mpc")
    path.unlink()
    with pytest.raises(GeneratedCodeError, match="missing: run `make codegen`"):
        runtime.CMPC("mpc")


@pytest.mark.slow
def test_a_stale_or_missing_build_is_rebuilt(gen_root):
    d = gen_root / "mpc"
    assert not build.library_path(d).exists()
    c = runtime.CMPC("mpc")  # builds
    assert build.is_current(d)
    stamp = d / "build" / "build.json"
    data = json.loads(stamp.read_text())
    data["manifest_sha256"] = "0" * 64
    stamp.write_text(json.dumps(data))
    assert not build.is_current(d)
    before = build.library_path(d).stat().st_mtime_ns
    build.ensure_built(d)
    assert build.is_current(d) and build.library_path(d).stat().st_mtime_ns >= before
    del c


def test_sources_from_another_config_or_templates_say_run_make_codegen(
    gen_root, tmp_path, monkeypatch
):
    cfg_dir = tmp_path / "configs"
    cfg_dir.mkdir()
    text = (
        (codegen_config.CONFIG_DIR / "mpc.toml")
        .read_text()
        .replace("max_iter = 200\n\n[params]", "max_iter = 201\n\n[params]")
    )
    assert "max_iter = 201" in text
    (cfg_dir / "mpc.toml").write_text(text)
    monkeypatch.setattr(codegen_config, "CONFIG_DIR", cfg_dir)
    with pytest.raises(GeneratedCodeError, match="another version of mpc.toml.*make codegen"):
        runtime.CMPC("mpc")
    monkeypatch.setattr(
        codegen_config, "CONFIG_DIR", Path(codegen_config.__file__).parent / "configs"
    )
    tdir = tmp_path / "templates"
    shutil.copytree(codegen_config.template_dir(), tdir)
    (tdir / "se23_mpc.c.j2").write_text((tdir / "se23_mpc.c.j2").read_text() + "\n")
    monkeypatch.setattr(codegen_config, "template_dir", lambda: tdir)
    with pytest.raises(
        GeneratedCodeError, match=r"templates/se23_mpc\.c\.j2 changed.*make codegen"
    ):
        runtime.CMPC("mpc")


def test_loading_a_generated_library_never_imports_the_generator():
    """The loader checks freshness through se23gen.codegen_config, not se23gen.codegen
    (CasADi's code generator and Jinja2 are the generator's, not the flight's)."""
    code = (
        "import sys; from se23gen import runtime; runtime.CMPC('mpc'); "
        "print(sorted(m for m in ('se23gen.codegen', 'jinja2') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_params_dt_and_controller_names_are_checked():
    ref = reference.circle(params=PARAMS)
    heavy = PARAMS.replace(mass=1.2)
    with pytest.raises(ConfigError) as exc:
        runtime.make_c_controller("mpc", reference.circle(params=heavy), heavy, dt=0.002)
    assert "mass" in str(exc.value) and "make codegen" in str(exc.value)
    with pytest.raises(ConfigError, match="reference built for the controller's vehicle"):
        runtime.make_c_controller("mpc", ref, heavy, dt=0.002)  # a 1 kg reference
    with pytest.raises(ConfigError, match="prediction step"):
        runtime.make_c_controller("mpc-paper", ref, PARAMS, dt=0.004)
    with pytest.raises(ConfigError, match="pid"):
        runtime.make_c_controller("pid", ref, PARAMS, dt=0.002)
    with pytest.raises(ConfigError) as exc:
        runs.run_named("pid", "hover", "paper", 0.01, 0, backend="c")
    assert exc.value.field == "controller"
    c = runtime.make_c_controller("mpc-paper", ref, PARAMS, dt=0.002)
    assert (c.name, c.n_stages, c.window_step, c.nx) == ("mpc-paper", 11, 0.002, 9)
