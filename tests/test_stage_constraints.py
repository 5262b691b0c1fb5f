"""Linearised state constraints along the window ([constraints], issue 13): the CasADi rows
against the nonlinear constraint values, the config and its validation, the generated rows
and step against the Python twin, the run-time setter, and the closed loop."""

from __future__ import annotations

import ctypes
import dataclasses
import math

import numpy as np
import pytest
from test_mpc_riccati import SPAN, _perturbed

from se23gen import codegen, reference, runtime
from se23gen.codegen_config import (
    STAGE_CONSTRAINT_LIMITS,
    QPSettings,
    StageConstraints,
    StateBound,
    config_from_dict,
)
from se23gen.controllers import make_controller, stage_constraints
from se23gen.controllers.base import Status
from se23gen.controllers.common import error_and_rotation
from se23gen.controllers.mpc import SE23MPC, _state_rows
from se23gen.controllers.mpc_config import preview_constraints
from se23gen.exceptions import ConfigError
from se23gen.lie import skew, so3_exp
from se23gen.model import QuadrotorParams
from se23gen.sim import scenarios, simulate
from se23gen.sim.constraints import Constraints
from se23gen.sim.runner import WindowSampler

PARAMS = QuadrotorParams()
E3 = np.array([0.0, 0.0, 1.0])
REFS = ("circle-fast", "lemniscate-fast", "helix")


def _stages(rng, n):
    """n reference stages of the fast trajectories at random times, yawed at random."""
    out = []
    for i in range(n):
        ref = reference.named(REFS[i % len(REFS)], PARAMS, 20.0)
        s = ref.stages(np.array([rng.uniform(0, 10)]))[0].copy()
        s[6:15] = (so3_exp(rng.normal(0, 0.5, 3)) @ s[6:15].reshape(3, 3)).reshape(9)
        out.append(s)
    return np.array(out)


def _g(xi, stage):
    return np.asarray(stage_constraints.constraint_function()(xi, stage)).reshape(-1)


NO_LIMITS = StageConstraints().limits_vector()


# --------------------------------------------------------------------------------------
# The rows: one CasADi expression
# --------------------------------------------------------------------------------------


def test_the_rows_are_the_jacobian_of_the_nonlinear_values():
    """C = dg/dxi at 0 against central differences of g, on random references."""
    rng = np.random.default_rng(0)
    S = _stages(rng, 9)
    C, lo, hi = stage_constraints.window_rows(S, NO_LIMITS)
    h = 1e-6
    for k, s in enumerate(S):
        fd = np.empty((5, 9))
        for j in range(9):
            e = np.zeros(9)
            e[j] = h
            fd[:, j] = (_g(e, s) - _g(-e, s)) / (2 * h)
        np.testing.assert_allclose(C[k], fd, rtol=0, atol=1e-8)
        # the offsets are g(0): the limits absent, the bounds are infinite
        assert np.all(np.isneginf(lo[k, :4])) and np.all(np.isposinf(hi[k, [0, 1, 2, 4]]))
        g0 = _g(np.zeros(9), s)
        np.testing.assert_allclose(g0[:3], s[0:3], rtol=0, atol=1e-15)
        np.testing.assert_allclose(g0[3], math.hypot(np.linalg.norm(s[3:6]), 1e-3), rtol=1e-15)
        np.testing.assert_allclose(g0[4], s[14], rtol=0, atol=1e-15)


def test_the_rows_predict_the_values_to_first_order():
    """|g(xi) - g(0) - C xi| = O(|xi|^2): a tenth of the step, a hundredth of the error."""
    rng = np.random.default_rng(1)
    S = _stages(rng, 6)
    C, _, _ = stage_constraints.window_rows(S, NO_LIMITS)
    for k, s in enumerate(S):
        d = rng.normal(size=9)
        d /= np.linalg.norm(d)
        g0 = _g(np.zeros(9), s)
        err = [np.linalg.norm(_g(a * d, s) - g0 - C[k] @ (a * d)) for a in (1e-2, 1e-3)]
        assert err[0] < 1e-3  # second order at 1 cm / 10 mrad
        assert 50 < err[0] / err[1] < 200, err


