"""Code generation: one MPC configuration -> ``generated/NAME/`` (dependency-free C + manifest).

``se23gen codegen --config FILE --out DIR`` (and ``--all``: every packaged
config in ``se23gen/configs/`` into ``generated/NAME/``) writes:

* ``se23_model.c`` / ``se23_model.h`` -- CasADi-generated C of the model side
  of one control step, built from the very CasADi expressions the Python
  controllers evaluate (:mod:`se23gen.error`, :mod:`se23gen.lie` through
  :mod:`se23gen.controllers.common`):

  - ``se23_error(x[15], stage[19]) -> (xi[9], dR[9])``: the left-invariant
    error and its log map (``common.error_function``);
  - ``se23_stage_model(stage[19]) -> ...``: the reference-dependent
    discretised model of one window stage (``common.stage_model_function``,
    9 or 12 states).  Euler: only the three blocks that vary,
    ``blocks[27] = (h A21, I + h A22, I + h A33)`` row-major (every other block
    of A_d, B_d is proved constant at codegen -- it does not depend on the
    stage symbol -- and its value is baked into the condensing as a literal);
    ZOH: dense ``A_d[nx*nx], B_d[nx*4]`` row-major;
  - ``se23_bounds(window[(N+1)*19], dR[9]) -> (lb[4N], ub[4N])``: the per-stage
    box of :func:`se23gen.controllers.mpc.qp_bounds`;
  - ``se23_terminal_cost() -> P[nx*nx]``: Q_N as data, the DARE solution of
    the hover-stage model (:func:`~se23gen.controllers.mpc.hover_terminal_cost`,
    ``terminal="dare-hover"``) or diag(Q) (``terminal="none"``);
  - with ``[constraints]``: ``se23_stage_constraints(stage[19], limits[9]) -> (C[5*9],
    lo[5], hi[5])``, the linearised stage rows of
    :func:`se23gen.controllers.stage_constraints.rows_function` (the Python MPC's); with
    ``points = "rollout"`` a third input, the rollout's point[9] of the stage.

  CodeGenerator options: ``casadi_real = se23_real``, ``casadi_int = int``,
  ``prefix = se23_model`` (internal symbols ``se23_model_*``: every symbol starts with ``se23_``),
  ``with_header``, no export macros.  Post-processing (documented, the only
  edits of CasADi's text): the banner is prepended, and, because CasADi's
  fixed function signatures carry arguments it does not use (``iw``, ``w``,
  ``mem``) and ``-Wextra`` reports them, a ``#pragma GCC diagnostic ignored
  "-Wunused-parameter"`` (inside ``#if defined(__GNUC__)``) follows it.
* C rendered from ``templates/`` (Jinja2, StrictUndefined): ``se23_types.h``,
  ``se23_qp.h/.c`` (the box-QP solver), ``se23_mpc.h/.c`` (public API,
  workspace, structured condensing), ``se23_lqr.h/.c`` (the TV-LQR gain-table
  law) and ``se23_timer_posix.c`` (the clock hook, host library only).
* ``manifest.json``: the canonical config and its sha256, the casadi /
  se23gen / Jinja2 versions, the sha256 of every template used and of every
  generated file, and the build recipe.

Every generated file starts with a "do not edit" banner naming the generator,
its version and the config hash, never a timestamp, so regenerating is byte
identical.  Then the directory's ``libse23_mpc.so`` is compiled into
``build/`` (:mod:`se23gen.build`, which needs no CasADi).

The template context is the canonical JSON of the whole config (``config``)
plus values derived from it alone (``d``: dimensions, the constants of the
discretised model, the terminal cost) and ``banner``, ``n`` (QP size).

The configuration itself (:class:`CodegenConfig`, :func:`load_config`, the
packaged configs and the templates' location) is :mod:`se23gen.codegen_config`,
re-exported here; the loader of a generated library reads it without this module.
"""

from __future__ import annotations

import json
import math
import re
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from se23gen import __version__, build
from se23gen.codegen_config import (
    CONFIG_DIR,
    CodegenConfig,
    QPSettings,
    c_prefix,
    config_from_dict,
    load_config,
    packaged_configs,
    template_dir,
)
from se23gen.controllers.mpc import bounds_function  # the box's one rule (re-exported)
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.reference import STAGE_SIZE

