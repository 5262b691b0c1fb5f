"""The ``se23gen`` command: the only place that knows every room.

Each subcommand imports what it needs lazily, so ``se23gen --help`` is fast and
a command never pays for rooms it does not use.  Errors in user input are
reported as one line naming the field and the allowed range, exit code 2.

Where each command lives (its parser builder ``add_commands`` and its ``cmd_*`` handler):

* :mod:`~se23gen.cli.model_commands`: ``params``, ``verify``, ``reference``;
* :mod:`~se23gen.cli.run_commands`: ``sim``, ``compare``, ``montecarlo``;
* :mod:`~se23gen.cli.build_commands`: ``codegen``, ``build``, ``bench``;
* :mod:`~se23gen.cli.bridge_commands`: ``fly``, ``sitl``, ``plot-log``.

Shared by them:

* :mod:`~se23gen.cli.parser`: :func:`build_parser`, the top level and the groups in order;
* :mod:`~se23gen.cli.options`: options whose default lives in a config dataclass
  (``FlyConfig``, ``SitlConfig``, ``BenchOptions``) or a function's keywords, and the help
  formatter that shows it;
* :mod:`~se23gen.cli.inputs`: ``--params FILE``, positive durations, worker counts,
  comma-separated lists, ``NAME=NUMBER`` overrides (the rules are
  :mod:`se23gen.validate`'s);
* :mod:`~se23gen.cli.output`: output paths checked before a run, JSON results, the
  metrics table, figures and report.md;
* :mod:`~se23gen.cli.late_cycles`: the late-cycle table of ``plot-log``.
"""

from __future__ import annotations

import sys

# the name tests/test_bridge_cli.py calls the late-cycle table by
from se23gen.cli.late_cycles import late_cycles as _late_cycles  # noqa: F401
from se23gen.cli.parser import build_parser
from se23gen.exceptions import Se23genError

__all__ = ["build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Se23genError as exc:
        print(f"se23gen {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