def test_the_rows_at_a_point_are_first_order_about_it():
    """points = "rollout": the position rows at an error point p are dp/dxi at p with the
    offset g(p) - C p (C p + offset = p(p): exact at the point, second order about it);
    the speed and tilt rows are the reference's; at p = 0 all are the reference's."""
    rng = np.random.default_rng(4)
    S = _stages(rng, 6)
    lim = StageConstraints(fence_lower=(-1, -2, 0.2), fence_upper=(1, 2, 3), speed_max=3.0,
                           tilt_max_deg=40.0).validated().limits_vector()  # fmt: skip
    C0, lo0, hi0 = stage_constraints.window_rows(S, lim)
    Cz, loz, hiz = stage_constraints.window_rows(S, lim, np.zeros((6, 9)))
    np.testing.assert_array_equal(Cz, C0)
    np.testing.assert_array_equal(loz, lo0)
    np.testing.assert_array_equal(hiz, hi0)
    P = np.concatenate([rng.normal(0, 0.8, (6, 3)), rng.normal(0, 1, (6, 3)),
                        rng.normal(0, 0.5, (6, 3))], axis=1)  # fmt: skip
    C, lo, hi = stage_constraints.window_rows(S, lim, P)
    np.testing.assert_array_equal(C[:, 3:], C0[:, 3:])
    np.testing.assert_array_equal(lo[:, 3:], lo0[:, 3:])
    h = 1e-6
    for k, s in enumerate(S):
        p = P[k]
        fd = np.column_stack([(_g(p + h * e, s) - _g(p - h * e, s)) / (2 * h) for e in np.eye(9)])
        np.testing.assert_allclose(C[k, 0:3], fd[0:3], rtol=0, atol=1e-8)
        gp = _g(p, s)[0:3]
        # row i: lo_i <= C_i xi <= hi_i with lo_i = limit - (g_i(p) - C_i p)
        np.testing.assert_allclose(np.array(lim[0:3]) - lo[k, 0:3], gp - C[k, 0:3] @ p,
                                   rtol=0, atol=1e-12)  # fmt: skip
        np.testing.assert_allclose(np.array(lim[3:6]) - hi[k, 0:3], gp - C[k, 0:3] @ p,
                                   rtol=0, atol=1e-12)  # fmt: skip
        d = rng.normal(size=9)
        d /= np.linalg.norm(d)
        lin = lambda xi: C[k, 0:3] @ xi + gp - C[k, 0:3] @ p  # noqa: E731
        err = [np.linalg.norm(_g(p + a * d, s)[0:3] - lin(p + a * d)) for a in (1e-2, 1e-3)]
        assert 50 < err[0] / err[1] < 200, err  # second order about the point
        assert np.max(np.abs(C[k, 0:3] - C0[k, 0:3])) > 1e-3  # not the reference's


def test_the_signs_of_the_rows():
    """p ~ p_r - R_r xi_p, v ~ v_r - R_r xi_v, e3'R e3 ~ r33 + e3'R_r skew(e3) xi_theta."""
    rng = np.random.default_rng(2)
    S = _stages(rng, 6)
    C, _, _ = stage_constraints.window_rows(S, NO_LIMITS)
    for k, s in enumerate(S):
        R_r, v = s[6:15].reshape(3, 3), s[3:6]
        np.testing.assert_allclose(C[k, 0:3, 6:9], -R_r, atol=1e-14)
        np.testing.assert_allclose(C[k, 0:3, 0:6], 0, atol=1e-14)
        speed = math.sqrt(v @ v + stage_constraints.SPEED_EPS**2)
        np.testing.assert_allclose(C[k, 3, 3:6], -(v @ R_r) / speed, atol=1e-14)
        np.testing.assert_allclose(C[k, 4, 0:3], E3 @ R_r @ skew(E3), atol=1e-14)
        np.testing.assert_allclose(C[k, 4, 3:9], 0, atol=1e-14)
    # at hover the speed and tilt rows vanish (their quantities are stationary there)
    hover = reference.hover(params=PARAMS).stages(np.array([0.0]))
    C, lo, hi = stage_constraints.window_rows(hover, (-1, -1, 0, 1, 1, 2, 0.5, 3.0, 30.0))
    assert np.all(C[0, 3:5] == 0) and lo[0, 4] < 0 and hi[0, 3] > 0  # met by g(0)


