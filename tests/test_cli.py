"""The se23gen command: listed commands, outputs and every error path."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from se23gen import reference
from se23gen.cli import main


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("verify", "reference", "params"):
        assert cmd in out


def test_console_entry_point_runs_as_module():
    out = subprocess.run(
        [sys.executable, "-m", "se23gen", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("se23gen ")


@pytest.mark.slow
def test_verify_passes_and_writes_json(tmp_path, capsys):
    path = tmp_path / "verify.json"
    assert main(["verify", "--samples", "20", "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    assert data["results"] and all(r["ok"] for r in data["results"])
    assert {r["source"] for r in data["results"]} >= {"circle", "lemniscate", "helix", "hover"}
    assert max(r["max_abs_A_vs_jacobian"] for r in data["results"]) <= 1e-9
    assert "random(seed=0)" in capsys.readouterr().out


def test_reference_csv_matches_the_reference(tmp_path):
    path = tmp_path / "c.csv"
    assert main(["reference", "--trajectory", "circle", "--dt", "0.5", "--out", str(path)]) == 0
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == 61  # 0 .. 30 s every 0.5 s
    ref = reference.circle()
    s = ref.sample(float(rows[7]["t"]))
    np.testing.assert_allclose([float(rows[7][k]) for k in ("px", "py", "pz")], s.p, atol=1e-9)
    assert float(rows[7]["f"]) == pytest.approx(s.f, abs=1e-9)


def test_params_prints_canonical_fields(capsys):
    assert main(["params"]) == 0
    assert json.loads(capsys.readouterr().out)["mass"] == 1.0


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"mass": -1}', "QuadrotorParams.mass"),
        ('{"mass": 1.0, "wings": 2}', "unknown field(s) wings"),
        ("[1, 2]", "expected a JSON object"),
        ("{mass: 1}", "not valid JSON"),
    ],
)
def test_bad_params_file_is_one_clear_line(tmp_path, capsys, content, message):
    path = tmp_path / "p.json"
    path.write_text(content)
    assert main(["params", "--params", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_missing_params_file(capsys, tmp_path):
    assert main(["verify", "--params", str(tmp_path / "nope.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["reference", "--duration", "-1"], "--duration"),
        (["reference", "--dt", "0"], "--dt"),
    ],
)
def test_reference_bad_arguments(capsys, argv, message):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_unknown_trajectory_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["reference", "--trajectory", "square"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


# ---------------------------------------------------------------- sim / compare / montecarlo


@pytest.mark.slow
def test_sim_writes_the_per_run_json_and_plots(tmp_path, capsys):
    path = tmp_path / "run.json"
    plots = tmp_path / "plots"
    argv = ["sim", "--controller", "lqr", "--duration", "0.5", "--json", str(path)]
    assert main([*argv, "--plots", str(plots)]) == 0
    data = json.loads(path.read_text())
    assert set(data) == {
        "controller",
        "trajectory",
        "scenario",
        "backend",
        "dt",
        "duration",
        "pos_err_rms_m",
        "pos_err_ss_m",
        "pos_err_max_m",
        "vel_err_ss_mps",
        "att_err_ss_deg",
        "solve_time_us_median",
        "solve_time_us_p99",
        "bound_violations",
        "diverged",
    }
    assert data["controller"] == "lqr" and data["scenario"] == "paper" and not data["diverged"]
    assert data["pos_err_max_m"] < 0.02
    assert (plots / "report.md").exists() and (plots / "traj3d_lqr.png").stat().st_size > 1000
    assert "lqr" in capsys.readouterr().out


def test_compare_runs_every_controller(tmp_path):
    path = tmp_path / "cmp.json"
    argv = ["compare", "--duration", "0.2", "--json", str(path), "--workers", "1"]
    assert main(argv) == 0
    runs = json.loads(path.read_text())["runs"]
    assert [r["controller"] for r in runs] == ["lqr", "mpc", "mpc-paper", "pid"]


def test_montecarlo_summary_fields(tmp_path):
    path = tmp_path / "mc.json"
    argv = ["montecarlo", "--controller", "pid", "--runs", "2", "--duration", "0.4"]
    assert main([*argv, "--workers", "1", "--no-progress", "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    for key in ("runs", "converged", "success_rate", "pos_err_ss_m_p50", "pos_err_ss_m_p95"):
        assert key in data
    assert data["runs"] == 2 and [r["seed"] for r in data["records"]] == [0, 1]
    # identical seeds give identical records (every random draw is seeded)
    again = tmp_path / "again.json"
    assert main([*argv, "--workers", "1", "--no-progress", "--json", str(again)]) == 0

    def seeded(records):  # solve times are measured, everything else is determined by the seed
        return [{k: v for k, v in r.items() if not k.startswith("solve_time")} for r in records]

    assert seeded(json.loads(again.read_text())["records"]) == seeded(data["records"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sim", "--duration", "0"], "--duration"),
        (["sim", "--duration", "nan"], "--duration"),
        (["compare", "--duration", "-2"], "--duration"),
        (["montecarlo", "--runs", "0"], "--runs"),
        (["montecarlo", "--duration", "-1"], "--duration"),
    ],
)
def test_run_commands_reject_bad_values(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--controller", "pd"],
        ["sim", "--scenario", "windy"],
        ["sim", "--trajectory", "square"],
        ["sim", "--backend", "fpga"],
        ["compare", "--scenario", "x"],
        ["montecarlo", "--controller", "x"],
        ["sim", "--seed", "one"],
    ],
)
def test_run_commands_reject_unknown_choices(capsys, argv):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "invalid" in capsys.readouterr().err


@pytest.mark.slow
def test_montecarlo_on_a_local_dask_cluster_matches_the_process_pool(tmp_path):
    pytest.importorskip("dask.distributed")
    from se23gen import montecarlo

    kw = dict(seed=3, duration=0.3, progress=False)
    pool = montecarlo.campaign("pid", 2, workers=1, **kw)
    dask = montecarlo.campaign("pid", 2, scheduler="local", **kw)

    def seeded(records):
        return [{k: v for k, v in r.items() if not k.startswith("solve_time")} for r in records]

    assert seeded(dask["records"]) == seeded(pool["records"])
    assert dask["runs"] == 2
