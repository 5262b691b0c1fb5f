"""ctypes wrappers of the generated C: the simulator's ``--backend c`` and the companion loop's.

* :class:`CMPC` -- one generated MPC library (``generated/NAME/build/libse23_mpc.so``)
  behind the controller interface of :mod:`se23gen.controllers.base`;
* :class:`CLQR` -- the TV-LQR gain-table law of the same library (``PREFIX_lqr_*``),
  with the table computed offline by :class:`se23gen.controllers.lqr.TVLQR`;
* :func:`make_c_controller` -- ``"mpc"``, ``"mpc-paper"``, ``"lqr"`` by name, as
  :func:`se23gen.controllers.make_controller` does for the Python backend.

Loading (:func:`load_library`): the directory ``generated/NAME/`` of the
checkout must hold the sources listed in its ``manifest.json`` with matching
sha256, generated from the present ``se23gen/configs/NAME.toml`` and
``templates/`` (else :class:`~se23gen.build.GeneratedCodeError`: "run ``make
codegen``"); a build that does not match the manifest (or none) is rebuilt
automatically; the loaded library must report the manifest's config hash, and
the memory layout of every struct mirrored here (:class:`_MPCInfo`,
:class:`_LQRInfo`, and :class:`_MPCConstraints` in a folder with ``[constraints]``:
sizeof, field count, each offsetof, as its
``{prefix}_mpc_layout`` reports them) must be the ctypes copy's, else
:class:`~se23gen.build.GeneratedCodeError` before any call.  Every symbol is
looked up under the folder's C prefix (``manifest.json``'s ``prefix``,
``mpc_paper`` for ``generated/mpc-paper/``): :class:`GeneratedLibrary` names
them without it (``lib.mpc_step`` is ``mpc_paper_mpc_step``).
The config and the templates are read through :mod:`se23gen.codegen_config`:
loading a generated library never imports the generator (:mod:`se23gen.codegen`).
The controller params passed must equal the ones baked into the config.

Every exported symbol gets its argtypes / restype.  Buffers are preallocated
and their pointers cached (reading ``ndarray.ctypes`` per call costs
microseconds); the controllers' ``step`` calls a second handle of the C step
without argtypes (:func:`_hot_handle`), with its arguments built once as
ctypes objects of the C parameter types: the per-argument conversion that
argtypes cost (1.4 us of a 10 us N = 10 step here) is not paid per call;
arrays are checked for size and dtype before each call; a C status is never
asserted, it becomes the :class:`~se23gen.controllers.base.StepInfo` status.
``step`` never raises on bad data: like the Python controllers, a
malformed, complex, non-finite or implausible state or window, or a time that
is not a finite number, gives ``Status.INVALID_INPUT`` and a safe finite u.
``step_raw`` is the direct call (explicit rates and elapsed time) and raises
:class:`InputError` for arrays of the wrong size or dtype (complex included).
After ``close()`` every call raises :class:`ClosedError`: a freed workspace
never answers with a stale or made-up input (the choice over returning
INVALID_INPUT: a caller that steps a closed controller has a bug that a
status code in a loop would hide).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from se23gen import build, codegen_config, validate
from se23gen.build import GeneratedCodeError
from se23gen.controllers.base import Status, StepInfo
from se23gen.controllers.common import check_reference_mass, fallback_input
from se23gen.controllers.registry import C_CONTROLLERS, MPC_CONFIGS, MPC_VARIANTS
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.model import QuadrotorParams
from se23gen.reference import STAGE_SIZE

__all__ = [
    "C_CONTROLLERS",
    "CLQR",
    "CMPC",
    "ClosedError",
    "GeneratedCodeError",
    "GeneratedLibrary",
    "InputError",
    "load_library",
    "make_c_controller",
]

#: The generated directory whose library carries the LQR law (and its limits).
LQR_LIBRARY = "mpc"

_F8 = np.dtype(np.float64)
_REAL_P = ctypes.POINTER(ctypes.c_double)
_STATUS = {int(s): s for s in Status}


class InputError(Se23genError, ValueError):
    """An array of the wrong size or dtype passed to a generated-code call."""


class ClosedError(Se23genError, RuntimeError):
    """A step (or any call) on a controller whose C workspace was freed by ``close()``."""


class _MPCInfo(ctypes.Structure):
    _fields_ = [
        ("status", ctypes.c_int),
        ("qp_status", ctypes.c_int),
        ("iterations", ctypes.c_int),
        ("saturated", ctypes.c_int),
        ("solve_time_ns", ctypes.c_longlong),
    ]


class _LQRInfo(ctypes.Structure):
    _fields_ = [
        ("status", ctypes.c_int),
        ("row", ctypes.c_int),
        ("saturated", ctypes.c_int),
        ("solve_time_ns", ctypes.c_longlong),
    ]


class _MPCConstraints(ctypes.Structure):
    """``PREFIX_mpc_constraints``: the limits of the linearised stage constraints."""

    _fields_ = [
        ("fence_lower", ctypes.c_double * 3),
        ("fence_upper", ctypes.c_double * 3),
        ("floor", ctypes.c_double),
        ("speed_max", ctypes.c_double),
        ("tilt_max_deg", ctypes.c_double),
    ]


#: The structs mirrored here, by the ``which`` of ``{prefix}_mpc_layout(which, field)``
#: (2 only in a folder with ``[constraints]``: :func:`mirrored_structs`).
MIRRORED_STRUCTS = {0: _MPCInfo, 1: _LQRInfo, 2: _MPCConstraints}


def mirrored_structs(constraints: bool) -> dict:
    """The structs a folder's ``{prefix}_mpc_layout`` reports: every one of
    :data:`MIRRORED_STRUCTS`, the stage constraints' only with ``[constraints]``."""
    return {w: s for w, s in MIRRORED_STRUCTS.items() if constraints or w != 2}


