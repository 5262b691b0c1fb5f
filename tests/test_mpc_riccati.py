"""The generated step on the stage-wise Riccati solver ([qp] solver = "riccati"): the config
and its validation, the flop model's choice, the step against the condensed step and the
Python MPC, and the state bounds ([[qp.state_bounds]]) against the Python twin."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from se23gen import codegen, ocp_codegen, reference, runtime
from se23gen.codegen_config import QPSettings, StateBound, config_from_dict
from se23gen.controllers.base import Status
from se23gen.controllers.mpc import SE23MPC
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.model import QuadrotorParams

PARAMS = QuadrotorParams()
SPAN = np.array([PARAMS.thrust_max - PARAMS.thrust_min, *(2 * np.array(PARAMS.rate_max))])
LO = np.array([PARAMS.thrust_min, *(-np.array(PARAMS.rate_max))])
HI = np.array([PARAMS.thrust_max, *PARAMS.rate_max])


def _config(name: str, N: int, solver: str, rows=()) -> codegen.CodegenConfig:
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    qp = QPSettings(max_iter=500, solver=solver, state_bounds=tuple(rows))
    return dataclasses.replace(base, name=name, mpc=base.mpc.replace(horizon=N), qp=qp)


def _perturbed(rng, stage, scale):
    x = np.zeros(18)
    x[0:3] = stage[0:3] + rng.normal(0, scale, 3)
    x[3:6] = stage[3:6] + rng.normal(0, 2 * scale, 3)
    x[6:15] = (stage[6:15].reshape(3, 3) @ so3_exp(rng.normal(0, scale, 3))).reshape(9)
    x[15:18] = stage[16:19]
    return x


@pytest.fixture(scope="module")
def libs(tmp_path_factory):
    """C controllers generated into a temporary directory, by key."""
    root = tmp_path_factory.mktemp("riccati")
    out = {}
    rows = [
        StateBound("p_x", -0.05, 0.05), StateBound("p_y", -0.05, 0.05),
        StateBound("p_z", -0.05, 0.05), StateBound("v_z", None, 0.2, soft=False),
    ]  # fmt: skip
    for key, N, solver, r in (
        ("n10-condensed", 10, "condensed", ()),
        ("n40-riccati", 40, "riccati", ()),
        ("n40-condensed", 40, "condensed", ()),
        ("n20-rows", 20, "auto", rows),
    ):
        cfg = _config(f"t-{key}", N, solver, r)
        m = codegen.generate(cfg, root / cfg.name)
        out[key] = (runtime.CMPC(directory=root / cfg.name, params=PARAMS, dt=0.002), cfg, m)
    return out


# --------------------------------------------------------------------------------------
# Config and choice
# --------------------------------------------------------------------------------------


def test_qp_settings_validate_the_solver_and_the_state_bounds():
    with pytest.raises(ConfigError, match=r"qp.solver = 'dense' is invalid: allowed 'auto'"):
        QPSettings(solver="dense")
    with pytest.raises(ConfigError, match=r"qp.state_bounds\[0\].state = 'p_w'"):
        QPSettings(state_bounds=({"state": "p_w", "upper": 1.0},))
    with pytest.raises(ConfigError, match=r"qp.state_bounds\[0\].lower / upper"):
        QPSettings(state_bounds=({"state": "p_x"},))
    with pytest.raises(
        ConfigError, match=r"qp.state_bounds\[0\].upper = 0.5 is invalid: allowed > lower"
    ):
        QPSettings(state_bounds=({"state": "p_x", "lower": 1.0, "upper": 0.5},))
    with pytest.raises(ConfigError, match=r"qp.state_bounds\[1\].l2 = 0.0"):
        QPSettings(
            state_bounds=({"state": "p_x", "upper": 1}, {"state": "v_x", "upper": 1, "l2": 0.0})
        )
    with pytest.raises(ConfigError, match=r"qp.state_bounds\[0\].upperr"):
        QPSettings(state_bounds=({"state": "p_x", "upperr": 1.0},))
    with pytest.raises(ConfigError, match=r"qp.solver = 'condensed'.*state_bounds"):
        QPSettings(solver="condensed", state_bounds=({"state": "p_x", "upper": 1.0},))
    with pytest.raises(ConfigError, match=r"lower = inf is invalid"):
        QPSettings(state_bounds=({"state": "p_x", "lower": float("inf")},))
    # a TOML config names the file and the field
    data = {"name": "x", "mpc": {"terminal": "none"}, "qp": {"state_bounds": [{"state": 3}]}}
    with pytest.raises(ConfigError, match=r"cfg: qp.state_bounds\[0\].state = 3"):
        config_from_dict(data, source="cfg")


def test_integral_bounds_need_the_integral_state():
    """Refused when the config is made (CodegenConfig) and by the Python MPC; with the
    rate lag and no integral, indices 9..11 are the rate errors, still refused."""
    from se23gen.controllers.lqr import RATE_LAG_Q

    cfg = _config("t-noint", 10, "auto", [StateBound("int_x", upper=1.0)])
    for mc in (
        cfg.mpc.replace(integral=False, Q=cfg.mpc.Q[:9]),
        cfg.mpc.replace(integral=False, Q=cfg.mpc.Q[:9] + RATE_LAG_Q, rate_lag=True),
    ):
        with pytest.raises(ConfigError, match=r"qp.state_bounds: int_x"):
            dataclasses.replace(cfg, mpc=mc)
        with pytest.raises(ConfigError, match=r"SE23MPC.state_bounds: int_x"):
            SE23MPC(mc, PARAMS, 0.002, solver="riccati", state_bounds=cfg.qp.state_bounds)


def test_auto_picks_by_the_flop_model():
    st = ocp_codegen.euler_structure(12, {"a_pv": 0.002, "b_w": 0.002, "b_f": 0.002,
                                          "a_iv": 0.002, "a_ip": 0.002})  # fmt: skip
    for N in (1, 2, 5, 10, 20, 50, 100):
        cheaper = (
            "riccati"
            if ocp_codegen.flops_riccati(st, N)["total"]
            < ocp_codegen.flops_condensed(st, N)["total"]
            else "condensed"
        )
        assert ocp_codegen.choose_solver("auto", st, N) == cheaper
        assert ocp_codegen.choose_solver("auto", st, N, n_rows=1) == "riccati"
        assert ocp_codegen.choose_solver("condensed", st, N) == "condensed"
    # the condensed cost grows like N^3, the Riccati one like N
    assert ocp_codegen.choose_solver("auto", st, 1) == "condensed"
    assert ocp_codegen.choose_solver("auto", st, 100) == "riccati"
    r = [ocp_codegen.flops_riccati(st, N)["total"] for N in (50, 100)]
    assert r[1] == 2 * r[0]
    c = [ocp_codegen.flops_condensed(st, N)["total"] for N in (50, 100)]
    assert c[1] > 6 * c[0]


def test_the_manifest_and_the_folder_name_the_solver(libs):
    for key, (_, _, m) in libs.items():
        want = "condensed" if key.endswith("condensed") else "riccati"
        assert m["qp_solver"] == want
        qp_c = "se23_qp.c" if want == "condensed" else "se23_ocp.c"
        assert qp_c in m["build"]["sources"] and qp_c in m["files"]
        other = "se23_ocp.c" if want == "condensed" else "se23_qp.c"
        assert other not in m["files"]


# --------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------


def _compare(cs, py, rng, trials, refs):
    """Max |u_i - u_py| / span over trials of 3 warm steps each; the statuses agree."""
    worst = np.zeros(len(cs))
    saturated = 0
    for trial in range(trials):
        ref = refs[trial % len(refs)]
        t = float(rng.uniform(0, 20))
        W = ref.window(t, py.n_stages, py.window_step)
        x = _perturbed(rng, W[0], (0.02, 0.2, 1.0)[trial % 3])
        for c in (*cs, py):
            c.reset()
        for k in range(3):
            up, ip = py.step(t + 0.002 * k, x, W)
            for i, c in enumerate(cs):
                uc, ic = c.step(t + 0.002 * k, x, W)
                assert ic.status == ip.status, (trial, k, ic, ip)
                assert np.all(np.isfinite(uc)) and np.all(uc >= LO - 1e-12)
                assert np.all(uc <= HI + 1e-12)
                worst[i] = max(worst[i], float(np.max(np.abs(uc - up) / SPAN)))
            saturated += bool(py.saturated)
    return worst, saturated


def test_the_riccati_step_equals_the_condensed_step_and_the_python_mpc(libs):
    """Packaged mpc (N = 10, "auto" = riccati) and N = 40, against the same config on the
    condensed solver and the tight Python reference; bounds active in a third of the steps."""
    packaged = runtime.CMPC("mpc", params=PARAMS, dt=0.002)
    assert packaged.manifest["qp_solver"] == "riccati"
    refs = [reference.circle(params=PARAMS), reference.lemniscate(params=PARAMS)]
    rng = np.random.default_rng(12)
    for N, cs in ((10, [packaged, libs["n10-condensed"][0]]),
                  (40, [libs["n40-riccati"][0], libs["n40-condensed"][0]])):  # fmt: skip
        cfg = libs["n40-riccati"][1] if N == 40 else libs["n10-condensed"][1]
        py = SE23MPC(cfg.mpc.replace(tight=True), PARAMS, 0.002)
        worst, saturated = _compare(cs, py, rng, 30, refs)
        assert saturated >= 10, saturated
        assert np.all(worst <= 1e-9), (N, worst)
        # the Riccati step's condensed QP (get_qp condenses on demand) is the condensed one's
        qr, qc = cs[0].last_qp(), cs[1].last_qp()
        for key in ("H", "g", "lb", "ub", "xi0"):
            np.testing.assert_allclose(
                qr[key], qc[key], rtol=1e-12, atol=1e-12 * np.abs(qc[key]).max()
            )
    packaged.close()


def test_state_bounds_in_the_c_step_equal_the_python_twin(libs):
    """A soft 5 cm tube on the position error and a hard bound on the vertical speed error:
    the C step and SE23MPC(solver="riccati", state_bounds=...) agree, rows active."""
    c, cfg, _ = libs["n20-rows"]
    py = SE23MPC(cfg.mpc, PARAMS, 0.002, solver="riccati", state_bounds=cfg.qp.state_bounds)
    py_free = SE23MPC(cfg.mpc, PARAMS, 0.002, solver="riccati")
    rng = np.random.default_rng(7)
    refs = [reference.circle(params=PARAMS)]
    worst, _ = _compare([c], py, rng, 24, refs)
    assert worst[0] <= 1e-8, worst
    # the rows change the answer: the tube binds on these errors
    changed = 0
    for _trial in range(12):
        t = float(rng.uniform(0, 20))
        W = refs[0].window(t, py.n_stages, py.window_step)
        x = _perturbed(rng, W[0], 0.2)
        py.reset()
        py_free.reset()
        u1, i1 = py.step(t, x, W)
        u2, _ = py_free.step(t, x, W)
        if i1.status == Status.OK and np.max(np.abs(u1 - u2) / SPAN) > 1e-6:
            changed += 1
    assert changed >= 6, changed


def test_hard_state_bounds_that_cannot_be_met_are_infeasible_then_recover(libs):
    """A vertical speed error far beyond the hard bound's reach in one stage: the step says
    INFEASIBLE, flies a finite input within the limits, and recovers once the error is sane."""
    c, cfg, _ = libs["n20-rows"]
    ref = reference.circle(params=PARAMS)
    W = ref.window(1.0, c.n_stages, c.window_step)
    x = _perturbed(np.random.default_rng(3), W[0], 0.0)
    c.reset()
    u0, i0 = c.step(1.0, x, W)
    assert i0.status == Status.OK
    bad = x.copy()
    bad[5] -= 3.0  # 3 m/s downward: xi_v_z cannot fall below 0.2 m/s in one step
    u, info = c.step(1.002, bad, W)
    assert info.status == Status.INFEASIBLE
    assert c.last_info["qp_status"] == 4
    assert np.all(np.isfinite(u)) and np.all(u >= LO - 1e-12) and np.all(u <= HI + 1e-12)
    u2, i2 = c.step(1.004, x, W)
    assert i2.status == Status.OK


# --------------------------------------------------------------------------------------
# A non-uniform prediction grid (mpc.steps)
# --------------------------------------------------------------------------------------

GRID = tuple([0.002] * 10 + [0.05] * 20)  # 20 ms fine, then 1 s of preview in all


def test_the_grid_is_validated_and_needs_the_riccati_solver(tmp_path):
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml").mpc
    with pytest.raises(
        ConfigError, match=r"MPCConfig.steps\[0\] = 0.05 is invalid: allowed = step"
    ):
        base.replace(horizon=2, steps=(0.05, 0.05))
    with pytest.raises(ConfigError, match=r"MPCConfig.steps = .* allowed 3 steps"):
        base.replace(horizon=3, steps=(0.002, 0.05))
    with pytest.raises(ConfigError, match=r"MPCConfig.steps"):
        base.replace(horizon=2, steps=(0.002, -0.05))
    c = base.replace(horizon=3, steps=(0.002, 0.01, 0.05))
    np.testing.assert_allclose(c.offsets, [0, 0.002, 0.012, 0.062])
    np.testing.assert_allclose(c.cost_scale, [1, 5, 25])
    assert "steps" in c.to_dict() and "steps" not in base.to_dict()  # old hashes stay
    cfg = dataclasses.replace(_config("t-gridc", 3, "condensed"), mpc=c)
    with pytest.raises(ConfigError, match=r"qp.solver = 'condensed' is invalid.*mpc.steps"):
        codegen.generate(cfg, tmp_path / "x", compile=False)


def test_a_uniform_grid_written_out_is_the_uniform_controller():
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml").mpc
    a = SE23MPC(base, PARAMS, 0.002)
    b = SE23MPC(base.replace(steps=(base.step,) * base.horizon), PARAMS, 0.002)
    assert b.window_offsets is None
    ref = reference.circle_fast(params=PARAMS)
    W = ref.window(1.0, a.n_stages, a.window_step)
    x = _perturbed(np.random.default_rng(1), W[0], 0.3)
    np.testing.assert_array_equal(a.step(1.0, x, W)[0], b.step(1.0, x, W)[0])


@pytest.fixture(scope="module")
def grid_lib(tmp_path_factory):
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    cfg = dataclasses.replace(
        base, name="t-grid", mpc=base.mpc.replace(horizon=len(GRID), steps=GRID),
        qp=QPSettings(max_iter=500),
    )  # fmt: skip
    d = tmp_path_factory.mktemp("grid") / cfg.name
    m = codegen.generate(cfg, d)
    return runtime.CMPC(directory=d, params=PARAMS, dt=0.002), cfg, m


def test_the_grid_c_step_equals_the_python_mpc_on_the_grid(grid_lib):
    """The C step on the 1 s grid against the tight Python MPC sampling the same grid:
    the same statuses, inputs to 1e-9 of the bound range, bounds active on circle-fast."""
    from se23gen.sim.runner import WindowSampler

    c, cfg, m = grid_lib
    assert m["qp_solver"] == "riccati"
    off = np.zeros(len(GRID) + 1)
    c._lib.mpc_get_offsets(off.ctypes.data_as(runtime._REAL_P))
    np.testing.assert_array_equal(off, c.window_offsets)
    np.testing.assert_allclose(off[-1], sum(GRID), rtol=1e-15)
    py = SE23MPC(cfg.mpc.replace(tight=True), PARAMS, 0.002)
    np.testing.assert_array_equal(py.window_offsets, c.window_offsets)
    ref = reference.circle_fast(params=PARAMS)
    sc, sp = WindowSampler.of(ref, c), WindowSampler.of(ref, py)
    rng = np.random.default_rng(5)
    worst, saturated = 0.0, 0
    for _ in range(16):
        t = float(rng.uniform(0, 5))
        x = _perturbed(rng, sc(t)[0], 0.3)
        c.reset()
        py.reset()
        for k in range(3):
            tk = t + 0.002 * k
            W = sc(tk)
            np.testing.assert_array_equal(W, sp(tk))
            np.testing.assert_allclose(W[-1], ref.stages(np.array([tk + sum(GRID)]))[0], atol=1e-12)
            uc, ic = c.step(tk, x, W)
            up, ip = py.step(tk, x, W)
            assert ic.status == ip.status == Status.OK
            worst = max(worst, float(np.max(np.abs(uc - up) / SPAN)))
            saturated += bool(py.saturated)
    assert worst <= 1e-9, worst
    assert saturated >= 10
    # no condensing on a grid: get_qp refuses H and g, gives the rest
    assert c.last_qp() is None
    lb = np.zeros(4 * len(GRID))
    P = runtime._REAL_P
    assert c._lib.mpc_get_qp(c._open(), None, None, lb.ctypes.data_as(P), None, None) == 0
    np.testing.assert_allclose(lb, py.last_qp["lb"], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------
# The body-rate loop in the generated model (mpc.rate_lag)
# --------------------------------------------------------------------------------------


def _lag_config(name, **mpc):
    from se23gen.controllers.lqr import RATE_LAG_Q

    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    mc = base.mpc.replace(rate_lag=True, Q=base.mpc.Q + RATE_LAG_Q, **mpc)
    return dataclasses.replace(base, name=name, mpc=mc, qp=QPSettings(max_iter=500))


def test_the_rate_lag_needs_a_sound_discretisation_and_the_riccati_solver(tmp_path):
    tau = PARAMS.rate_time_constant
    grid = (0.002,) * 4 + (0.03,) * 8  # 30 ms stages: 6 tau
    with pytest.raises(ConfigError, match=r"mpc.steps = 0.03 is invalid: allowed every stage <= "):
        _lag_config("t-x", horizon=12, steps=grid)
    with pytest.raises(ConfigError, match=r"SE23MPC.config.steps"):
        SE23MPC(_lag_config("t-x", horizon=12, steps=grid, discretization="zoh").mpc.replace(
            discretization="euler"), PARAMS, 0.002)  # fmt: skip
    assert 0.002 <= tau
    cfg = _lag_config("t-lagc")
    cfg = dataclasses.replace(cfg, qp=QPSettings(solver="condensed"))
    with pytest.raises(ConfigError, match=r"qp.solver = 'condensed' is invalid.*rate_lag"):
        codegen.generate(cfg, tmp_path / "x", compile=False)


@pytest.mark.parametrize(
    "key, mpc",
    [
        ("lag", {}),
        (
            "lag-grid-zoh",
            {"horizon": 12, "steps": (0.002,) * 4 + (0.03,) * 8, "discretization": "zoh"},
        ),
    ],  # fmt: skip
)
def test_the_rate_lag_c_step_equals_the_python_mpc(tmp_path, key, mpc):
    """15 states (the rate errors of the measured rates last), the inputs about the rate
    commands: the C step equals the tight Python MPC (uniform Euler, and a ZOH grid of
    30 ms stages); without the measured rates the step is INVALID_INPUT."""
    from se23gen.sim.runner import WindowSampler

    cfg = _lag_config(f"t-{key}", **mpc)
    m = codegen.generate(cfg, tmp_path / cfg.name)
    assert m["qp_solver"] == "riccati"
    c = runtime.CMPC(directory=tmp_path / cfg.name, params=PARAMS, dt=0.002)
    py = SE23MPC(cfg.mpc.replace(tight=True), PARAMS, 0.002)
    ref = reference.circle_fast(params=PARAMS)
    sc, sp = WindowSampler.of(ref, c), WindowSampler.of(ref, py)
    rng = np.random.default_rng(11)
    worst, saturated = 0.0, 0
    for _ in range(12):
        t = float(rng.uniform(0, 5))
        x = _perturbed(rng, sc(t)[0], 0.3)
        x[15:18] += rng.normal(0, 0.5, 3)  # measured rates off the reference's
        c.reset()
        py.reset()
        for k in range(3):
            tk = t + 0.002 * k
            uc, ic = c.step(tk, x, sc(tk))
            up, ip = py.step(tk, x, sp(tk))
            assert ic.status == ip.status == Status.OK
            worst = max(worst, float(np.max(np.abs(uc - up) / SPAN)))
            saturated += bool(py.saturated)
    assert worst <= 1e-9, worst
    assert saturated >= 6
    u, info = c.step(t, x[:15], sc(t))
    assert info.status == Status.INVALID_INPUT and np.all(np.isfinite(u))


# --------------------------------------------------------------------------------------
# Linearised along a rollout of the exact error dynamics (mpc.linearize = "rollout")
# --------------------------------------------------------------------------------------


def _rollout_stage():
    ref = reference.circle_fast(params=PARAMS)
    return ref.stages(np.array([0.37]))[0]


@pytest.mark.parametrize("integral", [True, False])
def test_the_rollout_stage_is_the_reference_model_at_zero(integral):
    """At xi = 0, du = 0 the rollout's stage is the reference's Euler model, b = 0, and
    its next point stays 0."""
    from se23gen.controllers import common

    s, h, D = _rollout_stage(), 0.013, PARAMS.D
    Ad, Bd, b, nxt = common.rollout_stage_function(integral, 3.0)(
        s, h, np.zeros(9), np.zeros(4), PARAMS.mass, D, PARAMS.g
    )
    A0, B0 = common.stage_model_function(integral, 3.0, h, "euler")(s, PARAMS.mass, D)
    np.testing.assert_allclose(np.asarray(Ad), np.asarray(A0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(Bd), np.asarray(B0), rtol=0, atol=1e-12)
    assert np.max(np.abs(np.asarray(b))) <= 1e-12
    assert np.max(np.abs(np.asarray(nxt))) <= 1e-12


def test_the_rollout_stage_is_the_exact_dynamics_at_its_point():
    """At a large error (80 deg, 0.5 m, 2 m/s) and input error: A_d xi + B_d du + b is the
    exact Euler step xi + h F(xi, du), and A_d, B_d are I + h dF/dxi, h dF/ddu by central
    differences of the exact F."""
    from se23gen import error
    from se23gen.controllers import common

    rng = np.random.default_rng(7)
    s, h, D = _rollout_stage(), 0.02, PARAMS.D
    ax = rng.normal(size=3)
    xi = np.concatenate([np.radians(80) * ax / np.linalg.norm(ax), rng.normal(0, 2, 3),
                         rng.normal(0, 0.5, 3)])  # fmt: skip
    du = np.array([3.0, 1.0, -2.0, 0.5])
    Ad, Bd, b, nxt = (np.asarray(z) for z in common.rollout_stage_function(False, 3.0)(
        s, h, xi, du, PARAMS.mass, D, PARAMS.g))  # fmt: skip
    R_r = s[6:15].reshape(3, 3)
    v_r, f_r, w_r = s[3:6], s[15], s[16:19]
    a_r = -PARAMS.g * error.E3 + (f_r * R_r @ error.E3 - R_r @ D @ R_r.T @ v_r) / PARAMS.mass

    def F(x, u):
        return error.error_dynamics(x, u, R_r, v_r, a_r, f_r, w_r, PARAMS.mass, D, PARAMS.g)

    exact = xi + h * F(xi, du)
    np.testing.assert_allclose(Ad @ xi + Bd @ du + b.ravel(), exact, rtol=0, atol=1e-10)
    np.testing.assert_allclose(nxt.ravel(), exact, rtol=0, atol=1e-12)
    eps = 1e-6
    JA = np.column_stack(
        [(F(xi + eps * e, du) - F(xi - eps * e, du)) / (2 * eps) for e in np.eye(9)]
    )
    JB = np.column_stack(
        [(F(xi, du + eps * e) - F(xi, du - eps * e)) / (2 * eps) for e in np.eye(4)]
    )
    np.testing.assert_allclose(Ad, np.eye(9) + h * JA, rtol=0, atol=1e-7)
    np.testing.assert_allclose(Bd, h * JB, rtol=0, atol=1e-7)
    assert np.max(np.abs(b)) > 1e-3  # far from the reference the affine term is not small


def test_rollout_is_validated():
    """'rollout' needs Euler stages of the base model and the stage-wise solver; the hash of
    a 'reference' config is unchanged (the field is left out of its dict)."""
    from se23gen.controllers.mpc_config import MPCConfig

    with pytest.raises(ConfigError, match="MPCConfig.linearize"):
        MPCConfig(linearize="rollout", discretization="zoh")
    with pytest.raises(ConfigError, match="MPCConfig.linearize"):
        MPCConfig(linearize="rollout", rate_lag=True, Q=tuple([1.0] * 15))
    with pytest.raises(ConfigError, match="MPCConfig.linearize"):
        MPCConfig(linearize="taylor")
    with pytest.raises(ConfigError, match="SE23MPC.solver"):
        SE23MPC(MPCConfig(linearize="rollout"), PARAMS, 0.002)
    assert "linearize" not in MPCConfig().to_dict()
    assert MPCConfig(linearize="rollout").to_dict()["linearize"] == "rollout"


def test_rollout_with_a_dare_terminal_keeps_stage_n_at_the_reference():
    """With terminal = "dare" the rollout's twin linearises stages 0..N-1 along the rollout
    and takes the DARE of stage N's reference model (the only reference model it needs)."""
    from se23gen.controllers.common import error_and_rotation
    from se23gen.controllers.mpc_config import preview_config
    from se23gen.controllers.riccati import sda
    from se23gen.sim.runner import WindowSampler

    py = SE23MPC(preview_config().replace(terminal="dare"), PARAMS, 0.002, solver="riccati")
    ref = reference.circle_fast(params=PARAMS, drag_aware=True)
    W = WindowSampler.of(ref, py)(1.0)
    x = _large_error(np.random.default_rng(5), W[0], 40)
    u, info = py.step(1.0, x, W)
    assert info.status == Status.OK and np.all(np.isfinite(u))
    As, Bs = py.models(W)
    A_N, B_N = py.models(W, first=py.N)
    np.testing.assert_array_equal(A_N[0], As[py.N])
    np.testing.assert_array_equal(B_N[0], Bs[py.N])
    scale = float(py.config.cost_scale[-1])
    P = sda(As[py.N], Bs[py.N], scale * py.Q, scale * py.R)
    np.testing.assert_allclose(py._terminal_P, P, rtol=1e-12, atol=0)  # the step's P
    rolled = py.rollout_models(W, error_and_rotation(x, W[0])[0])[0]
    assert np.max(np.abs(rolled[0] - As[0])) > 1e-3  # stage 0 is not the reference's


