"""Code generation (se23gen.codegen, se23gen.build): configs, round trip, reproducibility,
compile hygiene, and the structured C condensing against the dense Python formula."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from conftest import ARM_FLAGS, STRICT_FLAGS, folder_qp_source, folder_sources, need_compiler

from se23gen import build, codegen
from se23gen.cli import main
from se23gen.controllers import lqr as lqr_mod
from se23gen.controllers import mpc as mpc_mod
from se23gen.controllers import mpc_config
from se23gen.exceptions import ConfigError
from se23gen.lie import so3_exp
from se23gen.model import QuadrotorParams
from se23gen.sim import scenarios

REPO = Path(__file__).resolve().parent.parent
GENERATED = REPO / "generated"
PACKAGED = ("mpc", "mpc-paper", "mpc-preview")
STRICT = STRICT_FLAGS
ARM = ARM_FLAGS


def base_config(name="t", **mpc_changes) -> codegen.CodegenConfig:
    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    return codegen.CodegenConfig(
        name=name, mpc=cfg.mpc.replace(**mpc_changes), params=cfg.params, qp=cfg.qp
    )


def paper_base(name="tp", **mpc_changes) -> codegen.CodegenConfig:
    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc-paper.toml")
    return codegen.CodegenConfig(
        name=name, mpc=cfg.mpc.replace(**mpc_changes), params=cfg.params, qp=cfg.qp
    )


#: Variants generated (and built) once per session into a temporary directory.
VARIANTS = {
    "mpc": lambda: base_config("v-mpc"),
    "mpc-n1": lambda: base_config("v-mpc-n1", horizon=1),
    "mpc-n20": lambda: base_config("v-mpc-n20", horizon=20),
    "paper": lambda: paper_base("v-paper"),
    "paper-n1": lambda: paper_base("v-paper-n1", horizon=1),
    "paper-n20": lambda: paper_base("v-paper-n20", horizon=20),
    "zoh": lambda: base_config("v-zoh", discretization="zoh", horizon=6),
    "drag": lambda: base_config("v-drag", model_drag=True, horizon=4),
    # a non-uniform grid (mpc.steps: the OCP solver, per-stage weights) with state bounds
    "grid": lambda: grid_config("v-grid", "euler"),
    "grid-zoh": lambda: grid_config("v-grid-zoh", "zoh"),
    # the body-rate loop in the model (15 states)
    "lag": lambda: base_config("v-lag", horizon=4, rate_lag=True, Q=(10.0,) * 15),
}


def grid_config(name, discretization) -> codegen.CodegenConfig:
    cfg = base_config(name, horizon=5, steps=(0.002, 0.002, 0.01, 0.05, 0.05),
                      discretization=discretization)  # fmt: skip
    rows = (
        {"state": "p_z", "lower": -0.3, "upper": 0.3},
        {"state": "v_x", "upper": 1.0, "soft": False},
    )
    return dataclasses.replace(cfg, qp=codegen.QPSettings(state_bounds=rows))


@pytest.fixture(scope="session")
def variants(tmp_path_factory):
    root = tmp_path_factory.mktemp("codegen")
    out = {}
    for key, make in VARIANTS.items():
        cfg = make()
        d = root / key
        codegen.generate(cfg, d)
        lib = ctypes.CDLL(str(build.library_path(d)))
        out[key] = (cfg, d, lib)
    return out


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


def test_packaged_configs_are_the_python_presets_and_the_scenarios_params():
    assert [p.stem for p in codegen.packaged_configs()] == sorted(PACKAGED)
    mpc = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    paper = codegen.load_config(codegen.CONFIG_DIR / "mpc-paper.toml")
    preview = codegen.load_config(codegen.CONFIG_DIR / "mpc-preview.toml")
    assert mpc.name == "mpc" and paper.name == "mpc-paper" and preview.name == "mpc-preview"
    assert mpc.mpc == mpc_mod.default_config()
    assert paper.mpc == mpc_mod.paper_config()
    assert preview.mpc == mpc_mod.preview_config()
    assert preview.qp.max_iter == mpc_config.PREVIEW_QP_MAX_ITER
    assert preview.params == mpc.params and preview.limits == mpc.limits
    assert mpc.mpc.terminal == "dare-hover"
    for cfg in (mpc, paper):
        assert cfg.params == QuadrotorParams()
        assert cfg.params == scenarios.paper().controller_params
        assert cfg.params == scenarios.realistic().controller_params


def test_canonical_json_is_sorted_compact_and_hashed():
    cfg = codegen.load_config(codegen.CONFIG_DIR / "mpc.toml")
    js = cfg.to_json()
    data = json.loads(js)
    assert set(data) == {"name", "mpc", "params", "qp", "limits"} and " " not in js
    assert js == json.dumps(data, sort_keys=True, separators=(",", ":"))
    assert cfg.sha256() == codegen.load_config(codegen.CONFIG_DIR / "mpc.toml").sha256()
    other = codegen.CodegenConfig(name="mpc", mpc=cfg.mpc.replace(c1=2.0), params=cfg.params)
    assert other.sha256() != cfg.sha256()
    assert codegen.config_from_dict(data) == cfg


@pytest.mark.parametrize(
    "text, field",
    [
        ('name = "x"\n[mpcc]\nhorizon = 3\n', "mpcc"),
        ('name = "x"\n[mpc]\nhorizont = 3\n', "mpc.horizont"),
        ('name = "x"\n[mpc]\nhorizon = 0\n', "MPCConfig.horizon"),
        ('name = "x"\n[mpc]\nterminal = "dare"\n', "mpc.terminal"),
        ('name = "x"\n[params]\nmass = -1.0\n', "QuadrotorParams.mass"),
        ('name = "x"\n[qp]\nmax_iter = 0\n', "qp.max_iter"),
        ('name = "Bad Name"\n', "name"),
    ],
)
def test_config_errors_name_the_field(tmp_path, text, field):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        codegen.load_config(path)
    assert field in exc.value.field


def test_bad_toml_is_a_clear_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("name = \n")
    with pytest.raises(codegen.Se23genError, match="not valid TOML"):
        codegen.load_config(path)


def test_hover_terminal_cost_is_the_dare_of_the_hover_model():
    import scipy.linalg as sla

    params = QuadrotorParams()
    for cfg in (mpc_mod.default_config(), mpc_mod.paper_config().replace(terminal="dare-hover")):
        P = mpc_mod.hover_terminal_cost(cfg, params)
        As, Bs = lqr_mod.stage_models(
            lqr_mod.hover_stage(params), params, integral=cfg.integral, c1=cfg.c1, h=cfg.step
        )
        ref = sla.solve_discrete_are(As[0], Bs[0], np.diag(cfg.Q), np.diag(cfg.R))
        np.testing.assert_allclose(P, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))
        assert np.array_equal(P, P.T)


# --------------------------------------------------------------------------------------
# Round trip: files, banner, build, symbols, generated functions vs CasADi
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_round_trip_writes_the_expected_files_with_banners_and_a_manifest(variants):
    cfg, d, _ = variants["mpc"]
    names = sorted(p.name for p in d.iterdir() if p.is_file())
    manifest = json.loads((d / build.MANIFEST).read_text())
    solver = manifest["qp_solver"]
    assert solver == "riccati"  # the mpc config at N = 10: "auto" by the flop model
    files = codegen.generated_files(solver)
    assert names == sorted([*files, build.MANIFEST])
    assert "se23_ocp.c" in files and "se23_qp.c" not in files
    assert manifest["config_sha256"] == cfg.sha256()
    assert manifest["config"] == json.loads(cfg.to_json())
    assert manifest["versions"]["casadi"] == ca.__version__
    assert set(manifest["versions"]) == {"se23gen", "casadi", "jinja2"}
    assert set(manifest["templates"]) == set(codegen.template_files(solver))
    assert "se23_kernels.j2" in manifest["templates"]  # the imported macro file too
    assert "se23_ocp_riccati.c.j2" in manifest["templates"]  # and the included parts
    stamp = re.compile(r"\d{4}-\d{2}-\d{2}|\d{2}:\d{2}:\d{2}")
    for name in files:
        text = (d / name).read_text()
        first = text.splitlines()[0]
        opener = "# " if name == "CMakeLists.txt" else "/* "  # the comment of the language
        assert first.startswith(f"{opener}Generated by se23gen ") and "DO NOT EDIT" in first
        assert cfg.sha256() in first
        assert not stamp.search(text), name
        assert manifest["files"][name] == build.sha256_file(d / name)
    assert build.is_current(d)


@pytest.mark.slow
@pytest.mark.parametrize("key", ["mpc", "paper-n20"])
def test_every_exported_symbol_starts_with_the_config_prefix(variants, key):
    nm = need_compiler("nm")
    cfg, d, _ = variants[key]
    p = cfg.prefix
    assert p == cfg.name.replace("-", "_")
    assert json.loads((d / build.MANIFEST).read_text())["prefix"] == p
    out = subprocess.run(
        [nm, "-D", "--defined-only", str(build.library_path(d))],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    syms = [line.split()[-1] for line in out.splitlines() if line.strip()]
    assert syms and all(s.startswith(f"{p}_") for s in syms), [
        s for s in syms if not s.startswith(f"{p}_")
    ]
    qp = "qp" if folder_qp_source(d) == "se23_qp.c" else "ocp"
    want = {"mpc_step", "mpc_layout", "lqr_step", f"{qp}_solve", "now_ns", "error", "stage_model"}
    assert {f"{p}_{s}" for s in want} <= set(syms)


def test_c_prefix_is_the_c_identifier_of_the_name():
    assert codegen.c_prefix("mpc") == "mpc"
    assert codegen.c_prefix("mpc-paper") == "mpc_paper"
    assert base_config("a-b-3").prefix == "a_b_3"
    with pytest.raises(ConfigError):
        codegen.c_prefix("Mpc paper")


def _call(lib, fn: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """A CasADi-generated C function called directly: f(arg, res, iw, w, mem)."""
    P = ctypes.POINTER(ctypes.c_double)
    f = getattr(lib, fn.name())
    f.restype = ctypes.c_int
    f.argtypes = [ctypes.POINTER(P), ctypes.POINTER(P), ctypes.c_void_p, P, ctypes.c_int]
    ins = [np.ascontiguousarray(x, dtype=float).reshape(-1) for x in inputs]
    outs = [np.full(fn.nnz_out(i), np.nan) for i in range(fn.n_out())]
    arg = (P * max(1, fn.sz_arg()))(*[x.ctypes.data_as(P) for x in ins])
    res = (P * max(1, fn.sz_res()))(*[y.ctypes.data_as(P) for y in outs])
    iw = (ctypes.c_int * (1 + fn.sz_iw()))()
    w = (ctypes.c_double * (1 + fn.sz_w()))()
    assert f(arg, res, iw, w, 0) == 0
    return outs


def _casadi(fn: ca.Function, inputs):
    return [
        np.asarray(v).reshape(-1)
        for v in fn.call([ca.DM(np.asarray(x, float).reshape(-1)) for x in inputs])
    ]


def _close(c, ref, rel=1e-10):
    scale = max(1.0, float(np.max(np.abs(ref))))
    assert np.all(np.isfinite(c))
    assert np.max(np.abs(c - ref)) <= rel * scale, np.max(np.abs(c - ref)) / scale


def _random_stage(rng):
    s = np.zeros(19)
    s[0:3] = rng.normal(0, 2, 3)
    s[3:6] = rng.normal(0, 2, 3)
    s[6:15] = so3_exp(rng.normal(0, 1.5, 3)).reshape(9)
    s[15] = rng.uniform(2, 20)
    s[16:19] = rng.normal(0, 1, 3)
    return s


def _state_at(stage, theta_axis, dv=(0, 0, 0), dp=(0, 0, 0)):
    """A state whose error against stage has rotation vector theta_axis (dR = exp)."""
    R_r = stage[6:15].reshape(3, 3)
    dR = so3_exp(np.asarray(theta_axis, float))
    x = np.zeros(15)
    R = R_r @ dR.T
    x[0:3] = stage[0:3] - R @ np.asarray(dp, float)
    x[3:6] = stage[3:6] - R @ np.asarray(dv, float)
    x[6:15] = R.reshape(9)
    return x


@pytest.mark.slow
@pytest.mark.parametrize("key", ["mpc", "paper", "zoh", "drag"])
def test_generated_functions_equal_the_casadi_functions(variants, key):
    cfg, _, lib = variants[key]
    fns, derived = codegen.model_functions(cfg)
    f_error, f_stage, f_bounds, f_term = fns
    rng = np.random.default_rng(7)
    # error + log map: random points and the edges xi = 0, theta -> 0, theta = pi - 1e-6
    edges = []
    for _ in range(6):
        st = _random_stage(rng)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for theta in (
            0.0,
            1e-9,
            1e-4,
            np.sqrt(0.5),
            2.0,
            np.arccos(-0.9),
            np.pi - 1e-3,
            np.pi - 1e-6,
        ):
            edges.append((_state_at(st, theta * axis, rng.normal(size=3), rng.normal(size=3)), st))
        edges.append((_state_at(st, np.zeros(3)), st))  # xi = 0 exactly
        x = np.zeros(15)
        x[0:3], x[3:6] = rng.normal(0, 3, 3), rng.normal(0, 3, 3)
        x[6:15] = so3_exp(rng.normal(0, 2, 3)).reshape(9)
        edges.append((x, st))
    for x, st in edges:
        c = _call(lib, f_error, [x, st])
        ref = _casadi(f_error, [x, st])
        for a, b in zip(c, ref):
            _close(a, b)
    zero = _call(lib, f_error, edges[8])  # the xi = 0 point
    assert np.max(np.abs(zero[0])) <= 1e-12
    # stage model, bounds, terminal cost
    for _ in range(20):
        st = _random_stage(rng)
        for a, b in zip(_call(lib, f_stage, [st]), _casadi(f_stage, [st])):
            _close(a, b)
    hover = lqr_mod.hover_stage(cfg.params)
    for a, b in zip(_call(lib, f_stage, [hover]), _casadi(f_stage, [hover])):
        _close(a, b)
    N = cfg.mpc.horizon
    for _ in range(5):
        W = np.stack([_random_stage(rng) for _ in range(N + 1)])
        dR = so3_exp(rng.normal(size=3))
        c = _call(lib, f_bounds, [W, dR])
        for a, b in zip(c, _casadi(f_bounds, [W, dR])):
            _close(a, b)
        lb, ub = mpc_mod.qp_bounds(W, dR, cfg.params, horizon=N)
        np.testing.assert_allclose(c[0], lb, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c[1], ub, rtol=0, atol=1e-12)
    (P,) = _call(lib, f_term, [])
    assert np.array_equal(P, np.asarray(derived["P"]))


def test_euler_blocks_are_the_python_discretised_model(variants):
    cfg, _, lib = variants["mpc"]
    fns, d = codegen.model_functions(cfg)
    rng = np.random.default_rng(3)
    for _ in range(10):
        st = _random_stage(rng)
        (blk,) = _call(lib, fns[1], [st])
        As, Bs = lqr_mod.stage_models(st, cfg.params, integral=True, c1=cfg.mpc.c1, h=cfg.mpc.step)
        A, B = As[0], Bs[0]
        np.testing.assert_allclose(blk[0:9].reshape(3, 3), A[3:6, 0:3], rtol=0, atol=1e-15)
        np.testing.assert_allclose(blk[9:18].reshape(3, 3), A[3:6, 3:6], rtol=0, atol=1e-15)
        np.testing.assert_allclose(blk[18:27].reshape(3, 3), A[6:9, 6:9], rtol=0, atol=1e-15)
        dense = _dense_model(blk.reshape(1, 27), d, 12)
        np.testing.assert_allclose(dense[0][0], A, rtol=0, atol=1e-15)
        np.testing.assert_allclose(dense[1][0], B, rtol=0, atol=1e-15)


# --------------------------------------------------------------------------------------
# Reproducibility
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PACKAGED)
def test_regeneration_is_byte_identical_to_the_committed_sources(tmp_path, name):
    committed = GENERATED / name
    assert (committed / build.MANIFEST).is_file(), "generated/ missing: run `make codegen`"
    cfg = codegen.load_config(codegen.CONFIG_DIR / f"{name}.toml")
    codegen.generate(cfg, tmp_path / name, compile=False)
    manifest = json.loads((committed / build.MANIFEST).read_text())
    for fname in [*manifest["files"], build.MANIFEST]:
        assert (tmp_path / name / fname).read_bytes() == (committed / fname).read_bytes(), fname
    again = tmp_path / "again"
    codegen.generate(cfg, again, compile=False)
    for fname in manifest["files"]:
        assert (again / fname).read_bytes() == (tmp_path / name / fname).read_bytes()


# --------------------------------------------------------------------------------------
# Compile hygiene: gcc, clang (double, float), arm-none-eabi-gcc
# --------------------------------------------------------------------------------------


def _compile(cc, d: Path, flags, sources, tmp_path):
    proc = subprocess.run(
        [cc, *flags, "-c", *sources],
        cwd=d if d is not None else None,
        capture_output=True,
        text=True,
        env={**os.environ, "TMPDIR": str(tmp_path)},
    )
    for src in sources:
        o = (d / src).with_suffix(".o")
        if o.exists():
            o.unlink()
    assert proc.returncode == 0, f"{cc} {' '.join(flags)}:\n{proc.stderr}"
    assert proc.stderr.strip() == "", proc.stderr


def _compile_all(cc, jobs, sources, tmp_path):
    """_compile over (directory, flags) jobs, two at a time (each job in its own copy)."""
    from concurrent.futures import ThreadPoolExecutor

    copies = []
    for k, (work, flags) in enumerate(jobs):
        dst = tmp_path / f"job{k}"
        shutil.copytree(work, dst)
        copies.append((dst, flags))
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [
            pool.submit(_compile, cc, dst, flags, sources, tmp_path) for dst, flags in copies
        ]
        for f in futures:
            f.result()


def _sources_in(tmp_path, d: Path) -> Path:
    work = tmp_path / d.name
    shutil.copytree(d, work, ignore=shutil.ignore_patterns("build"))
    return work


#: The files rendered from this issue's templates and CasADi (the QP solver has its own test).
MINE = ["se23_model.c", "se23_mpc.c", "se23_lqr.c"]


def _variant_dirs(variants, *keys):
    return [GENERATED / n for n in PACKAGED] + [variants[k][1] for k in keys]


@pytest.mark.slow
@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("real", ["double", "float"])
def test_generated_c_compiles_warning_free(tmp_path, variants, cc, real):
    path = need_compiler(cc)
    jobs = []
    for d in _variant_dirs(variants, "zoh", "grid", "grid-zoh", "lag"):
        work = _sources_in(tmp_path, d)
        flags = [*STRICT, f"-DSE23_REAL={real}"]
        static = ["-DSE23_STATIC_WORKSPACE", "-DSE23_NO_TIMER"]
        jobs += [(work, [*flags, "-O0"]), (work, [*flags, "-O2"]), (work, [*flags, "-O2", *static])]
    _compile_all(path, jobs, [*MINE, "se23_timer_posix.c"], tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("real", ["double", "float"])
def test_generated_qp_solver_compiles_warning_free(tmp_path, variants, cc, real):
    """The QP solver of each folder (templates/se23_qp.c.j2 or the OCP solver's
    templates/se23_ocp.c.j2) under the same flags.

    (The one compile-hygiene test of the QP solver: test_qp.py tests its numbers.)"""
    path = need_compiler(cc)
    jobs = []
    for d in _variant_dirs(variants, "zoh", "paper-n1", "grid"):
        work = _sources_in(tmp_path, d)
        jobs += [(work, [*STRICT, opt, f"-DSE23_REAL={real}"]) for opt in ("-O0", "-O2")]
    by_source: dict = {}  # each folder's own solver: the condensed QP or the OCP's
    for work, flags in jobs:
        by_source.setdefault(folder_qp_source(work), []).append((work, flags))
    assert set(by_source) == {"se23_qp.c", "se23_ocp.c"}  # both solvers are compiled
    for src, js in by_source.items():
        (tmp_path / src).mkdir()
        _compile_all(path, js, [src], tmp_path / src)


@pytest.mark.slow
@pytest.mark.parametrize("name", PACKAGED)
@pytest.mark.parametrize("files", ["mine", "qp"])
def test_generated_c_cross_compiles_for_cortex_m4(tmp_path, name, files):
    path = need_compiler("arm-none-eabi-gcc")
    work = _sources_in(tmp_path, GENERATED / name)
    flags = [*STRICT, *ARM, "-DSE23_REAL=float", "-DSE23_STATIC_WORKSPACE", "-DSE23_NO_TIMER"]
    sources = MINE if files == "mine" else [folder_qp_source(work)]
    for opt in ("-O0", "-O2", "-Os"):
        _compile(path, work, [*flags, opt], sources, tmp_path)


@pytest.mark.slow
def test_rendered_c_is_in_the_clang_format_style_as_written(variants):
    """The templates emit the style of .clang-format themselves (the generator runs no
    formatter): every rendered file of every variant -- Euler and ZOH, with and without
    the integral, N = 1 to 20 -- is already formatted (`make lint` checks generated/)."""
    exe = need_compiler("clang-format")
    files = [
        str(d / name)
        for d in _variant_dirs(variants, *VARIANTS)
        for name in (*codegen.TEMPLATES, *codegen.NAME_FILES)
        if name.endswith((".c", ".h"))
    ]
    res = subprocess.run(
        [exe, f"--style=file:{REPO / '.clang-format'}", "--dry-run", "--Werror", *files],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr[-4000:]


STATIC_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include "se23_mpc.h"
int main(void) {
  mpc_real state[15] = {0}, rates[3] = {0}, window[MPC_MPC_NWINDOW], u[4];
  mpc_mpc_info info;
  mpc_mpc_workspace *a, *b;
  int k, st;
  for (k = 0; k < MPC_MPC_NWINDOW; ++k) window[k] = 0;
  for (k = 0; k < MPC_MPC_NSTAGES; ++k) {
    mpc_real* s = window + k * MPC_MPC_NSTAGE;
    s[2] = 1; s[6] = 1; s[10] = 1; s[14] = 1; s[15] = 9.81;
  }
  state[2] = 1.01; state[6] = 1; state[10] = 1; state[14] = 1;
  a = mpc_mpc_create();
  b = mpc_mpc_create();
  if (a == 0 || b != 0) return 10;
  st = mpc_mpc_step(a, state, rates, 0.0, window, u, &info);
  if (st != MPC_OK || info.solve_time_ns != 0 || !(u[0] < 9.81) || !(u[0] > 0.5)) return 11;
  mpc_mpc_free(a);
  a = mpc_mpc_create();
  if (a == 0) return 12;
  printf("%.17g %.17g %.17g %.17g\n", (double)u[0], (double)u[1], (double)u[2], (double)u[3]);
  return 0;
}
"""