class GeneratedLibrary:
    """A loaded generated library: its C functions by name without the folder's prefix.

    ``lib.mpc_step`` is the C ``{prefix}_mpc_step`` (``mpc_paper_mpc_step`` for
    ``generated/mpc-paper/``); ``prefix``, ``path`` and ``cdll`` (the
    :class:`ctypes.CDLL`) are attributes.
    """

    def __init__(self, cdll: ctypes.CDLL, prefix: str, path) -> None:
        self.cdll = cdll
        self.prefix = prefix
        self.path = Path(path)

    def symbol(self, name: str) -> str:
        """The C symbol of ``name`` (``mpc_step`` -> ``{prefix}_mpc_step``)."""
        return f"{self.prefix}_{name}"

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            fn = getattr(self.cdll, self.symbol(name))
        except AttributeError as exc:
            raise GeneratedCodeError(
                f"{self.path}: no symbol {self.symbol(name)} (the library was not generated "
                f"with the prefix {self.prefix!r}): run `make codegen`"
            ) from exc
        setattr(self, name, fn)
        return fn


def _hot_handle(lib: GeneratedLibrary, name: str):
    """A second handle of the C function ``name`` with its restype and no argtypes, for a
    controller's ``step``: its callers pass only ctypes objects of the C parameter types
    (c_void_p, c_double, byref), built once, so nothing is converted or checked per call
    (the argtypes handle, ``lib.NAME``, stays for every other call)."""
    fn = lib.cdll[lib.symbol(name)]  # indexing returns a new handle; attributes are cached
    fn.restype = getattr(lib, name).restype
    fn.argtypes = None
    return fn


def check_layout(lib: GeneratedLibrary, constraints: bool = False) -> None:
    """GeneratedCodeError unless every mirrored struct has the C layout (sizeof, offsets);
    ``constraints``: the folder has ``[constraints]`` (its limits struct is checked too)."""
    try:
        layout = lib.mpc_layout
    except GeneratedCodeError as exc:
        raise GeneratedCodeError(
            f"{lib.path}: reports no struct layout ({lib.symbol('mpc_layout')} missing): "
            "run `make codegen`"
        ) from exc
    for which, struct in mirrored_structs(constraints).items():
        fields = struct._fields_
        want = [ctypes.sizeof(struct), len(fields)]
        want += [getattr(struct, f).offset for f, _ in fields]
        got = [layout(which, -1), layout(which, -2)]
        got += [layout(which, k) for k in range(len(fields))]
        if got != want:
            raise GeneratedCodeError(
                f"{lib.path}: the C layout of struct {which} (sizeof, fields, offsets {got}) is "
                f"not the ctypes mirror {struct.__name__}'s ({want}): the library and "
                "se23gen.runtime disagree; regenerate (`make codegen`) or update the mirror"
            )


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------


def _directory(name: str | None, directory) -> tuple[str, Path]:
    if directory is not None:
        d = Path(directory)
        return (name or d.name), d
    if not isinstance(name, str) or not name:
        raise ConfigError("runtime.name", "a generated configuration name, e.g. 'mpc'", name)
    return name, build.generated_root() / name


def _check_fresh(name: str, d: Path, manifest: dict) -> None:
    """Sources generated from the present config and templates, else GeneratedCodeError."""
    cfg_path = codegen_config.CONFIG_DIR / f"{name}.toml"
    if cfg_path.is_file():
        current = codegen_config.load_config(cfg_path).sha256()
        if manifest.get("config_sha256") != current:
            raise GeneratedCodeError(
                f"{d}: generated from another version of {cfg_path.name} (manifest config "
                f"sha256 {str(manifest.get('config_sha256'))[:12]}.., the config's is "
                f"{current[:12]}..): run `make codegen` to regenerate"
            )
    try:
        tdir = codegen_config.template_dir()
    except Se23genError:
        return
    for tname, digest in sorted((manifest.get("templates") or {}).items()):
        path = tdir / tname
        if path.is_file() and build.sha256_file(path) != digest:
            raise GeneratedCodeError(
                f"{d}: templates/{tname} changed since the sources were generated: "
                "run `make codegen` to regenerate"
            )


