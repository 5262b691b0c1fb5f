"""Options whose default lives in a config dataclass: one home for each default.

An option added through :meth:`ConfigDefaults.add` keeps ``None`` ("not given") in the
parser; its handler passes only the given options (:meth:`ConfigDefaults.given`) and the
dataclass (``FlyConfig``, ``SitlConfig``, ``BenchOptions``) supplies the rest.  The help
text reads the default from there when it is shown (:class:`HelpFormatter`), so building
the parser imports none of those rooms (``se23gen --help`` never loads firmware_bridge).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib


class ConfigDefaults:
    """The options of one command whose defaults are the fields of the dataclass
    ``module.name``; ``fields`` maps an option's dest to the field it sets, e.g.
    ``{"rate": "rate_hz"}``.
    """

    def __init__(self, module: str, name: str, fields: dict[str, str] | None = None) -> None:
        self.module = module
        self.name = name
        self.fields = dict(fields or {})

    def default(self, field: str):
        """The dataclass's default of ``field`` (imports its module)."""
        owner = getattr(importlib.import_module(self.module), self.name)
        f = {f.name: f for f in dataclasses.fields(owner)}[field]
        if f.default is not dataclasses.MISSING:
            return f.default
        return f.default_factory()  # type: ignore[misc]

    def add(self, parser, *flags, field: str | None = None, show=None, **kw):
        """``parser.add_argument`` with the default ``None``; ``field`` defaults to
        ``fields[dest]``, and ``show`` turns the default into its help text (e.g. one entry
        of a tuple)."""
        action = parser.add_argument(*flags, default=None, **kw)
        action.config_default = _Shown(self, field or self.fields[action.dest], show)
        return action

    def given(self, args) -> dict:
        """{field: value} of the options in ``fields`` that the user gave."""
        return {
            field: getattr(args, dest)
            for dest, field in self.fields.items()
            if getattr(args, dest) is not None
        }


@dataclasses.dataclass(frozen=True)
class _Shown:
    source: ConfigDefaults
    field: str
    show: object = None

    def value(self):
        value = self.source.default(self.field)
        return value if self.show is None else self.show(value)


class HelpFormatter(argparse.HelpFormatter):
    """Shows the config default of an option added by :meth:`ConfigDefaults.add`.

    Where the help has a ``%(default)`` placeholder the default goes there; otherwise
    " (default: X)" is appended, unless the default is None or False.
    """

    def _expand_help(self, action):
        source = getattr(action, "config_default", None)
        if source is None:
            return super()._expand_help(action)
        shown = copy.copy(action)
        shown.default = source.value()
        hidden = shown.default is None or shown.default is False  # (0 is a default to show)
        if "%(default)" not in (shown.help or "") and not hidden:
            shown.help = (shown.help or "") + " (default: %(default)s)"
        return super()._expand_help(shown)
