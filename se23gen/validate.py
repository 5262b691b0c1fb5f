"""The one rule for a user's numbers, vectors, names and paths: validated where they enter.

Every helper raises :class:`~se23gen.exceptions.ConfigError` (or the subclass given
as ``error``) naming the field and the allowed range; none returns a value it
did not check.  The rules, the same everywhere:

* a number is an ``int`` / ``float`` (or a numpy integer / floating scalar):
  never a ``bool`` (``True`` is not 1 s), never a string (``"0.002"`` is not a
  step), never ``None``; finite unless the range says otherwise;
* an integer is an ``int`` (or numpy integer), not a bool, not a float;
* a vector is a list / tuple / numpy array of numbers of the stated length:
  never a string (``"123"`` is not (1, 2, 3)), never a mapping, never a scalar
  unless ``broadcast`` allows it;
* a range is written in interval notation in the error, e.g. ``(0, 90) deg``;
* a path to write is checked (and its directory created) before any work
  starts, so a run never ends in an unwritable path: :func:`output_path`.

The modules that take user input (``model``, ``reference``, ``controllers``,
``error``, ``sim.scenarios``, ``codegen_config``, ``runs``, ``runtime``, ``cli``,
``firmware_bridge``) call these; no module keeps its own "finite number, else
ConfigError".  The real-time path, which never raises, asks the same rule as a
question (:func:`is_finite_real`, :func:`is_number`).
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path
from typing import Any

import numpy as np

from se23gen.exceptions import ConfigError

__all__ = [
    "boolean",
    "choice",
    "interval",
    "integer",
    "is_finite_real",
    "is_number",
    "matrix3",
    "number",
    "one_of",
    "output_path",
    "positive",
    "read_text",
    "rescue",
    "vector",
    "write_text",
]


def interval(lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False, unit: str = ""):
    """``"(0, 90) deg"``, ``"> 0 s"``, ``"a finite number"``: the allowed range as text."""
    u = f" {unit}" if unit else ""
    if lo is None and hi is None:
        return f"a finite number{u}"
    if hi is None:
        return f"{'>' if lo_open else '>='} {lo:g}{u} (finite)"
    if lo is None:
        return f"{'<' if hi_open else '<='} {hi:g}{u} (finite)"
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}{u}"


def is_number(value: Any) -> bool:
    """``value`` is a real number by the rules above (finite or not; never a bool or a string)."""
    if isinstance(value, (bool, np.bool_)):
        return False
    return isinstance(value, (numbers.Real, np.integer, np.floating))


def is_finite_real(value: Any) -> bool:
    """``value`` is a finite real number by the rules above (never a bool or a string).

    The test, not the error: the real-time path (a controller's ``step``, the
    ctypes wrappers) turns a refused value into a status instead of raising;
    :func:`number` is the same rule for a user's input.
    """
    if type(value) is float:  # the real-time path's case, first: x - x is 0 iff finite
        return value - value == 0.0
    if not is_number(value):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:  # an int beyond the float range
        return False


def number(
    field: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    allowed: str | None = None,
    error: type[ConfigError] = ConfigError,
) -> float:
    """``value`` as a finite float within [lo, hi] (open ends by ``lo_open`` / ``hi_open``).

    Refused: bools, strings, None, complex, non-finite values, values outside
    the range.  ``allowed`` replaces the generated range text of the error.
    """
    text = allowed or interval(lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)
    if not is_number(value):
        raise error(field, text, value, "not a number")
    if not is_finite_real(value):
        raise error(field, text, value)
    x = float(value)
    if lo is not None and (x <= lo if lo_open else x < lo):
        raise error(field, text, value)
    if hi is not None and (x >= hi if hi_open else x > hi):
        raise error(field, text, value)
    return x


def positive(
    field: str,
    value: Any,
    hi: float | None = None,
    *,
    hi_open: bool = False,
    unit: str = "",
    allowed: str | None = None,
    error: type[ConfigError] = ConfigError,
) -> float:
    """``value`` as a finite float > 0 (and <= ``hi`` when given): :func:`number` with
    an open lower end at 0, the range of every step, period, length and weight."""
    return number(
        field,
        value,
        0.0,
        hi,
        lo_open=True,
        hi_open=hi_open,
        unit=unit,
        allowed=allowed,
        error=error,
    )


def integer(
    field: str,
    value: Any,
    lo: int | None = None,
    hi: int | None = None,
    *,
    allowed: str | None = None,
    error: type[ConfigError] = ConfigError,
) -> int:
    """``value`` as an int in [lo, hi]; a bool, a float or a string is refused."""
    if allowed is None:
        if lo is not None and hi is not None:
            allowed = f"an integer in [{lo}, {hi}]"
        elif lo is not None:
            allowed = f"an integer >= {lo}"
        elif hi is not None:
            allowed = f"an integer <= {hi}"
        else:
            allowed = "an integer"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise error(field, allowed, value)
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise error(field, allowed, value)
    return v


def boolean(field: str, value: Any, *, error: type[ConfigError] = ConfigError) -> bool:
    """``value`` as a bool: only True / False (a 0 / 1 or "yes" is refused)."""
    if not isinstance(value, (bool, np.bool_)):
        raise error(field, "true or false", value)
    return bool(value)


def choice(field: str, value: Any, options, *, error: type[ConfigError] = ConfigError):
    """``value`` if it is one of ``options`` (compared by equality, strings exactly)."""
    options = tuple(options)
    if not isinstance(value, str) or value not in options:
        raise error(field, " | ".join(repr(o) for o in options), value)
    return value


def one_of(field: str, value: Any, names, *, error: type[ConfigError] = ConfigError) -> str:
    """``value`` if it is one of the registry's ``names`` (a name of a controller, scenario,
    trajectory, backend); the error lists them: "allowed one of a, b, c"."""
    names = tuple(names)
    if not isinstance(value, str) or value not in names:
        raise error(field, f"one of {', '.join(names)}", value)
    return value


def vector(
    field: str,
    value: Any,
    n: int | None = None,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    broadcast: bool = False,
    allowed: str | None = None,
    error: type[ConfigError] = ConfigError,
) -> tuple:
    """``value`` as a tuple of ``n`` finite floats within [lo, hi] (each).

    A sequence (list, tuple, 1-D array) of numbers; a string, a mapping or a
    nested sequence is refused; a bare number only with ``broadcast`` (then it
    is repeated n times).  ``n = None`` accepts any length >= 1.
    """
    rng = interval(lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)
    count = "" if n is None else f"{n} "
    text = allowed or (
        f"{count}finite numbers{f' {unit}' if unit and lo is None and hi is None else ''}"
        + ("" if lo is None and hi is None else f", each in {rng}")
    )
    if broadcast and is_number(value):
        value = (value,) * (1 if n is None else n)
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise error(field, text, value, f"shape {value.shape}")
        items = list(value)
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        raise error(field, text, value, "not a list of numbers")
    if (n is not None and len(items) != n) or not items:
        raise error(field, text, value, f"{len(items)} values")
    out = []
    for i, x in enumerate(items):
        if not is_number(x):
            raise error(field, text, value, f"entry {i} is not a number")
        v = float(x)
        if not math.isfinite(v):
            raise error(field, text, value, f"entry {i} is not finite")
        if (lo is not None and (v <= lo if lo_open else v < lo)) or (
            hi is not None and (v >= hi if hi_open else v > hi)
        ):
            raise error(field, text, value, f"entry {i} = {v:g} outside {rng}")
        out.append(v)
    return tuple(out)


def matrix3(
    field: str,
    value: Any,
    *,
    diagonal_only: bool = False,
    unit: str = "",
    error: type[ConfigError] = ConfigError,
) -> tuple:
    """A 3-vector (the diagonal) or a 3x3 nested sequence of finite numbers, as 3 tuples."""
    u = f" ({unit})" if unit else ""
    text = f"a 3-vector (diagonal) or a 3x3 matrix of finite numbers{u}"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise error(field, text, value)
    if all(is_number(x) for x in value):
        d = vector(field, value, 3, allowed=text, error=error)
        rows = [[d[i] if i == j else 0.0 for j in range(3)] for i in range(3)]
    else:
        rows = [list(vector(field, r, 3, allowed=text, error=error)) for r in value]
    if diagonal_only and any(rows[i][j] != 0.0 for i in range(3) for j in range(3) if i != j):
        raise error(field, "a diagonal matrix (rotor drag acts along body axes)", value)
    return tuple(tuple(r) for r in rows)


def read_text(field: str, path, *, error: type[ConfigError] = ConfigError) -> str:
    """The UTF-8 text of a user's file; a missing, unreadable or non-UTF-8 file is one error."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(field, "a UTF-8 text file", str(p), f"byte {exc.start} is not UTF-8") from None
    except IsADirectoryError:
        raise error(field, "a readable file", str(p), "cannot read: a directory") from None
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise error(field, "a readable file", str(p), f"cannot read: {reason}") from None