@pytest.mark.slow
def test_static_workspace_build_runs(tmp_path):
    """-DSE23_STATIC_WORKSPACE: create hands out the one static instance; NO_TIMER reads 0
    (the names of generated/mpc/ carry its prefix mpc)."""
    cc = need_compiler("gcc")
    work = _sources_in(tmp_path, GENERATED / "mpc")
    (work / "main.c").write_text(STATIC_MAIN)
    exe = work / "static_main"
    proc = subprocess.run(
        [
            cc,
            *STRICT,
            "-O2",
            "-DSE23_STATIC_WORKSPACE",
            "-DSE23_NO_TIMER",
            "-o",
            str(exe),
            "main.c",
            *[f for f in folder_sources(work) if f != "se23_timer_posix.c"],
            "-lm",
        ],
        cwd=work,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True)
    assert run.returncode == 0, (run.returncode, run.stdout)
    u = np.array([float(v) for v in run.stdout.split()])
    assert u.shape == (4,) and np.all(np.isfinite(u)) and u[0] < 9.81  # 1 cm high: less thrust


# --------------------------------------------------------------------------------------
# Structured condensing (C) vs the dense formula (Python)
# --------------------------------------------------------------------------------------


def _dense_model(blocks, d: dict, nx: int):
    """Dense A_k, B_k of Euler blocks (N, 27) with the codegen constants d."""
    N = blocks.shape[0]
    As = np.zeros((N, nx, nx))
    Bs = np.zeros((N, nx, 4))
    I3 = np.eye(3)
    for k in range(N):
        A = np.eye(nx)
        A[3:6, 0:3] = blocks[k, 0:9].reshape(3, 3)
        A[3:6, 3:6] = blocks[k, 9:18].reshape(3, 3)
        A[6:9, 3:6] = d["a_pv"] * I3
        A[6:9, 6:9] = blocks[k, 18:27].reshape(3, 3)
        if nx == 12:
            A[9:12, 3:6] = d["a_iv"] * I3
            A[9:12, 6:9] = d["a_ip"] * I3
        B = np.zeros((nx, 4))
        B[0:3, 1:4] = d["b_w"] * I3
        B[5, 0] = d["b_f"]
        As[k], Bs[k] = A, B
    return As, Bs


