"""Helpers of tests/test_ocp_codegen.py (and the callgrind measurement): render the
OCP templates, compile them, and call them through ctypes.

Not a test module.  Rendering, compiling and the ctypes solver (:class:`COCP`)
live in :mod:`se23gen.ocp_runtime` (the bench uses them too); the compile
checks of the tests (cross-compiles, other flags) are here.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from se23gen.ocp_runtime import (  # noqa: F401 - the tests' names for them
    COCP,
    QP_FIELDS,
    WARN_FLAGS,
    WS_FIELDS,
    compile_so,
    compiler_cmd,
    render,
)

ARM_FLAGS = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"]


def compile_check(src_dir: Path, real: str, cc: str, extra=(), opt="-O2", prefix="se23"):
    src_dir = Path(src_dir)
    obj = src_dir / f"{prefix}_ocp_{cc}_{real}{opt}.o"
    cmd = compiler_cmd(cc, real, src_dir, [*extra, "-c"])
    cmd = [cmd[0], opt, *cmd[2:], str(src_dir / f"{prefix}_ocp.c"), "-o", str(obj)]
    return subprocess.run(cmd, capture_output=True, text=True), obj


def have(cc: str) -> bool:
    return shutil.which(cc) is not None
