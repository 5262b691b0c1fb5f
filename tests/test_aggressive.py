"""The ``aggressive`` scenario, its constraints (se23gen.sim.constraints) and the violation metrics.

The numbers of the scenario (what the fast references demand, the geofence and tilt limit
derived as defined), the metrics on synthetic trajectories with known violations (exact
counts, worst excess, time outside), the refusal of bad values (every error names its
field), and the CLI's compare / montecarlo on it.  Randomness is seeded; nothing is timed.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from se23gen import montecarlo, reference, runs
from se23gen.cli import main
from se23gen.controllers.base import Status, StepInfo
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.report import CONSTRAINT_TABLE_FIELDS, TABLE_FIELDS, markdown_table, table_fields
from se23gen.sim import (
    METRIC_FIELDS,
    VIOLATION_FIELDS,
    Constraints,
    ConstraintSpec,
    Scenario,
    SimResult,
    aggressive,
    montecarlo_sample,
    paper,
    realistic,
    simulate,
)
from se23gen.sim.constraints import reference_demand, tilt_deg, violations
from se23gen.sim.scenarios import SCENARIOS

FAST = ("circle-fast", "lemniscate-fast")
DT = 0.002


# --------------------------------------------------------------------------------------
# The scenario and the numbers derived from its references
# --------------------------------------------------------------------------------------


def test_aggressive_is_realistic_from_the_trajectory_start_with_constraints():
    sc, r = aggressive(), realistic()
    assert SCENARIOS["aggressive"] is aggressive and runs.SCENARIOS[-1] == "aggressive"
    assert sc.name == "aggressive" and sc.hover_start_s == 0.0 and sc.hover_steps == 0
    assert sc.constraints == ConstraintSpec(fence_margin_m=0.3, tilt_margin_deg=5.0)
    same = r.replace(
        name="aggressive", hover_start_s=0.0, constraints=sc.constraints, estimator="model_kf"
    )
    assert sc == same  # sensing, delay, rate lag, mass error and gust are realistic's
    assert r.estimator == "none"  # realistic's controllers see the measurement itself
    assert sc.plant.mass == 1.05 and sc.controller_params.mass == 1.0
    assert sc.plant.rate_time_constant == 0.030 and sc.delay_steps == 5
    assert sc.vel_estimator == "fd_lowpass" and sc.pose_rate_hz == 100.0
    assert sc.gust_force_n == (1.0, 0.0, 0.0) and sc.gust_duration_s == 1.0
    assert runs.default_trajectories("aggressive") == FAST
    assert runs.default_controllers("aggressive") == ("mpc", "lqr", "pid")
    assert runs.default_trajectories("paper") == ("circle",)
    assert runs.default_controllers("realistic") == runs.COMPARED


def test_scenario_json_carries_the_constraints_and_omits_none():
    sc = aggressive()
    text = sc.to_json()
    assert '"constraints":{"fence_margin_m":0.3,"tilt_margin_deg":5.0}' in text
    assert Scenario.from_json(text) == sc
    for other in (paper(), realistic(), montecarlo_sample(np.random.default_rng(0))):
        assert "constraints" not in other.to_dict()  # unchanged JSON of the others
        assert Scenario.from_json(other.to_json()) == other


@pytest.mark.parametrize(
    "name, thrust_frac, tilt, box",
    [
        ("circle-fast", 0.740, 56.47, ((-1.5, -1.5, 1.0), (1.5, 1.5, 1.0))),
        ("lemniscate-fast", 0.708, 54.72, ((-5.0, -2.5, 1.0), (5.0, 2.5, 1.0))),
    ],
)
def test_fast_references_demand_and_the_derived_fence_and_tilt_limit(name, thrust_frac, tilt, box):
    sc = aggressive()
    ref = reference.named(name, sc.controller_params)
    d = reference_demand(ref, ref.duration, DT)
    assert d.thrust_peak_frac >= 0.70 and d.tilt_peak_deg >= 35.0  # the demand
    assert d.thrust_peak_frac == pytest.approx(thrust_frac, abs=1e-3)
    assert d.tilt_peak_deg == pytest.approx(tilt, abs=0.01)
    assert d.thrust_max_n == sc.controller_params.thrust_max == 24.0
    # the samples' peaks are the peaks of the reference on [0, duration]
    S = ref.stages(DT * np.arange(int(round(ref.duration / DT)) + 1))
    assert d.thrust_peak_n == S[:, 15].max()
    assert d.tilt_peak_deg == tilt_deg(S[:, 6:15]).max()
    c = sc.constraints.derive(ref, ref.duration, DT)
    # geofence: the bounding box of the samples grown by 0.3 m (the closed-form box to 1e-5)
    np.testing.assert_allclose(c.fence_min, np.array(box[0]) - 0.3, atol=1e-5)
    np.testing.assert_allclose(c.fence_max, np.array(box[1]) + 0.3, atol=1e-5)
    assert c.fence_min == tuple(S[:, 0:3].min(axis=0) - 0.3)
    assert c.fence_max == tuple(S[:, 0:3].max(axis=0) + 0.3)
    assert c.floor_m == c.fence_min[2] == pytest.approx(0.7, abs=1e-12)
    assert c.tilt_max_deg == d.tilt_peak_deg + 5.0
    assert c.fence_tuple() == (
        c.fence_min[0],
        c.fence_max[0],
        c.fence_min[1],
        c.fence_max[1],
        c.fence_min[2],
        c.fence_max[2],
    )
    # what compare prints and writes for a 30 s run: the same box (periodic) and limit
    info = runs.constraint_summary("aggressive", name, 30.0)
    np.testing.assert_allclose(info["constraints"]["fence_min"], c.fence_min, atol=1e-9)
    np.testing.assert_allclose(info["constraints"]["fence_max"], c.fence_max, atol=1e-9)
    assert info["constraints"]["tilt_max_deg"] == pytest.approx(c.tilt_max_deg, abs=1e-9)
    assert info["demand"]["thrust_peak_frac"] >= 0.70
    assert runs.constraint_summary("paper", name) is None


class _Feedforward:
    name = "feedforward"
    n_stages = 1
    window_step = DT

    def reset(self):
        pass

    def step(self, t, state, window):
        return window[0, 15:19].copy(), StepInfo(Status.OK, 1e-5, 1)


def test_a_run_measures_against_the_constraints_its_scenario_derives():
    sc = aggressive(gust_duration_s=0.0)
    ref = reference.named("circle-fast", sc.controller_params)
    res = simulate(_Feedforward(), ref, sc, 0.1, seed=0)
    assert res.constraints == sc.constraints.derive(ref, 0.1, DT)
    m = res.metrics()
    assert tuple(m) == (*METRIC_FIELDS, *VIOLATION_FIELDS, "constraints")
    assert m["constraints"] == res.constraints.to_dict()
    json.dumps(m)
    # given constraints replace the derived ones; a scenario without has none
    tight = Constraints((-9.0, -9.0, 5.0), (9.0, 9.0, 6.0), 10.0)
    m = simulate(_Feedforward(), ref, sc, 0.1, seed=0, constraints=tight).metrics()
    assert m["fence_violation_samples"] == m["tilt_violation_samples"] == 50  # every row
    assert m["fence_violation_time_pct"] == m["tilt_violation_time_pct"] == 100.0
    plain = simulate(_Feedforward(), ref, sc.replace(constraints=None), 0.1, seed=0)
    assert plain.constraints is None and tuple(plain.metrics()) == METRIC_FIELDS


# --------------------------------------------------------------------------------------
# Violation metrics on synthetic trajectories
# --------------------------------------------------------------------------------------

BOX = Constraints(fence_min=(0.0, 0.0, 0.0), fence_max=(1.0, 1.0, 1.0), tilt_max_deg=30.0)


def _tilted(deg: float) -> np.ndarray:
    return so3_exp(np.array([math.radians(deg), 0.0, 0.0])).reshape(9)


def test_violations_count_worst_and_time_of_known_excursions():
    p = np.array(
        [
            [0.5, 0.5, 0.5],  # inside
            [1.2, 0.5, 0.5],  # 0.2 m past x
            [1.3, 1.4, 0.5],  # corner: sqrt(0.3^2 + 0.4^2) = 0.5 m
            [1.0, 1.0, 1.0],  # on the corner: inside
            [0.5, 0.5, -0.1],  # 0.1 m below the floor
            [0.0, 0.5, 0.5],  # on a face: inside
            [np.nan, 0.5, 0.5],  # non-finite: left out
            [0.5, 0.5, 0.5],
        ]
    )
    tilts = [10.0, 29.0, 31.0, 45.0, 30.5, 0.0, 60.0, 5.0]
    R = np.array([_tilted(a) for a in tilts])
    out = violations(BOX, p, R, dt=0.01)
    assert tuple(out) == VIOLATION_FIELDS
    assert out["fence_violation_samples"] == 3
    assert out["fence_violation_worst_m"] == pytest.approx(0.5, abs=1e-12)
    assert out["fence_violation_time_s"] == pytest.approx(0.03, abs=1e-15)
    assert out["fence_violation_time_pct"] == pytest.approx(100.0 * 3 / 8, abs=1e-12)
    assert out["tilt_violation_samples"] == 3  # 31, 45, 30.5; the 60 deg row is not finite
    assert out["tilt_violation_worst_deg"] == pytest.approx(15.0, abs=1e-9)
    assert out["tilt_violation_time_s"] == pytest.approx(0.03, abs=1e-15)
    assert out["tilt_violation_time_pct"] == pytest.approx(37.5, abs=1e-12)
    np.testing.assert_allclose(BOX.fence_excess(p[:6]), [0.0, 0.2, 0.5, 0.0, 0.1, 0.0], atol=1e-15)
    assert list(BOX.contains(p[:6])) == [True, False, False, True, False, True]
    clean = violations(BOX, p[[0, 3, 5]], R[[0, 1, 5]], dt=0.01)
    assert clean == {
        k: (0 if k.endswith("samples") else 0.0) for k in VIOLATION_FIELDS
    }  # nothing outside: zeros, not NaN
    none = violations(BOX, np.zeros((0, 3)), np.zeros((0, 9)), dt=0.01)
    assert none["fence_violation_samples"] == 0 and math.isnan(none["fence_violation_time_pct"])


def _result(p, tilts, n_hover=2, constraints=BOX):
    n = len(p)
    state = np.zeros((n, 18))
    state[:, 0:3] = p
    state[:, 6:15] = [_tilted(a) for a in tilts]
    ref = np.zeros((n, 19))
    ref[:, 0:3] = 0.5
    ref[:, 6:15] = np.eye(3).reshape(9)
    ref[:, 15] = 9.81
    u = np.tile([9.81, 0.0, 0.0, 0.0], (n, 1))
    return SimResult(
        t=0.002 * (np.arange(n) - n_hover),
        state=state,
        ref=ref,
        u=u,
        status=np.zeros(n, dtype=int),
        solve_time_s=np.full(n, 1e-5),
        iterations=np.ones(n, dtype=int),
        tracking=np.arange(n) >= n_hover,
        controller="c",
        trajectory="traj",
        scenario="sc",
        dt=0.002,
        duration=0.002 * (n - n_hover),
        limits=(0.5, 24.0, (3.84, 3.84, 3.49)),
        constraints=constraints,
    )


def test_run_metrics_count_only_the_tracking_rows():
    p = [[5.0, 5.0, 5.0], [5.0, 5.0, 5.0]]  # hover rows far outside: not counted
    p += [[0.5, 0.5, 0.5]] * 6 + [[0.5, 1.25, 0.5]] * 3 + [[0.5, 0.5, 0.5]]
    tilts = [80.0, 80.0] + [0.0] * 4 + [40.0, 35.0] + [0.0] * 4
    m = _result(np.array(p), tilts).metrics()
    assert (m["fence_violation_samples"], m["tilt_violation_samples"]) == (3, 2)
    assert m["fence_violation_worst_m"] == pytest.approx(0.25, abs=1e-12)
    assert m["tilt_violation_worst_deg"] == pytest.approx(10.0, abs=1e-9)
    assert m["fence_violation_time_s"] == pytest.approx(0.006, abs=1e-15)
    assert m["tilt_violation_time_s"] == pytest.approx(0.004, abs=1e-15)
    assert m["fence_violation_time_pct"] == pytest.approx(30.0, abs=1e-12)
    assert m["tilt_violation_time_pct"] == pytest.approx(20.0, abs=1e-12)
    assert m["diverged"] is False and m["pos_err_max_m"] == pytest.approx(0.75, abs=1e-12)
    assert m["constraints"] == {
        "fence_min": [0.0, 0.0, 0.0],
        "fence_max": [1.0, 1.0, 1.0],
        "tilt_max_deg": 30.0,
    }
    plain = _result(np.array(p), tilts, constraints=None).metrics()
    assert tuple(plain) == METRIC_FIELDS
    assert {k: plain[k] for k in METRIC_FIELDS} == {k: m[k] for k in METRIC_FIELDS}


def test_the_table_adds_trajectory_and_violation_columns_only_with_constraints():
    p = np.array([[0.5, 0.5, 0.5]] * 3 + [[1.1, 0.5, 0.5]])
    with_c = _result(p, [0.0] * 4, n_hover=0).metrics()
    without = _result(p, [0.0] * 4, n_hover=0, constraints=None).metrics()
    assert table_fields([without]) is TABLE_FIELDS
    fields = table_fields([with_c])
    assert [k for k, _, _ in fields[:2]] == ["controller", "trajectory"]
    assert fields[2:] == TABLE_FIELDS[1:] + CONSTRAINT_TABLE_FIELDS
    row = markdown_table([with_c]).splitlines()[2]
    assert "| c | traj | False |" in row and "| 1 | 0.1000 | 0.002 | 25.00 | 0 |" in row
    assert "fence" not in markdown_table([without])


# --------------------------------------------------------------------------------------
# Bad values: refused, the field named
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: ConstraintSpec(fence_margin_m=0.0), "ConstraintSpec.fence_margin_m"),
        (lambda: ConstraintSpec(fence_margin_m=-0.3), "ConstraintSpec.fence_margin_m"),
        (lambda: ConstraintSpec(fence_margin_m=True), "ConstraintSpec.fence_margin_m"),
        (lambda: ConstraintSpec(fence_margin_m="0.3"), "ConstraintSpec.fence_margin_m"),
        (lambda: ConstraintSpec(tilt_margin_deg=90.0), "ConstraintSpec.tilt_margin_deg"),
        (lambda: ConstraintSpec(tilt_margin_deg=math.nan), "ConstraintSpec.tilt_margin_deg"),
        (lambda: Constraints((0, 0, 0), (1, -1, 1), 30.0), "Constraints.fence_max"),
        (lambda: Constraints((0, 0), (1, 1, 1), 30.0), "Constraints.fence_min"),
        (lambda: Constraints((0, 0, 0), (1, 1, math.inf), 30.0), "Constraints.fence_max"),
        (lambda: Constraints((0, 0, 0), (1, 1, 1), 0.0), "Constraints.tilt_max_deg"),
        (lambda: Constraints((0, 0, 0), (1, 1, 1), 90.0), "Constraints.tilt_max_deg"),
        (lambda: aggressive(constraints="tight"), "Scenario.constraints"),
        (lambda: aggressive(constraints={"margin": 1.0}), "Scenario.constraints.margin"),
        (
            lambda: aggressive(constraints={"fence_margin_m": -1.0}),
            "ConstraintSpec.fence_margin_m",
        ),
        (lambda: violations(BOX, np.zeros((2, 3)), np.zeros((3, 9)), 0.01), "violations.R"),
        (lambda: violations(BOX, np.zeros((2, 3)), np.zeros((2, 9)), 0.0), "violations.dt"),
        (lambda: violations("box", np.zeros((2, 3)), np.zeros((2, 9)), 0.01), "violations."),
    ],
)
def test_bad_values_are_refused_naming_the_field(make, field):
    with pytest.raises(ConfigError) as e:
        make()
    assert e.value.field.startswith(field)


def test_a_tilt_limit_past_90_degrees_is_refused_at_derivation():
    ref = reference.named("circle-fast", aggressive().controller_params)
    with pytest.raises(ConfigError) as e:
        ConstraintSpec(tilt_margin_deg=40.0).derive(ref, 2.0, DT)  # 56.5 + 40 > 90
    assert e.value.field == "ConstraintSpec.tilt_margin_deg" and "56.47" in e.value.allowed
    with pytest.raises(ConfigError) as e:
        simulate(_Feedforward(), ref, aggressive(), 0.1, seed=0, constraints={"tilt": 1})
    assert e.value.field == "simulate.constraints"


# --------------------------------------------------------------------------------------
# Monte-Carlo starts inside the geofence
# --------------------------------------------------------------------------------------


def test_montecarlo_starts_are_inside_the_fence_and_within_the_ball():
    sc = aggressive()
    ref = reference.named("circle-fast", sc.controller_params)
    fence = sc.constraints.derive(ref, 15.0, DT)
    p0 = ref.sample(0.0).p
    rng = np.random.default_rng(7)
    draws = [montecarlo_sample(rng, sc, fence=fence, start=p0) for _ in range(200)]
    dp = np.array([d.init_pos_offset_m for d in draws])
    assert np.all(fence.contains(p0 + dp))
    assert np.all(np.linalg.norm(dp, axis=1) <= 1.0)
    assert np.max(np.linalg.norm(dp, axis=1)) > 0.8  # the ball is used, not only near p0
    # the fence holds the start only 0.3 m above and below: z offsets within it
    assert np.all(np.abs(dp[:, 2]) <= 0.3 + 1e-12) and np.ptp(dp[:, 2]) > 0.5
    assert all(d.name == "aggressive-mc" and d.constraints == sc.constraints for d in draws)
    # a fence that holds the whole ball changes nothing: the draws of before, exactly
    wide = Constraints((-9.0, -9.0, -9.0), (9.0, 9.0, 9.0), 80.0)
    a = montecarlo_sample(np.random.default_rng(3), sc, fence=wide, start=p0)
    assert a == montecarlo_sample(np.random.default_rng(3), sc)


def test_montecarlo_refuses_a_fence_that_holds_no_start():
    far = Constraints((10.0, 10.0, 10.0), (11.0, 11.0, 11.0), 60.0)
    with pytest.raises(ConfigError) as e:
        montecarlo_sample(np.random.default_rng(0), aggressive(), fence=far, start=(0, 0, 1))
    assert e.value.field == "montecarlo_sample.fence"
    with pytest.raises(ConfigError) as e:
        montecarlo_sample(
            np.random.default_rng(0), aggressive(), fence=far.to_dict(), start=(0,) * 3
        )
    assert e.value.field == "montecarlo_sample.fence"
    with pytest.raises(ConfigError) as e:
        montecarlo_sample(np.random.default_rng(0), aggressive(), fence=far, start=None)
    assert e.value.field == "montecarlo_sample.start"


def test_constraint_summary_of_a_campaign():
    recs = [
        {"fence_violation_worst_m": w, "tilt_violation_worst_deg": t, "diverged": d}
        | {"pos_err_ss_m": 0.01, "converged": not d}
        for w, t, d in ((0.0, 0.0, False), (0.02, 1.5, False), (0.07, 0.0, True), (0.051, 0, False))
    ]
    s = montecarlo.summarise(recs)
    assert {k: s[k] for k in montecarlo.CONSTRAINT_SUMMARY} == {
        "diverged_runs": 1,
        "fence_exit_runs": 3,
        "fence_exit_past_5cm_runs": 2,
        "fence_violation_worst_m_max": 0.07,
        "tilt_exit_runs": 1,
        "tilt_violation_worst_deg_max": 1.5,
    }
    plain = montecarlo.summarise([{"pos_err_ss_m": 0.01, "converged": True}])
    assert not set(montecarlo.CONSTRAINT_SUMMARY) & set(plain)


# --------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------


def test_compare_on_aggressive_flies_both_fast_trajectories(tmp_path, capsys):
    path = tmp_path / "cmp.json"
    argv = ["compare", "--scenario", "aggressive", "--duration", "0.2", "--workers", "1"]
    assert main([*argv, "--controllers", "pid,lqr", "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    assert [(r["controller"], r["trajectory"]) for r in data["runs"]] == [
        ("pid", "circle-fast"),
        ("lqr", "circle-fast"),
        ("pid", "lemniscate-fast"),
        ("lqr", "lemniscate-fast"),
    ]
    assert set(data["references"]) == set(FAST)
    for r in data["runs"]:
        assert set(VIOLATION_FIELDS) <= set(r)
        assert r["constraints"] == data["references"][r["trajectory"]]["constraints"]
    out = capsys.readouterr().out
    assert "circle-fast: reference peak thrust 17.76 N = 74.0 % of thrust_max" in out
    assert "tilt limit 61.47 deg" in out and "fence worst [m]" in out
    assert main([*argv, "--controllers", "pid,foo"]) == 2
    assert "--controllers" in capsys.readouterr().err


@pytest.mark.slow
def test_compare_on_aggressive_writes_a_report_per_trajectory(tmp_path):
    plots = tmp_path / "plots"
    argv = ["compare", "--scenario", "aggressive", "--duration", "0.2", "--workers", "1"]
    assert main([*argv, "--controllers", "lqr", "--plots", str(plots)]) == 0
    for t in FAST:  # one report per trajectory, with the constraint figures
        report = (plots / t / "report.md").read_text()
        assert "| lqr | " + t + " |" in report and "fence worst [m]" in report
        assert (plots / t / "constraints_lqr.png").stat().st_size > 1000
        assert "--trajectory " + t + " " in report and "--controllers lqr" in report
    assert not (plots / "report.md").exists()


def test_montecarlo_on_aggressive_reports_the_constraint_summary(tmp_path, capsys):
    path = tmp_path / "mc.json"
    argv = ["montecarlo", "--scenario", "aggressive", "--controller", "pid", "--runs", "2"]
    argv += ["--duration", "0.2", "--workers", "1", "--no-progress", "--json", str(path)]
    assert main(argv) == 0
    data = json.loads(path.read_text())
    assert set(montecarlo.CONSTRAINT_SUMMARY) <= set(data)
    assert all(r["trajectory"] == "circle-fast" and r["scenario"] == "aggressive-mc"
               for r in data["records"])  # fmt: skip
    assert "fence_exit_past_5cm_runs=" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["mpc", "mpc-preview"])
def test_the_bridge_flies_the_aggressive_circle_inside_its_limits_in_lockstep(controller):
    """``se23gen fly --lockstep --scenario aggressive --trajectory circle-fast``: the track is
    entered from rest, the bridge's tilt limit and fence are the scenario's, the estimate
    is the model-aided filter's; the flight completes with no failsafe and no tilt clip.
    mpc-preview (C) flies the drag-aware reference with the bridge's fence and tilt limit
    as its stage constraints.  20 s: with the limiter's old 0.1 s look-ahead its
    levelling fired from 11 s on, at 57-58 deg, and fought mpc-preview into a geofence
    breach (safety.SetpointLimiter)."""
    from firmware_bridge.harness import lockstep_flight

    fly = {"scenario": "aggressive", "trajectory": "circle-fast", "duration": 20.0,
           "controller": controller, "backend": "c"}  # fmt: skip
    sitl_cfg = {"scenario": "aggressive", "trajectory": "circle-fast"}
    comp, sitl, _, _ = lockstep_flight(fly=fly, sitl=sitl_cfg, seconds=400.0)
    s = comp.summary()
    assert (s["state"], s["exit_reason"]) == ("done", "flight complete")
    assert s["failsafe_events"] == 0 and s["tilt_limited"] == 0
    assert comp.est.kf is not None  # the scenario's estimator
    assert s["pos_err_rms_m"] < 0.05  # (mpc with fd_lowpass: 0.17 m on the same flight)
    if controller == "mpc-preview":
        lim = comp.ctrl.get_constraints()
        assert lim[8] == pytest.approx(comp.tilt_max_deg)
        assert all(lo < 0.0 for lo in lim[0:2]) and lim[6] <= 0.0


def test_the_bridge_hands_its_fence_and_tilt_limit_to_an_mpc_that_takes_constraints():
    """mission.hand_limits: mpc-preview (C) takes the bridge's geofence box, its bottom as
    the floor, and the limiter's tilt limit (read back from the C workspace); mpc has no
    stage constraints and is left alone; a limit the controller refuses is a FlyError
    naming it, not a flight without it."""
    from firmware_bridge.mission import FlyError, hand_limits
    from firmware_bridge.safety import Geofence
    from se23gen.runtime import CMPC

    fence = Geofence(lo=np.array([-2.0, -1.5, -0.5]), hi=np.array([2.5, 1.0, 2.0]))
    preview = CMPC("mpc-preview", dt=DT)
    assert hand_limits(preview, fence, 61.5)
    got = preview.get_constraints()
    np.testing.assert_allclose(got[0:3], fence.lo)
    np.testing.assert_allclose(got[3:6], fence.hi)
    assert got[6] == pytest.approx(-0.5) and got[8] == pytest.approx(61.5)
    assert not hand_limits(CMPC("mpc", dt=DT), fence, 61.5)
    with pytest.raises(FlyError, match="tilt_max_deg"):
        hand_limits(preview, fence, 120.0)
    np.testing.assert_allclose(preview.get_constraints()[8], 61.5)  # unchanged