__all__ = [
    "CONFIG_DIR",
    "GENERATED_FILES",
    "QP_TEMPLATES",
    "TEMPLATES",
    "TEMPLATE_FILES",
    "CodegenConfig",
    "QPSettings",
    "bounds_function",
    "c_prefix",
    "config_from_dict",
    "generate",
    "generate_all",
    "generated_files",
    "load_config",
    "model_functions",
    "packaged_configs",
    "qp_structure",
    "template_dir",
    "template_files",
]

#: Rendered templates: output file -> template file (both QP solvers).
TEMPLATES = {
    "se23_types.h": "se23_types.h.j2",
    "se23_mpc.h": "se23_mpc.h.j2",
    "se23_mpc.c": "se23_mpc.c.j2",
    "se23_lqr.h": "se23_lqr.h.j2",
    "se23_lqr.c": "se23_lqr.c.j2",
    "se23_timer_posix.c": "se23_timer_posix.c.j2",
    "example.c": "example.c.j2",
    "CMakeLists.txt": "CMakeLists.txt.j2",
}
#: The QP solver's files of each ``[qp] solver`` (output file -> template file):
#: the condensed box QP, or the stage-wise OCP solver (se23gen.ocp_codegen, its
#: Schur-complement method, rendered embedded in the folder).
QP_TEMPLATES = {
    "condensed": {"se23_qp.h": "se23_qp.h.j2", "se23_qp.c": "se23_qp.c.j2"},
    "riccati": {"se23_ocp.h": "se23_ocp.h.j2", "se23_ocp.c": "se23_ocp.c.j2"},
}
#: Template files a rendered template includes or imports, per solver (manifest.json
#: hashes them too).
QP_TEMPLATE_PARTS = {
    "condensed": (),
    "riccati": (
        "se23_ocp_stage.c.j2",
        "se23_ocp_riccati.c.j2",
        "se23_ocp_eqp.c.j2",
        "se23_ocp_scan.c.j2",
    ),  # fmt: skip
}
#: CasADi-generated files.
CASADI_FILES = ("se23_model.c", "se23_model.h")
#: The prefix's #defines (:func:`names_sources`): written from the other files' names.
NAME_FILES = ("se23_names.h", "se23_unnames.h")
#: The public headers whose names get the prefix (besides CasADi's and the OCP's, which
#: spell the prefixed names themselves).
PUBLIC_HEADERS = ("se23_types.h", "se23_mpc.h", "se23_lqr.h")


def template_files(solver: str = "condensed") -> tuple[str, ...]:
    """Every template file a folder of ``solver`` reads (the rendered ones, their parts
    and the Jinja2 macro file ``se23_kernels.j2``); manifest.json hashes each."""
    return tuple(
        sorted(
            {
                *TEMPLATES.values(),
                *QP_TEMPLATES[solver].values(),
                *QP_TEMPLATE_PARTS[solver],
                "se23_kernels.j2",
            }  # fmt: skip
        )
    )


def generated_files(solver: str = "condensed") -> tuple[str, ...]:
    """Every generated source file of a folder of ``solver`` (manifest.json lists them)."""
    return tuple(sorted((*TEMPLATES, *QP_TEMPLATES[solver], *CASADI_FILES, *NAME_FILES)))


#: The condensed folder's sets (the packaged configs' solver before [qp] solver existed).
TEMPLATE_FILES = template_files("condensed")
GENERATED_FILES = generated_files("condensed")

_NU = 4


# --------------------------------------------------------------------------------------
# The CasADi functions (same expressions as the Python controllers)
# --------------------------------------------------------------------------------------


def _rowmajor(M) -> ca.SX:
    r, c = M.shape
    return ca.reshape(M.T, r * c, 1)


def _const(e, s) -> float | None:
    """The value of a scalar SX that provably does not depend on s, else None."""
    if ca.depends_on(e, s):
        return None
    return float(ca.evalf(e))


