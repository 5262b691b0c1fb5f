"""What the commands write: output paths checked up front, JSON results, tables, reports.

A path a run will write is checked (and its directory created) before the run starts;
a finished run's results are never lost to a path that fails after all: they go to a
rescue file that the error names (:func:`se23gen.validate.write_text`,
:func:`se23gen.validate.rescue`).
"""

from __future__ import annotations

import json
from pathlib import Path

from se23gen import validate


def check_output(args, attr: str, *, directory: bool = False) -> None:
    """Check (and create the directory of) the output option ``args.<attr>``, if given."""
    value = getattr(args, attr, None)
    if value:
        flag = "--" + attr.replace("_", "-")
        validate.output_path(flag, value, directory=directory)


def write_json(path: str | None, data, flag: str = "--json") -> None:
    """Write a run's results; if the path fails after all, they go to a named rescue file."""
    if path:
        validate.write_text(flag, path, json.dumps(data, indent=2, allow_nan=True) + "\n")


def write_plots(args, runs, traces, title: str, command: str, results, sub: str = "") -> None:
    """Figures + report.md into ``--plots DIR`` (or its subdirectory ``sub``); the results
    are rescued if the writing fails."""
    if not args.plots:
        return
    from se23gen.report import write_report

    try:
        path = write_report(runs, traces, Path(args.plots) / sub, title, command)
    except OSError as exc:
        text = json.dumps(results, indent=2, allow_nan=True) + "\n"
        validate.rescue(f"--plots {args.plots}", exc.strerror or str(exc), text, "results.json")
    print(f"wrote {path}")


def print_table(runs: list[dict]) -> None:
    """The metrics of each run, one row per run, in the report's columns."""
    from se23gen.report import TABLE_FIELDS, format_cell, table_fields

    fields = table_fields(runs)
    widths = [max(len(label), 9) for _, label, _ in fields]
    if fields is not TABLE_FIELDS:  # with constraints: each column as wide as its longest cell
        widths = [
            max(w, *(len(format_cell(r.get(k, float("nan")), spec)) for r in runs))
            for w, (k, _, spec) in zip(widths, fields)
        ]
    print("  ".join(label.rjust(w) for (_, label, _), w in zip(fields, widths)))
    for r in runs:
        print(
            "  ".join(
                format_cell(r.get(k, float("nan")), spec).rjust(w)
                for (k, _, spec), w in zip(fields, widths)
            )
        )