def test_the_bounds_are_the_limits_less_g0():
    rng = np.random.default_rng(3)
    s = _stages(rng, 1)
    lim = StageConstraints(
        tilt_max_deg=40.0,
        speed_max=3.0,
        floor=0.5,
        fence_lower=(-1, -2, 0.2),
        fence_upper=(1, 2, 3),
    ).validated()
    _, lo, hi = stage_constraints.window_rows(s, lim.limits_vector())
    g0 = _g(np.zeros(9), s[0])
    want_lo = [-1, -2, 0.5, -np.inf, math.cos(math.radians(40.0))] - g0  # floor above fence z
    want_hi = [1, 2, 3, 3.0, np.inf] - g0
    np.testing.assert_allclose(lo[0], want_lo, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(hi[0], want_hi, rtol=1e-15, atol=1e-15)
    _, lo, _ = stage_constraints.window_rows(
        s, dataclasses.replace(lim, floor=-5.0).limits_vector()
    )
    np.testing.assert_allclose(lo[0, 2], 0.2 - g0[2], rtol=1e-15)  # the fence's face above it


# --------------------------------------------------------------------------------------
# Config and validation
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, match",
    [
        (
            "tilt_max_deg",
            90.0,
            r"constraints.tilt_max_deg = 90.0 is invalid: allowed \(0.0, 90.0\)",
        ),
        ("tilt_max_deg", 0, r"constraints.tilt_max_deg = 0 is invalid"),
        ("speed_max", 0.0, r"constraints.speed_max = 0.0 is invalid: allowed \[0.01, 1000.0\]"),
        ("speed_max", float("nan"), r"constraints.speed_max = nan"),
        ("floor", float("inf"), r"constraints.floor = inf is invalid"),
        ("fence_lower", (0, 0), r"constraints.fence_lower = \(0, 0\) is invalid: allowed 3"),
        ("fence_upper", "abc", r"constraints.fence_upper = 'abc' is invalid"),
        ("soft", 1, r"constraints.soft = 1 is invalid: allowed true or false"),
        ("l1", -1.0, r"constraints.l1 = -1.0 is invalid"),
        ("l2", 0.0, r"constraints.l2 = 0.0 is invalid"),
        ("points", "stage", r"constraints.points = 'stage' is invalid: allowed 'reference'"),
    ],
)
def test_each_bad_field_is_named_with_its_range(field, value, match):
    with pytest.raises(ConfigError, match=match):
        StageConstraints(**{field: value}).validated()


def test_rows_at_the_rollouts_points_need_the_rollout():
    """points = "rollout" is refused, naming the field, by the codegen config and by
    SE23MPC when the model is linearised at the reference; accepted with the rollout."""
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    cons = StageConstraints(points="rollout")
    with pytest.raises(ConfigError, match=r"constraints.points = 'rollout' .*linearize"):
        dataclasses.replace(base, name="t-points", constraints=cons)
    with pytest.raises(ConfigError, match=r"SE23MPC.constraints.points = 'rollout'"):
        SE23MPC(base.mpc, PARAMS, 0.002, solver="riccati", constraints=cons)
    rollout = base.mpc.replace(linearize="rollout")
    cfg = dataclasses.replace(base, name="t-points", mpc=rollout, constraints=cons)
    assert cfg.constraints.points == "rollout" and cfg.to_dict()["constraints"]["points"]
    assert "points" not in StageConstraints().validated().to_dict()  # the hashes stay
    SE23MPC(rollout, PARAMS, 0.002, solver="riccati", constraints=cons)