def _euler_structure(Ad, Bd, s, nx: int) -> dict:
    """Prove the block structure the structured condensing relies on; its constants.

    A_d = [[I, 0, 0, 0], [hA21, I + hA22, 0, 0], [0, a_pv I, I + hA33, 0],
    [0, a_iv I, a_ip I, I]] and B_d = [[0, b_w I], [b_f e3, 0], [0, 0], [0, 0]]:
    every entry outside the three stage-dependent 3x3 blocks must be
    independent of the stage symbol and equal the expected constant.
    """
    consts = {
        "a_pv": _const(Ad[6, 3], s),
        "b_w": _const(Bd[0, 1], s),
        "b_f": _const(Bd[5, 0], s),
    }
    if nx == 12:
        consts["a_iv"] = _const(Ad[9, 3], s)
        consts["a_ip"] = _const(Ad[9, 6], s)
    if any(v is None for v in consts.values()):
        raise Se23genError("codegen: the Euler model's constant blocks depend on the stage")

    def expect_A(i: int, j: int):
        bi, bj = i // 3, j // 3
        same = (i % 3) == (j % 3)
        if (bi, bj) in ((1, 0), (1, 1), (2, 2)):
            return None  # a stage-dependent block
        if bi == bj:
            return 1.0 if same else 0.0
        if (bi, bj) == (2, 1):
            return consts["a_pv"] if same else 0.0
        if (bi, bj) == (3, 1):
            return consts["a_iv"] if same else 0.0
        if (bi, bj) == (3, 2):
            return consts["a_ip"] if same else 0.0
        return 0.0

    for i in range(nx):
        for j in range(nx):
            want = expect_A(i, j)
            if want is None:
                continue
            got = _const(Ad[i, j], s)
            if got is None or got != want:
                raise Se23genError(
                    f"codegen: A_d[{i}, {j}] is not the constant {want} the condensing assumes"
                )
    for i in range(nx):
        for j in range(_NU):
            if 0 <= i < 3 and j == i + 1:
                want = consts["b_w"]
            elif i == 5 and j == 0:
                want = consts["b_f"]
            else:
                want = 0.0
            got = _const(Bd[i, j], s)
            if got is None or got != want:
                raise Se23genError(
                    f"codegen: B_d[{i}, {j}] is not the constant {want} the condensing assumes"
                )
    return consts