@pytest.mark.parametrize("key", ["mpc-n1", "mpc", "mpc-n20", "paper-n1", "paper", "paper-n20"])
def test_structured_condensing_equals_the_dense_formula(variants, key):
    from se23gen.runtime import CMPC

    cfg, d, _ = variants[key]
    c = CMPC(directory=d)
    _, derived = codegen.model_functions(cfg)
    N, nx = cfg.mpc.horizon, cfg.mpc.nx
    P = np.asarray(derived["P"]).reshape(nx, nx)
    rng = np.random.default_rng(11 + N + nx)
    for _ in range(4):
        blocks = np.empty((N, 27))
        for k in range(N):  # random time-varying blocks, far from the h-small ones
            blocks[k, 0:9] = rng.normal(0, 0.3, 9)
            blocks[k, 9:18] = (np.eye(3) + rng.normal(0, 0.1, (3, 3))).reshape(9)
            blocks[k, 18:27] = (np.eye(3) + rng.normal(0, 0.1, (3, 3))).reshape(9)
        xi0 = rng.normal(0, 1, nx)
        H, g = c.condense(blocks, xi0)
        As, Bs = _dense_model(blocks, derived, nx)
        Hr, gr, _, _ = mpc_mod.condense(As, Bs, cfg.mpc.Q, cfg.mpc.R, P, xi0)
        assert np.max(np.abs(H - Hr)) <= 1e-10 * np.max(np.abs(Hr))
        assert np.max(np.abs(g - gr)) <= 1e-10 * max(np.max(np.abs(gr)), 1e-300)
        assert np.array_equal(H, H.T)