def test_the_box_must_be_ordered_and_unknown_fields_are_named():
    with pytest.raises(
        ConfigError, match=r"constraints.fence_upper = .* > fence_lower .*y: 2 >= 1"
    ):
        StageConstraints(fence_lower=(0, 2, 0), fence_upper=(1, 1, 1)).validated()
    with pytest.raises(
        ConfigError, match=r"constraints.floor = 1.0 is invalid: allowed < fence_upper"
    ):
        StageConstraints(floor=1.0, fence_upper=(1, 1, 1)).validated()
    with pytest.raises(ConfigError, match=r"constraints.tilt_max"):
        StageConstraints.of("constraints", {"tilt_max": 30})
    data = {"name": "x", "mpc": {"terminal": "none"}, "constraints": {"speed_max": -1}}
    with pytest.raises(ConfigError, match=r"cfg: constraints.speed_max = -1"):
        config_from_dict(data, source="cfg")
    data["constraints"] = {"speed_max": 2.0}
    data["qp"] = {"solver": "condensed"}
    with pytest.raises(ConfigError, match=r"qp.solver = 'condensed' is invalid.*\[constraints\]"):
        config_from_dict(data, source="cfg")
    with pytest.raises(ConfigError, match=r"SE23MPC.constraints"):
        SE23MPC(constraints={"speed_max": 2.0})  # the default solver: Clarabel
    lim = StageConstraints(speed_max=2.0).validated()
    with pytest.raises(ConfigError, match=r"set_constraints.speed"):
        lim.with_limits({"speed": 1.0})
    assert lim.with_limits({"speed_max": None, "floor": 0.0}).limits() == {
        "fence_lower": None, "fence_upper": None, "floor": 0.0, "speed_max": None,
        "tilt_max_deg": None,
    }  # fmt: skip


def test_an_absent_table_keeps_the_configs_and_the_packaged_preview_has_its_rows():
    for name in ("mpc", "mpc-paper"):
        cfg = codegen.load_config(codegen.CONFIG_DIR / f"{name}.toml")
        assert cfg.constraints is None and "constraints" not in cfg.to_dict()
        manifest = runtime.load_library(name)[1]
        assert manifest["config_sha256"] == cfg.sha256()
        assert "constraints" not in manifest["config"]
    preview = codegen.load_config(codegen.CONFIG_DIR / "mpc-preview.toml")
    assert preview.constraints == preview_constraints().validated()
    assert preview.constraints.soft and preview.constraints.limits_vector() == NO_LIMITS
    # the Python mpc-preview is the packaged one: the stage-wise solver, the same rows
    hover = reference.hover(params=PARAMS)
    py = make_controller("mpc-preview", hover, PARAMS)
    assert py.solver == "riccati" and py.constraints == preview.constraints
    assert py.qp_max_iter == preview.qp.max_iter  # the twin stops where the C stops
    assert py.accepts_constraints
    assert not make_controller("mpc-preview-free", hover, PARAMS).accepts_constraints
    c = runtime.make_c_controller("mpc-preview-free", hover, PARAMS)
    assert c.name == "mpc-preview-free" and not c.accepts_constraints
    assert runtime.make_c_controller("mpc-preview", hover, PARAMS).accepts_constraints


# --------------------------------------------------------------------------------------
# The generated rows and step against the twin
# --------------------------------------------------------------------------------------