def load_library(name: str | None = "mpc", *, directory=None, check_fresh: bool = True):
    """(:class:`GeneratedLibrary`, manifest) of a generated configuration, rebuilt if stale.

    ``name`` is the configuration (``generated/NAME/`` of the checkout) unless
    ``directory`` points elsewhere.  ``check_fresh``: also require the sources
    to have been generated from the packaged ``NAME.toml`` and the present
    ``templates/`` (for a packaged name).
    """
    name, d = _directory(name, directory)
    if not (d / build.MANIFEST).is_file():
        raise GeneratedCodeError(
            f"{d}: no generated C for {name!r} ({build.MANIFEST} missing): run `make codegen` "
            "(se23gen codegen --all)"
        )
    manifest = build.verify_sources(d)
    if check_fresh and directory is None:
        _check_fresh(name, d, manifest)
    lib_path = build.ensure_built(d)
    try:
        cdll = ctypes.CDLL(str(lib_path))
    except OSError as exc:
        raise GeneratedCodeError(
            f"{lib_path}: cannot be loaded ({exc}): run `se23gen build {d}`"
        ) from exc
    lib = GeneratedLibrary(cdll, build.prefix_of(manifest), lib_path)
    constraints = manifest["config"].get("constraints") is not None
    _declare(lib, manifest.get("qp_solver", "condensed"), constraints)
    check_layout(lib, constraints)
    got = lib.mpc_config_sha256().decode()
    if got != manifest["config_sha256"]:
        raise GeneratedCodeError(
            f"{lib_path} was built from config sha256 {got[:12]}.., not the manifest's "
            f"{manifest['config_sha256'][:12]}..: run `se23gen build {d}`"
        )
    if lib.model_casadi_real_size() != 8:
        raise GeneratedCodeError(f"{lib_path}: se23_real is not double; rebuild it")
    return lib, manifest


def _declare(
    lib: GeneratedLibrary, qp_solver: str = "condensed", constraints: bool = False
) -> None:
    """argtypes / restype of the library's API: PREFIX_mpc_*, PREFIX_lqr_*, the QP solver's
    (PREFIX_qp_* of a "condensed" folder, PREFIX_ocp_* of a "riccati" one), the
    CasADi-generated model functions and the timer hook (not CasADi's meta functions);
    ``constraints``: the stage constraints' setter, getter and CasADi function too."""
    P = _REAL_P
    PP = ctypes.POINTER(_REAL_P)
    vp = ctypes.c_void_p
    ci = ctypes.c_int
    cd = ctypes.c_double
    casadi_fn = (ci, [PP, PP, vp, P, ci])  # f(arg, res, iw, w, mem)
    sigs = {
        "error": casadi_fn,
        "stage_model": casadi_fn,
        "bounds": casadi_fn,
        "terminal_cost": casadi_fn,
        "now_ns": (ctypes.c_longlong, []),
        "mpc_create": (vp, []),
        "mpc_free": (None, [vp]),
        "mpc_reset": (None, [vp]),
        "mpc_set_integral_frozen": (None, [vp, ci]),
        "mpc_step": (ci, [vp, P, P, cd, P, P, ctypes.POINTER(_MPCInfo)]),
        "mpc_get_qp": (ci, [vp, P, P, P, P, P]),
        "mpc_get_integral": (ci, [vp, P]),
        "mpc_condense": (ci, [vp, P, P, P, P]),
        "mpc_config_sha256": (ctypes.c_char_p, []),
        "mpc_get_offsets": (None, [P]),
        "lqr_create": (vp, [P, ci, ci, cd, cd, cd, cd]),
        "lqr_free": (None, [vp]),
        "lqr_reset": (None, [vp]),
        "lqr_set_integral_frozen": (None, [vp, ci]),
        "lqr_get_integral": (ci, [vp, P]),
        "lqr_step": (ci, [vp, cd, P, P, cd, P, P, ctypes.POINTER(_LQRInfo)]),
        "model_casadi_real_size": (ci, []),
        "mpc_layout": (ci, [ci, ci]),
    }
    if constraints:
        cp = ctypes.POINTER(_MPCConstraints)
        sigs["mpc_set_constraints"] = (ci, [vp, cp])
        sigs["mpc_get_constraints"] = (ci, [vp, cp])
        sigs["mpc_get_rows"] = (ci, [vp, P, P, P])
        sigs["stage_constraints"] = casadi_fn
    if qp_solver == "riccati":  # the stage-wise OCP solver (se23_ocp.h)
        sigs["ocp_init"] = (None, [vp])
        sigs["ocp_shift"] = (None, [vp])
        sigs["ocp_solve"] = (ci, [vp, vp, P, P, ci, ctypes.POINTER(ci)])
    else:  # the condensed box QP (se23_qp.h)
        sigs["qp_init"] = (None, [vp])
        sigs["qp_shift"] = (None, [vp, ci])
        sigs["qp_solve"] = (ci, [vp, P, P, P, P, P, ci, ctypes.POINTER(ci)])
    for sym, (res, args) in sigs.items():
        fn = getattr(lib, sym)
        fn.restype = res
        fn.argtypes = args


