"""What code generation reads, without the generator: the configs, their hash, the templates.

A generated directory is fresh when its ``manifest.json`` names the hash of
the present ``se23gen/configs/NAME.toml`` (:meth:`CodegenConfig.sha256`) and
of every template in ``templates/``.  Both the generator
(:mod:`se23gen.codegen`, which re-exports everything here) and the loader of a
generated library (:mod:`se23gen.runtime`) read them from this module, so
loading a library never imports CasADi's code generator or Jinja2.

* :class:`CodegenConfig` -- one generated controller: its name, an
  :class:`~se23gen.controllers.mpc_config.MPCConfig`, the believed
  :class:`~se23gen.model.QuadrotorParams`, :class:`QPSettings` and the
  :class:`~se23gen.controllers.base.InputLimits` baked into the C;
* :func:`load_config` / :func:`config_from_dict` -- a TOML file or mapping to
  a validated config (every error names its field);
* :data:`CONFIG_DIR` / :func:`packaged_configs`, :func:`template_dir`.
"""

from __future__ import annotations

import dataclasses
import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from se23gen import validate
from se23gen.build import sha256_hex
from se23gen.exceptions import ConfigError, Se23genError
from se23gen.model import QuadrotorParams

__all__ = [
    "CONFIG_DIR",
    "CodegenConfig",
    "ERROR_STATE_NAMES",
    "QPSettings",
    "QP_SOLVERS",
    "STAGE_CONSTRAINT_LIMITS",
    "StageConstraints",
    "StateBound",
    "c_prefix",
    "check_state_bounds",
    "config_from_dict",
    "load_config",
    "packaged_configs",
    "template_dir",
]

#: The packaged configurations (``se23gen codegen --all``).
CONFIG_DIR = Path(__file__).resolve().parent / "configs"

_NAME_RE = re.compile(r"[a-z][a-z0-9-]{0,63}")  # fullmatch: no trailing newline


#: The QP solvers a generated step can use (``[qp] solver``); "auto" picks one of
#: the other two by the flop model of :func:`se23gen.qp_choice.choose_solver`.
QP_SOLVERS = ("auto", "condensed", "riccati")

#: The error-state components a ``[[qp.state_bounds]]`` row may bound, in the
#: error's order (docs/CONVENTIONS.md): attitude, velocity, position, integral.
ERROR_STATE_NAMES = tuple(
    f"{blk}_{ax}" for blk in ("theta", "v", "p", "int") for ax in ("x", "y", "z")
)


@dataclass(frozen=True)
class StateBound:
    """One row of a tube around the reference: ``lower <= xi_k[state] <= upper``.

    Imposed on the predicted error xi_k at stages k = 1 .. N (the measured xi_0
    is not the solver's to change).  Fields (``[[qp.state_bounds]]``):

        state: the component, one of :data:`ERROR_STATE_NAMES` ("p_z", "v_x", ...;
            the ``int_*`` ones only with ``mpc.integral``).
        lower, upper: the bounds (m, m/s, rad; None / absent: that side is free), at
            least one given, lower < upper, each |value| <= 1e6.
        soft: an exact-penalty soft row (default true): met exactly whenever it can
            be, violated by the least the penalty allows when it cannot; a hard row
            (false) that cannot be met makes the step SE23_SOLVER_FAILED (the
            previous plan is flown).
        l1, l2: the slack's penalty weights l1 s + 1/2 l2 s^2 of a soft row
            (l1 in [0, 1e12], l2 in (0, 1e12]); l1 must exceed the row's
            multiplier for the penalty to be exact (the default 1e6 is 1e4 times
            the ``mpc`` config's largest state weight).
    """

    state: str
    lower: float | None = None
    upper: float | None = None
    soft: bool = True
    l1: float = 1e6
    l2: float = 1e2

    def validated(self, field: str) -> StateBound:
        validate.choice(f"{field}.state", self.state, ERROR_STATE_NAMES)
        lo = (
            None if self.lower is None else validate.number(f"{field}.lower", self.lower, -1e6, 1e6)
        )
        hi = (
            None if self.upper is None else validate.number(f"{field}.upper", self.upper, -1e6, 1e6)
        )
        if lo is None and hi is None:
            raise ConfigError(f"{field}.lower / upper", "at least one of them", None)
        if lo is not None and hi is not None and not lo < hi:
            raise ConfigError(f"{field}.upper", f"> lower = {lo!r}", hi)
        return StateBound(
            state=self.state,
            lower=lo,
            upper=hi,
            soft=validate.boolean(f"{field}.soft", self.soft),
            l1=validate.number(f"{field}.l1", self.l1, 0.0, 1e12),
            l2=validate.positive(f"{field}.l2", self.l2, 1e12),
        )

    @property
    def index(self) -> int:
        """The component's index in the error state."""
        return ERROR_STATE_NAMES.index(self.state)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def check_row_points(constraints, linearize: str, field: str) -> None:
    """ConfigError unless the stage rows' ``points`` fit the model's ``linearize``: the
    rows at the rollout's points (``points = "rollout"``) need ``linearize = "rollout"``
    (the codegen config's and SE23MPC's rule)."""
    if constraints is not None and constraints.points == "rollout" and linearize != "rollout":
        raise ConfigError(
            f"{field}.points", "'reference' unless mpc.linearize = 'rollout'",
            constraints.points, "the rows' points are the rollout's",
        )  # fmt: skip