def model_functions(cfg: CodegenConfig) -> tuple[list[ca.Function], dict]:
    """The CasADi Functions generated into ``se23_model.c`` and the derived constants."""
    from se23gen.controllers import common
    from se23gen.controllers.mpc import hover_terminal_cost

    mc, params = cfg.mpc, cfg.params
    nx = mc.nx
    pfx = cfg.prefix
    f_err = common.error_function()  # (x, stage) -> (xi, dR row-major)
    f_error = ca.Function(
        f"{pfx}_error", f_err.sx_in(), f_err.call(f_err.sx_in()), f_err.name_in(), f_err.name_out()
    )
    s = ca.SX.sym("stage", STAGE_SIZE)
    D = common.model_drag_matrix(params, mc.model_drag)
    # the generic model: a non-uniform grid or the rate lag.  h is the stage function's
    # second input, the entries that depend on it (the Euler constants too) vary per
    # stage, and the OCP structure is read off the symbolic model (ZERO / CONST / VAR),
    # Av and Bv its outputs; the baked-constant kernels of the condensed step do not apply
    # "rollout" (MPCConfig.linearize) is generic too: every entry of A_k, B_k varies
    rollout = mc.linearize == "rollout"
    generic = not mc.uniform or mc.rate_lag or rollout
    derived: dict = {"generic": generic, "rate_lag": mc.rate_lag, "rollout": rollout}
    derived["integral_leak"] = mc.integral_leak  # absent from the config's JSON when 0
    # the window check's force balance carries the drag the model carries (common.
    # window_mass_plausible); row-major, None without
    derived["drag"] = [float(x) for x in np.asarray(D).reshape(-1)] if np.any(D) else None
    if generic:
        from se23gen import ocp_codegen

        h = ca.SX.sym("h")
        if rollout:
            # (stage, h, xi, du) -> (Av, Bv, b (the 9 error rows), xi_next): the stage
            # linearised at the rollout's point (common.rollout_stage_expr)
            xi_s = ca.SX.sym("xi", 9)
            du_s = ca.SX.sym("du", _NU)
            Ad, Bd, b, xi_next = common.rollout_stage_expr(
                s, xi_s, du_s, params.mass, ca.DM(D), params.g, mc.integral, mc.c1, h
            )
            st = ocp_codegen.structure_of("rollout-euler", Ad, Bd, [s, h, xi_s, du_s])
            Av, Bv = ocp_codegen.varying_entries(st, Ad, Bd)
            f_stage = ca.Function(
                f"{pfx}_stage_model", [s, h, xi_s, du_s], [Av, Bv, b[0:9], xi_next],
                ["stage", "h", "xi", "du"], ["Av", "Bv", "b", "xi_next"], {"cse": True},
            )  # fmt: skip
        else:
            tau = float(params.rate_time_constant) if mc.rate_lag else None
            Ad, Bd = common.stage_model_expr(
                s, params.mass, ca.DM(D), mc.integral, mc.c1, h, mc.discretization, tau
            )
            st = ocp_codegen.structure_of(f"grid-{mc.discretization}", Ad, Bd, [s, h])
            Av, Bv = ocp_codegen.varying_entries(st, Ad, Bd)
            f_stage = ca.Function(
                f"{pfx}_stage_model", [s, h], [Av, Bv], ["stage", "h"], ["Av", "Bv"]
            )
        derived["structure"] = st
        derived["n_model"] = st.nav + st.nbv
        derived["steps"] = [float(x) for x in mc.grid]
        derived["offsets"] = [float(x) for x in mc.offsets]
        derived["cost_scale"] = [float(x) for x in mc.cost_scale]
    else:
        fn = common.stage_model_function(mc.integral, mc.c1, mc.step, mc.discretization)
        Ad, Bd = fn(s, params.mass, ca.DM(D))
        if mc.discretization == "euler":
            derived.update(_euler_structure(Ad, Bd, s, nx))
            blocks = ca.vertcat(
                _rowmajor(Ad[3:6, 0:3]), _rowmajor(Ad[3:6, 3:6]), _rowmajor(Ad[6:9, 6:9])
            )
            f_stage = ca.Function(f"{pfx}_stage_model", [s], [blocks], ["stage"], ["blocks"])
            derived["n_model"] = 27
        else:
            f_stage = ca.Function(
                f"{pfx}_stage_model", [s], [_rowmajor(Ad), _rowmajor(Bd)], ["stage"],
                ["A_d", "B_d"],
            )  # fmt: skip
            derived["n_model"] = nx * nx + nx * _NU
    lag_steps = mc.grid if mc.rate_lag else None
    f_bounds = bounds_function(params, mc.horizon, name=f"{pfx}_bounds", steps=lag_steps)
    if mc.terminal == "dare-hover":
        P = hover_terminal_cost(mc, params)
    else:
        P = np.diag(np.asarray(mc.Q, dtype=float))
    f_term = ca.Function(
        f"{pfx}_terminal_cost", [], [ca.DM(np.ascontiguousarray(P).reshape(-1))], [], ["P"]
    )
    derived["P"] = [float(x) for x in np.asarray(P).reshape(-1)]
    fns = [f_error, f_stage, f_bounds, f_term]
    if cfg.constraints is not None:
        from se23gen.controllers import stage_constraints

        at_points = cfg.constraints.points == "rollout"
        fns.append(stage_constraints.rows_function(f"{pfx}_stage_constraints", at_points))
        derived["constraints"] = _constraint_context(cfg.constraints)
    else:
        derived["constraints"] = None
    derived["work"] = {
        f.name().replace(pfx, "se23", 1): {
            "arg": int(f.sz_arg()),
            "res": int(f.sz_res()),
            "iw": int(f.sz_iw()),
            "w": int(f.sz_w()),
        }
        for f in fns
    }
    return fns, derived


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


def banner(cfg_hash: str, name: str) -> str:
    """The first line of every generated file (no timestamp)."""
    return (
        f"Generated by se23gen {__version__} (se23gen.codegen) from config '{name}' "
        f"sha256:{cfg_hash}. DO NOT EDIT: change the config or templates/ and run `make codegen`."
    )


def c_real(x) -> str:
    """A C floating literal that reads back as the same double (Python's shortest repr)."""
    v = float(x)
    if not math.isfinite(v):
        raise Se23genError(f"codegen: non-finite constant {v!r}")
    r = repr(v)
    if "e" not in r and "." not in r:
        r += ".0"
    return r


