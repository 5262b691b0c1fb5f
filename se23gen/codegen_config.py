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
    "QPSettings",
    "c_prefix",
    "config_from_dict",
    "load_config",
    "packaged_configs",
    "template_dir",
]

#: The packaged configurations (``se23gen codegen --all``).
CONFIG_DIR = Path(__file__).resolve().parent / "configs"

_NAME_RE = re.compile(r"[a-z][a-z0-9-]{0,63}")  # fullmatch: no trailing newline


@dataclass(frozen=True)
class QPSettings:
    """Settings of the generated box-QP solver (``[qp]``).

    Fields:
        max_iter: active-set iteration cap per control step, integer in [1, 10000].
    """

    max_iter: int = 100

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "max_iter", validate.integer("qp.max_iter", self.max_iter, 1, 10000)
        )

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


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
        if not isinstance(self.qp, QPSettings):
            raise ConfigError("qp", "a QPSettings", self.qp)
        from se23gen.controllers.base import InputLimits

        if self.limits is None:
            object.__setattr__(self, "limits", InputLimits())
        if not isinstance(self.limits, InputLimits):
            raise ConfigError("limits", "an InputLimits", self.limits)

    @property
    def prefix(self) -> str:
        """The C prefix of the generated symbols (:func:`c_prefix` of the name)."""
        return c_prefix(self.name)

    @property
    def nx(self) -> int:
        return self.mpc.nx

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "mpc": self.mpc.to_dict(),
            "params": self.params.to_dict(),
            "qp": self.qp.to_dict(),
            "limits": self.limits.to_dict(),
        }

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


_SECTIONS = {"mpc", "params", "qp", "limits"}


def config_from_dict(data: dict, *, source: str = "config", default_name: str | None = None):
    """A :class:`CodegenConfig` from a parsed TOML / JSON mapping (errors name the field)."""
    from se23gen.controllers.base import InputLimits
    from se23gen.controllers.mpc_config import MPCConfig

    if not isinstance(data, dict):
        raise ConfigError(
            source, "a table with name, [mpc], [params], [qp], [limits]", type(data).__name__
        )
    unknown = sorted(set(data) - _SECTIONS - {"name"})
    if unknown:
        raise ConfigError(
            f"{source}: {unknown[0]}", "one of name, [mpc], [params], [qp], [limits]", unknown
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
    ):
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
            sections[sec] = cls(**args)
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