def _configs():
    from se23gen.controllers.lqr import RATE_LAG_Q
    from se23gen.controllers.mpc_config import PREVIEW_STEPS

    mpc = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    cons = StageConstraints(soft=True, l1=1e5, l2=1e2)
    qp = QPSettings(max_iter=1000)
    vz = (StateBound("v_z", -0.5, 0.5),)
    m = mpc.mpc
    return {
        "uniform": (m, qp, cons),
        "grid": (m.replace(horizon=len(PREVIEW_STEPS), steps=PREVIEW_STEPS), qp, cons),
        "noint-bounds": (m.replace(integral=False, Q=m.Q[:9]),
                         QPSettings(max_iter=1000, state_bounds=vz), cons),
        "lag": (m.replace(rate_lag=True, Q=m.Q + RATE_LAG_Q), qp, cons),
        "hard": (m, qp, StageConstraints(soft=False)),
        "rollout-points": (m.replace(linearize="rollout"), qp,
                           StageConstraints(soft=True, l1=1e5, l2=1e2, points="rollout")),
    }  # fmt: skip


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("stagecons")
    base = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    out = {}
    for key, (mc, qp, cons) in _configs().items():
        cfg = dataclasses.replace(base, name=f"t-sc-{key}", mpc=mc, qp=qp, constraints=cons)
        m = codegen.generate(cfg, root / cfg.name)
        assert m["qp_solver"] == "riccati"
        c = runtime.CMPC(directory=root / cfg.name, params=PARAMS, dt=0.002)
        out[key] = (c, cfg)
    return out


def _twin(cfg, **kw):
    return SE23MPC(cfg.mpc.replace(tight=True), PARAMS, 0.002, solver="riccati",
                   state_bounds=cfg.qp.state_bounds, constraints=cfg.constraints, **kw)  # fmt: skip


def _limits(rng, x):
    """Random limits near the state: each present or absent (None), the box around p."""
    lim = dict.fromkeys(STAGE_CONSTRAINT_LIMITS)
    if rng.random() < 0.8:
        lim["fence_lower"] = tuple(x[0:3] - rng.uniform(0.01, 0.3, 3))
        lim["fence_upper"] = tuple(x[0:3] + rng.uniform(0.01, 0.3, 3))
    if rng.random() < 0.5:
        lim["floor"] = float(x[2] - rng.uniform(0.0, 0.2))
    if rng.random() < 0.7:
        lim["speed_max"] = float(np.linalg.norm(x[3:6]) + rng.uniform(-0.3, 0.3))
    if rng.random() < 0.7:
        tilt = math.degrees(math.acos(min(1.0, x[14])))
        lim["tilt_max_deg"] = float(np.clip(tilt + rng.uniform(-3, 3), 1.0, 89.0))
    return lim