def output_path(field: str, path, *, directory: bool = False, create: bool = True) -> Path:
    """Check (and create the parent of) a path a run will write, before the run starts.

    File (``directory=False``): its parent is created if missing, must be a
    writable directory, and the path itself must not be a directory.
    Directory (``directory=True``): created if missing (parents too), must be a
    writable directory.  A component that is a regular file, a permission
    problem or a read-only file system gives one ConfigError naming ``field``.
    """
    if path is None or (isinstance(path, str) and not path):
        raise ConfigError(field, "a path", path)
    p = Path(path)
    d = p if directory else (p.parent if str(p.parent) else Path("."))
    what = "a writable directory (created if missing)" if directory else "a writable file path"
    if not directory and p.is_dir():
        raise ConfigError(field, what, str(p), "it is a directory")
    try:
        if create:
            d.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(field, what, str(p), f"{_blocking_file(d)} is a file") from None
    except NotADirectoryError:
        raise ConfigError(field, what, str(p), f"{_blocking_file(d)} is a file") from None
    except OSError as exc:
        raise ConfigError(field, what, str(p), exc.strerror or str(exc)) from None
    if not d.is_dir():
        raise ConfigError(
            field, what, str(p), f"{_blocking_file(d)} is a file" if d.exists() else "no directory"
        )
    if not os.access(d, os.W_OK | os.X_OK):
        raise ConfigError(field, what, str(p), f"directory {d} is not writable")
    if not directory and p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(field, what, str(p), "the file is not writable")
    return p