def check_state_bounds(rows, mpc, field: str) -> None:
    """ConfigError unless every :class:`StateBound` of ``rows`` names a component of
    ``mpc``'s error state: the ``int_*`` ones need ``mpc.integral`` (with the rate lag and
    no integral, indices 9..11 are the rate errors, not an integral)."""
    for r in rows:
        if r.state.startswith("int_") and not mpc.integral:
            raise ConfigError(
                f"{field}: {r.state}",
                "a component of the model's error state (int_* needs mpc.integral = true)",
                r.state,
            )


#: The limits of a :class:`StageConstraints`, in the order of the C struct
#: ``PREFIX_mpc_constraints`` and of :meth:`StageConstraints.limits_vector` (9 values:
#: the fence's lower corner, its upper corner, the floor, the speed and the tilt limit).
STAGE_CONSTRAINT_LIMITS = ("fence_lower", "fence_upper", "floor", "speed_max", "tilt_max_deg")
#: Allowed ranges of the limits (the C setter checks the same, ``se23_mpc.c.j2``).
STAGE_POSITION_MAX = 1e6  # m, |fence corner|, |floor|
STAGE_SPEED_RANGE = (0.01, 1e3)  # m/s: above the speed row's smoothing eps (1e-3 m/s)
STAGE_WEIGHT_MAX = 1e12
#: Where the position rows are linearised (StageConstraints.points).
STAGE_ROW_POINTS = ("reference", "rollout")
#: The default penalty weights of the stage rows.  l1 by measurement (README "Stage
#: constraints": the C step on ``aggressive``, l1 = 1e1 .. 1e6): from 1e4 on the scenario's
#: limits fly identical runs (the penalty is exact), with unreachable ones 1e4 still left
#: the fence by 6 mm where 1e5 and 1e6 did not, and no value diverged.
DEFAULT_STAGE_L1 = 1e5
DEFAULT_STAGE_L2 = 1e2


