"""Issue 11, what a user types: every number, vector, URL and path is validated where it
enters, with one line naming the field and its range (exit 2, no traceback), and a
finished run's results are never lost to an unwritable path.

Cases (numbered as in the issue): 4 --tilt-max; 5 output paths and the rescue of a
finished run's results, fly's default log; 7 tracebacks that became one line; 8 nonsense
that used to be accepted.  Plus the shared rules of se23gen.validate.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from se23gen import codegen, runs, validate
from se23gen.cli import main
from se23gen.controllers.mpc import MPCConfig
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.model import QuadrotorParams


def _one_line_error(capsys, argv, *needles):
    assert main(argv) == 2, argv
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


@pytest.fixture
def afile(tmp_path):
    """A regular file where a directory would have to be."""
    p = tmp_path / "AFILE"
    p.write_text("x")
    return p


@pytest.fixture
def no_run(monkeypatch):
    """Any simulation, campaign, flight or code generation started fails the test: the
    checks must come first."""

    def boom(*a, **k):
        raise AssertionError("the run started before its output path was checked")

    monkeypatch.setattr(runs, "run_named", boom)
    monkeypatch.setattr(runs, "compare", boom)
    monkeypatch.setattr(codegen, "generate", boom)
    from se23gen import montecarlo

    monkeypatch.setattr(montecarlo, "campaign", boom)
    from firmware_bridge import companion, sitl

    monkeypatch.setattr(companion, "run_fly", boom)
    monkeypatch.setattr(sitl, "main_sitl", boom)


# --------------------------------------------------------------------------------------
# the shared rules
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [True, False, "0.002", None, 1j, [1.0], float("nan")])
def test_a_number_is_a_finite_real_never_a_bool_or_a_string(bad):
    with pytest.raises(ConfigError) as exc:
        validate.number("step", bad, 0.0, 1.0, lo_open=True, unit="s")
    assert exc.value.field == "step" and "(0.0, 1.0] s" in str(exc.value)


@pytest.mark.parametrize("bad", ["123", "abc", {"a": 1}, 3.0, [1.0, "2", 3.0], [1, 2]])
def test_a_vector_is_a_sequence_of_numbers_never_a_string(bad):
    with pytest.raises(ConfigError):
        validate.vector("rate_max", bad, 3)


def test_integers_and_booleans_are_what_they_say():
    assert validate.integer("n", np.int64(3), 1, 5) == 3
    for bad in (True, 3.0, "3", 0, 6):
        with pytest.raises(ConfigError):
            validate.integer("n", bad, 1, 5)
    assert validate.boolean("b", np.bool_(True)) is True
    for bad in (1, "true", None):
        with pytest.raises(ConfigError):
            validate.boolean("b", bad)


def test_output_path_is_checked_and_created(tmp_path, afile):
    p = validate.output_path("--json", tmp_path / "new" / "deep" / "x.json")
    assert p.parent.is_dir()
    assert validate.output_path("--plots", tmp_path / "d1" / "d2", directory=True).is_dir()
    for path, directory in ((afile / "x.json", False), (afile / "sub", True), (tmp_path, False)):
        with pytest.raises(ConfigError):
            validate.output_path("--out", path, directory=directory)


def test_a_failed_write_is_rescued_to_a_named_file(afile):
    with pytest.raises(Se23genError) as exc:
        validate.write_text("--json", afile / "x.json", '{"pos_err_rms_m": 0.002}\n')
    msg = str(exc.value)
    assert "cannot write" in msg and "saved to" in msg
    rescued = Path(msg.rsplit("saved to ", 1)[1])
    assert json.loads(rescued.read_text()) == {"pos_err_rms_m": 0.002}
    assert (os.stat(rescued).st_mode & 0o077) == 0
    rescued.unlink()


# --------------------------------------------------------------------------------------
# 4. --tilt-max
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("tilt", ["nan", "180", "-35", "inf", "0", "90", "-inf"])
def test_tilt_max_outside_0_90_is_refused(capsys, no_run, tilt):
    _one_line_error(capsys, ["fly", f"--tilt-max={tilt}"], "--tilt-max", "(0.0, 90.0) deg")


@pytest.mark.parametrize("tilt", [float("nan"), 180.0, -35.0, math.inf, 0.0, 90.0])
def test_tilt_max_is_refused_by_the_limiter_and_the_flight(tilt):
    from firmware_bridge.companion import Companion, FlyConfig, FlyError
    from firmware_bridge.safety import SetpointLimiter

    with pytest.raises(ConfigError, match="tilt_max_deg"):
        SetpointLimiter(QuadrotorParams(), tilt)
    with pytest.raises(FlyError, match="--tilt-max"):
        Companion(FlyConfig(tilt_max_deg=tilt, backend="python"))


@pytest.mark.parametrize("cpu", ["-1", "4096", "x"])
def test_cpu_outside_the_process_cpus_is_refused(capsys, no_run, cpu):
    import os

    if cpu == "x":  # not an integer: argparse's own one-line error
        with pytest.raises(SystemExit):
            main(["fly", "--cpu", cpu])
        assert "--cpu" in capsys.readouterr().err
        return
    allowed = sorted(os.sched_getaffinity(0))
    _one_line_error(
        capsys, ["fly", f"--cpu={cpu}"], "--cpu", f"one of this process's CPUs {allowed}"
    )


def test_pin_to_cpu_pins_the_calling_thread_and_says_so():
    import os
    import threading

    from firmware_bridge.safety import pin_to_cpu

    cpu = max(os.sched_getaffinity(0))
    seen = {}

    def worker():  # a thread of its own: the test process keeps its affinity
        seen["said"] = pin_to_cpu(cpu)
        seen["affinity"] = os.sched_getaffinity(0)
        seen["bad"] = pin_to_cpu(10**6)

    th = threading.Thread(target=worker)
    th.start()
    th.join()
    assert seen["said"] == f"pinned to CPU {cpu}" and seen["affinity"] == {cpu}
    assert seen["bad"].startswith("not pinned (CPU 1000000")


# --------------------------------------------------------------------------------------
# 5. output paths before the run; a finished run's results are never lost
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--json", "{A}/x.json"],
        ["sim", "--plots", "{A}/plots"],
        ["compare", "--json", "{A}/x.json"],
        ["compare", "--plots", "{A}/plots"],
        ["montecarlo", "--json", "{A}/x.json"],
        ["verify", "--json", "{A}/x.json"],
        ["reference", "--out", "{A}/x.csv"],
        ["fly", "--json", "{A}/x.json"],
        ["fly", "--log", "{A}/x.npz"],
        ["fly", "--lockstep", "--sitl-log", "{A}/t.csv"],
        ["sitl", "--log", "{A}/t.csv"],
        ["codegen", "--config", "se23gen/configs/mpc.toml", "--out", "{A}/gen"],
        ["codegen", "--all", "--root", "{A}/gen"],
    ],
)
def test_an_unwritable_output_path_is_refused_before_the_run(capsys, no_run, afile, argv):
    root = Path(__file__).resolve().parents[1]
    argv = [a.replace("{A}", str(afile)) for a in argv]
    argv = [str(root / a) if a.startswith("se23gen/configs") else a for a in argv]
    _one_line_error(capsys, argv, "is a file")


def test_a_sim_whose_write_fails_after_the_run_leaves_its_results_named(
    capsys, monkeypatch, tmp_path
):
    out = tmp_path / "out"
    real = runs.run_named

    def run_then_break_the_path(*a, **k):
        result = real(*a, **k)
        out.rmdir()
        out.write_text("now a file")  # the directory vanished under the run
        return result

    monkeypatch.setattr(runs, "run_named", run_then_break_the_path)
    argv = ["sim", "--controller", "pid", "--duration", "0.02", "--json", str(out / "m.json")]
    err = _one_line_error(capsys, argv, "cannot write", "saved to")
    rescued = Path(err.strip().rsplit("saved to ", 1)[1])
    assert json.loads(rescued.read_text())["controller"] == "pid"
    rescued.unlink()


def test_fly_writes_no_log_unless_asked():
    from firmware_bridge.companion import FlyConfig

    assert FlyConfig().log_path is None
    from se23gen.cli import build_parser

    args = build_parser().parse_args(["fly"])
    assert args.log is None


def test_fly_and_sitl_defaults_come_from_their_config_dataclasses(capsys):
    from firmware_bridge.companion import FlyConfig
    from firmware_bridge.sitl import SitlConfig

    with pytest.raises(SystemExit):
        main(["fly", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    f = FlyConfig()
    assert f.tilt_max_deg is None  # the scenario decides (firmware_bridge.mission.flight_limits)
    for text in (f"(default: {f.rate_hz})", "(default: 35 deg; a scenario", f.connect):
        assert text in out
    with pytest.raises(SystemExit):
        main(["sitl", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"(default: {SitlConfig().scenario})" in out


def test_bench_and_sitl_link_help_read_their_defaults_from_the_dataclasses(capsys):
    from firmware_bridge.sitl import SitlConfig
    from se23gen.bench import BenchOptions

    b = BenchOptions()
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for text in (
        f"closed-loop steps (default {b.steps})",
        f"N values (default {','.join(str(h) for h in b.horizons)})",
        f"packaged configs ({','.join(b.configs)}; or",
        f"stops (default {b.row_budget_s:g}; 0 = all steps)",
        f"install, s (default {b.peer_install_timeout_s:g})",
        f"(default {b.work.name}/)",
    ):
        assert text in out, text
    with pytest.raises(SystemExit):
        main(["sitl", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"replaces the defaults {' and '.join(SitlConfig().urls)})" in out


def test_options_not_given_are_the_dataclass_defaults(monkeypatch):
    """What ``bench``, ``fly`` and ``sitl`` run with no options is their dataclass's default."""
    from firmware_bridge import companion, sitl
    from se23gen import bench

    seen = []
    monkeypatch.setattr(bench, "main", lambda opts, json_path: seen.append(opts) or 0)
    monkeypatch.setattr(companion, "run_fly", lambda cfg: seen.append(cfg) or 0)
    monkeypatch.setattr(sitl, "main_sitl", lambda cfg, **kw: seen.append(cfg) or 0)
    for argv in (["bench"], ["fly"], ["sitl"]):
        assert main(argv) == 0
    assert seen == [bench.BenchOptions(), companion.FlyConfig(), sitl.SitlConfig()]