def _blocking_file(d: Path) -> Path:
    """The first component of ``d`` that exists and is not a directory."""
    for q in [*reversed(d.parents), d]:
        if q.exists() and not q.is_dir():
            return q
    return d


def write_text(field: str, path, text: str, *, rescue_name: str | None = None) -> Path:
    """Write ``text`` to ``path``; if that fails, to a rescue file, and say where.

    The results of a finished run are never lost to an unwritable path: on any
    OSError the text goes to :func:`rescue`, which raises a
    :class:`~se23gen.exceptions.Se23genError` naming both paths.  Returns the path
    written (``path`` on success).
    """
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
        return p
    except OSError as exc:
        rescue(f"{field} {p}", exc.strerror or str(exc), text, rescue_name or p.name or "output")


def rescue(what: str, reason: str, text: str, name: str = "output"):
    """Save ``text`` to a new file ``$TMPDIR/se23gen-rescued-*-NAME`` (mode 0600) and raise
    a Se23genError naming it: "WHAT: cannot write (REASON); the results were saved to ..."."""
    import tempfile

    from se23gen.exceptions import Se23genError

    fd, rescued = tempfile.mkstemp(prefix="se23gen-rescued-", suffix=f"-{Path(name).name}")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    raise Se23genError(f"{what}: cannot write ({reason}); the results were saved to {rescued}")