@dataclass(frozen=True)
class StageConstraints:
    """Linearised state constraints along the MPC's window (``[constraints]``).

    The physical quantities of the predicted state X_k = X_r,k exp(xi_k)^-1 -- world
    position p, speed |v| and cos(tilt) = e3'R e3 -- linearised at the window's stage
    k reference (:mod:`se23gen.controllers.stage_constraints`) and imposed on xi_k at
    stages 1 .. N.  Every limit is optional (None / absent: that row side is free);
    the rows exist whenever the table does, so each limit can be set at run time
    (``PREFIX_mpc_set_constraints``, :meth:`SE23MPC.set_constraints`).  Fields:

        tilt_max_deg: tilt <= tilt_max_deg, in (0, 90) deg.
        speed_max: |v| <= speed_max, in [0.01, 1000] m/s.
        floor: altitude p_z >= floor (m, world z up), |floor| <= 1e6.
        fence_lower, fence_upper: the geofence box's corners (3 values each, m, world),
            |x| <= 1e6, fence_lower[i] < fence_upper[i] when both are given (and floor <
            fence_upper[2]).
        soft: exact-penalty soft rows (default true): a hard row the inputs cannot meet
            makes the step SE23_INFEASIBLE (the previous plan is flown).
        l1, l2: the slack's penalty l1 s + 1/2 l2 s^2 of a soft row (l1 in [0, 1e12], l2
            in (0, 1e12]).  Defaults :data:`DEFAULT_STAGE_L1` / :data:`DEFAULT_STAGE_L2`
            (chosen by measurement, README "Stage constraints").
        points: where the position rows (geofence, floor) are linearised: "reference"
            (default: at the window's stage k reference, xi = 0) or "rollout" (at the
            rollout's point xi_k of ``mpc.linearize = "rollout"``, which it needs; the
            speed and tilt rows stay at the reference).  Far from the reference (a
            90 deg start) the reference's rows misplace the fence by the error's
            second-order terms; at the rollout's points they are first order about
            the plan the step is linearised along.

    Needs the stage-wise Riccati solver (``[qp] solver`` "riccati" or "auto").
    """

    tilt_max_deg: float | None = None
    speed_max: float | None = None
    floor: float | None = None
    fence_lower: tuple | None = None
    fence_upper: tuple | None = None
    soft: bool = True
    l1: float = DEFAULT_STAGE_L1
    l2: float = DEFAULT_STAGE_L2
    points: str = "reference"

    def validated(self, field: str = "constraints") -> StageConstraints:
        """A copy with every field checked (ConfigError naming ``field.NAME`` and its range)."""
        pmax = STAGE_POSITION_MAX

        def opt(name, fn):
            v = getattr(self, name)
            return None if v is None else fn(f"{field}.{name}", v)

        tilt = opt("tilt_max_deg", lambda f, v: validate.number(
            f, v, 0.0, 90.0, lo_open=True, hi_open=True, unit="deg"))  # fmt: skip
        speed = opt("speed_max", lambda f, v: validate.number(f, v, *STAGE_SPEED_RANGE, unit="m/s"))
        floor = opt("floor", lambda f, v: validate.number(f, v, -pmax, pmax, unit="m"))
        lo = opt("fence_lower", lambda f, v: validate.vector(f, v, 3, -pmax, pmax, unit="m"))
        hi = opt("fence_upper", lambda f, v: validate.vector(f, v, 3, -pmax, pmax, unit="m"))
        if lo is not None and hi is not None:
            for i, axis in enumerate("xyz"):
                if not lo[i] < hi[i]:
                    raise ConfigError(
                        f"{field}.fence_upper", f"> fence_lower on every axis ({lo})", hi,
                        f"{axis}: {lo[i]:g} >= {hi[i]:g}",
                    )  # fmt: skip
        if floor is not None and hi is not None and not floor < hi[2]:
            raise ConfigError(f"{field}.floor", f"< fence_upper[2] = {hi[2]:g} m", floor)
        return StageConstraints(
            tilt_max_deg=tilt,
            speed_max=speed,
            floor=floor,
            fence_lower=lo,
            fence_upper=hi,
            soft=validate.boolean(f"{field}.soft", self.soft),
            l1=validate.number(f"{field}.l1", self.l1, 0.0, STAGE_WEIGHT_MAX),
            l2=validate.positive(f"{field}.l2", self.l2, STAGE_WEIGHT_MAX),
            points=validate.choice(f"{field}.points", self.points, STAGE_ROW_POINTS),
        )

    @classmethod
    def of(cls, field: str, value) -> StageConstraints | None:
        """``value`` (None, a StageConstraints or a table of its fields), validated."""
        if value is None:
            return None
        if isinstance(value, dict):
            names = [f.name for f in dataclasses.fields(cls)]
            bad = sorted(set(value) - set(names))
            if bad:
                raise ConfigError(f"{field}.{bad[0]}", ", ".join(names), value[bad[0]])
            value = cls(**{k: _tuples(v) for k, v in value.items()})
        if not isinstance(value, cls):
            raise ConfigError(field, "a table of StageConstraints fields", value)
        return value.validated(field)

    def with_limits(self, limits, field: str = "set_constraints") -> StageConstraints:
        """A validated copy with the limits of ``limits`` (a mapping of some of
        :data:`STAGE_CONSTRAINT_LIMITS`; a name absent keeps this one's value, None
        removes that limit; or a :class:`se23gen.sim.Constraints`, whose
        ``stage_limits()`` are its fence, floor and tilt limit) -- the run-time setters' rule."""
        if hasattr(limits, "stage_limits"):
            limits = limits.stage_limits()
        if not isinstance(limits, dict):
            raise ConfigError(field, f"a mapping of {', '.join(STAGE_CONSTRAINT_LIMITS)}", limits)
        bad = sorted(set(limits) - set(STAGE_CONSTRAINT_LIMITS))
        if bad:
            raise ConfigError(f"{field}.{bad[0]}", ", ".join(STAGE_CONSTRAINT_LIMITS), bad[0])
        changes = {k: _tuples(v) for k, v in limits.items()}
        return dataclasses.replace(self, **changes).validated(field)

    def limits_vector(self) -> tuple:
        """The 9 limits of the C struct ``PREFIX_mpc_constraints`` (and of the rows'
        CasADi function): fence_lower (3), fence_upper (3), floor, speed_max,
        tilt_max_deg, an absent limit as -inf (lower, floor) or +inf (upper, speed, tilt)."""
        inf = float("inf")
        lo = self.fence_lower if self.fence_lower is not None else (-inf,) * 3
        hi = self.fence_upper if self.fence_upper is not None else (inf,) * 3
        return (
            *(float(x) for x in lo), *(float(x) for x in hi),
            -inf if self.floor is None else float(self.floor),
            inf if self.speed_max is None else float(self.speed_max),
            inf if self.tilt_max_deg is None else float(self.tilt_max_deg),
        )  # fmt: skip

    def limits(self) -> dict:
        """The limits as a mapping (None: absent), :meth:`with_limits`' form."""
        return {k: getattr(self, k) for k in STAGE_CONSTRAINT_LIMITS}

    def to_dict(self) -> dict:
        """The fields given (absent limits left out: TOML has no None)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if d["points"] == "reference":  # absent by default: the hashes of the configs stay
            del d["points"]
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items() if v is not None}


@dataclass(frozen=True)
class QPSettings:
    """Settings of the generated QP solver (``[qp]``).

    Fields:
        max_iter: active-set iteration cap per control step, integer in [1, 10000].
        solver: "condensed" (the dense box QP of the condensed problem: cost
            cubic in N), "riccati" (the stage-wise OCP QP solver, cost linear in N,
            state rows) or "auto" (default: "riccati" when there are state
            bounds, else the cheaper of the two by the flop model,
            :func:`se23gen.qp_choice.choose_solver`).
        state_bounds: the :class:`StateBound` rows (``[[qp.state_bounds]]``;
            "riccati" only), at most 24.
    """

    max_iter: int = 100
    solver: str = "auto"
    state_bounds: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "max_iter", validate.integer("qp.max_iter", self.max_iter, 1, 10000)
        )
        validate.choice("qp.solver", self.solver, QP_SOLVERS)
        rows = self.state_bounds
        if not isinstance(rows, (tuple, list)) or len(rows) > 24:
            raise ConfigError("qp.state_bounds", "a list of at most 24 tables", rows)
        out = []
        for i, row in enumerate(rows):
            field = f"qp.state_bounds[{i}]"
            if isinstance(row, dict):
                names = {f.name for f in dataclasses.fields(StateBound)}
                bad = sorted(set(row) - names)
                if bad:
                    raise ConfigError(f"{field}.{bad[0]}", ", ".join(sorted(names)), row[bad[0]])
                if "state" not in row:
                    raise ConfigError(f"{field}.state", " | ".join(ERROR_STATE_NAMES), "missing")
                row = StateBound(**row)
            if not isinstance(row, StateBound):
                raise ConfigError(field, "a table of StateBound fields", row)
            out.append(row.validated(field))
        object.__setattr__(self, "state_bounds", tuple(out))
        if out and self.solver == "condensed":
            raise ConfigError(
                "qp.solver",
                "'riccati' or 'auto' with state_bounds",
                self.solver,
                "the condensed box QP has no state rows",
            )

    def to_dict(self) -> dict:
        d = {"max_iter": self.max_iter, "solver": self.solver}
        if self.state_bounds:  # absent when empty: the hash of the configs without rows stays
            d["state_bounds"] = [r.to_dict() for r in self.state_bounds]
        return d


@dataclass(frozen=True)
class CodegenConfig:
    """One generated controller: name, MPC settings, believed vehicle, QP settings.

    ``mpc`` is a validated :class:`~se23gen.controllers.mpc_config.MPCConfig`;
    ``limits`` the :class:`~se23gen.controllers.base.InputLimits` baked into the
    C's input checks (``[limits]``; default limits when absent);
    codegen supports ``terminal`` "none" and "dare-hover" (the per-step DARE
    of ``"dare"`` is not generated).  ``params`` is the
    :class:`~se23gen.model.QuadrotorParams` the controller believes.
    """

    name: str
    mpc: Any  # MPCConfig (imported lazily: se23gen.controllers pulls in clarabel)
    params: QuadrotorParams = dataclasses.field(default_factory=QuadrotorParams)
    qp: QPSettings = dataclasses.field(default_factory=QPSettings)
    limits: Any = None  # InputLimits (default limits when None)
    constraints: StageConstraints | None = None  # [constraints]: the linearised stage rows

    def __post_init__(self) -> None:
        from se23gen.controllers.mpc_config import MPCConfig

        if not isinstance(self.name, str) or not _NAME_RE.fullmatch(self.name):
            raise ConfigError("name", "lower-case letters, digits and '-', starting a-z", self.name)
        if not isinstance(self.mpc, MPCConfig):
            raise ConfigError("mpc", "an MPCConfig", self.mpc)
        if self.mpc.terminal not in ("none", "dare-hover"):
            raise ConfigError(
                "mpc.terminal",
                "'none' or 'dare-hover' for generated code",
                self.mpc.terminal,
                "the per-step DARE of 'dare' is not generated",
            )
        if not isinstance(self.params, QuadrotorParams):
            raise ConfigError("params", "a QuadrotorParams", self.params)
        from se23gen.controllers.mpc_config import check_rate_lag_steps

        check_rate_lag_steps(self.mpc, self.params, "mpc")
        check_state_bounds(self.qp.state_bounds, self.mpc, "qp.state_bounds")
        if not isinstance(self.qp, QPSettings):
            raise ConfigError("qp", "a QPSettings", self.qp)
        from se23gen.controllers.base import InputLimits

        if self.limits is None:
            object.__setattr__(self, "limits", InputLimits())
        if not isinstance(self.limits, InputLimits):
            raise ConfigError("limits", "an InputLimits", self.limits)
        object.__setattr__(
            self, "constraints", StageConstraints.of("constraints", self.constraints)
        )
        check_row_points(self.constraints, self.mpc.linearize, "constraints")
        if self.constraints is not None and self.qp.solver == "condensed":
            raise ConfigError(
                "qp.solver", "'riccati' or 'auto' with [constraints]", self.qp.solver,
                "the condensed box QP has no state rows",
            )  # fmt: skip

    @property
    def prefix(self) -> str:
        """The C prefix of the generated symbols (:func:`c_prefix` of the name)."""
        return c_prefix(self.name)

    @property
    def nx(self) -> int:
        return self.mpc.nx

    def to_dict(self) -> dict:
        d = {
            "name": self.name,
            "mpc": self.mpc.to_dict(),
            "params": self.params.to_dict(),
            "qp": self.qp.to_dict(),
            "limits": self.limits.to_dict(),
        }
        if self.constraints is not None:  # absent without the table: the hashes stay
            d["constraints"] = self.constraints.to_dict()
        return d

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): the template context and the hash."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        """The config's hash: sha256 of :meth:`to_json` (the manifest's and the C's)."""
        return sha256_hex(self.to_json().encode())