def _large_error(rng, stage, deg):
    x = np.zeros(18)
    ax = rng.normal(size=3)
    x[0:3] = stage[0:3] + rng.normal(0, 0.3, 3)
    x[3:6] = stage[3:6] + rng.normal(0, 0.5, 3)
    x[6:15] = (
        stage[6:15].reshape(3, 3) @ so3_exp(np.radians(deg) * ax / np.linalg.norm(ax))
    ).reshape(9)
    x[15:18] = stage[16:19]
    return x


@pytest.mark.parametrize("case", ["free", "fenced", "capped"])
def test_the_rollout_c_step_equals_the_python_mpc(case, tmp_path):
    """The packaged mpc-preview (rollout) in C against its Python twin from 40-80 deg
    starts on circle-fast, five steps each (so the previous solution's shifted inputs
    are the rollout's): the same statuses and iterations, inputs to 1e-9 of the range;
    "fenced": with the aggressive scenario's geofence and tilt limit (the rows bind);
    "capped": the same with the folder generated at [qp] max_iter = 40, which the cold
    starts reach (MAX_ITER in both, the twin given the same cap)."""
    from se23gen.controllers.mpc_config import preview_constraints
    from se23gen.sim.runner import WindowSampler

    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc-preview.toml")
    assert cfg.mpc.linearize == "rollout"
    P = cfg.params
    if case == "capped":
        cfg = dataclasses.replace(
            cfg, name="t-preview-cap", qp=dataclasses.replace(cfg.qp, max_iter=40)
        )
        codegen.generate(cfg, tmp_path / cfg.name)
        c = runtime.CMPC(directory=tmp_path / cfg.name, params=P, dt=0.002)
    else:
        c = runtime.CMPC("mpc-preview", params=P, dt=0.002)
    py = SE23MPC(cfg.mpc.replace(tight=True), P, 0.002, solver="riccati",
                 constraints=preview_constraints(), qp_max_iter=cfg.qp.max_iter)  # fmt: skip
    if case != "free":
        lim = {"fence_lower": (-1.8, -1.8, 0.7), "fence_upper": (1.8, 1.8, 1.3),
               "tilt_max_deg": 61.47}  # fmt: skip
        c.set_constraints(lim)
        py.set_constraints(lim)
    ref = reference.circle_fast(params=P, drag_aware=True)
    sc, sp = WindowSampler.of(ref, c), WindowSampler.of(ref, py)
    rng = np.random.default_rng(3)
    worst, iterations, capped = 0.0, 0, 0
    for deg in (40, 60, 80, 80):
        t = float(rng.uniform(0, 5))
        x = _large_error(rng, sc(t)[0], deg)
        c.reset()
        py.reset()
        for k in range(5):
            tk = t + 0.002 * k
            uc, ic = c.step(tk, x, sc(tk))
            up, ip = py.step(tk, x, sp(tk))
            assert ic.status == ip.status
            assert ic.status in ((Status.OK,) if case == "free" else (Status.OK, Status.MAX_ITER))
            assert ic.iterations == ip.iterations
            worst = max(worst, float(np.max(np.abs(uc - up) / SPAN)))
            iterations += ic.iterations
            capped += ic.status == Status.MAX_ITER
    assert worst <= 1e-9, worst
    assert iterations > 40  # the bounds bind from these starts
    assert capped > 0 if case == "capped" else capped == 0


