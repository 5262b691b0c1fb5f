"""A generated folder as the people who link it take it away: the prefix on every name, the
build file and example (CMakeLists.txt, example.c), two configs in one image, C++ callers
(extern "C"), and the struct layouts the ctypes mirrors of se23gen.runtime check."""

from __future__ import annotations

import ctypes
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import STRICT_FLAGS, folder_qp_source, folder_sources, need_compiler

from se23gen import build, runtime
from se23gen.build import GeneratedCodeError

GENERATED = Path(__file__).resolve().parent.parent / "generated"
PACKAGED = ("mpc", "mpc-paper", "mpc-preview")


def _copy(name: str, root: Path) -> Path:
    """generated/NAME/ without its build/ (what is committed and handed out)."""
    dst = root / name
    shutil.copytree(GENERATED / name, dst, ignore=shutil.ignore_patterns("build"))
    return dst


def _manifest(name: str) -> dict:
    return json.loads((GENERATED / name / build.MANIFEST).read_text())


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))}:\n{proc.stdout}\n{proc.stderr}"
    return proc


def _hover(cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """The state and window of example.c: at the origin, level, at rest; hover stages."""
    m, g = cfg["params"]["mass"], cfg["params"]["g"]
    state = np.zeros(15)
    state[6:15] = np.eye(3).reshape(9)
    window = np.zeros((cfg["mpc"]["horizon"] + 1, 19))
    window[:, 6:15] = np.eye(3).reshape(9)
    window[:, 15] = m * g
    return state, window


def _example_output(text: str) -> tuple[int, np.ndarray]:
    """(status, u) of a line ``status S, I QP iterations, u = f w1 w2 w3``."""
    head, _, values = text.strip().partition("u =")
    status = int(head.split(",")[0].split()[1])
    return status, np.array([float(v) for v in values.split()])


def _python_step(name: str) -> np.ndarray:
    """u of the same step through the ctypes runtime (the closed-loop tests' path)."""
    c = runtime.CMPC(name)
    try:
        state, window = _hover(c.config)
        u, info = c.step_raw(state, None, 0.0, window)
        assert info.status.name == "OK"
        return u
    finally:
        c.close()


def test_the_prefix_is_in_the_manifest_and_on_every_name_of_the_headers():
    for name in PACKAGED:
        pfx = name.replace("-", "_")
        assert _manifest(name)["prefix"] == pfx
        names = (GENERATED / name / "se23_names.h").read_text()
        qp = "qp" if folder_qp_source(GENERATED / name) == "se23_qp.c" else "ocp"
        for sym in ("mpc_step", "mpc_layout", "mpc_workspace", "real", f"{qp}_solve", "lqr_step"):
            assert f"#define se23_{sym} {pfx}_{sym}\n" in names
        for mac in ("OK", "MPC_N", "MPC_NWINDOW", f"{qp.upper()}_N", "LQR_NSTAGE", "MPC_SPEED_MAX"):
            assert f"#define SE23_{mac} {pfx.upper()}_{mac}\n" in names
        unnames = (GENERATED / name / "se23_unnames.h").read_text()
        defined = [ln.split()[1] for ln in names.splitlines() if ln.startswith("#define ")]
        assert [ln.split()[1] for ln in unnames.splitlines() if ln.startswith("#undef ")] == defined


def test_every_header_has_extern_c():
    for name in PACKAGED:
        qp_h = folder_qp_source(GENERATED / name).replace(".c", ".h")
        for h in ("se23_types.h", qp_h, "se23_mpc.h", "se23_lqr.h", "se23_model.h"):
            text = (GENERATED / name / h).read_text()
            assert 'extern "C" {' in text and '} /* extern "C" */' in text, (name, h)


@pytest.mark.slow
@pytest.mark.parametrize("shared", [False, True], ids=["static", "shared"])
@pytest.mark.parametrize("name", PACKAGED)
def test_the_folder_builds_with_its_cmakelists_and_the_example_runs(tmp_path, name, shared):
    cmake = need_compiler("cmake")
    src = _copy(name, tmp_path)
    bld = tmp_path / "build"
    flag = "ON" if shared else "OFF"
    _run([cmake, "-S", src, "-B", bld, "-DCMAKE_BUILD_TYPE=Release", f"-DBUILD_SHARED_LIBS={flag}"])
    _run([cmake, "--build", bld])
    pfx = name.replace("-", "_")
    lib = list(bld.glob(f"lib{pfx}_se23.so" if shared else f"lib{pfx}_se23.a"))
    assert lib, sorted(p.name for p in bld.iterdir())
    out = _run([bld / f"{pfx}_example"]).stdout
    status, u = _example_output(out)
    assert status == 0
    cfg = _manifest(name)["config"]
    np.testing.assert_allclose(u, [cfg["params"]["mass"] * cfg["params"]["g"], 0, 0, 0])
    np.testing.assert_allclose(u, _python_step(name), rtol=0, atol=1e-12)


TWO_MAIN = r"""
#include <stdio.h>

#include "mpc-paper/se23_lqr.h"
#include "mpc-paper/se23_mpc.h"
#include "mpc/se23_lqr.h"
#include "mpc/se23_mpc.h"

#if defined(se23_mpc_step) || defined(se23_real) || defined(SE23_MPC_N) || defined(SE23_OK)
#error "a header left a se23_ name defined"
#endif

#define HOVER(PFX, real, window, state, f)                                                 \
    do {                                                                                   \
        int k_;                                                                            \
        for (k_ = 0; k_ < PFX##_MPC_NSTAGES; ++k_) {                                       \
            real* s_ = window + k_ * PFX##_MPC_NSTAGE;                                     \
            s_[6] = s_[10] = s_[14] = 1;                                                   \
            s_[15] = f;                                                                    \
        }                                                                                  \
        state[6] = state[10] = state[14] = 1;                                              \
    } while (0)

int main(void)
{
    static mpc_real wa[MPC_MPC_NWINDOW];
    static mpc_paper_real wb[MPC_PAPER_MPC_NWINDOW];
    mpc_real xa[MPC_MPC_NSTATE] = {0}, ua[MPC_MPC_NU];
    mpc_paper_real xb[MPC_PAPER_MPC_NSTATE] = {0}, ub[MPC_PAPER_MPC_NU];
    mpc_mpc_info ia;
    mpc_paper_mpc_info ib;
    mpc_mpc_workspace* a = mpc_mpc_create();
    mpc_paper_mpc_workspace* b = mpc_paper_mpc_create();
    int sa, sb;
    if (a == NULL || b == NULL) {
        return 3;
    }
    HOVER(MPC, mpc_real, wa, xa, FA);
    HOVER(MPC_PAPER, mpc_paper_real, wb, xb, FB);
    sa = mpc_mpc_step(a, xa, NULL, 0.0, wa, ua, &ia);
    sb = mpc_paper_mpc_step(b, xb, NULL, 0.0, wb, ub, &ib);
    printf("%s %d %.17g\n%s %d %.17g\n", mpc_mpc_config_sha256(), sa, ua[0],
           mpc_paper_mpc_config_sha256(), sb, ub[0]);
    mpc_mpc_free(a);
    mpc_paper_mpc_free(b);
    return sa == MPC_OK && sb == MPC_PAPER_OK ? 0 : 1;
}
"""


@pytest.mark.slow
def test_the_two_packaged_configs_link_into_one_executable(tmp_path):
    """Both folders by add_subdirectory, both headers in one file: the prefixes keep every
    symbol, type and macro apart (and no se23_ name leaks out of a header)."""
    cmake = need_compiler("cmake")
    gen = tmp_path / "gen"
    for name in PACKAGED:
        _copy(name, gen)
    f = {n: _manifest(n)["config"]["params"] for n in PACKAGED}
    app = tmp_path / "app"
    app.mkdir()
    (app / "main.c").write_text(TWO_MAIN)
    (app / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.10)\n"
        "project(two LANGUAGES C)\n"
        f'add_subdirectory("{gen / "mpc"}" mpc)\n'
        f'add_subdirectory("{gen / "mpc-paper"}" mpc_paper)\n'
        "add_executable(two main.c)\n"
        'set(CMAKE_C_FLAGS "${CMAKE_C_FLAGS} ' + " ".join(STRICT_FLAGS) + '")\n'
        f'target_include_directories(two PRIVATE "{gen}")\n'
        "target_compile_definitions(two PRIVATE "
        f"FA={f['mpc']['mass'] * f['mpc']['g']!r} "
        f"FB={f['mpc-paper']['mass'] * f['mpc-paper']['g']!r})\n"
        "target_link_libraries(two PRIVATE mpc_se23 mpc_paper_se23)\n"
    )
    bld = tmp_path / "build"
    _run([cmake, "-S", app, "-B", bld])
    _run([cmake, "--build", bld])
    lines = _run([bld / "two"]).stdout.split("\n")
    for line, name in zip(lines, ("mpc", "mpc-paper")):  # the two of TWO_MAIN
        sha, status, f0 = line.split()
        assert sha == _manifest(name)["config_sha256"]
        assert int(status) == 0
        assert float(f0) == pytest.approx(f[name]["mass"] * f[name]["g"], abs=1e-12)