def c_prefix(name: str) -> str:
    """The C prefix of a config name: its C-identifier form (``mpc-paper`` -> ``mpc_paper``).

    Every exported symbol and type of ``generated/NAME/`` starts with ``PREFIX_``
    and every macro with its upper-case form (``mpc_paper_mpc_step``,
    ``MPC_PAPER_MPC_N``).  A config name is lower-case letters, digits and '-'
    starting with a letter, so the prefix is a C identifier and two names never
    share one.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ConfigError("name", "lower-case letters, digits and '-', starting a-z", name)
    return name.replace("-", "_")


_SECTIONS = {"mpc", "params", "qp", "limits", "constraints"}


def config_from_dict(data: dict, *, source: str = "config", default_name: str | None = None):
    """A :class:`CodegenConfig` from a parsed TOML / JSON mapping (errors name the field)."""
    from se23gen.controllers.base import InputLimits
    from se23gen.controllers.mpc_config import MPCConfig

    if not isinstance(data, dict):
        raise ConfigError(
            source,
            "a table with name, [mpc], [params], [qp], [limits], [constraints]",
            type(data).__name__,
        )
    unknown = sorted(set(data) - _SECTIONS - {"name"})
    if unknown:
        raise ConfigError(
            f"{source}: {unknown[0]}",
            "one of name, [mpc], [params], [qp], [limits], [constraints]",
            unknown,
        )
    name = data.get("name", default_name)
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ConfigError("name", "lower-case letters, digits and '-', starting a-z", name)
    sections = {}
    for sec, cls in (
        ("mpc", MPCConfig),
        ("params", QuadrotorParams),
        ("qp", QPSettings),
        ("limits", InputLimits),
        ("constraints", StageConstraints),
    ):
        if sec == "constraints" and sec not in data:
            continue  # optional: no rows
        table = data.get(sec, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{sec}]", "a table", table)
        known = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(table) - known)
        if bad:
            raise ConfigError(
                f"{source}: {sec}.{bad[0]}", f"a field of [{sec}]: {', '.join(sorted(known))}", bad
            )
        args = {k: _tuples(v) for k, v in table.items()}
        try:
            sections[sec] = cls.of(sec, args) if sec == "constraints" else cls(**args)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc.field}", exc.allowed, exc.value) from exc
    # what the user did not write is named as missing, not as a default's error
    if not data.get("mpc"):
        raise ConfigError(
            f"{source}: [mpc]",
            "a table of MPCConfig fields (required; at least terminal = 'none' | 'dare-hover')",
            "missing",
        )
    if "terminal" not in data["mpc"]:
        raise ConfigError(
            f"{source}: mpc.terminal",
            "'none' or 'dare-hover' (required: the MPCConfig default 'dare' is not generated)",
            "missing",
        )
    return CodegenConfig(name=name, **sections)


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def load_config(path) -> CodegenConfig:
    """Read and validate a codegen TOML file (``name`` defaults to the file stem)."""
    path = Path(path)
    text = validate.read_text(f"--config {path}", path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise Se23genError(f"--config {path}: not valid TOML ({exc})") from exc
    return config_from_dict(data, source=str(path), default_name=path.stem)


def packaged_configs() -> list[Path]:
    """The packaged configuration files, sorted by name."""
    return sorted(CONFIG_DIR.glob("*.toml"), key=lambda p: p.stem)


def template_dir() -> Path:
    """``templates/`` of the checkout, or the copy an installed wheel carries."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "templates", here / "_templates"):
        if (cand / "se23_types.h.j2").is_file():
            return cand
    raise Se23genError("codegen: no templates/ directory found next to the se23gen package")