def _casadi_sources(fns: list[ca.Function], header: str, pfx: str) -> dict[str, str]:
    opts = {
        "casadi_real": f"{pfx}_real",
        "casadi_int": "int",
        "prefix": f"{pfx}_model",
        "with_header": True,
        "with_export": False,
        "verbose": False,
    }
    cg = ca.CodeGenerator("se23_model", opts)
    cg.add_include("se23_types.h", True)
    for f in fns:
        cg.add(f)
    with tempfile.TemporaryDirectory(prefix="se23gen-cg-") as tmp:
        cg.generate(tmp + "/")
        c_text = Path(tmp, "se23_model.c").read_text()
        h_text = Path(tmp, "se23_model.h").read_text()
    pragma = (
        "/* se23gen: CasADi's generated signatures carry arguments it does not use\n"
        " * (iw, w, mem); -Wextra would report them. */\n"
        "#if defined(__GNUC__)\n"
        '#pragma GCC diagnostic ignored "-Wunused-parameter"\n'
        "#endif\n"
    )
    return {
        "se23_model.c": f"/* {header} */\n{pragma}{c_text}",
        "se23_model.h": f"/* {header} */\n{h_text}",
    }


_COMMENT = re.compile(r"/\*.*?\*/|//[^\n]*|\"[^\"\n]*\"", re.S)


def names_sources(files: dict[str, str], pfx: str, header: str) -> dict[str, str]:
    """``se23_names.h`` / ``se23_unnames.h``: the prefix as ``#define``s, read off the headers.

    The templates spell every exported name ``se23_X`` and every macro a header
    defines ``SE23_X``, and the text stays that whatever the prefix, so its
    layout (and its .clang-format style) does not depend on the prefix's
    length.  ``se23_names.h`` maps each ``se23_X`` that the code of the public
    headers (:data:`PUBLIC_HEADERS` and the QP solver's, comments and strings
    aside) names to ``PFX_X`` (lower case: functions, types), each ``se23_X`` of
    the ``PFX_X`` names CasADi's ``se23_model.h`` and the OCP solver's
    ``se23_ocp.h`` spell themselves likewise, and each ``SE23_X`` to
    the macro ``PFX_X`` (upper case) a header defines under its prefixed
    name; ``se23_unnames.h`` undefines them all.  Each header includes
    the first after its own includes and the second at its end (an
    application sees only the prefixed names, so two folders' headers go in
    one file), each .c file includes the first after its includes.
    """
    up = pfx.upper()
    lower: set[str] = set()
    upper: set[str] = set()
    headers = [*PUBLIC_HEADERS, "se23_qp.h", "se23_ocp.h"]
    for fname in (f for f in headers if f in files):
        code = _COMMENT.sub(" ", files[fname])
        lower.update(re.findall(r"\bse23_(\w+)", code))
        if fname == "se23_ocp.h":  # spells its own names prefixed, as CasADi's header does
            lower.update(re.findall(rf"\b{pfx}_(\w+)", code))
        for m in re.findall(rf"^#define {up}_(\w+)", code, re.M):
            if not m.endswith("_H"):  # include guards stay the headers' own
                upper.add(m)
    model = _COMMENT.sub(" ", files["se23_model.h"])
    lower.update(re.findall(rf"\b{pfx}_(\w+)", model))
    pairs = [(f"se23_{n}", f"{pfx}_{n}") for n in sorted(lower)]
    pairs += [(f"SE23_{n}", f"{up}_{n}") for n in sorted(upper)]
    if pfx == "se23":
        pairs = []
    names = (
        f"/* {header} */\n"
        f"/* se23_names.h: the prefix {pfx} of this folder's names.  The generated sources\n"
        " * spell every exported function and type se23_X and every macro of a header SE23_X;\n"
        " * these #defines make them the prefixed names that are compiled, linked and called.\n"
        " * Every header includes this file after its own includes and se23_unnames.h at its\n"
        " * end (an application sees only the prefixed names: the headers of two generated\n"
        " * folders go in one file); every .c file includes it after its includes.  No include\n"
        " * guard: identical definitions may repeat. */\n"
        + "".join(f"#define {a} {b}\n" for a, b in pairs)
    )
    unnames = (
        f"/* {header} */\n"
        "/* se23_unnames.h: undoes se23_names.h at the end of every header. */\n"
        + "".join(f"#undef {a}\n" for a, _ in pairs)
    )
    return {"se23_names.h": names, "se23_unnames.h": unnames}