CPP_MAIN = r"""
#include "mpc-paper/se23_mpc.h"
#include "mpc/se23_lqr.h"
#include "mpc/se23_mpc.h"

int main()
{
    mpc_mpc_workspace* a = mpc_mpc_create();
    mpc_paper_mpc_workspace* b = mpc_paper_mpc_create();
    int ok = a != 0 && b != 0 && mpc_mpc_layout(0, -1) == (int)sizeof(mpc_mpc_info) &&
             mpc_paper_mpc_layout(1, -1) == (int)sizeof(mpc_lqr_info);
    mpc_mpc_free(a);
    mpc_paper_mpc_free(b);
    return ok ? 0 : 1;
}
"""


@pytest.mark.slow
def test_a_cpp_caller_links_the_c_of_both_configs(tmp_path):
    """extern "C": a C++ translation unit calls the C-compiled libraries of both folders."""
    cxx = need_compiler("clang++")
    cc = need_compiler("gcc")
    gen = tmp_path / "gen"
    objs = []
    for name in PACKAGED:
        d = _copy(name, gen)
        for src in folder_sources(d):
            obj = tmp_path / f"{name}-{src}.o"
            _run([cc, *STRICT_FLAGS, "-O2", "-c", d / src, "-o", obj])
            objs.append(obj)
    (tmp_path / "main.cpp").write_text(CPP_MAIN)
    main_o = tmp_path / "main.o"
    flags = ["-std=c++11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fno-exceptions"]
    _run([cxx, *flags, "-fno-rtti", f"-I{gen}", "-c", tmp_path / "main.cpp", "-o", main_o])
    exe = tmp_path / "cpp_main"
    _run([cc, "-o", exe, main_o, *objs, "-lm"])
    _run([exe])


