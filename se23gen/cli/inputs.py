"""What a user types on the command line, parsed and checked before any work starts.

The rules are :mod:`se23gen.validate`'s; this module adds what is particular to a
command line: ``--params FILE`` (a JSON object of ``QuadrotorParams`` fields),
comma-separated lists (``--horizons``, ``--configs``, ``--fence``, ``--thrust-poly``)
and the SITL's ``NAME=NUMBER`` parameter overrides.  Each error names the flag and the
text the user gave.
"""

from __future__ import annotations

import json
import math

from se23gen import validate
from se23gen.exceptions import ConfigError, Se23genError

PARAMS_HELP = "JSON object of QuadrotorParams fields"


def load_params(path: str | None):
    """The vehicle of ``--params FILE``, or the default ``QuadrotorParams()``."""
    from se23gen.model import QuadrotorParams

    if path is None:
        return QuadrotorParams()
    text = validate.read_text(f"--params {path}", path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise Se23genError(f"--params {path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise Se23genError(f"--params {path}: expected a JSON object of QuadrotorParams fields")
    from dataclasses import fields

    known = {f.name for f in fields(QuadrotorParams)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise Se23genError(
            f"--params {path}: unknown field(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(known))}"
        )
    return QuadrotorParams(**data)


def positive(flag: str, value: float, hi: float = 1e5, unit: str = "s") -> float:
    """A duration (or rate) in (0, hi]."""
    return validate.number(flag, value, 0.0, hi, lo_open=True, unit=unit)


def check_workers(workers: int | None) -> None:
    """``--workers``: None (every core) or a process count in [1, 1024]."""
    if workers is not None:
        validate.integer("--workers", workers, 1, 1024)


def int_list(flag: str, text: str) -> tuple:
    """``"10,20,40"`` as ``(10, 20, 40)``; empty entries are skipped."""
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError as exc:
        raise Se23genError(f"{flag} {text!r}: expected comma-separated integers") from exc


def name_list(text: str) -> tuple:
    """``"mpc, mpc-paper"`` as ``("mpc", "mpc-paper")``; empty entries are skipped."""
    return tuple(c.strip() for c in text.split(",") if c.strip())


# The three parsers below keep their own finiteness test: validate.vector would name the
# parsed tuple, and their errors name the text the user typed.
def _finite_floats(text: str) -> tuple:
    """Comma-separated finite numbers, or () if any entry is not one."""
    try:
        vals = tuple(float(c) for c in text.split(","))
    except ValueError:
        return ()
    return vals if all(math.isfinite(v) for v in vals) else ()


def fence(text: str) -> tuple:
    """``--fence XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX``: a box with each MIN < MAX."""
    vals = _finite_floats(text)
    allowed = "XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX: 6 finite numbers (m), each MIN < MAX"
    if len(vals) != 6:
        raise ConfigError("--fence", allowed, text)
    for axis, (lo, hi) in zip("xyz", (vals[0:2], vals[2:4], vals[4:6])):
        if not lo < hi:
            raise ConfigError("--fence", allowed, text, f"{axis}: {lo:g} >= {hi:g} (inverted box)")
    return vals


def thrust_poly(text: str) -> tuple:
    """``--thrust-poly C0,C1[,C2...]``: the coefficients of a thrust calibration."""
    vals = _finite_floats(text)
    if len(vals) < 2:
        raise ConfigError("--thrust-poly", "C0,C1[,C2...]: at least 2 finite numbers", text)
    return vals


def param_overrides(items, flag: str) -> dict:
    """``NAME=NUMBER`` items as a dict of autopilot parameter overrides."""
    overrides = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            x = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip() or not math.isfinite(x):
            raise ConfigError(flag, "NAME=NUMBER (a finite number)", item)
        overrides[name.strip()] = x
    return overrides
