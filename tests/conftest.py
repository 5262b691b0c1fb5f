"""Shared helpers of the test suite: compilers and their flags, loopback ports and
``se23gen`` processes, and stall-aware waiting.

Test modules import what they need from here (``from conftest import ...``);
pytest puts this folder on ``sys.path`` (rootdir ``tests/``, no package).

Markers (``pyproject.toml``): ``slow`` -- more than a few seconds (the inner
loop is ``pytest -m "not slow"``); ``integration`` -- crosses rooms (codegen +
compile, sim + bridge, real processes).  CI runs everything.

Stalls: this VM's hypervisor takes the CPU away for hundreds of milliseconds at
a time.  A test that waits on another process waits with :class:`StallWatch`:
its timeout counts only *live* time (the waiting loop ran and the hypervisor
did not steal the machine), and its failure message says how much was not
counted, so a red test tells a slow machine from a broken program.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_bridge import safety as sf

ROOT = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------------------
# compilers
# --------------------------------------------------------------------------------------

#: The warning flags every generated / template C file compiles clean under.
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
#: Cortex-M4 with its single-precision FPU (the cross-compile target).
ARM_FLAGS = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]


def folder_sources(directory) -> list[str]:
    """The C sources of a generated folder, from its manifest (se23_qp.c of a "condensed"
    folder, se23_ocp.c of a "riccati" one; se23gen.build.sources)."""
    import json

    manifest = json.loads((Path(directory) / "manifest.json").read_text())
    return list(manifest["build"]["sources"])


def folder_qp_source(directory) -> str:
    """The QP solver's source of a generated folder: se23_qp.c or se23_ocp.c."""
    return next(f for f in folder_sources(directory) if f in ("se23_qp.c", "se23_ocp.c"))


def in_ci() -> bool:
    return bool(os.environ.get("CI"))


def have(cc: str) -> bool:
    return shutil.which(cc) is not None


def need_compiler(cc: str) -> str:
    """A build tool's path (compilers, nm, clang-format); a missing one skips locally and
    fails in CI (.ci/run installs it)."""
    path = shutil.which(cc)
    if path is None:
        if in_ci():
            pytest.fail(f"{cc} is required in CI (the compile tests need it)")
        pytest.skip(f"{cc} is not installed (CI installs it)")
    return path


# --------------------------------------------------------------------------------------
# ports and processes
# --------------------------------------------------------------------------------------


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port the OS has just handed out (UDP by default, or SOCK_STREAM)."""
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def spawn_se23gen(args, log) -> subprocess.Popen:
    """``python -m se23gen ARGS`` from the repository root, output (unbuffered) to ``log``."""
    return subprocess.Popen(
        [sys.executable, "-m", "se23gen", *args],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` s; returns once the process is gone."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def flight_controller(period: float = 0.002) -> tuple[str, str]:
    """(controller, backend) for a real-time flight test: the generated C MPC when
    it loads (a step of tens of microseconds, so a loaded machine does not make
    the companion's pre-flight timing check refuse it), else the Python LQR."""
    from se23gen import reference
    from se23gen.sim import scenarios

    try:
        from se23gen.runtime import make_c_controller

        params = scenarios.make("realistic").controller_params
        ref = reference.named("circle", params, 30.0)
        make_c_controller("mpc", ref, params, dt=period, duration=30.0)
        return "mpc", "c"
    except Exception:  # noqa: BLE001
        return "lqr", "python"


# --------------------------------------------------------------------------------------
# stall-aware waiting
# --------------------------------------------------------------------------------------


class StallWatch:
    """Live time since construction: wall time less this process's own long gaps
    (a poll loop that did not run for more than ``cap_s``) and less the hypervisor
    steal (:class:`firmware_bridge.safety.LiveClock` on the real clock)."""

    def __init__(self, cap_s: float = 0.25) -> None:
        self.t0 = time.monotonic()
        self.steal0 = sf.machine_steal_s()
        self.live = sf.LiveClock(cap_s=cap_s, steal=sf.machine_steal_s, steal_every_s=0.1)
        self.live.advance(self.t0)

    def elapsed(self) -> float:
        """Live seconds so far (advances the clock: call it from the polling loop)."""
        return self.live.advance(time.monotonic())

    def steal_s(self) -> float:
        return sf.machine_steal_s() - self.steal0

    def describe(self) -> str:
        wall = time.monotonic() - self.t0
        return (
            f"{self.elapsed():.2f} s live of {wall:.2f} s on the clock "
            f"({self.live.excluded_s:.2f} s of stall / steal not counted; "
            f"hypervisor steal {self.steal_s():.2f} s)"
        )

    def wait_until(self, condition, timeout: float, what: str, poll: float = 0.02, alive=None):
        """Poll ``condition()`` until truthy (returned) or ``timeout`` s of live time pass.

        ``alive()``, when given, is checked too: a false value ends the wait early
        (a child process died).  The AssertionError names what was waited for and
        how much of the wait the machine stalled.
        """
        start = self.elapsed()
        while True:
            value = condition()
            if value:
                return value
            if alive is not None and not alive():
                raise AssertionError(f"{what}: gave up, a process ended; {self.describe()}")
            if self.elapsed() - start > timeout:
                raise AssertionError(f"{what}: not within {timeout:g} s; {self.describe()}")
            time.sleep(poll)


@pytest.fixture
def stall_watch() -> StallWatch:
    return StallWatch()