# --------------------------------------------------------------------------------------
# The ctypes mirrors against the C
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PACKAGED)
def test_the_c_reports_the_layout_of_every_mirrored_struct(name):
    lib, manifest = runtime.load_library(name)
    assert lib.prefix == name.replace("-", "_")
    structs = runtime.mirrored_structs("constraints" in manifest["config"])
    for which, struct in structs.items():
        fields = struct._fields_
        assert lib.mpc_layout(which, -1) == ctypes.sizeof(struct)
        assert lib.mpc_layout(which, -2) == len(fields)
        for k, (field, _) in enumerate(fields):
            assert lib.mpc_layout(which, k) == getattr(struct, field).offset, (struct, field)
        assert lib.mpc_layout(which, len(fields)) == -1
        assert lib.mpc_layout(which, -3) == -1
    assert lib.mpc_layout(len(structs), -1) == -1


def test_a_library_whose_layout_differs_from_the_mirror_is_refused(monkeypatch):
    class Shifted(ctypes.Structure):  # the info of another generator version, say
        _fields_ = [
            ("status", ctypes.c_int),
            ("iterations", ctypes.c_int),
            ("solve_time_ns", ctypes.c_longlong),
        ]

    monkeypatch.setitem(runtime.MIRRORED_STRUCTS, 0, Shifted)
    with pytest.raises(GeneratedCodeError, match=r"C layout of struct 0 .* not the ctypes mirror"):
        runtime.load_library("mpc")
    with pytest.raises(GeneratedCodeError, match="layout"):
        runtime.CMPC("mpc-paper")


def test_a_symbol_without_the_prefix_is_a_clear_error():
    lib, _ = runtime.load_library("mpc")
    with pytest.raises(GeneratedCodeError, match=r"no symbol mpc_no_such_thing"):
        lib.no_such_thing  # noqa: B018