# --------------------------------------------------------------------------------------
# 7. one line instead of a traceback; 8. nonsense refused
# --------------------------------------------------------------------------------------


def test_non_utf8_config_and_params_files_are_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "x"\n# \xff\xfe\n')
    _one_line_error(capsys, ["codegen", "--config", str(bad)], "UTF-8")
    badp = tmp_path / "bad.json"
    badp.write_bytes(b'{"mass": 1.0, "x": "\xff"}')
    _one_line_error(capsys, ["params", "--params", str(badp)], "UTF-8")


def _config(tmp_path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


BASE = 'name = "probe"\n[mpc]\nterminal = "none"\n'


@pytest.mark.parametrize(
    "text, field",
    [
        (BASE + "step = true\n", "MPCConfig.step"),
        (BASE + 'step = "0.002"\n', "MPCConfig.step"),
        (BASE + "horizon = 10.0\n", "MPCConfig.horizon"),
        (BASE + "integral_max = 0.0\n", "MPCConfig.integral_max"),
        (BASE + "[params]\nmass = true\n", "QuadrotorParams.mass"),
        (BASE + '[params]\nrate_max = "123"\n', "QuadrotorParams.rate_max"),
        (BASE + '[params]\nrate_max = "abc"\n', "QuadrotorParams.rate_max"),
        (BASE + "[params]\nrate_max = {x = 1}\n", "QuadrotorParams.rate_max"),
        (BASE + "[limits]\nspeed_max = -1.0\n", "limits.speed_max"),
        ('name = "probe\\n"\n[mpc]\nterminal = "none"\n', "name"),
        ("", "[mpc]"),
        ('name = "probe"\n[mpc]\nhorizon = 5\n', "mpc.terminal"),
    ],
)
def test_nonsense_in_a_codegen_config_is_refused_naming_the_field(tmp_path, capsys, text, field):
    path = _config(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        codegen.load_config(path)
    assert field in exc.value.field, str(exc.value)
    err = _one_line_error(capsys, ["codegen", "--config", str(path)], field)
    if text == "":
        assert "missing" in err and "terminal" in err  # what is missing, not a default's error


def test_an_empty_config_names_no_field_the_user_never_wrote(tmp_path):
    with pytest.raises(ConfigError) as exc:
        codegen.load_config(_config(tmp_path, ""))
    assert "dare" not in str(exc.value).replace("dare-hover", "")


def test_mpcconfig_and_params_refuse_bools_and_strings():
    for bad in (True, "0.002"):
        with pytest.raises(ConfigError, match="MPCConfig.step"):
            MPCConfig(step=bad)
    with pytest.raises(ConfigError, match="QuadrotorParams.mass"):
        QuadrotorParams(mass=True)
    with pytest.raises(ConfigError, match="rate_max"):
        QuadrotorParams(rate_max="123")
    assert QuadrotorParams(rate_max=3.0).rate_max == (3.0, 3.0, 3.0)  # one for all axes


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["fly", "--pose-rate", "0"], "--pose-rate"),
        (["fly", "--pose-rate", "nan"], "--pose-rate"),
        (["fly", "--pose-rate", "-100"], "--pose-rate"),
        (["fly", "--fence", "1,0,-1,1,0,2"], "inverted"),
        (["fly", "--fence", "0,1,0,1,0"], "--fence"),
        (["fly", "--fence", "0,1,0,1,0,inf"], "--fence"),
        (["fly", "--target-system", "300"], "--target-system"),
        (["fly", "--target-system", "0"], "--target-system"),
        (["fly", "--target-component", "-1"], "--target-component"),
        (["fly", "--rate", "nan"], "--rate"),
        (["fly", "--duration", "inf"], "--duration"),
        (["fly", "--thrust-poly", "1,nan"], "--thrust-poly"),
        (["fly", "--connect", "garbage"], "--connect"),
        (["fly", "--lockstep", "--sitl-param", "COM_OF_LOSS_T=nan"], "--sitl-param"),
        (["sitl", "--mavlink", "garbage"], "--mavlink"),
        (["sitl", "--mavlink", "udpout:127.0.0.1:99999"], "65535"),
        (["sitl", "--mavlink", "udpout:256.1.1.1:14540"], "IPv4"),
        (["sitl", "--mavlink", "tcp:127.0.0.1:"], "--mavlink"),
        (["sitl", "--duration", "-1"], "--duration"),
        (["sitl", "--duration", "0"], "--duration"),
        (["sitl", "--gust-after-arm", "nan"], "--gust-after-arm"),
        (["sitl", "--param", "COM_OF_LOSS_T=inf"], "--param"),
        (["montecarlo", "--workers", "0"], "--workers"),
        (["verify", "--samples", "0"], "--samples"),
        (["reference", "--dt", "nan"], "--dt"),
    ],
)
def test_nonsense_on_the_command_line_is_one_line(capsys, no_run, argv, needle):
    _one_line_error(capsys, argv, needle)


def test_sitl_with_a_link_that_cannot_open_is_one_line(capsys):
    from conftest import free_port

    port = free_port(__import__("socket").SOCK_STREAM)  # nobody listens there
    _one_line_error(
        capsys,
        ["sitl", "--mavlink", f"tcp:127.0.0.1:{port}", "--duration", "1", "--no-realtime"],
        "cannot open",
    )
