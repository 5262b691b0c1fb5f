"""``build_parser``: the ``se23gen`` command and its subcommands, one builder per group.

Each command group's module adds its subcommands (in the order ``se23gen --help`` lists
them) and names its handler as ``func``; a handler imports the rooms it needs lazily.
"""

from __future__ import annotations

import argparse

from se23gen import __version__
from se23gen.cli import bridge_commands, build_commands, model_commands, run_commands

COMMAND_GROUPS = (model_commands, run_commands, build_commands, bridge_commands)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="se23gen",
        description="SE_2(3) error-dynamics controllers for quadrotors, generated as C.",
    )
    p.add_argument("--version", action="version", version=f"se23gen {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for group in COMMAND_GROUPS:
        group.add_commands(sub)
    return p