def test_dense_zoh_condensing_equals_the_dense_formula(variants):
    from se23gen.runtime import CMPC

    cfg, d, _ = variants["zoh"]
    c = CMPC(directory=d)
    _, derived = codegen.model_functions(cfg)
    N, nx = cfg.mpc.horizon, cfg.mpc.nx
    P = np.asarray(derived["P"]).reshape(nx, nx)
    rng = np.random.default_rng(5)
    As = np.eye(nx) + rng.normal(0, 0.2, (N, nx, nx))
    Bs = rng.normal(0, 0.2, (N, nx, 4))
    model = np.concatenate([As.reshape(N, -1), Bs.reshape(N, -1)], axis=1)
    xi0 = rng.normal(0, 1, nx)
    H, g = c.condense(model, xi0)
    Hr, gr, _, _ = mpc_mod.condense(As, Bs, cfg.mpc.Q, cfg.mpc.R, P, xi0)
    assert np.max(np.abs(H - Hr)) <= 1e-10 * np.max(np.abs(Hr))
    assert np.max(np.abs(g - gr)) <= 1e-10 * np.max(np.abs(gr))


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_codegen_and_build_commands(tmp_path, capsys):
    out = tmp_path / "one"
    assert (
        main(
            [
                "codegen",
                "--config",
                str(codegen.CONFIG_DIR / "mpc-paper.toml"),
                "--out",
                str(out),
                "--no-compile",
            ]
        )
        == 0
    )
    assert (out / build.MANIFEST).is_file() and not build.library_path(out).exists()
    assert main(["build", str(out)]) == 0
    assert build.library_path(out).is_file() and build.is_current(out)
    assert "built" in capsys.readouterr().out
    root = tmp_path / "all"
    assert main(["codegen", "--all", "--root", str(root), "--no-compile"]) == 0
    assert sorted(p.name for p in root.iterdir()) == sorted(PACKAGED)
    assert [p.parent.parent.name for p in build.build_all(root)] == sorted(PACKAGED)


def test_codegen_command_errors(tmp_path, capsys):
    assert main(["codegen"]) == 2
    assert "exactly one of --config FILE or --all" in capsys.readouterr().err
    assert main(["codegen", "--all", "--out", str(tmp_path)]) == 2
    assert main(["codegen", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["build"]) == 2
    assert main(["build", str(tmp_path)]) == 2
    assert "make codegen" in capsys.readouterr().err