def _buffer(*shape) -> tuple[np.ndarray, ctypes._Pointer]:
    a = np.zeros(shape, dtype=np.float64)
    return a, a.ctypes.data_as(_REAL_P)


def _as_f8(name: str, x, shape: tuple) -> np.ndarray:
    """x as a C-contiguous float64 array of ``shape``, else InputError."""
    if not isinstance(x, np.ndarray):
        try:
            a = np.asarray(x)
            if a.dtype.kind not in "fiu":
                raise TypeError(f"dtype {a.dtype}")
            x = a.astype(np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(
                f"{name}: expected real float64 numbers of shape {shape} ({exc})"
            ) from exc
    if x.dtype != _F8:
        raise InputError(f"{name}: dtype {x.dtype}, expected float64")
    if x.shape != shape:
        raise InputError(f"{name}: shape {x.shape}, expected {shape}")
    return x


def _check_params(field: str, params, baked: dict) -> None:
    if params is None:
        return
    if not isinstance(params, QuadrotorParams):
        raise ConfigError(field, "a QuadrotorParams", params)
    want = QuadrotorParams(**{k: v for k, v in baked.items()})
    if params != want:
        diff = sorted(k for k in baked if getattr(params, k) != getattr(want, k))
        raise ConfigError(
            field,
            "the vehicle parameters the generated code was built for",
            {k: getattr(params, k) for k in diff},
            f"baked: {', '.join(f'{k}={getattr(want, k)!r}' for k in diff)}; change the "
            "config's [params] and run `make codegen`",
        )


# --------------------------------------------------------------------------------------
# The MPC
# --------------------------------------------------------------------------------------


class _CWorkspace:
    """Lifecycle and integral state shared by the wrappers of one C workspace.

    Subclasses set ``_lib``, ``_ws`` and ``_prefix`` ("mpc" or "lqr": ``{prefix}_mpc_*``),
    whose ``_reset``, ``_free``, ``_set_integral_frozen`` and ``_get_integral``
    symbols :func:`_declare` declares.
    """

    _prefix = ""
    _ws = None

    def _c(self, suffix: str):
        return getattr(self._lib, f"{self._prefix}_{suffix}")

    def _hot_arguments(self, step: str) -> None:
        """The step's hot-path handle (:func:`_hot_handle` of ``step``) and the arguments
        both wrappers share, as ctypes objects: the state and rates in ``_x18``, ``_u``,
        ``_info`` and the control period ``dt`` (set before this is called)."""
        self._hot_step = _hot_handle(self._lib, step)
        self._a_state = ctypes.c_void_p(self._x18.ctypes.data)
        self._a_rates = ctypes.c_void_p(self._x18.ctypes.data + 15 * 8)
        self._a_dt = ctypes.c_double(self.dt)  # the control period per step
        self._a_u = ctypes.c_void_p(self._u.ctypes.data)
        self._a_info = ctypes.byref(self._info)

    def _open(self):
        """The workspace, or ClosedError after :meth:`close` (never a freed pointer)."""
        if self._ws is None:
            raise ClosedError(
                f"{type(self).__name__}({self.name!r}) is closed: its C workspace was freed; "
                "make a new controller"
            )
        return self._ws

    @property
    def closed(self) -> bool:
        return self._ws is None

    def reset(self) -> None:
        self._c("reset")(self._open())
        self.saturated = False

    def close(self) -> None:
        """Free the C workspace (also done when the object is collected).

        Afterwards every call that needs the workspace (``step``, ``step_raw``,
        ``reset``, ``xi_int``, ...) raises :class:`ClosedError`: a closed
        controller never returns a stale or made-up input.  Closing twice is fine.
        """
        if self._ws is not None:
            self._c("free")(self._ws)
            self._ws = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    @property
    def freeze_integral(self) -> bool:
        return self._frozen

    @freeze_integral.setter
    def freeze_integral(self, value: bool) -> None:
        self._frozen = bool(value)
        self._c("set_integral_frozen")(self._open(), int(self._frozen))

    @property
    def xi_int(self) -> np.ndarray:
        out, p = _buffer(3)
        self._c("get_integral")(self._open(), p)
        return out


class CMPC(_CWorkspace):
    """The generated MPC of ``generated/NAME/`` behind the controller interface.

    ``step(t, state, window)`` as :class:`se23gen.controllers.mpc.SE23MPC`:
    state (15 or 18: [p, v, R, w]), window (n_stages, 19) with
    ``n_stages = N + 1`` at ``window_step = h``; as in the Python controllers
    the integral state advances by the control period ``dt`` per step (the
    elapsed time passed to C is ``dt``, 0 on the first step after construction
    or :meth:`reset`), whatever ``t`` does; ``t`` must be finite.  The measured
    body rates are state[15:18] when given.  ``params`` / ``dt`` (optional) are
    checked against the baked config.  :meth:`step_raw` passes an explicit
    elapsed time instead (a companion loop timing itself).

    Attributes: ``name``, ``n_stages``, ``window_step``, ``N``, ``nx``,
    ``config`` (the manifest's canonical config), ``saturated`` (last step),
    ``freeze_integral`` (settable), ``xi_int``; with ``[constraints]``,
    ``constraints`` (the :class:`~se23gen.codegen_config.StageConstraints` in force) and
    :meth:`set_constraints`; ``accepts_constraints`` (the simulator hands a run's
    geofence and tilt limit over; ``accepts_constraints=False`` does not, as for
    ``mpc-preview-free``).
    """

    _prefix = "mpc"

    def __init__(
        self,
        name: str = "mpc",
        *,
        directory=None,
        params: QuadrotorParams | None = None,
        dt: float | None = None,
        label: str | None = None,
        accepts_constraints: bool = True,
    ) -> None:
        self._ws = None
        self._lib, self.manifest = load_library(name, directory=directory)
        cfg = self.manifest["config"]
        self.config = cfg
        self.name = label or (cfg["name"] if directory is not None else name)
        #: the limits in force (None: the folder has no [constraints])
        self.constraints = codegen_config.StageConstraints.of(
            f"CMPC({self.name!r}).constraints", cfg.get("constraints")
        )
        self.accepts_constraints = self.constraints is not None and validate.boolean(
            f"CMPC({self.name!r}).accepts_constraints", accepts_constraints
        )
        mc = cfg["mpc"]
        self.N = int(mc["horizon"])
        # the model's error state: xi, xi_int with the integral, xi_w with the rate lag
        self.nx = (12 if mc["integral"] else 9) + (3 if mc.get("rate_lag") else 0)
        self.nv = 4 * self.N
        self.n_stages = self.N + 1
        self.window_step = float(mc["step"])
        #: the window's stage times after stage 0 on a non-uniform grid (mpc.steps), else
        #: None: the library's own (PREFIX_mpc_get_offsets)
        self.window_offsets = None
        if mc.get("steps") is not None:
            self.window_offsets, p = _buffer(self.N + 1)
            self._lib.mpc_get_offsets(p)
        self.params = QuadrotorParams(**cfg["params"])
        _check_params(f"CMPC({self.name!r}).params", params, cfg["params"])
        if dt is not None:
            validate.positive(f"CMPC({self.name!r}).dt", dt, allowed="a finite number > 0 s")
            if abs(float(dt) - self.window_step) > 1e-12:
                raise ConfigError(
                    f"CMPC({self.name!r}).dt",
                    f"the generated prediction step h = {self.window_step:g} s (the Python "
                    "MPC uses h = dt)",
                    dt,
                )
        self.dt = self.window_step if dt is None else float(dt)
        self._x18, _ = _buffer(18)
        self._p_state = self._x18.ctypes.data_as(_REAL_P)
        self._p_rates = ctypes.cast(ctypes.c_void_p(self._x18.ctypes.data + 15 * 8), _REAL_P)
        self._window, self._p_window = _buffer(self.n_stages, STAGE_SIZE)
        self._u, self._p_u = _buffer(4)
        self._info = _MPCInfo()
        self._p_info = ctypes.pointer(self._info)
        self._step = self._lib.mpc_step  # step_raw's (argtypes checked)
        self._hot_arguments("mpc_step")  # step's
        self._a_window = ctypes.c_void_p(self._window.ctypes.data)
        ws = self._lib.mpc_create()
        if not ws:
            raise Se23genError(
                f"{self._lib.symbol('mpc_create')} failed for {self.name!r} (out of memory)"
            )
        self._ws = ctypes.c_void_p(ws)
        self._frozen = False
        self.saturated = False

    # -- stage constraints -------------------------------------------------------------

    def set_constraints(self, limits) -> None:
        """New limits of the linearised stage constraints (``PREFIX_mpc_set_constraints``):
        a mapping of some of :data:`~se23gen.codegen_config.STAGE_CONSTRAINT_LIMITS` (an
        absent name keeps its value, None removes that limit) or a
        :class:`se23gen.sim.Constraints`; checked by the config's rule first
        (ConfigError naming the field, limits unchanged), then by the C's."""
        field = f"CMPC({self.name!r}).set_constraints"
        if self.constraints is None:
            raise ConfigError(field, "a folder generated with [constraints]", None)
        new = self.constraints.with_limits(limits, field)
        v = new.limits_vector()
        c = _MPCConstraints((*v[0:3],), (*v[3:6],), v[6], v[7], v[8])
        st = self._lib.mpc_set_constraints(self._open(), ctypes.byref(c))
        if st != 0:
            raise Se23genError(f"{self._lib.symbol('mpc_set_constraints')} refused {v} ({st})")
        self.constraints = new

    def get_constraints(self) -> tuple:
        """The 9 limits the C workspace holds (``PREFIX_mpc_get_constraints``, the order of
        :meth:`~se23gen.codegen_config.StageConstraints.limits_vector`)."""
        if self.constraints is None:
            raise ConfigError(f"CMPC({self.name!r}).get_constraints", "[constraints]", None)
        c = _MPCConstraints()
        self._lib.mpc_get_constraints(self._open(), ctypes.byref(c))
        return (*c.fence_lower, *c.fence_upper, c.floor, c.speed_max, c.tilt_max_deg)

    def last_rows(self) -> dict | None:
        """The last step's general rows (``PREFIX_mpc_get_rows``): C (N + 1, nc, nx), lc,
        uc (N + 1, nc), stage N's the terminal ones; None before a step."""
        if self.constraints is None:
            raise ConfigError(f"CMPC({self.name!r}).last_rows", "[constraints]", None)
        from se23gen.controllers.stage_constraints import NCONS

        nc = len(self.config["qp"].get("state_bounds", ())) + NCONS
        C, pC = _buffer(self.N + 1, nc, self.nx)
        lc, plc = _buffer(self.N + 1, nc)
        uc, puc = _buffer(self.N + 1, nc)
        if self._lib.mpc_get_rows(self._open(), pC, plc, puc) != 0:
            return None
        return {"C": C, "lc": lc, "uc": uc}

    # -- steps -----------------------------------------------------------------------

    def _fallback(self, window) -> np.ndarray:
        return fallback_input(window, self.params)

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        """The controller interface (see the class docstring); never raises on bad data
        (but :class:`ClosedError` after :meth:`close`)."""
        ws = self._open()
        # the control period per step (self._a_dt), as the Python controllers integrate
        rates = self._a_rates
        try:
            if not validate.is_finite_real(t):
                raise InputError("t: not a finite number")
            if state.dtype.kind not in "fiu" or window.dtype.kind not in "fiu":
                raise InputError("state / window: not real numbers")
            shape = state.shape
            if shape == (18,):
                self._x18[:] = state
            elif shape == (15,):
                self._x18[:15] = state
                rates = None
            else:
                raise InputError("state: shape")
            if window.shape == self._window.shape:
                self._window[:] = window
            elif window.ndim == 2 and window.shape[1] == STAGE_SIZE and window.shape[0] > self.N:
                self._window[:] = window[: self.n_stages]
            else:
                raise InputError("window: shape")
        except (AttributeError, TypeError, ValueError):
            return self._fallback(window), StepInfo(Status.INVALID_INPUT, 0.0, 0)
        status = self._hot_step(
            ws, self._a_state, rates, self._a_dt, self._a_window, self._a_u, self._a_info
        )
        info = self._info
        self.saturated = bool(info.saturated)
        return self._u.copy(), StepInfo(
            _STATUS.get(status, Status.SOLVER_FAILED), info.solve_time_ns * 1e-9, info.iterations
        )

    def step_raw(self, state, rates, dt: float, window) -> tuple[np.ndarray, StepInfo]:
        """se23_mpc_step directly: state (15,), rates (3,) or None, elapsed dt (s),
        window (N + 1, 19); InputError for a wrong size or dtype (complex included),
        ClosedError after :meth:`close`."""
        ws = self._open()
        self._x18[:15] = _as_f8("state", state, (15,))
        p_rates = None
        if rates is not None:
            self._x18[15:] = _as_f8("rates", rates, (3,))
            p_rates = self._p_rates
        self._window[:] = _as_f8("window", window, (self.n_stages, STAGE_SIZE))
        if not validate.is_number(dt):
            raise InputError(f"dt: {dt!r} is not a number")
        dt = float(dt)
        status = self._step(ws, self._p_state, p_rates, dt, self._p_window, self._p_u, self._p_info)
        info = self._info
        self.saturated = bool(info.saturated)
        return self._u.copy(), StepInfo(
            _STATUS.get(status, Status.SOLVER_FAILED), info.solve_time_ns * 1e-9, info.iterations
        )

    @property
    def last_info(self) -> dict:
        """The C info of the last step (status, qp_status, iterations, saturated, ns)."""
        i = self._info
        return {
            "status": i.status,
            "qp_status": i.qp_status,
            "iterations": i.iterations,
            "saturated": i.saturated,
            "solve_time_ns": i.solve_time_ns,
        }

    # -- introspection (tests, benchmarks) -------------------------------------------

    def last_qp(self, cost: bool = True) -> dict | None:
        """H, g, lb, ub, xi0 of the last solved step's QP (None before one, and with
        ``cost`` on a generic model -- a grid or the rate lag --, whose step never
        condenses: ``cost=False`` gives its lb, ub, xi0 with H, g None)."""
        H, pH = _buffer(self.nv, self.nv) if cost else (None, None)
        g, pg = _buffer(self.nv) if cost else (None, None)
        lb, plb = _buffer(self.nv)
        ub, pub = _buffer(self.nv)
        x0, px0 = _buffer(self.nx)
        if self._lib.mpc_get_qp(self._open(), pH, pg, plb, pub, px0) != 0:
            return None
        return {"H": H, "g": g, "lb": lb, "ub": ub, "xi0": x0}

    @property
    def n_model(self) -> int:
        return (
            27
            if self.config["mpc"]["discretization"] == "euler"
            else (self.nx * self.nx + 4 * self.nx)
        )

    def condense(self, model, xi0) -> tuple[np.ndarray, np.ndarray]:
        """(H, g) of the C structured condensing for a model (N, n_model) and xi0 (nx,)."""
        m = np.ascontiguousarray(_as_f8("model", model, (self.N, self.n_model)))
        x = np.ascontiguousarray(_as_f8("xi0", xi0, (self.nx,)))
        H, pH = _buffer(self.nv, self.nv)
        g, pg = _buffer(self.nv)
        st = self._lib.mpc_condense(
            self._open(), m.ctypes.data_as(_REAL_P), x.ctypes.data_as(_REAL_P), pH, pg
        )
        if st != 0:
            raise Se23genError(f"se23_mpc_condense returned status {st}")
        return H, g


# --------------------------------------------------------------------------------------
# The LQR
# --------------------------------------------------------------------------------------


class CLQR(_CWorkspace):
    """The C TV-LQR law (``PREFIX_lqr_*``) over a gain table, behind the controller interface.

    ``step(t, state, window)`` looks the gain up at ``t`` and, as TVLQR,
    advances the integral state by ``dt`` per step.

    ``gains`` (n_steps, 4, nx) with nx 12 (integral) or 9; row k is the gain at
    ``t0 + k dt``; ``c1`` the integral constant.  The limits are those baked
    into the library (``generated/NAME``, default ``"mpc"``, or ``directory``:
    any generated folder, e.g. another vehicle's); ``params``, when given, must
    equal them.  ``integral_max`` clamps every |xi_int_i| (anti-windup).  The
    table is always copied (a caller that later changes its array changes
    nothing here) and kept alive here (the C reads it in place).
    """

    n_stages = 1
    _prefix = "lqr"

    def __init__(
        self,
        gains,
        *,
        t0: float = 0.0,
        dt: float = 0.002,
        c1: float = 0.01,
        name: str = "lqr",
        library: str = LQR_LIBRARY,
        directory=None,
        params: QuadrotorParams | None = None,
        integral_max: float = 2.0,
    ) -> None:
        self._ws = None
        self.name = name
        try:
            a = np.asarray(gains)
            if a.dtype.kind not in "fiu":
                raise TypeError(f"dtype {a.dtype}")
            G = np.array(a, dtype=np.float64, order="C", copy=True)
        except (TypeError, ValueError) as exc:
            raise InputError(f"gains: expected a real (n_steps, 4, 9 or 12) array ({exc})") from exc
        if G.ndim != 3 or G.shape[1] != 4 or G.shape[2] not in (9, 12) or G.shape[0] < 1:
            raise InputError(f"gains: shape {G.shape}, expected (n_steps, 4, 9 or 12)")
        if not np.all(np.isfinite(G)):
            raise InputError("gains: non-finite entries")
        self._lib, self.manifest = load_library(library, directory=directory)
        self.params = QuadrotorParams(**self.manifest["config"]["params"])
        _check_params(f"CLQR({name!r}).params", params, self.manifest["config"]["params"])
        G.setflags(write=False)
        self.gains = G
        self.nx = int(G.shape[2])
        self.t0 = validate.number("CLQR.t0", t0, unit="s")
        self.dt = validate.number("CLQR.dt", dt, 0.0, lo_open=True, unit="s")
        self.window_step = self.dt
        self.c1 = validate.number("CLQR.c1", c1, 0.0, lo_open=True)
        self.integral_max = validate.number(
            "CLQR.integral_max", integral_max, 0.0, 1e6, lo_open=True, unit="m"
        )
        ws = self._lib.lqr_create(
            G.ctypes.data_as(_REAL_P),
            int(G.shape[0]),
            self.nx,
            self.t0,
            self.dt,
            self.c1,
            self.integral_max,
        )
        if not ws:
            raise ConfigError(
                "CLQR",
                "finite t0, dt > 0, c1 > 0, integral_max > 0 (se23_lqr_create refused)",
                (t0, dt, c1, integral_max),
            )
        self._ws = ctypes.c_void_p(ws)
        self._x18, _ = _buffer(18)
        self._stage, _ = _buffer(STAGE_SIZE)
        self._u, _ = _buffer(4)
        self._info = _LQRInfo()
        self._hot_arguments("lqr_step")  # dt: the control period per step, as TVLQR's
        self._a_stage = ctypes.c_void_p(self._stage.ctypes.data)
        self._frozen = False
        self.saturated = False

    def step(self, t, state, window) -> tuple[np.ndarray, StepInfo]:
        """The controller interface; never raises on bad data (ClosedError after close())."""
        ws = self._open()
        rates = self._a_rates
        try:
            if not validate.is_finite_real(t):
                raise InputError("t: not a finite number")
            t = ctypes.c_double(float(t))
            if state.dtype.kind not in "fiu" or window.dtype.kind not in "fiu":
                raise InputError("state / window: not real numbers")
            if state.shape == (18,):
                self._x18[:] = state
            elif state.shape == (15,):
                self._x18[:15] = state
                rates = None
            else:
                raise InputError("state: shape")
            w = window
            if w.ndim == 2 and w.shape[1] == STAGE_SIZE and w.shape[0] >= 1:
                self._stage[:] = w[0]
            elif w.shape == (STAGE_SIZE,):
                self._stage[:] = w
            else:
                raise InputError("window: shape")
        except (AttributeError, TypeError, ValueError):
            return fallback_input(window, self.params), StepInfo(Status.INVALID_INPUT, 0.0, 0)
        status = self._hot_step(
            ws, t, self._a_state, rates, self._a_dt, self._a_stage, self._a_u, self._a_info
        )
        info = self._info
        self.saturated = bool(info.saturated)
        return self._u.copy(), StepInfo(
            _STATUS.get(status, Status.SOLVER_FAILED), info.solve_time_ns * 1e-9, 0
        )


# --------------------------------------------------------------------------------------
# By name
# --------------------------------------------------------------------------------------


def make_c_controller(
    name: str,
    ref,
    params,
    dt: float = 0.002,
    duration: float | None = None,
    *,
    directory=None,
):
    """The C backend of a named controller ("mpc", "mpc-paper", "mpc-preview",
    "mpc-preview-free", "lqr").

    "mpc" / "mpc-paper" / "mpc-preview" load ``generated/NAME/`` (or ``directory``: any
    generated folder, e.g. another vehicle's); their baked params and step
    must equal ``params`` and ``dt``.  "lqr" computes the gain table with the
    Python :class:`~se23gen.controllers.lqr.TVLQR` (same arguments as
    :func:`se23gen.controllers.make_controller`) and applies it in C with the
    limits of ``generated/mpc/`` (or of ``directory``, whose baked params must
    equal ``params``).  ``ref`` must have been built for ``params``' mass
    (ConfigError).  "pid" (and any other name) has no C backend: ConfigError.
    """
    if params is not None:
        check_reference_mass(f"make_c_controller({name!r}).ref", ref, params)
    if name in MPC_CONFIGS:
        return CMPC(name, params=params, dt=dt, directory=directory)
    if name in MPC_VARIANTS:  # the same folder, not handed the run's constraints
        return CMPC(MPC_VARIANTS[name], params=params, dt=dt, directory=directory, label=name,
                    accepts_constraints=False)  # fmt: skip
    if name == "lqr":
        from se23gen.controllers.lqr import TVLQR

        tv = TVLQR(ref, params, dt, duration=duration)
        c = CLQR(
            tv.gains,
            t0=tv.t0,
            dt=tv.dt,
            c1=tv.c1,
            name="lqr",
            params=params,
            directory=directory,
            integral_max=tv.integral_max,
        )
        return c
    raise ConfigError(
        "controller",
        f"a controller with a C backend ({' | '.join(C_CONTROLLERS)}); "
        f"{name!r} runs only with --backend python",
        name,
    )
