"""Build the committed generated sources into ``generated/NAME/build/libse23_mpc.so``.

No CasADi here: ``make install`` runs ``se23gen build --all`` on the sources
committed under ``generated/``, and :mod:`se23gen.runtime` calls
:func:`ensure_built` before loading a library.

* :func:`verify_sources` checks every file listed in ``manifest.json``
  against its sha256 (a mismatch means hand-edited or half-regenerated
  sources: :class:`GeneratedCodeError` telling the user to run ``make codegen``);
* :func:`build` compiles the manifest's sources with the manifest's recipe
  (``gcc -O3 -fPIC -shared -std=c99``, no ``-march=native`` or
  ``-ffast-math``; ``CC`` overrides the compiler) into a temporary file and
  renames it into place (safe when several processes build at once), then
  writes ``build/build.json``: the sha256 of the manifest it was built from,
  the compiler and flags;
* :func:`is_current` / :func:`ensure_built`: a build is current when
  ``build.json`` names the present manifest's sha256 and the same compiler
  and flags; otherwise it is rebuilt;
* :func:`sha256_hex` / :func:`sha256_file`: the one hash of every manifest
  entry (the generator writes them, the loader and the build check them).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from se23gen.exceptions import Se23genError

__all__ = [
    "BUILD_DIR",
    "CFLAGS",
    "LIBRARY",
    "MANIFEST",
    "GeneratedCodeError",
    "build",
    "build_all",
    "ensure_built",
    "generated_root",
    "is_current",
    "library_path",
    "prefix_of",
    "read_manifest",
    "recipe",
    "sources",
    "sha256_file",
    "sha256_hex",
    "verify_sources",
]

MANIFEST = "manifest.json"
BUILD_DIR = "build"
LIBRARY = "libse23_mpc.so"
STAMP = "build.json"
#: Sources of the host shared library, in link order (a "condensed" folder's; a
#: "riccati" folder has se23_ocp.c in place of se23_qp.c: :func:`sources`).
SOURCES = (
    "se23_model.c",
    "se23_qp.c",
    "se23_mpc.c",
    "se23_lqr.c",
    "se23_timer_posix.c",
)


def sources(solver: str = "condensed") -> tuple[str, ...]:
    """The C sources of a folder whose step uses ``solver`` ("condensed" | "riccati")."""
    qp = {"condensed": "se23_qp.c", "riccati": "se23_ocp.c"}[solver]
    return tuple(qp if f == "se23_qp.c" else f for f in SOURCES)


#: The optimisation level of every build of generated C (the host library, the bench's
#: harness and standalone OCP solver, the compiled peers): -O3, portable (no
#: -march=native, no -ffast-math: the inputs of 2000 rate-lag QPs were bit-identical to
#: the -O2 build's).  Why not -O2: gcc 12's -O2 vectorises only loops whose trip count is
#: a multiple of the vector width, so the Riccati kernels of an odd state count (15 with
#: the rate lag) ran scalar.  ``python tests/ocp_instances.py [--lag] --opt O2 O3`` times
#: both levels round-robin: -O3 / -O2 = 0.95 (rate lag) and 0.93 (12 states) on the
#: present code, 0.83 and 0.89 on the code before its cost-to-go update went triangular.
OPT_LEVEL = "-O3"
#: Flags of the host shared library.
CFLAGS = (OPT_LEVEL, "-fPIC", "-shared", "-std=c99")
LIBS = ("-lm",)


class GeneratedCodeError(Se23genError):
    """Generated code that is missing, stale or does not build."""


def generated_root() -> Path:
    """``generated/`` of the repository checkout."""
    return Path(__file__).resolve().parent.parent / "generated"


def recipe(srcs=SOURCES) -> dict:
    """The build recipe recorded in manifest.json (``srcs``: :func:`sources` of the folder)."""
    return {
        "cflags": list(CFLAGS),
        "libs": list(LIBS),
        "library": LIBRARY,
        "sources": list(srcs),
    }


def sha256_hex(data: bytes) -> str:
    """The hex sha256 of ``data``: every hash of the manifest (config, templates, files)."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    """The hex sha256 of a file's bytes."""
    return sha256_hex(Path(path).read_bytes())