def qp_structure(cfg: CodegenConfig, derived: dict):
    """The sparsity structure of the stage model A_k, B_k the OCP solver is generated for."""
    from se23gen import ocp_codegen

    if derived.get("generic"):
        return derived["structure"]
    if cfg.mpc.discretization == "euler":
        return ocp_codegen.euler_structure(cfg.nx, derived)
    return ocp_codegen.dense_structure(cfg.nx, _NU)


def _state_rows(cfg: CodegenConfig) -> list[dict]:
    """The template's view of ``[[qp.state_bounds]]``: index, C bounds (None: absent), weights."""
    rows = []
    for r in cfg.qp.state_bounds:  # checked against the model by CodegenConfig
        rows.append({"index": r.index, "name": r.state, "lower": r.lower, "upper": r.upper,
                     "soft": r.soft, "l1": r.l1, "l2": r.l2})  # fmt: skip
    return rows


def _c_limit(v: float) -> str:
    """A limit as a C literal (an absent one is +-INFINITY)."""
    return ("INFINITY" if v > 0 else "-INFINITY") if math.isinf(v) else c_real(v)


def _constraint_context(cons) -> dict:
    """The template's view of ``[constraints]``: the default limits (C literals), the
    rows' softness and weights, and the setter's ranges (codegen_config's constants)."""
    from se23gen import codegen_config as cc
    from se23gen.controllers import stage_constraints

    return {
        "n": stage_constraints.NCONS,
        "names": list(stage_constraints.ROW_NAMES),
        "defaults": [_c_limit(v) for v in cons.limits_vector()],
        "soft": cons.soft,
        "at_points": cons.points == "rollout",
        "l1": cons.l1 if cons.soft else 0.0,
        "l2": cons.l2 if cons.soft else 1.0,
        "position_max": cc.STAGE_POSITION_MAX,
        "speed_lo": cc.STAGE_SPEED_RANGE[0],
        "speed_hi": cc.STAGE_SPEED_RANGE[1],
    }


def _n_rows(cfg: CodegenConfig) -> int:
    """General rows per stage: the state bounds, then the linearised stage rows."""
    from se23gen.controllers import stage_constraints

    return len(cfg.qp.state_bounds) + (0 if cfg.constraints is None else stage_constraints.NCONS)


def _ocp_sources(cfg: CodegenConfig, derived: dict, tdir: Path, header: str) -> dict[str, str]:
    """``se23_ocp.h`` / ``.c``: the stage-wise solver of a "riccati" folder (per stage the
    state bounds' rows and the linearised stage rows, the same rows at the terminal stage)."""
    from se23gen import ocp_codegen

    n_rows = _n_rows(cfg)
    return ocp_codegen.render(
        qp_structure(cfg, derived), cfg.mpc.horizon, n_rows, n_rows, prefix=cfg.prefix,
        banner=header, tv_cost=bool(derived.get("generic")), embedded=True, templates=tdir,
    )  # fmt: skip


def _render(tdir: Path, context: dict, solver: str = "condensed") -> dict[str, str]:
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(tdir)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        autoescape=False,
    )
    env.filters["c_real"] = c_real
    out = {}
    templates = dict(TEMPLATES)
    if solver == "condensed":
        templates.update(QP_TEMPLATES["condensed"])
    for fname, tname in templates.items():
        try:
            tmpl = env.get_template(tname)
        except jinja2.TemplateNotFound as exc:
            raise Se23genError(f"codegen: template {tdir / tname} is missing") from exc
        text = tmpl.render(**context)
        if not text.endswith("\n"):
            text += "\n"
        out[fname] = text
    return out


def context_of(cfg: CodegenConfig, derived: dict) -> dict:
    """The Jinja2 context: the canonical config, derived values, banner, n."""
    mc, params = cfg.mpc, cfg.params
    h = banner(cfg.sha256(), cfg.name)
    N = mc.horizon
    rollout = mc.linearize == "rollout"
    d = {
        "N": N,
        "nx": mc.nx,
        "nu": _NU,
        "nv": N * _NU,
        "n_stage": STAGE_SIZE,
        "n_state": 15,
        "n_window": (N + 1) * STAGE_SIZE,
        "integral": mc.integral,
        # the baked-constant Euler kernels: not on a grid, with the lag or along a rollout
        # (the generic stage model; a uniform "rollout" config took the kernels' path)
        "euler": mc.discretization == "euler" and mc.uniform and not (mc.rate_lag or rollout),
        # the error state's components, in order (docs/CONVENTIONS.md): the Q comments
        "state_names": [f"{b}_{a}" for b in ("theta", "v", "p") for a in "xyz"]
        + ([f"int_{a}" for a in "xyz"] if mc.integral else [])
        + ([f"w_{a}" for a in "xyz"] if mc.rate_lag else []),
        "config_sha256": cfg.sha256(),
        "hover_thrust": params.hover_thrust,
        **derived,
    }
    return {
        "banner": h,
        "prefix": cfg.prefix,
        "n": N * _NU,
        "config": json.loads(cfg.to_json()),
        "d": d,
    }