@pytest.mark.parametrize("key", ["uniform", "grid", "noint-bounds", "lag", "rollout-points"])
def test_the_c_rows_are_the_twins(folders, key):
    """After a step, the C's general rows (C, lc, uc of every stage) are the twin's, to
    round-off, on random references and random limits (the state bounds first);
    "rollout-points": the position rows at the rollout's points (a first step: the
    rollout of zero inputs from the measured error)."""
    c, cfg = folders[key]
    py = _twin(cfg)
    rng = np.random.default_rng(20)
    N = cfg.mpc.horizon
    for trial in range(6):
        ref = reference.named(REFS[trial % 3], PARAMS, 20.0)
        t = float(rng.uniform(0, 10))
        W = WindowSampler.of(ref, c)(t)
        x = _perturbed(rng, W[0], 0.1)
        lim = _limits(rng, x)
        c.set_constraints(lim)
        py.set_constraints(lim)
        c.reset()
        c.step(t, x, W)
        got = c.last_rows()
        points = None
        if cfg.constraints.points == "rollout":
            py.reset()
            points = py.rollout_models(W, error_and_rotation(x, W[0])[0])[3]
        want = _state_rows(py.state_bounds, N, py.nx, py.constraints, W, points)
        C = np.concatenate([want["C"], want["CN"][None]])
        lc = np.concatenate([want["lc"], want["lcN"][None]])
        uc = np.concatenate([want["uc"], want["ucN"][None]])
        assert got["C"].shape == C.shape
        np.testing.assert_allclose(got["C"], C, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(got["lc"], lc, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(got["uc"], uc, rtol=1e-13, atol=1e-13)
        assert np.all(np.isinf(got["lc"][0])) and np.all(got["C"][0, -5:] == 0)  # stage 0 free
        assert np.all(got["C"][1:, -5:, 9:] == 0)  # the rows act on xi only


@pytest.mark.parametrize("key", ["uniform", "grid", "rollout-points"])
def test_the_c_step_equals_the_twin_with_active_rows(folders, key):
    """The C step and SE23MPC(constraints=...) under limits near the state: the same
    statuses, the inputs to 1e-8 of the bound range; the rows change the answer."""
    c, cfg = folders[key]
    py = _twin(cfg)
    free = _twin(cfg.__class__(**{**cfg.__dict__, "constraints": None}))
    rng = np.random.default_rng(21)
    worst, changed = 0.0, 0
    for trial in range(8):
        ref = reference.named(REFS[trial % 2], PARAMS, 20.0)
        sc, sp = WindowSampler.of(ref, c), WindowSampler.of(ref, py)
        t = float(rng.uniform(0, 10))
        x = _perturbed(rng, sc(t)[0], 0.1)
        lim = _limits(rng, x)
        c.set_constraints(lim)
        py.set_constraints(lim)
        for ctl in (c, py, free):
            ctl.reset()
        for k in range(3):
            tk = t + 0.002 * k
            uc, ic = c.step(tk, x, sc(tk))
            up, ip = py.step(tk, x, sp(tk))
            uf, _ = free.step(tk, x, sp(tk))
            assert ic.status == ip.status == Status.OK, (trial, k, ic, ip)
            assert ic.iterations == ip.iterations, (trial, k, ic, ip)  # the same decisions
            worst = max(worst, float(np.max(np.abs(uc - up) / SPAN)))
            changed += bool(np.max(np.abs(up - uf) / SPAN) > 1e-6)
    assert worst <= 1e-8, worst
    assert changed >= 8, changed


def test_hard_rows_that_cannot_be_met_are_infeasible_soft_rows_absorb(folders):
    """A fence 1 m behind the vehicle: no input moves it there within the window's first
    stages; hard rows make the step INFEASIBLE (a finite input), soft ones are OK."""
    ref = reference.named("circle-fast", PARAMS, 20.0)
    for key, want in (("hard", Status.INFEASIBLE), ("uniform", Status.OK)):
        c, _ = folders[key]
        W = WindowSampler.of(ref, c)(1.0)
        x = _perturbed(np.random.default_rng(4), W[0], 0.0)
        c.reset()
        c.set_constraints({"fence_lower": (-10, -10, -10), "fence_upper": tuple(x[0:3] - 1.0)})
        u, info = c.step(1.0, x, W)
        assert info.status == want, key
        assert np.all(np.isfinite(u))
        c.set_constraints({"fence_lower": None, "fence_upper": None})
        assert c.step(1.002, x, W)[1].status == Status.OK


# --------------------------------------------------------------------------------------
# The run-time setter
# --------------------------------------------------------------------------------------


def test_set_constraints_validates_and_leaves_the_limits_on_refusal(folders):
    c, cfg = folders["uniform"]
    py = _twin(cfg)
    good = {"fence_lower": (-1, -1, 0), "fence_upper": (1, 1, 2), "floor": 0.1,
            "speed_max": 4.0, "tilt_max_deg": 45.0}  # fmt: skip
    for ctl in (c, py):
        ctl.set_constraints(good)
        before = ctl.constraints
        for name, value, match in (
            ("tilt_max_deg", 95.0, "tilt_max_deg"),
            ("speed_max", -1.0, "speed_max"),
            ("floor", float("nan"), "floor"),
            ("fence_upper", (1, 1, -1), "fence_upper"),
            ("fence_lower", (0, 0), "fence_lower"),
            ("fence", (0, 0, 0), "fence"),
        ):
            with pytest.raises(ConfigError, match=rf"set_constraints.{match}"):
                ctl.set_constraints({name: value})
            assert ctl.constraints == before
    want = StageConstraints(**good).validated().limits_vector()
    assert c.get_constraints() == want
    # a run's Constraints: its fence, floor = the fence's bottom, tilt; the speed kept
    run = Constraints(fence_min=(-2, -2, 0.5), fence_max=(2, 2, 3), tilt_max_deg=50.0)
    py.set_constraints(run)
    assert py.constraints.limits_vector() == (-2, -2, 0.5, 2, 2, 3, 0.5, 4.0, 50.0)
    # the C's own check: each bad value SE23_INVALID_INPUT, the limits unchanged
    lib, ws = c._lib, c._open()
    inf = float("inf")
    for i, bad in enumerate([math.nan, inf, -inf, 2e6]):
        for j in range(9):
            v = list(want)
            if (bad == -inf) == (j in (0, 1, 2, 6)) and math.isinf(bad):
                continue  # that field's "absent"
            v[j] = bad
            s = runtime._MPCConstraints(tuple(v[0:3]), tuple(v[3:6]), *v[6:])
            assert lib.mpc_set_constraints(ws, ctypes.byref(s)) == 2, (i, j, v)
    for j, v in ((6, 2.5), (7, 0.001), (8, 0.0), (8, 90.0)):  # floor above the box, ...
        w = list(want)
        w[j] = v
        s = runtime._MPCConstraints(tuple(w[0:3]), tuple(w[3:6]), *w[6:])
        assert lib.mpc_set_constraints(ws, ctypes.byref(s)) == 2, (j, v)
    assert lib.mpc_set_constraints(ws, None) == 2
    assert c.get_constraints() == want
    # absent limits are the infinities; reset keeps the limits
    c.set_constraints({k: None for k in good})
    c.reset()
    assert c.get_constraints() == NO_LIMITS
    # the layout of the mirrored struct is the C's (checked at load, here by hand)
    assert lib.mpc_layout(2, -1) == ctypes.sizeof(runtime._MPCConstraints)
    assert lib.mpc_layout(2, 4) == runtime._MPCConstraints.tilt_max_deg.offset
    assert runtime.load_library("mpc")[0].mpc_layout(2, -1) == -1  # no [constraints]


# --------------------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------------------


def test_the_runner_hands_the_constraints_to_a_controller_that_takes_them():
    sc = scenarios.make("aggressive")
    ref = reference.named("circle-fast", sc.controller_params, 1.0)
    seen = []

    class Taking:
        name, n_stages, window_step, accepts_constraints = "t", 1, 0.002, True

        def reset(self):
            pass

        def set_constraints(self, limits):
            seen.append(limits)

        def step(self, t, x, w):
            from se23gen.controllers.base import StepInfo

            return np.concatenate([[w[0][15]], w[0][16:19]]), StepInfo(Status.OK, 0.0, 0)

    simulate(Taking(), ref, sc, 0.01, 0)
    cons = sc.constraints.derive(ref, 0.01, sc.dt)
    assert seen == [cons.stage_limits()]
    assert seen[0]["floor"] == cons.floor_m and seen[0]["tilt_max_deg"] == cons.tilt_max_deg
    refusing = Taking()
    refusing.accepts_constraints = False
    simulate(refusing, ref, sc, 0.01, 0)
    assert len(seen) == 1


def test_a_soft_fence_keeps_the_vehicle_closer_to_it():
    """circle-fast (radius 1.5 m) with a fence face at x = -1.2 m: the C mpc-preview
    handed the fence leaves it by far less than the same controller not handed it."""
    sc = scenarios.make("aggressive")
    P = sc.controller_params
    ref = reference.named("circle-fast", P, 3.0)
    cons = Constraints(fence_min=(-1.2, -10.0, -10.0), fence_max=(10.0, 10.0, 10.0),
                       tilt_max_deg=89.0)  # fmt: skip
    worst = {}
    for name in ("mpc-preview", "mpc-preview-free"):
        c = runtime.make_c_controller(name, ref, P, dt=sc.dt)
        m = simulate(c, ref, sc, 3.0, 0, constraints=cons).metrics()
        assert not m["diverged"]
        worst[name] = m["fence_violation_worst_m"]
    assert worst["mpc-preview-free"] > 0.15, worst  # the reference leaves the fence by 0.3 m
    assert worst["mpc-preview"] < 0.25 * worst["mpc-preview-free"], worst