def read_manifest(directory) -> dict:
    """The parsed manifest.json of a generated directory (GeneratedCodeError if missing)."""
    d = Path(directory)
    path = d / MANIFEST
    if not path.is_file():
        raise GeneratedCodeError(
            f"{d}: no generated sources ({MANIFEST} missing): run `make codegen` "
            "(or `se23gen codegen --all`)"
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise GeneratedCodeError(
            f"{path}: not valid JSON ({exc}): run `make codegen` to regenerate"
        ) from exc


def verify_sources(directory) -> dict:
    """The manifest, after checking every listed file against its sha256."""
    d = Path(directory)
    manifest = read_manifest(d)
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise GeneratedCodeError(f"{d / MANIFEST}: lists no files: run `make codegen`")
    for name, digest in sorted(files.items()):
        path = d / name
        if not path.is_file():
            raise GeneratedCodeError(
                f"{d}: generated file {name} is missing: run `make codegen` to regenerate"
            )
        if sha256_file(path) != digest:
            raise GeneratedCodeError(
                f"{d}: {name} does not match its sha256 in {MANIFEST} (edited by hand, or "
                "half-regenerated): run `make codegen` to regenerate"
            )
    return manifest


def prefix_of(manifest: dict) -> str:
    """The C prefix of a generated folder's symbols (``{prefix}_mpc_step``): the manifest's
    ``prefix``; ``se23`` for a folder generated before prefixes (every symbol ``se23_*``)."""
    return str(manifest.get("prefix") or "se23")


def library_path(directory) -> Path:
    return Path(directory) / BUILD_DIR / LIBRARY


def compiler() -> str:
    """The C compiler: $CC, else gcc."""
    return os.environ.get("CC") or "gcc"


def _stamp(manifest_sha: str, cc: str, flags: list[str]) -> dict:
    return {"cc": cc, "cflags": flags, "manifest_sha256": manifest_sha}


def _flags(manifest: dict) -> list[str]:
    rec = manifest.get("build") or recipe()
    return [*rec.get("cflags", CFLAGS)]


def is_current(directory) -> bool:
    """True when build/ holds a library built from the present manifest and recipe."""
    d = Path(directory)
    lib = library_path(d)
    stamp = d / BUILD_DIR / STAMP
    if not (lib.is_file() and stamp.is_file() and (d / MANIFEST).is_file()):
        return False
    try:
        got = json.loads(stamp.read_text())
    except json.JSONDecodeError:
        return False
    manifest = read_manifest(d)
    want = _stamp(sha256_file(d / MANIFEST), compiler(), _flags(manifest))
    return got == want


def build(directory, *, cc: str | None = None, verify: bool = True) -> Path:
    """Compile ``directory``'s sources into ``build/libse23_mpc.so``; returns its path."""
    d = Path(directory).resolve()
    manifest = verify_sources(d) if verify else read_manifest(d)
    rec = manifest.get("build") or recipe()
    srcs = list(rec.get("sources", SOURCES))
    flags = _flags(manifest)
    libs = list(rec.get("libs", LIBS))
    cc = cc or compiler()
    if shutil.which(cc) is None:
        raise GeneratedCodeError(
            f"{d}: the C compiler {cc!r} is not installed (set CC, or install gcc) "
            f"to build {LIBRARY}"
        )
    bdir = d / BUILD_DIR
    bdir.mkdir(exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".so", dir=bdir)
    os.close(fd)
    cmd = [cc, *flags, "-o", tmp, *srcs, *libs]
    try:
        proc = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
        if proc.returncode != 0:
            raise GeneratedCodeError(
                f"{d}: building {LIBRARY} failed ({' '.join(cmd)}):\n{proc.stderr.strip()}"
            )
        os.replace(tmp, bdir / LIBRARY)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    stamp = _stamp(sha256_file(d / MANIFEST), cc, flags)
    tmp_stamp = bdir / f".{STAMP}.{os.getpid()}"
    tmp_stamp.write_text(json.dumps(stamp, indent=2, sort_keys=True) + "\n")
    os.replace(tmp_stamp, bdir / STAMP)
    return bdir / LIBRARY


def ensure_built(directory) -> Path:
    """The library of ``directory``, verified against its manifest and rebuilt if stale."""
    d = Path(directory)
    verify_sources(d)
    if is_current(d):
        return library_path(d)
    return build(d, verify=False)


def build_all(root=None) -> list[Path]:
    """Build every ``root/*/`` holding a manifest (default: the checkout's ``generated/``)."""
    root = generated_root() if root is None else Path(root)
    if not root.is_dir():
        raise GeneratedCodeError(f"{root}: no generated/ directory: run `make codegen`")
    dirs = sorted(p.parent for p in root.glob(f"*/{MANIFEST}"))
    if not dirs:
        raise GeneratedCodeError(f"{root}: no generated configurations: run `make codegen`")
    return [build(d) for d in dirs]