@pytest.mark.slow
def test_rollout_recovers_a_start_the_reference_linearisation_loses(tmp_path, monkeypatch):
    """Monte-Carlo draw 447 of the aggressive campaign (90 deg and 0.88 m off a reference
    at 4.7 m/s): the packaged mpc-preview recovers it inside the fence with at most
    1.22 m of error; the same controller linearised at the reference loses the reference
    by 2 m (diverged) within 0.4 s.  (Draw 155, this test's before the preview's l1 went
    from 1e5 to 1e4, is still recovered, with a 6.9 cm exit.)"""
    from se23gen.montecarlo import RunSpec, _draw
    from se23gen.runs import run_named

    seed = 447

    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc-preview.toml")
    ref_cfg = dataclasses.replace(
        cfg, name="t-preview-reference", mpc=cfg.mpc.replace(linearize="reference")
    )
    codegen.generate(ref_cfg, tmp_path / ref_cfg.name)
    spec = RunSpec("mpc-preview", seed, 15.0, "circle-fast", "c", "aggressive")
    sc = _draw(spec, np.random.default_rng(seed))
    rollout = run_named("mpc-preview", "circle-fast", sc, 1.5, seed, "c")
    assert not rollout.diverged
    assert float(np.max(rollout.pos_err)) < 1.3
    m = rollout.metrics()
    assert m["fence_violation_worst_m"] <= 0.05

    import se23gen.runtime as rt

    orig = rt.make_c_controller
    folder = tmp_path / ref_cfg.name
    monkeypatch.setattr(
        rt, "make_c_controller", lambda n, *a, **k: orig(n, *a, directory=folder, **k)
    )
    lost = run_named("mpc-preview", "circle-fast", sc, 1.5, seed, "c")
    assert lost.diverged and lost.t[-1] < 0.4