def resolved_solver(cfg: CodegenConfig, derived: dict) -> str:
    """The QP solver of ``cfg``'s step: ``[qp] solver``, "auto" resolved by the flop model
    (:func:`se23gen.ocp_codegen.choose_solver`)."""
    from se23gen import ocp_codegen

    if derived.get("generic"):
        if cfg.qp.solver == "condensed":
            raise ConfigError(
                "qp.solver",
                "'riccati' or 'auto' with mpc.steps (a non-uniform grid) or mpc.rate_lag",
                cfg.qp.solver, "the condensed step's kernels assume the base model at one h",
            )  # fmt: skip
        return "riccati"
    st = qp_structure(cfg, derived)
    return ocp_codegen.choose_solver(cfg.qp.solver, st, cfg.mpc.horizon, _n_rows(cfg))


def generate(cfg: CodegenConfig, out, *, templates=None, compile: bool = True) -> dict:
    """Write every generated file of ``cfg`` into ``out`` (created); returns the manifest.

    ``templates``: the template directory (default :func:`template_dir`).
    ``compile``: then build ``out/build/libse23_mpc.so`` (:func:`se23gen.build.build`).
    """
    import jinja2

    if not isinstance(cfg, CodegenConfig):
        raise ConfigError("generate.cfg", "a CodegenConfig", cfg)
    out = Path(out)
    tdir = Path(templates) if templates is not None else template_dir()
    fns, derived = model_functions(cfg)
    solver = resolved_solver(cfg, derived)
    derived["qp_solver"] = solver
    derived["state_rows"] = _state_rows(cfg)
    ctx = context_of(cfg, derived)
    files = _render(tdir, ctx, solver)
    if solver == "riccati":
        files.update(_ocp_sources(cfg, derived, tdir, ctx["banner"]))
    files.update(_casadi_sources(fns, ctx["banner"], cfg.prefix))
    files.update(names_sources(files, cfg.prefix, ctx["banner"]))
    out.mkdir(parents=True, exist_ok=True)
    for other in QP_TEMPLATES:  # the other solver's files of an earlier generation
        for fname in set(QP_TEMPLATES[other]) - set(generated_files(solver)):
            (out / fname).unlink(missing_ok=True)
    for fname in generated_files(solver):
        data = files[fname].encode()
        target = out / fname
        if not target.is_file() or target.read_bytes() != data:
            target.write_bytes(data)
    manifest = {
        "banner": ctx["banner"],
        "generator": "se23gen.codegen",
        "versions": {
            "se23gen": __version__,
            "casadi": ca.__version__,
            "jinja2": jinja2.__version__,
        },
        "config": json.loads(cfg.to_json()),
        "config_sha256": cfg.sha256(),
        "prefix": cfg.prefix,
        "qp_solver": solver,
        "templates": {t: build.sha256_file(tdir / t) for t in template_files(solver)},
        "files": {f: build.sha256_hex(files[f].encode()) for f in generated_files(solver)},
        "build": build.recipe(build.sources(solver)),
    }
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    mpath = out / build.MANIFEST
    if not mpath.is_file() or mpath.read_text() != text:
        mpath.write_text(text)
    if compile:
        build.build(out)
    return manifest


def generate_all(root=None, *, compile: bool = True) -> list[Path]:
    """Every packaged config into ``root/NAME/`` (default: the checkout's ``generated/``)."""
    root = build.generated_root() if root is None else Path(root)
    outs = []
    for path in packaged_configs():
        cfg = load_config(path)
        out = root / cfg.name
        generate(cfg, out, compile=compile)
        outs.append(out)
    return outs
