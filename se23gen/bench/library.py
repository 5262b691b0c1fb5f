"""The generated code the bench times: one directory per (config, N).

The committed ``generated/NAME/`` serves the packaged horizon when its sources
are fresh (else a fresh generation from the current config and templates, and
the run's ``library`` field says why); other horizons are generated with
:func:`se23gen.codegen.generate` into ``.bench/gen/NAME-nN/``, cached on the
config hash, the template hashes and the CasADi / se23gen versions.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from se23gen import __version__
from se23gen.bench.options import ROOT, log
from se23gen.exceptions import Se23genError


def _cache_current(cfg, out: Path) -> bool:
    """True when ``out`` holds sources generated from cfg by the present templates/versions."""
    import casadi as ca

    from se23gen import build, codegen

    try:
        m = build.verify_sources(out)
    except Se23genError:
        return False
    if m.get("config_sha256") != cfg.sha256():
        return False
    v = m.get("versions") or {}
    if v.get("casadi") != ca.__version__ or v.get("se23gen") != __version__:
        return False
    tdir = codegen.template_dir()
    tmpl = m.get("templates") or {}
    if set(tmpl) != set(codegen.template_files(m.get("qp_solver", "condensed"))):
        return False
    return all(build.sha256_file(tdir / t) == d for t, d in tmpl.items())


def library_dir(config: str, N: int, work: Path) -> tuple[Path, object, str]:
    """(directory, CodegenConfig, origin) of the generated code of ``config`` at horizon N."""
    from se23gen import build, codegen, runtime

    base = codegen.load_config(codegen.CONFIG_DIR / f"{config}.toml")
    note = ""
    if N == base.mpc.horizon:
        try:
            runtime.load_library(config)  # verifies, checks freshness, rebuilds a stale build
            return build.generated_root() / config, base, f"generated/{config}"
        except Se23genError as exc:
            note = f"generated/{config} not used ({str(exc).splitlines()[0]}): fresh generation"
        cfg = base
    else:
        cfg = dataclasses.replace(base, name=f"{config}-n{N}", mpc=base.mpc.replace(horizon=N))
    out, origin = generated_dir(cfg, work)
    return out, cfg, (f"{origin}; {note}" if note else origin)


def with_solver(cfg, solver: str):
    """``cfg`` with ``[qp] solver`` set (its name says so: the bench's cache key)."""
    qp = dataclasses.replace(cfg.qp, solver=solver)
    return dataclasses.replace(cfg, name=f"{cfg.name}-{solver}", qp=qp)


def generated_dir(cfg, work: Path) -> tuple[Path, str]:
    """(directory, origin) of a fresh generation of ``cfg`` under ``work/gen/``, cached."""
    from se23gen import build, codegen

    out = Path(work) / "gen" / cfg.name
    if _cache_current(cfg, out):
        build.ensure_built(out)
    else:
        log(f"generating {cfg.name} (N = {cfg.mpc.horizon}) into {out}")
        codegen.generate(cfg, out)
    origin = str(out.relative_to(ROOT)) if out.is_relative_to(ROOT) else str(out)
    return out, origin
